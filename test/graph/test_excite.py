"""Identification runs: the excitation drives the simulated stage open loop, recorded exactly.

The bag is read with rosbags (not our reader); the voltages must be the excitation's values at
t_k = k T_s and the displacements the plant's open-loop response to them, sample for sample
(the Python plant stepper fed the same voltages).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from ude_piezo_control.config import build_config
from ude_piezo_control.core.excitation import ExcitationParameters
from ude_piezo_control.core.plant import Plant
from ude_piezo_control.nodes.experiment import excite_run

CLI = [sys.executable, '-m', 'ude_piezo_control.cli']


def read(bag: Path) -> dict[str, tuple[list[int], list[float]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, tuple[list[int], list[float]]] = {}
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            value = (
                msg.clock.sec * 10**9 + msg.clock.nanosec
                if conn.msgtype == 'rosgraph_msgs/msg/Clock'
                else msg.data
            )
            times, values = out.setdefault(conn.topic, ([], []))
            times.append(t)
            values.append(value)
    return out


def test_excitation_run_is_the_open_loop_response_sample_for_sample(tmp_path, domain_id):
    cfg = build_config()
    exc = ExcitationParameters(signal='multisine', offset_v=3.0, amplitude_v=0.8, tones=40)
    n = 3000
    out = excite_run(
        cfg, exc, n * cfg.sample_period_s, bag_dir=str(tmp_path / 'b'), domain_id=domain_id
    )
    assert out['recorded'] == {'/clock': n, '/voltage': n, '/displacement': n}
    got = read(tmp_path / 'b')
    ts_ns = round(cfg.sample_period_s * 1e9)
    k = np.arange(n)
    assert got['/clock'][1] == list(k * ts_ns)
    last_y = got['/displacement'][0][-1]
    assert sum(t > last_y for t in got['/voltage'][0]) <= 2  # none after the plant stopped
    u = np.array(got['/voltage'][1])
    np.testing.assert_array_equal(u, exc.build()(k * cfg.sample_period_s))
    plant = Plant(cfg.plant.model())
    y = []
    for uk in u:
        y.append(plant.measurement)
        plant.step(float(uk))
    np.testing.assert_array_equal(np.array(got['/displacement'][1]), np.array(y))
    assert np.ptp(y) > 1e-6  # the stage moved: the comparison is not vacuous


def test_an_excitation_beyond_the_amplifier_is_refused_with_one_line(tmp_path):
    env = dict(os.environ)
    r = subprocess.run(
        CLI + ['excite', '--param', 'offset_v=11.9', '--bag', str(tmp_path / 'x')],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'amplitude_v' in lines[0] and 'amplifier' in lines[0]
    assert not (tmp_path / 'x').exists()
    r = subprocess.run(
        CLI + ['excite', '--param', 'loudness=3'], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and 'KEY one of' in r.stderr


def test_a_wallclock_excitation_is_recorded_with_log_times_and_identified_by_them(
    tmp_path, domain_id
):
    # Wall clock, as against an outside stage driver: both nodes on their own timers (1 ms),
    # no /clock. The bag's log times must be the wall clock's (they were all 0 once: the
    # recorder took /clock's), and identify pairs command and displacement by them.
    from ude_piezo_control.analysis.identify_runs import identify_bags

    ts = 1e-3
    cfg = build_config(
        frequency_hz=10.0,
        overrides=[f'{c}.sample_period_s={ts}' for c in ('plant', 'controller', 'reference')],
    )
    exc = ExcitationParameters(
        signal='sine', frequency_hz=2.0, offset_v=5.0, amplitude_v=4.0, f_max_hz=400.0
    )
    bag = tmp_path / 'w'
    out = excite_run(cfg, exc, 2.0, bag_dir=str(bag), domain_id=domain_id, mode='wallclock')
    assert out['mode'] == 'wallclock' and out['deadline_misses'] is not None
    got = read(bag)
    assert '/clock' not in got
    for topic in ('/voltage', '/displacement'):
        t = np.array(got[topic][0], dtype=np.int64)
        assert t.size > 1000, topic  # ~2000 samples in 2 s
        assert np.all(np.diff(t) >= 0) and 1.5e9 < t[-1] - t[0] < 4e9, topic
    u = np.array(got['/voltage'][1])
    # from rest (the ramp-in), then offset +- amplitude
    assert u[0] == 0.0 and u.min() >= 0.0 and u.max() <= 9.0 + 1e-9
    assert u[100:].min() >= 1.0 - 1e-9
    res = identify_bags([bag])
    assert res['bags'][0]['pairing'] == 'log_time'
    assert res['hysteresis']['fit_rms_error_percent'] < 2.0, res['hysteresis']
