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
    p = ExcitationParameters(signal=signal, f_min_hz=100.0, f_max_hz=8000.0, tones=30)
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
    p = ExcitationParameters(signal='sine', frequency_hz=10.0, amplitude_v=2.0, offset_v=4.0)
    e = p.build()
    assert e.crest_factor() == pytest.approx(math.sqrt(2.0), rel=1e-6)
    u = e(np.arange(0, 0.1, TS))
    assert u.max() == pytest.approx(6.0, abs=1e-6) and u.min() == pytest.approx(2.0, abs=1e-6)


def test_prbs_is_a_maximum_length_sequence() -> None:
    p = ExcitationParameters(signal='prbs', hold_s=TS, amplitude_v=1.0)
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

    p = ExcitationParameters(signal='chirp', f_min_hz=100.0, f_max_hz=5000.0, period_s=0.05)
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
    ],
)
def test_out_of_range_excitations_are_refused_with_the_field(kwargs, field) -> None:
    with pytest.raises(ParameterError) as info:
        ExcitationParameters(**kwargs)
    assert info.value.field == field
