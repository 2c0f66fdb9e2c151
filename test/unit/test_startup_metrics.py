"""Start-up error and settling time (analysis.metrics.StartupTracker), by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ude_piezo_control.analysis.metrics import StartupTracker, tracking_metrics

TS = 1e-5


def test_settles_at_the_start_of_the_block_after_the_last_one_beyond_twice_the_rms():
    er = np.ones(2000)
    er[:250] = 10.0
    er[800] = -40.0  # one sample at 8 ms, inside the first 10 ms: the start-up maximum
    t = StartupTracker(TS, 1e-3)  # blocks of 100 samples
    t.update(er)
    # block 2 (samples 200..299): sqrt((50 * 100 + 50 * 1) / 100) = 7.1 > 2; block 8 holds
    # the -40: sqrt((99 + 1600) / 100) = 4.12 > 2, so the run settles at block 9 = 9 ms
    got = t.result(1.0)
    assert got['startup_max_abs_ref_error_m'] == 40.0
    assert got['settling_time_s'] == pytest.approx(9e-3)
    assert t.result(3.0)['settling_time_s'] == pytest.approx(3e-3)  # 4.12 <= 6 now
    assert t.result(100.0)['settling_time_s'] == 0.0
    # RMS over the whole run: (250 x 100 + 1600 + 1749 x 1) / 2000
    assert got['run_rms_ref_error_m'] == pytest.approx(math.sqrt((25000 + 1600 + 1749) / 2000))


def test_the_start_up_maximum_is_taken_over_the_first_10_ms_only():
    er = np.zeros(3000)
    er[999] = 5.0  # t = 9.99 ms: inside
    er[1000] = 50.0  # t = 10 ms: outside
    t = StartupTracker(TS, None)
    t.update(er)
    assert t.result(1.0)['startup_max_abs_ref_error_m'] == 5.0


def test_not_settled_when_the_last_complete_block_is_beyond():
    er = np.ones(1050)
    er[900:1000] = 5.0  # the last complete block (9); 50 samples of block 10 do not count
    t = StartupTracker(TS, 1e-3)
    t.update(er)
    assert t.result(1.0)['settling_time_s'] is None
    t = StartupTracker(TS, 1e-3)
    t.update(np.ones(99))  # no complete block
    assert t.result(1.0)['settling_time_s'] is None


def test_blocks_of_a_fractional_period_start_at_rounded_sample_indices():
    # 1100 Hz at 100 kHz: 90.909 samples a period; block 1 starts at round(90.909) = 91,
    # block 2 at round(181.82) = 182, block 3 at round(272.73) = 273
    er = np.ones(1000)
    er[181] = 30.0  # the last sample of block 1
    t = StartupTracker(TS, 1.0 / 1100.0)
    t.update(er)
    assert t.result(1.0)['settling_time_s'] == pytest.approx(182 * TS)
    er[181], er[182] = 1.0, 30.0  # now the first sample of block 2
    t = StartupTracker(TS, 1.0 / 1100.0)
    t.update(er)
    assert t.result(1.0)['settling_time_s'] == pytest.approx(273 * TS)


def test_chunks_of_any_size_give_the_whole_run_s_answer():
    rng = np.random.default_rng(5)
    er = np.exp(-np.arange(20000) / 3000.0) * rng.normal(size=20000) + 0.1 * rng.normal(size=20000)
    whole = StartupTracker(TS, 1.0 / 1100.0, er.size)
    whole.update(er)
    for _ in range(5):
        t = StartupTracker(TS, 1.0 / 1100.0, er.size)
        cuts = np.sort(rng.integers(0, er.size, size=40))
        for part in np.split(er, cuts):
            t.update(part)
        for steady in (0.05, 0.1, 0.2, 1.0):
            assert t.result(steady) == whole.result(steady)


def test_a_non_finite_run_has_an_infinite_start_up_error_and_no_settling():
    er = np.ones(500)
    er[300] = math.nan
    t = StartupTracker(TS, 1e-3)
    t.update(er)
    assert t.result(1.0) == {
        'startup_max_abs_ref_error_m': math.inf,
        'settling_time_s': None,
        'run_rms_ref_error_m': math.inf,
    }


def test_tracking_metrics_reports_both_against_the_reference_commanded():
    n = 20000
    t = np.arange(n) * TS
    r = 1e-6 + 1e-6 * np.sin(2 * np.pi * 100.0 * t - np.pi / 2)
    y = r - 1e-9 * np.sin(2 * np.pi * 100.0 * t)  # steady e_r: 1 nm amplitude
    y[:50] += 300e-9  # a 300 nm start-up error in the first half millisecond
    m = tracking_metrics(r, r, y, np.zeros(n), TS, (-2.0, 12.0), period_s=0.01)
    assert m['startup_max_abs_ref_error_m'] == pytest.approx(300e-9, rel=1e-3)
    # blocks are 10 ms periods: block 0 holds the 300 nm, block 1 on is within 2x
    assert m['settling_time_s'] == pytest.approx(0.01)
