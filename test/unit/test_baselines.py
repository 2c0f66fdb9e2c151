"""Baselines: Ziegler-Nichols rule, inverse PI, compiled loop == plain Python, stability."""

import math

import numpy as np
import pytest

from ude_piezo_control.analysis.metrics import tracking_metrics
from ude_piezo_control.baselines import (
    BaselineDesign,
    InversePIModel,
    InversePrandtlIshlinskii,
    conventional_ude,
    inverse_pi_baseline,
    linear_plant_response,
    pid_baseline,
    simulate_baseline,
    ultimate_point,
    ziegler_nichols_pi,
    ziegler_nichols_pid,
)
from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii
from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine, Step
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters

SIGNALS = [
    'measurement_m',
    'position_m',
    'command_v',
    'unsaturated_command_v',
    'reference_model_m',
    'tracking_error_m',
]


def metrics(res, f):
    return tracking_metrics(
        res.reference_m,
        res.reference_model_m,
        res.measurement_m,
        res.command_v,
        res.sample_period_s,
        (-2.0, 12.0),
        1.0 / f,
        f,
    )


# --- the PID rule -----------------------------------------------------------------------------


def test_ultimate_point_numbers_of_the_docstring():
    up = ultimate_point(preset('default'))
    assert up.frequency_hz == pytest.approx(4143.4, abs=0.2)
    assert up.gain_v_per_m == pytest.approx(3.290e5, rel=1e-3)
    assert up.period_s == pytest.approx(241.3e-6, rel=1e-3)
    # -180 deg and |P| = 1 / K_u at the crossing.
    p = linear_plant_response(preset('default'), np.array([up.frequency_hz]))[0]
    assert abs(np.angle(-p)) < 1e-8
    assert abs(p) * up.gain_v_per_m == pytest.approx(1.0, rel=1e-12)


def _p_loop_max_pole(plant, kp):
    """max |pole| of the linear loop u = -kp y (plant slope a_0 + sum a_i, DAC delay)."""
    m = plant.model()
    h = m.hysteresis
    g = m.amplifier_gain * (h.linear_gain_m_per_v + sum(h.weights_m_per_v))
    n, d = m.order, m.delay_samples
    a = np.zeros((n + d, n + d))
    a[:n, :n] = m.phi
    a[:n, n] = m.gamma * g
    for j in range(d - 1):
        a[n + j, n + j + 1] = 1.0
    a[n + d - 1, :n] = -kp * m.c
    ev = np.linalg.eigvals(a)
    return ev[np.argmax(np.abs(ev))]


def test_ultimate_gain_puts_a_proportional_loop_on_the_unit_circle():
    """Independent check: at K_u the P loop oscillates at f_180 (eigenvalues, not phase)."""
    plant = preset('default')
    up = ultimate_point(plant)
    z = _p_loop_max_pole(plant, up.gain_v_per_m)
    assert abs(z) == pytest.approx(1.0, abs=1e-9)
    assert abs(np.angle(z)) / (2 * math.pi * plant.sample_period_s) == pytest.approx(
        up.frequency_hz, rel=1e-6
    )
    assert abs(_p_loop_max_pole(plant, 0.95 * up.gain_v_per_m)) < 1.0
    assert abs(_p_loop_max_pole(plant, 1.05 * up.gain_v_per_m)) > 1.0


