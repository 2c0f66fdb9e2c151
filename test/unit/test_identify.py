"""System identification (analysis/identify.py) against plants whose truth we chose.

The linear truth is built with scipy.signal.cont2discrete (not our discretisation); the
hysteresis truth for the PI fit is our plant's model, fitted by an independent play operator.
"""

import math

import numpy as np
import pytest
from scipy import signal

from ude_piezo_control.analysis import identify

TS = 1.0e-5


def discrete_truth(fn_hz, zeta, gain, delay_samples):
    """(num, den) in z of a ZOH second-order system with a whole-sample input delay."""
    wn = 2 * math.pi * fn_hz
    num, den, _ = signal.cont2discrete(
        ([gain * wn * wn], [1.0, 2 * zeta * wn, wn * wn]), TS, method='zoh'
    )
    num = np.concatenate([np.zeros(delay_samples), np.ravel(num)])
    den = np.concatenate([np.ravel(den), np.zeros(delay_samples)])
    return num, den


def inside(ci, value):
    return ci[0] <= value <= ci[1]


def multisine(period, periods, f_max_hz, rng):
    """Random-phase multisine over every bin 1 .. f_max of one period, unit RMS."""
    bins = np.arange(1, int(f_max_hz * period * TS) + 1)
    spec = np.zeros(period // 2 + 1, complex)
    spec[bins] = np.exp(2j * np.pi * rng.random(bins.size))
    one = np.fft.irfft(spec, period)
    return np.tile(one / np.std(one), periods)


SYSTEMS = [(2000.0, 0.08, 1.5e-6, 2), (4200.0, 0.3, 0.7e-6, 0)]


def check_fit(fit, fn_hz, zeta, gain, delay):
    assert fit.natural_frequency_hz == pytest.approx(fn_hz, rel=0.01)
    assert fit.damping_ratio == pytest.approx(zeta, rel=0.10)
    assert fit.static_gain_m_per_v == pytest.approx(gain, rel=0.02)
    assert abs(fit.delay_s - delay * TS) < TS


@pytest.mark.parametrize(('fn_hz', 'zeta', 'gain', 'delay'), SYSTEMS)
def test_white_noise_response_and_fit(fn_hz, zeta, gain, delay):
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    rng = np.random.default_rng(3)
    u = rng.standard_normal(2**17) * 0.2
    y = signal.lfilter(num, den, u)
    resp = identify.frequency_response(u, y, TS, nperseg=8192)
    band = (0.2 * fn_hz, 3.0 * fn_hz)
    in_band = (resp.freq_hz > band[0]) & (resp.freq_hz <= band[1])
    # Noiseless: only the Hann window's leakage at the resonance keeps it below 1.
    assert resp.coherence[in_band].min() > 0.99
    # H1 against the truth's own frequency response (scipy.signal.freqz).
    _, h_true = signal.freqz(num, den, worN=resp.freq_hz[in_band], fs=1 / TS)
    rel = np.abs(resp.response_m_per_v[in_band] / h_true - 1)
    assert np.median(rel) < 0.01
    fit = identify.fit_resonance(
        resp.freq_hz, resp.response_m_per_v, resp.coherence, TS, band_hz=band
    )
    print(fit)
    check_fit(fit, fn_hz, zeta, gain, delay)
    assert fit.rms_error_db < 0.1


@pytest.mark.parametrize('estimator', ['H1', 'H2'])
@pytest.mark.parametrize(('fn_hz', 'zeta', 'gain', 'delay'), SYSTEMS)
def test_multisine_fit_and_confidence_intervals(fn_hz, zeta, gain, delay, estimator):
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    rng = np.random.default_rng(5)
    period = 4096
    u = 0.2 * multisine(period, 33, 20e3, rng)
    y = signal.lfilter(num, den, u)[period:]  # one period for the transient to die out
    u = u[period:]
    clean = identify.frequency_response(
        u, y, TS, nperseg=period, window='boxcar', estimator=estimator
    )
    band = (0.2 * fn_hz, 3.0 * fn_hz)
    in_band = (clean.freq_hz > band[0]) & (clean.freq_hz <= band[1])
    assert clean.coherence[in_band].min() > 1 - 1e-9
    _, h_true = signal.freqz(num, den, worN=clean.freq_hz[in_band], fs=1 / TS)
    np.testing.assert_allclose(clean.response_m_per_v[in_band], h_true, rtol=1e-6)
    # H1 is unbiased under output noise, H2 under input noise (Bendat & Piersol): each gets
    # the noise it is meant for.
    if estimator == 'H1':
        y = y + 0.05 * np.std(y) * rng.standard_normal(y.size)
    else:
        u = u + 0.05 * np.std(u) * rng.standard_normal(u.size)
    resp = identify.frequency_response(
        u, y, TS, nperseg=period, window='boxcar', estimator=estimator
    )
    assert resp.window_enbw_bins == pytest.approx(1.0)
    fit = identify.fit_resonance(
        resp.freq_hz,
        resp.response_m_per_v,
        resp.coherence,
        TS,
        band_hz=band,
        window_enbw_bins=resp.window_enbw_bins,
    )
    print(fit)
    check_fit(fit, fn_hz, zeta, gain, delay)
    assert inside(fit.natural_frequency_ci_hz, fn_hz)
    assert inside(fit.damping_ratio_ci, zeta)
    assert inside(fit.static_gain_ci_m_per_v, gain)
    assert inside(fit.delay_ci_s, delay * TS)


def test_confidence_intervals_cover_the_truth_about_95_percent_of_the_time():
    fn_hz, zeta, gain, delay = SYSTEMS[0]
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    period = 2048
    u = 0.2 * multisine(period, 17, 20e3, np.random.default_rng(11))
    y = signal.lfilter(num, den, u)[period:]
    u = u[period:]
    truth = (fn_hz, zeta, gain, delay * TS)
    hits = np.zeros(4, int)
    runs = 20
    for seed in range(runs):
        noise = np.random.default_rng(100 + seed).standard_normal(y.size)
        resp = identify.frequency_response(
            u, y + 0.1 * np.std(y) * noise, TS, nperseg=period, window='boxcar'
        )
        fit = identify.fit_resonance(
            resp.freq_hz,
            resp.response_m_per_v,
            resp.coherence,
            TS,
            band_hz=(400.0, 6000.0),
            window_enbw_bins=1.0,
        )
        cis = (
            fit.natural_frequency_ci_hz,
            fit.damping_ratio_ci,
            fit.static_gain_ci_m_per_v,
            fit.delay_ci_s,
        )
        hits += [inside(ci, t) for ci, t in zip(cis, truth)]
    print('coverage of fn, zeta, K, tau in', runs, 'runs:', hits)
    # Binomial(20, 0.95): fewer than 15 hits has probability 3e-4; a too wide interval would
    # pass, so the widths are bounded too (a few per mille of the value at 10 % noise).
    assert hits.min() >= 15
    assert fit.natural_frequency_ci_hz[1] - fit.natural_frequency_ci_hz[0] < 0.01 * fn_hz
