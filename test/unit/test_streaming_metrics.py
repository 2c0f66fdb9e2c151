"""Streaming metrics: numpy's sums to the last bit, tracking_metrics' dict, theory, traces."""

import math

import numpy as np
import pytest

from ude_piezo_control.analysis import stability
from ude_piezo_control.analysis.metrics import tracking_metrics
from ude_piezo_control.analysis.pairwise import PairwiseSum, envelope_growth
from ude_piezo_control.analysis.runs import build_reference, metrics_of, simulate_run
from ude_piezo_control.analysis.streaming import TRACE_FIELDS, TraceWriter, TrackingAccumulator
from ude_piezo_control.config import build_config
from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.simulate import simulate

LIMITS = (-2.0, 12.0)


def pieces(n, rng, sizes=(1, 3, 8, 100, 129, 1000, 70_000)):
    start = 0
    while start < n:
        stop = min(n, start + int(rng.choice(sizes)))
        yield slice(start, stop)
        start = stop


@pytest.mark.parametrize('leaf', [128, 1000, 65536])
@pytest.mark.parametrize('n', [0, 1, 7, 8, 129, 1000, 65536, 65537, 300_001])
def test_pairwise_sum_is_numpys_to_the_bit(n, leaf):
    rng = np.random.default_rng(n + leaf)
    x = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
    s = PairwiseSum(n, leaf)
    for sl in pieces(n, rng):
        s.add(x[sl])
    assert s.total == np.add.reduce(x)  # == np.sum(x), bit for bit
    # A plain running sum differs (so the test can tell the tree from a loop).
    if n > 1000:
        assert math.fsum(x) != s.total or float(np.cumsum(x)[-1]) != s.total


def test_pairwise_sum_refuses_extra_values_and_early_totals():
    s = PairwiseSum(10)
    s.add(np.ones(4))
    with pytest.raises(ValueError):
        _ = s.total
    with pytest.raises(ValueError):
        s.add(np.ones(7))


