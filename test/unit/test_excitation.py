"""Excitation signals against their definitions: spectra, bounds, sequence properties."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.excitation import (
    PRBS_BITS,
    ExcitationParameters,
    tone_frequencies_hz,
)

TS = 1.0e-5


@pytest.mark.parametrize('signal', ['multisine', 'random_phase'])
def test_multisine_has_equal_lines_on_its_grid_and_nothing_between(signal: str) -> None:
    p = ExcitationParameters(
        signal=signal, f_min_hz=100.0, f_max_hz=8000.0, tones=30, ramp_in_s=0.0
    )
    e = p.build()
    n = round(p.period_s / TS)  # one whole period: no leakage
    x = e(np.arange(n) * TS) - p.offset_v
    spec = np.abs(np.fft.rfft(x)) * 2.0 / n
    lines = np.round(tone_frequencies_hz(p) * p.period_s).astype(int)
    assert lines.size == e.frequencies_hz.size >= 25  # log spacing merges a few low tones
    on = spec[lines]
    np.testing.assert_allclose(on, on[0], rtol=1e-9)  # a flat amplitude spectrum
    off = np.delete(spec, lines)
    assert off.max() < 1e-9 * on[0]
    assert np.max(np.abs(x)) <= p.amplitude_v * (1 + 1e-12)
    assert np.max(np.abs(x)) >= 0.97 * p.amplitude_v
    # crest factor: peak over RMS, the RMS of N equal tones being a sqrt(N / 2)
    assert e.crest_factor() == pytest.approx(np.max(np.abs(x)) / (on[0] * math.sqrt(on.size / 2)))


def test_a_single_sine_has_crest_factor_sqrt2_and_its_amplitude() -> None:
    p = ExcitationParameters(
        signal='sine', frequency_hz=10.0, amplitude_v=2.0, offset_v=4.0, ramp_in_s=0.0
    )
    e = p.build()
    assert e.crest_factor() == pytest.approx(math.sqrt(2.0), rel=1e-6)
    u = e(np.arange(0, 0.1, TS))
    assert u.max() == pytest.approx(6.0, abs=1e-6) and u.min() == pytest.approx(2.0, abs=1e-6)


def test_prbs_is_a_maximum_length_sequence() -> None:
    p = ExcitationParameters(signal='prbs', hold_s=TS, amplitude_v=1.0, ramp_in_s=0.0)
    e = p.build()
    n = (1 << PRBS_BITS) - 1
    x = e(np.arange(2 * n) * TS) - p.offset_v
    assert set(np.unique(x)) == {-1.0, 1.0}
    np.testing.assert_array_equal(x[:n], x[n:])  # period 2^15 - 1 bits
    assert int(np.sum(x[:n] > 0)) == (n + 1) // 2  # one more 1 than 0
    # two-valued circular autocorrelation: n at lag 0, -1 at every other lag
    acf = np.fft.irfft(np.abs(np.fft.rfft(x[:n])) ** 2, n)
    assert round(acf[0]) == n
    np.testing.assert_allclose(acf[1:], -1.0, atol=1e-6)


def test_chirp_is_scipys_logarithmic_chirp_repeated() -> None:
    from scipy.signal import chirp

    p = ExcitationParameters(
        signal='chirp', f_min_hz=100.0, f_max_hz=5000.0, period_s=0.05, ramp_in_s=0.0
    )
    e = p.build()
    t = np.arange(0, 2 * p.period_s, TS)
    want = p.amplitude_v * chirp(
        t % p.period_s, f0=100.0, t1=p.period_s, f1=5000.0, method='logarithmic', phi=-90.0
    )
    np.testing.assert_allclose(e(t) - p.offset_v, want, atol=1e-9)


@pytest.mark.parametrize(
    'kwargs, field',
    [
        ({'offset_v': 11.8, 'amplitude_v': 0.5}, 'amplitude_v'),
        ({'offset_v': -1.8, 'amplitude_v': 0.5}, 'amplitude_v'),
        ({'f_max_hz': 60000.0}, 'f_max_hz'),
        ({'signal': 'square'}, 'signal'),
        ({'f_min_hz': 5000.0, 'f_max_hz': 100.0}, 'f_min_hz'),
        # inside the amplifier (-2 .. 12 V) but outside the nominal travel 0 .. 10 V
        ({'offset_v': 10.2, 'amplitude_v': 0.5}, 'offset_v'),
        ({'offset_v': 0.3, 'amplitude_v': 0.5}, 'offset_v'),
        # inside the travel, but 2 x 4.6 V = 9.2 V > 0.9 x 10 V
        ({'offset_v': 5.0, 'amplitude_v': 4.6}, 'amplitude_v'),
        ({'offset_v': 5.0, 'amplitude_v': 2.6, 'max_travel_fraction': 0.5}, 'amplitude_v'),
        ({'travel_min_v': 5.0, 'travel_max_v': 5.0}, 'travel_min_v'),
    ],
)
def test_out_of_range_excitations_are_refused_with_the_field(kwargs, field) -> None:
    with pytest.raises(ParameterError) as info:
        ExcitationParameters(**kwargs)
    assert info.value.field == field


def test_the_largest_excitation_the_travel_fraction_allows_is_accepted() -> None:
    p = ExcitationParameters(signal='sine', offset_v=5.0, amplitude_v=4.5)  # 0.5 .. 9.5 V
    assert 2 * p.amplitude_v == pytest.approx(p.max_travel_fraction * 10.0)
    ExcitationParameters(offset_v=5.0, amplitude_v=5.0, max_travel_fraction=1.0)


@pytest.mark.parametrize('signal', ['multisine', 'sine', 'chirp', 'prbs'])
def test_the_ramp_in_starts_at_rest_and_leaves_the_signal_unchanged_after_it(signal) -> None:
    ramp = 0.004
    with_ramp = ExcitationParameters(signal=signal, offset_v=5.0, ramp_in_s=ramp).build()
    without = ExcitationParameters(signal=signal, offset_v=5.0, ramp_in_s=0.0).build()
    t = np.arange(0, 0.01, TS)
    u, u0 = with_ramp(t), without(t)
    assert u[0] == 0.0  # the stage at rest
    after = t >= ramp
    np.testing.assert_array_equal(u[after], u0[after])
    # the raised cosine by hand at a quarter, half and three quarters of the ramp
    for frac, gain in ((0.25, (1 - math.cos(math.pi / 4)) / 2), (0.5, 0.5), (0.75, 0.8535534)):
        k = round(frac * ramp / TS)
        assert u[k] == pytest.approx(gain * u0[k], rel=1e-6)
    if signal == 'sine':
        # a smooth start: |d(s u)/dt| <= max|s'| max|u| + max|u'| = (5 + 0.5) pi / (2 ramp)
        # + 2 pi 10 Hz 0.5 V, per sample T_s (a jump would be 5 V in one sample)
        bound = (5.5 * math.pi / (2 * ramp) + 2 * math.pi * 10.0 * 0.5) * TS
        assert 0.9 * bound < np.max(np.abs(np.diff(u))) <= bound
