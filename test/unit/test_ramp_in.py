"""The reference's soft start (reference.ramp_in_s), by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.reference import ReferenceParameters, SignalSamples


def test_the_ramp_is_the_raised_cosine_and_then_the_reference_bit_for_bit():
    plain = ReferenceParameters(frequency_hz=100.0).build()
    ramped = ReferenceParameters(frequency_hz=100.0, ramp_in_s=0.02).build()
    t = np.arange(5000) * 1e-5
    r, r0 = ramped(t), plain(t)
    # w(t) = (1 - cos(pi t / T)) / 2: 0 at t = 0, 1/2 at T/2 (sample 1000), 1 from T on
    assert r[0] == 0.0
    assert r[1000] == pytest.approx(0.5 * r0[1000], rel=1e-15)
    k = 437
    assert r[k] == pytest.approx(r0[k] * (1 - math.cos(math.pi * k * 1e-5 / 0.02)) / 2, rel=1e-14)
    assert np.array_equal(r[2000:], r0[2000:])  # the reference itself once the ramp is over
    assert ramped(np.float64(0.01)) == pytest.approx(0.5 * float(plain(np.float64(0.01))))
    assert ramped.period_s == plain.period_s == pytest.approx(0.01)


def test_a_node_s_samples_equal_the_offline_evaluation():
    ref = ReferenceParameters(frequency_hz=1100.0, ramp_in_s=0.005).build()
    samples = SignalSamples(ref, 1e-5, block=1024)
    t = np.arange(3000, dtype=np.float64) * 1e-5
    offline = ref(t)
    assert [samples.value_at(k) for k in range(3000)] == offline.tolist()


def test_a_negative_ramp_is_refused():
    with pytest.raises(ParameterError, match='ramp_in_s'):
        ReferenceParameters(ramp_in_s=-1.0)