def synthetic(n, kind, rng):
    ts = 1e-5
    t = np.arange(n) * ts
    r = 1e-6 + 1e-6 * np.sin(2 * np.pi * 1100.0 * t - np.pi / 2)
    ym = r - 2e-8 * np.sin(2 * np.pi * 1100.0 * t)
    y = ym + 1e-8 * rng.standard_normal(n)
    u = 5.0 + 3.0 * np.sin(2 * np.pi * 1100.0 * t)
    period = 1 / 1100.0
    if kind == 'saturating':
        u[min(n - 1, n // 2 + 17)] = 12.0
    elif kind == 'nan':
        y[n // 3] = np.nan
    elif kind == 'inf in window':
        u[n - 5] = np.inf
    elif kind == 'constant':
        r[:] = 2e-6
        period = None
    elif kind == 'growing':
        y = ym + 1e-9 * np.exp(20.0 * t) * np.sin(2 * np.pi * 3000.0 * t)
    return r, ym, y, u, ts, period


@pytest.mark.parametrize(
    'kind', ['periodic', 'saturating', 'nan', 'inf in window', 'constant', 'growing']
)
@pytest.mark.parametrize('n', [3, 999, 50_000, 200_003])
def test_accumulator_gives_tracking_metrics_exactly(kind, n):
    rng = np.random.default_rng(n)
    r, ym, y, u, ts, period = synthetic(n, kind, rng)
    linear = {'linear_stable': True, 'max_abs_pole': 0.99}
    want = tracking_metrics(
        r, ym, y, u, ts, LIMITS, period, 1100.0, 1.2e-9, noise_std_m=1e-10, linear=linear
    )
    acc = TrackingAccumulator(n, ts, LIMITS, period, 1100.0)
    for sl in pieces(n, rng):
        acc.update(r[sl], ym[sl], y[sl], u[sl])
    got = acc.metrics(linear=linear, lsb_m=1.2e-9, noise_std_m=1e-10)
    assert list(got) == list(want)
    for k in want:
        a, b = got[k], want[k]
        if isinstance(b, float) and math.isnan(b):
            assert isinstance(a, float) and math.isnan(a), k
        else:
            assert a == b, k


def test_rms_and_maximum_of_a_known_sine_by_hand():
    # e = A sin(w t) over whole periods in the window: RMS A / sqrt(2), max A (theory).
    ts, f, a = 1e-5, 1000.0, 3e-8
    n = 200_000
    t = np.arange(n) * ts
    r = np.full(n, 1e-6)
    y = np.full(n, 1e-6)
    ym = y + a * np.sin(2 * np.pi * f * t + 0.3)
    acc = TrackingAccumulator(n, ts, LIMITS, 1 / f)
    for sl in pieces(n, np.random.default_rng(1)):
        acc.update(r[sl], ym[sl], y[sl], np.zeros(sl.stop - sl.start))
    m = acc.metrics()
    assert m['window_s'] == pytest.approx(1.0)
    assert m['rms_error_m'] == pytest.approx(a / math.sqrt(2), rel=1e-9)
    # Sampled 100 times a period the peak is missed by at most half a sample of phase.
    assert a * math.cos(math.pi * f * ts) <= m['max_abs_error_m'] <= a
    assert m['rms_ref_error_m'] == 0.0


def test_accumulator_refuses_more_samples_than_announced_and_early_metrics():
    acc = TrackingAccumulator(10, 1e-5, LIMITS)
    z = np.zeros(6)
    acc.update(z, z, z, z)
    with pytest.raises(ValueError):
        acc.metrics()
    with pytest.raises(ValueError):
        acc.update(z, z, z, z)


@pytest.mark.parametrize(
    'preset, overrides, frequency, duration',
    [
        ('default', [], None, 0.5),
        ('default', [], 100.0, 0.3),
        ('default', [], None, 3.0),  # a window of 150000 samples: several leaves of the sums
        ('low-damping', [], None, 0.05),  # unstable, saturating
        ('default', ['reference.waveform=step'], None, 0.2),
        ('default', ['reference.waveform=chirp'], None, 0.2),
        ('default', ['plant.sensor_noise_std_m=1e-9', 'plant.noise_seed=4'], None, 0.3),
    ],
)
def test_simulate_run_streaming_equals_full_traces(preset, overrides, frequency, duration):
    cfg = build_config(preset, [], overrides, frequency)
    got = simulate_run(cfg, duration)
    ref = build_reference(cfg)
    want = metrics_of(cfg, simulate(cfg.plant, cfg.controller, ref, duration), ref)
    assert got.pop('engine') == 'compiled'
    assert got.pop('duration_s') == pytest.approx(duration)
    assert list(got) == list(want)
    assert got == want


def test_trace_file_holds_the_run(tmp_path):
    cfg = build_config('default', [], [], None)
    path = tmp_path / 'run.npy'
    m = simulate_run(cfg, 0.2, trace=str(path))
    assert m['trace'] == str(path)
    tr = np.load(path, mmap_mode='r')
    res = simulate(cfg.plant, cfg.controller, build_reference(cfg), 0.2)
    assert tr.shape == (res.steps,)
    assert tr.dtype.names == TRACE_FIELDS
    assert np.array_equal(tr['time_s'], res.time_s)
    for f in TRACE_FIELDS[1:]:
        assert np.array_equal(tr[f], getattr(res, f)), f
    assert not (tmp_path / 'run.npy.part').exists()


def test_trace_larger_than_the_disk_refused_before_writing(tmp_path):
    path = tmp_path / 'huge.npy'
    with pytest.raises(ParameterError, match=r'^trace = .*GB.*free'):
        TraceWriter(str(path), 10**15, 1e-5)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('n', [0, 1, 2, 11, 1000, 65537, 300_000])
def test_sliced_envelope_fit_is_the_whole_arrays_fit_to_the_bit(n):
    rng = np.random.default_rng(n)
    t = np.arange(n) * 1e-3
    peaks = 1e-8 * np.exp(0.3 * t) * (1 + 0.2 * rng.random(n))
    peaks[::7] = 0.0  # floored at half an LSB
    want = stability._envelope_growth(peaks, 1e-3, 1.2e-9)
    assert envelope_growth(peaks, 1e-3, 1.2e-9, piece=4096) == want


def test_run_whose_statistics_would_not_fit_refused_up_front():
    # 1e12 samples at 1100 Hz: 5.5e9 reference periods in the window, one peak each.
    with pytest.raises(ParameterError, match=r'^steps = .*GB of memory.*available'):
        TrackingAccumulator(10**12, 1e-5, LIMITS, 1 / 1100.0)
