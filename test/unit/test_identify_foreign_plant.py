"""Issue 16 item 4: a bag from elsewhere, of a plant that is not ours, identified by the CLI.

The stage is simulated here, with nothing of the package: a plain second-order resonance at
1750 Hz, damping 0.07, unit DC gain, discretised by scipy.signal.cont2discrete (ZOH) with two
samples of input delay, behind a hysteresis made of a linear term and one simple backlash
(a play operator of half-width 0.6 V, written out below), and 0.5 nm RMS white sensor noise.
The bags hold only /voltage and /displacement (std_msgs/Float64), written by rosbags' own
Writer with no run info, the command logged 2 us after the measurement of the same sample
(as a controller sends it), so ``identify`` pairs them by log time.

Truth by hand: the small-signal gain around the operating point is the linear term alone
(a reversal smaller than 2 x 0.6 V leaves the backlash where it is), 1.2 um/V.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

TS = 1.0e-5
FN_HZ, ZETA, DELAY = 1750.0, 0.07, 2
K_LIN, K_BACKLASH, HALF_WIDTH_V = 1.2e-6, 0.8e-6, 0.6
CLI = [sys.executable, '-m', 'ude_piezo_control.cli']


def backlash(v, r):
    """Play operator from rest: the output follows the input at distance r, starting at 0."""
    out, w = np.empty(len(v)), 0.0
    for k, x in enumerate(v):
        w = min(max(w, x - r), x + r)
        out[k] = w
    return out


def stage(u, rng):
    """y_k (read before u_k is sent) of the stage for the commands u_k."""
    wn = 2 * math.pi * FN_HZ
    num, den, _ = signal.cont2discrete(([wn * wn], [1.0, 2 * ZETA * wn, wn * wn]), TS, 'zoh')
    b = np.concatenate([np.zeros(DELAY), np.ravel(num)])
    a = np.concatenate([np.ravel(den), np.zeros(DELAY)])
    h = K_LIN * u + K_BACKLASH * backlash(u, HALF_WIDTH_V)
    return signal.lfilter(b, a, h) + 0.5e-9 * rng.standard_normal(u.size)


def write_bag(path, u, y):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    f64 = store.types['std_msgs/msg/Float64']
    t0 = 1_700_000_000_000_000_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cu = w.add_connection('/voltage', 'std_msgs/msg/Float64', typestore=store)
        cy = w.add_connection('/displacement', 'std_msgs/msg/Float64', typestore=store)
        for k in range(u.size):
            t = t0 + k * 10_000
            w.write(cy, t, store.serialize_cdr(f64(data=float(y[k])), f64.__msgtype__))
            w.write(cu, t + 2_000, store.serialize_cdr(f64(data=float(u[k])), f64.__msgtype__))
    return path


@pytest.fixture(scope='module')
def result(tmp_path_factory):
    from ude_piezo_control.core.excitation import identification_runs

    tmp = tmp_path_factory.mktemp('foreign')
    rng = np.random.default_rng(16)
    bags, records = [], {}
    for name, exc, duration in identification_runs(TS):
        u = exc.build()(np.arange(round(duration / TS)) * TS)
        y = stage(u, rng)
        records[name] = (u, y)
        bags.append(write_bag(tmp / name, u, y))
    r = subprocess.run(
        CLI + ['identify', *map(str, bags), '--json'], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), records


def test_the_foreign_resonance_damping_and_gain_come_back(result):
    res, _ = result
    lin = res['linear']
    print(json.dumps({k: v for k, v in res.items() if k != 'bags'}, indent=1))
    assert [b['pairing'] for b in res['bags']] == ['log_time'] * 4
    assert [b['signal'] for b in res['bags']] == ['broadband', 'sine', 'sine', 'sine']
    assert lin['natural_frequency_hz'] == pytest.approx(FN_HZ, rel=0.01)
    assert lin['damping_ratio'] == pytest.approx(ZETA, rel=0.10)
    assert lin['static_gain_m_per_v'] == pytest.approx(K_LIN, rel=0.02)
    assert not lin['second_mode']['demanded']


def test_the_foreign_hysteresis_loop_is_predicted_within_one_percent(result):
    res, records = result
    val = res['validation']
    assert val['bag'].endswith('sine_50hz_held_out')
    assert val['rms_error_percent'] <= 1.0
    # the prediction error is measured against the record itself: its p-p is the bag's
    u, y = records['sine_50hz_held_out']
    assert val['peak_to_peak_m'] == pytest.approx(np.ptp(y[1:]), rel=1e-3)
    # no rate dependence in this stage: the fitted threshold growth at the fastest loop
    # (100 Hz, 4.5 V) stays a small fraction of the backlash
    beta = res['hysteresis']['hysteresis_rate_coefficient_s']
    assert beta * 2 * math.pi * 100.0 * 4.5 < 0.1 * HALF_WIDTH_V
