"""The DAC delay and the sample timing, measured from outside the loop (offline part).

The stated convention (plant.py, DESIGN.md 5): at sample k the sensor reads y_k, the controller
computes u_k, and the DAC holds u_k over [k + d, k + d + 1), d = ``input_delay_samples``. So
a command that first differs from zero at sample K changes the displacement first at sample
K + d + 1: d samples of computation delay plus the one sample the stage needs to integrate
the held input. Each case below applies a command of its own and looks only at the
displacement (the true position, or the sensor reading).

The first value after the onset is computed by hand and by scipy: a command jump of V volts in
one sample raises every rate-dependent threshold by beta G |dV| / T_s (1.5 G V here, more than
the jump G V itself), so no play operator moves on that sample; the hysteresis output is the
linear term a_0 G V. The stage then answers with its ZOH step response (scipy ``dlsim``).
"""

import numpy as np
import pytest
from oracle_helpers import run_open_loop, stage_response

from ude_piezo_control.core.plant import Plant, PlantParameters
from ude_piezo_control.core.reference import Step
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters

K = 20
STEPS = 60
V = 1.0


def first_change(x):
    nz = np.flatnonzero(np.asarray(x) != 0.0)
    return int(nz[0]) if nz.size else None


def expected_impulse_response(pp, onset, steps):
    """Position for an impulse of V volts at sample K, by hand + scipy (module notes)."""
    h = np.zeros(steps)
    h[onset] = pp.hysteresis_linear_gain_m_per_v * pp.amplifier_gain * V
    return stage_response(pp.resonance_frequency_hz, pp.damping_ratio, pp.sample_period_s, h)


def impulse():
    u = np.zeros(STEPS)
    u[K] = V
    return u


@pytest.mark.parametrize('delay', [0, 1, 2, 5])
def test_plant_stepper_impulse_appears_delay_plus_one_samples_later(delay):
    pp = PlantParameters(input_delay_samples=delay)
    plant = Plant(pp.model())
    y = []
    for u in impulse():
        y.append(plant.position_m)
        plant.step(float(u))
    assert first_change(y) == K + delay + 1
    want = expected_impulse_response(pp, K + delay, STEPS)
    np.testing.assert_allclose(y, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))


@pytest.mark.parametrize('engine', ['compiled', 'python'])
@pytest.mark.parametrize('delay', [0, 1, 3])
def test_simulate_impulse_appears_delay_plus_one_samples_later(delay, engine):
    pp = PlantParameters(input_delay_samples=delay)
    res = run_open_loop(pp, impulse(), engine)
    assert first_change(res.command_v) == K
    assert first_change(res.position_m) == K + delay + 1
    assert first_change(res.measurement_m) == K + delay + 1
    want = expected_impulse_response(pp, K + delay, STEPS)
    np.testing.assert_allclose(res.position_m, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))


@pytest.mark.parametrize('engine', ['compiled', 'python'])
@pytest.mark.parametrize('delay', [0, 1, 3])
def test_closed_loop_reference_step_timing(delay, engine):
    """The real controller: r steps at t = K T_s -> u moves at K -> y moves at K + d + 1."""
    pp = PlantParameters(input_delay_samples=delay)
    cp = ControllerParameters()
    ts = pp.sample_period_s
    res = simulate(pp, cp, Step(1e-6, 0.0, K * ts), steps=STEPS, engine=engine)
    np.testing.assert_array_equal(res.time_s, np.arange(STEPS) * ts)
    assert first_change(res.reference_m) == K  # the reference is sampled at t_k = k T_s
    assert first_change(res.command_v) == K  # the UDE feeds r_k through within the sample
    assert first_change(res.position_m) == K + delay + 1
    # The onset value: the command u_K through the linear term and the stage (by hand).
    h = np.zeros(STEPS)
    h[K + delay] = pp.hysteresis_linear_gain_m_per_v * pp.amplifier_gain * res.command_v[K]
    want = stage_response(pp.resonance_frequency_hz, pp.damping_ratio, ts, h)
    assert res.position_m[K + delay + 1] == pytest.approx(want[K + delay + 1], rel=1e-9)