def test_ziegler_nichols_formulas():
    plant = preset('default')
    up = ultimate_point(plant)
    pid, _ = ziegler_nichols_pid(plant)
    assert pid.proportional_gain_v_per_m == pytest.approx(0.6 * up.gain_v_per_m, rel=1e-12)
    assert pid.integral_time_s == pytest.approx(up.period_s / 2, rel=1e-12)
    assert pid.derivative_time_s == pytest.approx(up.period_s / 8, rel=1e-12)
    assert pid.tracking_time_s == pytest.approx(math.sqrt(up.period_s**2 / 16), rel=1e-12)
    assert pid.derivative_filter_n == 10.0
    # The docstring's numbers.
    assert pid.proportional_gain_v_per_m == pytest.approx(1.974e5, rel=1e-3)
    assert pid.integral_time_s == pytest.approx(120.7e-6, rel=1e-3)
    assert pid.derivative_time_s == pytest.approx(30.17e-6, rel=1e-3)
    pi, _ = ziegler_nichols_pi(plant)
    assert pi.proportional_gain_v_per_m == pytest.approx(0.45 * up.gain_v_per_m, rel=1e-12)
    assert pi.integral_time_s == pytest.approx(up.period_s / 1.2, rel=1e-12)
    assert pi.derivative_time_s == 0.0
    kp, ki, ad, bd, kt = pid.coefficients()
    ts, td = 1e-5, pid.derivative_time_s
    assert ki == pytest.approx(kp * ts / pid.integral_time_s)
    assert ad == pytest.approx(td / (td + 10 * ts))
    assert bd == pytest.approx(kp * td * 10 / (td + 10 * ts))


def test_conventional_ude_rule():
    plant = preset('default')
    p, info = conventional_ude(plant, ControllerParameters())
    assert p.internal_model_harmonics == ()
    assert info['filter_alpha_rad_s'] == pytest.approx(3153.0, rel=2e-3)
    assert info['filter_time_constant_s'] == pytest.approx(1.0 / p.filter_alpha_rad_s)
    from ude_piezo_control.design.tune import _Loops, large_signal_gains

    loops = _Loops([plant], large_signal_gains(plant))
    at = loops.check(p.discretise())
    above = loops.check(p.replace(filter_alpha_rad_s=1.05 * p.filter_alpha_rad_s).discretise())
    assert at['gain_margin_db'] >= 6.0 - 1e-6
    assert above['gain_margin_db'] < 6.0


# --- inverse Prandtl-Ishlinskii ---------------------------------------------------------------


def _test_signal(n=4000):
    t = np.linspace(0.0, 1.0, n)
    # Several reversals of decreasing and increasing amplitude, some at equal values.
    return (
        1.2e-6 * np.sin(2 * np.pi * 3 * t) * np.exp(-t)
        + 0.8e-6 * np.sin(2 * np.pi * 11 * t)
        + 1.0e-6 * t
    )


def test_inverse_pi_inverts_the_rate_independent_model():
    h = preset('default').hysteresis()
    h0 = HysteresisParameters(h.thresholds_v, h.weights_m_per_v, h.linear_gain_m_per_v, 0.0)
    inv = InversePIModel.of(h0)
    y = _test_signal()
    v = InversePrandtlIshlinskii(inv).run(y)
    back = PrandtlIshlinskii(h0, 1e-5).run(v)
    assert np.max(np.abs(back - y)) <= 1e-9 * np.max(np.abs(y))
    # And the other way round: H^-1[H[v]] == v.
    v2 = 10.0 * np.sin(np.linspace(0, 20, 3000)) * np.linspace(0.2, 1.0, 3000) + 3.0
    again = InversePrandtlIshlinskii(inv).run(PrandtlIshlinskii(h0, 1e-5).run(v2))
    assert np.max(np.abs(again - v2)) <= 1e-9 * np.max(np.abs(v2))


def test_inverse_pi_closed_form_on_a_small_model():
    """a_0 = 1, thresholds (0, 1), weights (1, 2): r' = (0, 2), a' = (1, -1/2, -2/(4*2))."""
    inv = InversePIModel.of(HysteresisParameters((0.0, 1.0), (1.0, 2.0), 1.0, 0.0))
    assert inv.linear_gain_v_per_m == 1.0
    assert inv.thresholds_m == pytest.approx((0.0, 2.0))
    assert inv.weights_v_per_m == pytest.approx((-0.5, -0.25))


