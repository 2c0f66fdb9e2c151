"""Anti-windup: an out-of-reach reference saturates the amplifier; the loop must recover."""

import numpy as np
import pytest

from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sampled
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters


def out_of_reach(hold_s):
    # Ramp to 45 um (beyond the ~41 um that 12 V gives), hold, ramp back to 20 um.
    t = (0.0, 0.02, 0.02 + hold_s, 0.03 + hold_s, 0.09 + hold_s)
    return Sampled(t, (0.0, 45e-6, 45e-6, 20e-6, 20e-6)), t[3], t[-1]


def recovery(anti_windup, hold_s):
    ref, back, end = out_of_reach(hold_s)
    c = ControllerParameters(internal_model_frequency_hz=1100.0, anti_windup=anti_windup)
    r = simulate(preset('default'), c, ref, end)
    after = r.time_s >= back
    e = r.tracking_error_m[after]
    bad = np.nonzero(np.abs(e) > 50e-9)[0]
    settle = (bad[-1] + 1) * r.sample_period_s if bad.size else 0.0
    saturated = np.count_nonzero(r.command_v >= c.voltage_max_v)
    return settle, float(np.max(np.abs(e))), r.controller_state_max, saturated


def test_without_anti_windup_recovery_grows_with_saturation_time():
    s1, e1, x1, n1 = recovery(False, 0.02)
    s2, e2, x2, n2 = recovery(False, 0.05)
    assert n1 > 500 and n2 > n1  # the amplifier really saturates, longer in the second run
    assert s2 > s1 + 5e-3  # windup: the longer the saturation, the later the recovery
    assert x2[0] > 1.5 * x1[0]  # the integrator state keeps growing while saturated
    assert e1 > 10e-6  # and the stage stays stuck far from the returned reference


def test_with_anti_windup_recovery_is_independent_of_saturation_time():
    s1, e1, x1, _ = recovery(True, 0.02)
    s2, e2, x2, _ = recovery(True, 0.05)
    assert s2 == pytest.approx(s1, abs=0.5e-3)
    np.testing.assert_allclose(x2, x1, rtol=1e-6)  # states bounded by the saturated level
    s_off, e_off, _, _ = recovery(False, 0.05)
    assert s2 < s_off - 5e-3 and e2 < e_off / 2
    # After recovering it tracks again (the loop did not go unstable).
    assert s2 < 0.02


def test_anti_windup_changes_nothing_inside_the_limits():
    from ude_piezo_control.core.reference import Sine

    a = simulate(
        preset('default'), ControllerParameters(anti_windup=True), Sine(1100.0), steps=20000
    )
    b = simulate(
        preset('default'), ControllerParameters(anti_windup=False), Sine(1100.0), steps=20000
    )
    np.testing.assert_array_equal(a.command_v, b.command_v)


def test_saturated_controller_dynamics_are_the_filter_poles():
    c = ControllerParameters(internal_model_frequency_hz=1100.0)
    d = c.discretise()
    closed = d.phi - np.outer(d.gamma_aw, d.c)
    got = np.sort_complex(np.linalg.eigvals(closed))
    want = np.sort_complex(np.exp(c.filter().denominator_roots() * c.sample_period_s))
    # The double root of D splits by sqrt(eps) under rounding: compare the polynomials.
    np.testing.assert_allclose(np.poly(got).real, np.poly(want).real, atol=1e-9)
    assert np.max(np.abs(got)) < 1.0
