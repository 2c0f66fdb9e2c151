"""record -> identify -> config: identification bags of the simulated stage give its model back.

The truth is the plant preset we excite (resonance 2900 Hz, damping 0.15, one sample of DAC
delay, small-signal gain G (a0 + a_1) by hand, 0.5 nm RMS sensor noise); the bags are recorded
through the graph (``excite_run``, the standard runs of ``identification_runs``) or written by
rosbags' own Writer with no run info (paired by log time then).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from ude_piezo_control.analysis.identify_runs import identify_bags, plant_section
from ude_piezo_control.config import build_config
from ude_piezo_control.core.excitation import ExcitationParameters, identification_runs
from ude_piezo_control.core.plant import Plant
from ude_piezo_control.nodes.experiment import excite_run

CLI = [sys.executable, '-m', 'ude_piezo_control.cli']
NOISE = ['plant.sensor_noise_std_m=5e-10']


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    import ude_test_domains as domains

    tmp = tmp_path_factory.mktemp('ident')
    cfg = build_config(overrides=NOISE)
    paths = {}
    for name, exc, duration in identification_runs(cfg.sample_period_s):
        paths[name] = tmp / name
        excite_run(cfg, exc, duration, bag_dir=str(paths[name]), domain_id=domains.next_domain())
    return paths


def test_the_resonance_and_the_hysteresis_come_back(bags, tmp_path):
    p = build_config(overrides=NOISE).plant
    res = identify_bags(list(bags.values()))
    lin, hyst, val = res['linear'], res['hysteresis'], res['validation']
    print(json.dumps({k: v for k, v in res.items() if k != 'bags'}, indent=1))
    # issue 16 item 3
    assert lin['natural_frequency_hz'] == pytest.approx(2900.0, rel=0.01)
    assert lin['damping_ratio'] == pytest.approx(0.15, rel=0.10)
    gain = p.amplifier_gain * (p.hysteresis_linear_gain_m_per_v + p.hysteresis_weights_m_per_v[0])
    assert lin['static_gain_m_per_v'] == pytest.approx(gain, rel=0.02)
    assert val['rms_error_percent'] <= 1.0 and val['bag'] == str(bags['sine_50hz_held_out'])
    # one DAC sample; the rate-dependent hysteresis adds a little lag at these rates
    assert 0.5e-5 <= lin['delay_s'] <= 1.5e-5
    assert lin['fit_rms_error_db'] < 0.5 and not lin['second_mode']['demanded']
    assert hyst['bags'] == [str(bags['sine_20hz']), str(bags['sine_100hz'])]
    assert hyst['hysteresis_rate_coefficient_s'] > 0.0
    assert [b['pairing'] for b in res['bags']] == ['sample'] * 4
    sec = plant_section(res)
    cfg = build_config(overrides=[f'plant.{k}={v}' for k, v in sec.items() if k.startswith('res')])
    assert cfg.plant.resonance_frequency_hz == pytest.approx(lin['natural_frequency_hz'])


def test_identify_cli_writes_a_plant_and_design_model_config_simulate_reads(bags, tmp_path):
    out = tmp_path / 'stage.yaml'
    r = subprocess.run(
        CLI + ['identify', *map(str, bags.values()), '--json', '--write-config', str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    doc = yaml.safe_load(out.read_text())
    plant = doc['piezo_plant']['ros__parameters']
    dm = doc['ude_controller']['ros__parameters']['design_model']
    assert plant['amplifier_gain'] == dm['amplifier_gain'] == 1.0
    assert dm['resonance_frequency_hz'] == res['linear']['natural_frequency_hz']
    assert dm['damping_ratio'] == plant['damping_ratio'] == res['linear']['damping_ratio']
    for k in ('thresholds_v', 'weights_m_per_v', 'linear_gain_m_per_v'):
        assert (
            dm[f'hysteresis_{k}']
            == plant[f'hysteresis_{k}']
            == res['hysteresis'][f'hysteresis_{k}']
        )
    assert (
        plant['hysteresis_rate_coefficient_s']
        == res['hysteresis']['hysteresis_rate_coefficient_s']
    )
    assert not {'first_order_pole_rad_s', 'first_order_gain_m_per_v_s'} & set(dm)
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
    exc = ExcitationParameters(offset_v=5.0, amplitude_v=0.1, f_min_hz=50.0, f_max_hz=8000.0)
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
    # no run info: a Hann-windowed Welch estimate of a multisine (leakage between its lines)
    # over the whole band, ramp-in included; this test is about the pairing
    assert res['linear']['natural_frequency_hz'] == pytest.approx(2900.0, rel=0.03)
    assert res['hysteresis'] is None and res['linear'] is not None


def test_identify_plots_the_response_and_the_loops(bags, tmp_path):
    r = subprocess.run(
        CLI + ['identify', *map(str, bags.values()), '--plots', str(tmp_path / 'figs')],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    for name in ('bode.png', 'hysteresis.png'):
        png = tmp_path / 'figs' / name
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 20_000
        assert f'figure: {png}' in r.stdout


def foreign_writer_bag(path, topics):
    """A bag from rosbags' own Writer with the given {topic: values}, 10 us apart, no run info."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    f64 = store.types['std_msgs/msg/Float64']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, 'std_msgs/msg/Float64', typestore=store) for t in topics}
        for t, values in topics.items():
            for k, x in enumerate(values):
                msg = store.serialize_cdr(f64(data=float(x)), f64.__msgtype__)
                w.write(conns[t], 1_700_000_000_000_000_000 + k * 10_000, msg)
    return path


def identify_cli(*args):
    return subprocess.run(
        CLI + ['identify', *map(str, args)], capture_output=True, text=True, timeout=120
    )


def test_bad_bags_are_refused_with_one_line_naming_the_problem(tmp_path):
    rng = np.random.default_rng(0)
    no_voltage = foreign_writer_bag(tmp_path / 'nov', {'/displacement': rng.random(500)})
    short = foreign_writer_bag(
        tmp_path / 'short', {'/voltage': rng.random(100), '/displacement': rng.random(100)}
    )
    # white command, displacement unrelated to it: no coherence anywhere
    incoherent = foreign_writer_bag(
        tmp_path / 'incoherent',
        {'/voltage': rng.standard_normal(20000), '/displacement': rng.standard_normal(20000)},
    )
    for bag, words in (
        (no_voltage, ['/voltage']),
        (short, ['100 samples', 'need']),
        (incoherent, ['coherence']),
    ):
        r = identify_cli(bag)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2, r.stderr
        assert len(lines) == 1 and all(w in lines[0] for w in words), r.stderr
        assert 'Traceback' not in r.stderr