def test_inverse_pi_does_not_invert_the_rate_dependent_model():
    """The test above can fail: with beta > 0 (the stage's model) H[H0^-1] is not the identity."""
    h = preset('default').hysteresis()
    inv = InversePIModel.of(
        HysteresisParameters(h.thresholds_v, h.weights_m_per_v, h.linear_gain_m_per_v, 0.0)
    )
    t = np.arange(2000) * 1e-5
    y = 1e-6 + 1e-6 * np.sin(2 * np.pi * 1100 * t - np.pi / 2)
    back = PrandtlIshlinskii(h, 1e-5).run(InversePrandtlIshlinskii(inv).run(y))
    assert np.max(np.abs(back - y)) > 1e-2 * np.ptp(y)


def test_inverse_pi_needs_a_linear_term():
    with pytest.raises(ValueError, match='linear_gain_m_per_v'):
        InversePIModel.of(HysteresisParameters((0.0,), (1.0,), 0.0, 0.0))


# --- the loop ---------------------------------------------------------------------------------


@pytest.mark.parametrize('make', [pid_baseline, inverse_pi_baseline])
@pytest.mark.parametrize(
    'plant_kw', [dict(), dict(sensor_noise_std_m=2e-9, noise_seed=3), dict(input_delay_samples=3)]
)
def test_compiled_loop_equals_python_steppers(make, plant_kw):
    plant = preset('default', **plant_kw)
    design = make(plant)
    a = simulate_baseline(plant, design, Sine(1100.0), steps=4000, engine='compiled')
    b = simulate_baseline(plant, design, Sine(1100.0), steps=4000, engine='python')
    for name in SIGNALS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.controller_state_max, b.controller_state_max)


def test_compiled_loop_equals_python_while_saturating():
    plant = preset('default')
    d = pid_baseline(plant)
    ref = Step(60e-6)  # out of reach: the command sits at 12 V
    a = simulate_baseline(plant, d, ref, steps=3000, engine='compiled')
    b = simulate_baseline(plant, d, ref, steps=3000, engine='python')
    assert np.max(a.command_v) == 12.0
    np.testing.assert_array_equal(a.measurement_m, b.measurement_m)
    np.testing.assert_array_equal(a.command_v, b.command_v)


@pytest.mark.parametrize('f', [100.0, 1100.0])
def test_baselines_are_stable_on_the_default_plant(f):
    plant = preset('default')
    conv, _ = conventional_ude(plant, ControllerParameters())
    d = 0.2  # a window of 10 periods at 100 Hz: the least that gives a stability verdict
    runs = {
        'pid': simulate_baseline(plant, pid_baseline(plant), Sine(f), d),
        'inverse-pi+pi': simulate_baseline(plant, inverse_pi_baseline(plant), Sine(f), d),
        'ude:conventional': simulate(
            plant, conv.replace(internal_model_frequency_hz=f), Sine(f), d
        ),
    }
    for name, res in runs.items():
        m = metrics(res, f)
        assert m['stable'] is True, (name, m['stable_reason'])
        for key in ('rms_error_m', 'max_abs_error_m', 'rma', 'rms_ref_error_m'):
            assert math.isfinite(m[key]), (name, key)
        # Tracking, not just bounded: well under the 1 um amplitude.
        assert m['rms_error_m'] < 0.6e-6, name


def test_feedforward_helps_at_low_frequency():
    """The inverse-PI feedforward removes most of the hysteresis the PI alone leaves."""
    plant = preset('default')
    ff = inverse_pi_baseline(plant)
    fb_only = BaselineDesign('pi', ff.pid, None, ff.amplifier_gain, ff.lookahead_samples)
    with_ff = metrics(simulate_baseline(plant, ff, Sine(100.0), 0.1), 100.0)
    without = metrics(simulate_baseline(plant, fb_only, Sine(100.0), 0.1), 100.0)
    assert with_ff['rms_error_m'] < 0.2 * without['rms_error_m']


