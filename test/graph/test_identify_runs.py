"""record -> identify -> config: identification bags of the simulated stage give its model back.

The truth is the plant preset we excite (resonance 2900 Hz, damping 0.15, one sample of DAC
delay); the bags are recorded through the graph (``excite_run``) or written by rosbags' own
Writer with no run info (paired by log time then).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ude_piezo_control.analysis.identify_runs import identify_bags, plant_section
from ude_piezo_control.config import build_config
from ude_piezo_control.core.excitation import ExcitationParameters
from ude_piezo_control.core.plant import Plant
from ude_piezo_control.nodes.experiment import excite_run

CLI = [sys.executable, '-m', 'ude_piezo_control.cli']


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    import ude_test_domains as domains

    tmp = tmp_path_factory.mktemp('ident')
    cfg = build_config()
    runs = {
        'multisine': (
            ExcitationParameters(offset_v=5.0, amplitude_v=0.1, f_min_hz=500.0, f_max_hz=15000.0),
            0.1,
        ),
        'sine_a': (
            ExcitationParameters(signal='sine', frequency_hz=10.0, offset_v=5.5, amplitude_v=5.5),
            0.1,
        ),
        'sine_b': (
            ExcitationParameters(signal='sine', frequency_hz=13.0, offset_v=3.0, amplitude_v=3.0),
            0.08,
        ),
    }
    paths = {}
    for name, (exc, duration) in runs.items():
        paths[name] = tmp / name
        excite_run(cfg, exc, duration, bag_dir=str(paths[name]), domain_id=domains.next_domain())
    return paths


def test_the_resonance_and_the_hysteresis_come_back(bags, tmp_path):
    res = identify_bags([bags['multisine'], bags['sine_a'], bags['sine_b']])
    lin = res['linear']
    assert lin['natural_frequency_hz'] == pytest.approx(2900.0, rel=0.03)
    assert lin['damping_ratio'] == pytest.approx(0.15, rel=0.25)
    # one DAC sample; the rate-dependent hysteresis adds a little lag at these rates
    assert 0.5e-5 <= lin['delay_s'] <= 1.5e-5
    assert lin['fit_rms_error_db'] < 1.5
    assert res['hysteresis']['fit_rms_error_percent'] < 2.0
    assert res['validation']['rms_error_percent'] < 3.0
    assert [b['pairing'] for b in res['bags']] == ['sample'] * 3
    sec = plant_section(res)
    cfg = build_config(overrides=[f'plant.{k}={v}' for k, v in sec.items() if k.startswith('res')])
    assert cfg.plant.resonance_frequency_hz == pytest.approx(lin['natural_frequency_hz'])


def test_identify_cli_writes_a_plant_config_simulate_reads(bags, tmp_path):
    out = tmp_path / 'stage.yaml'
    r = subprocess.run(
        CLI
        + ['identify', str(bags['multisine']), str(bags['sine_a']), '--json']
        + ['--write-config', str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res['validation'] is None and 'not validated' in ' '.join(res['notes'])
    cfg = build_config(files=[out])
    assert cfg.plant.damping_ratio == pytest.approx(res['linear']['damping_ratio'])
    assert cfg.plant.amplifier_gain == 1.0
    sim = subprocess.run(
        CLI + ['simulate', '--config', str(out), '--duration', '0.02', '--json'],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    assert np.isfinite(json.loads(sim.stdout)['rms_error_m'])  # the identified stage runs


def test_a_foreign_bag_without_run_info_pairs_by_log_time(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    cfg = build_config()
    ts = cfg.sample_period_s
    exc = ExcitationParameters(offset_v=5.0, amplitude_v=0.1, f_min_hz=500.0, f_max_hz=15000.0)
    n = 12000
    u = exc.build()(np.arange(n) * ts)
    plant, y = Plant(cfg.plant.model()), []
    for uk in u:
        y.append(plant.measurement)
        plant.step(float(uk))
    store = get_typestore(Stores.ROS2_JAZZY)
    f64 = store.types['std_msgs/msg/Float64']
    path = tmp_path / 'foreign'
    t0 = 1_700_000_000_000_000_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cu = w.add_connection('/voltage', 'std_msgs/msg/Float64', typestore=store)
        cy = w.add_connection('/displacement', 'std_msgs/msg/Float64', typestore=store)
        for k in range(n):
            t = t0 + k * 10_000
            w.write(cy, t, store.serialize_cdr(f64(data=float(y[k])), f64.__msgtype__))
            w.write(cu, t + 2_000, store.serialize_cdr(f64(data=float(u[k])), f64.__msgtype__))
    res = identify_bags([path])
    assert res['bags'][0]['pairing'] == 'log_time'
    assert res['bags'][0]['sample_period_s'] == pytest.approx(ts)
    assert res['linear']['natural_frequency_hz'] == pytest.approx(2900.0, rel=0.03)
    assert res['hysteresis'] is None and res['linear'] is not None


def test_identify_plots_the_response_and_the_loops(bags, tmp_path):
    r = subprocess.run(
        CLI
        + ['identify', str(bags['multisine']), str(bags['sine_a'])]
        + ['--plots', str(tmp_path / 'figs')],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    for name in ('bode.png', 'hysteresis.png'):
        png = tmp_path / 'figs' / name
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 20_000
        assert f'figure: {png}' in r.stdout