def test_pid_anti_windup_recovers_from_an_out_of_reach_step():
    """Step to 60 um (beyond 12 V) for 5 ms, then back to 1 um: anti-windup vs none."""
    plant = preset('default')
    d = pid_baseline(plant)
    no_aw = BaselineDesign('pid', d.pid.replace(tracking_time_s=1e9), None, 10.0, 1)

    def ref(t):
        return np.where(t < 5e-3, 60e-6, 1e-6)

    after = slice(1000, 1500)  # 5 .. 10 ms after the step back
    err = {}
    for name, design in (('aw', d), ('none', no_aw)):
        res = simulate_baseline(plant, design, ref, steps=1500)
        assert np.max(res.command_v) == 12.0
        err[name] = np.max(np.abs(res.measurement_m[after] - 1e-6))
    assert err['aw'] < 0.05e-6
    assert err['none'] > 1e-6  # the wound-up integrator still holds 12 V


def test_sample_period_mismatch_is_an_error():
    plant = preset('default')
    d = pid_baseline(plant)
    bad = BaselineDesign('pid', d.pid.replace(sample_period_s=2e-5))
    with pytest.raises(ValueError, match='sample_period_s'):
        simulate_baseline(plant, bad, Sine(100.0), steps=10)


# --- the PID as a controller of the contract ----------------------------------------------------


def _realisation_response(z, zk):
    m = zk * np.eye(z.order) - z.phi
    ky = z.c @ np.linalg.solve(m, z.gamma_y) + z.d_y
    kv = z.c @ np.linalg.solve(m, z.gamma_v) + z.d_v
    return complex(ky), complex(kv)


@pytest.mark.parametrize('rule', [ziegler_nichols_pid, ziegler_nichols_pi])
def test_pid_realisation_is_the_textbook_discrete_pid(rule):
    """U/E of the realisation = K_p + K_i / (z - 1) + b_d (z - 1) / (z - a_d), by hand.

    The module's difference equations in the z domain: I = K_i E / (z - 1) (forward Euler),
    D = b_d (1 - z^-1) E / (1 - a_d z^-1). The y path is the negative of the r path (pure
    error feedback: v = r, and y_m does not act).
    """
    pid, _ = rule(preset('default'))
    kp, ki, ad, bd, _ = pid.coefficients()
    z = pid.realisation()
    assert z.v_ym == 0.0 and z.v_r == 1.0 and z.estimate == (0.0,) * 5
    for f in (10.0, 500.0, 3000.0, 20000.0):
        zk = np.exp(2j * np.pi * f * pid.sample_period_s)
        ky, kv = _realisation_response(z, zk)
        want = kp + ki / (zk - 1.0) + bd * (zk - 1.0) / (zk - ad)
        assert kv == pytest.approx(want, rel=1e-10)
        assert ky == pytest.approx(-want, rel=1e-10)


def test_pid_step_response_matches_python_control():
    """The unsaturated PID stepped by the contract's stepper = python-control's forced response
    of the hand-written discrete transfer function K_p + K_i/(z-1) + b_d (z-1)/(z-a_d)."""
    import control as ct

    from ude_piezo_control.baselines import PIDController

    pid, _ = ziegler_nichols_pid(preset('default'))
    pid = pid.replace(
        voltage_min_v=-100.0,
        voltage_max_v=100.0,
        input_voltage_min_v=-100.0,
        input_voltage_max_v=100.0,
    )  # no saturation: e is 0.1 um, u a few tens of mV
    kp, ki, ad, bd, _ = pid.coefficients()
    ts = pid.sample_period_s
    zv = ct.tf([1.0, 0.0], [1.0], ts)
    c = kp + ki / (zv - 1) + bd * (zv - 1) / (zv - ad)
    rng = np.random.default_rng(5)
    e = rng.normal(size=400) * 1e-7
    _, u_ct = ct.forced_response(c, T=np.arange(e.size) * ts, U=e)
    ctrl = PIDController(pid)
    u = np.array([ctrl.update(float(x), 0.0) for x in e])
    np.testing.assert_allclose(u, u_ct, rtol=1e-9, atol=1e-12 * np.max(np.abs(u)))
