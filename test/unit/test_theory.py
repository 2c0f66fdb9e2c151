"""The discrete UDE loop against the paper's theorems on the nominal plant b/(s + a)."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from ude_piezo_control.analysis.linear import closed_loop
from ude_piezo_control.core.plant import PlantModel
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ContinuousUDE, ControllerParameters

FREQS = [100.0, 1100.0]


def nominal(p, delay=0):
    return PlantModel.first_order(
        p.first_order_pole_rad_s, p.first_order_gain_m_per_v_s, p.sample_period_s, delay
    )


def paper(f, **kw):
    return ControllerParameters(internal_model_frequency_hz=f, **kw)


def eq9_ky(p, s):
    """U/Y of eq. (9) evaluated directly from G_f (an oracle independent of the realisation)."""
    gf = p.filter().gf(s)
    a, b, k = p.first_order_pole_rad_s, p.first_order_gain_m_per_v_s, p.error_gain_per_s
    return (a - s * gf / (1 - gf) - k / (1 - gf)) / b


@pytest.mark.parametrize('f', FREQS)
def test_realisation_matches_eq9(f):
    p = paper(f)
    cont = ContinuousUDE.realise(p)
    for fr in [1.0, 37.0, 450.0, 0.97 * f, 2500.0, 20000.0]:
        s = 2j * math.pi * fr
        ky, kv = cont.transfer(s)
        assert ky == pytest.approx(eq9_ky(p, s), rel=1e-9)
        # V path: D/N / b = 1 / (b (1 - G_f)).
        assert kv == pytest.approx(
            1 / (p.first_order_gain_m_per_v_s * p.filter().one_minus_gf(s)), rel=1e-9
        )


@pytest.mark.parametrize('f', FREQS)
def test_theorem3_continuous_poles_are_minus_k_and_filter_poles(f):
    # Continuous loop with b/(s+a): char. polynomial (s + k) D(s) (and -a_m of y_m).
    p = paper(f)
    c = ContinuousUDE.realise(p)
    a, b = p.first_order_pole_rad_s, p.first_order_gain_m_per_v_s
    m = c.a.shape[0]
    big = np.zeros((m + 1, m + 1))
    big[0, 0] = -a + b * c.d_y
    big[0, 1:] = b * c.c
    big[1:, 0] = c.b_y
    big[1:, 1:] = c.a
    poles = np.sort_complex(np.linalg.eigvals(big))
    expected = np.sort_complex(
        np.concatenate([[-p.error_gain_per_s], p.filter().denominator_roots()])
    )
    # The double root of s^2 + 1800 pi s + 810000 pi^2 splits at sqrt(eps): compare products.
    assert np.prod(poles).real == pytest.approx(np.prod(expected).real, rel=1e-6)
    assert poles.real.min() == pytest.approx(-p.error_gain_per_s, rel=1e-9)
    assert np.sum(poles).real == pytest.approx(np.sum(expected).real, rel=1e-9)


def test_theorem3_discrete_pole_converges_to_minus_k():
    # Without computation delay the discrete loop's fast pole approaches s = -k as T_s -> 0;
    # at the paper's T_s (k T_s = 2) the ZOH approximation leaves it within 2 %.
    errors = []
    for ts in [1e-5, 2.5e-6, 6.25e-7]:
        p = paper(1100.0, sample_period_s=ts)
        s = closed_loop(nominal(p), p.discretise()).s_poles()
        fast = s[np.argmin(np.abs(s + p.error_gain_per_s))]
        errors.append(abs(fast + p.error_gain_per_s) / p.error_gain_per_s)
    assert errors[0] < 0.02
    assert errors[1] < errors[0] / 2 and errors[2] < errors[1] / 2


@pytest.mark.parametrize('delay', [0, 1])
@pytest.mark.parametrize('f', FREQS)
def test_discrete_loop_stable_on_nominal_plant(f, delay):
    p = paper(f)
    assert closed_loop(nominal(p, delay), p.discretise()).is_stable()


@pytest.mark.parametrize('f', FREQS)
def test_eq22_tracking_and_eq23_disturbance(f):
    p = paper(f)
    loop = closed_loop(nominal(p), p.discretise())
    fr = np.logspace(1, math.log10(2000), 121)
    fr = fr[np.abs(fr - f) > 1.0]  # the ratio at the exact notch is 0/0
    resp = loop.frequency_response(fr)
    s = 2j * np.pi * fr
    hm = p.reference_model_gain_rad_s / (s + p.reference_model_pole_rad_s)
    hd = p.filter().one_minus_gf(s) / (s + p.error_gain_per_s)
    # The disturbance u_d of eq. (5) enters as y' = -a y + b u + u_d, i.e. u_d/b at our input.
    y_ud = resp[:, 1] / p.first_order_gain_m_per_v_s
    db = lambda x: 20 * np.log10(np.abs(x))  # noqa: E731
    assert np.max(np.abs(db(resp[:, 0] / hm))) < 1.0
    assert np.max(np.abs(db(y_ud / hd))) < 1.0
    assert np.max(np.abs(np.angle(y_ud / hd, deg=True))) < 4.0


@pytest.mark.parametrize('f', FREQS)
def test_gf_unity_at_internal_model_and_hd_below_minus_120_db(f):
    p = paper(f)
    gf = p.filter()
    w = 2 * math.pi * f
    assert abs(gf.gf(1j * w) - 1.0) < 1e-12
    assert abs(gf.gf(0.9 * 1j * w) - 1.0) > 1e-3
    hd = gf.one_minus_gf(1j * w) / (1j * w + p.error_gain_per_s)
    assert abs(hd) <= 1e-6
    # The discrete loop: internal-model poles exactly on the unit circle at exp(j w T_s) ...
    d = p.discretise()
    z_im = np.exp(1j * w * p.sample_period_s)
    assert np.min(np.abs(d.poles() - z_im)) < 1e-12
    assert np.min(np.abs(d.poles() - 1.0)) < 1e-12
    # ... so |y/u_d| at w is far below the -120 dB of condition (25) with delta = 1e-6.
    loop = closed_loop(nominal(p, 1), d)
    y_ud = loop.frequency_response([f])[0, 1] / p.first_order_gain_m_per_v_s
    assert 20 * math.log10(abs(y_ud)) < -120.0


def test_discrete_blocks_are_the_exact_zoh_of_the_continuous_realisation():
    p = ControllerParameters(
        internal_model_harmonics=(1, 3, 5),
        internal_model_alpha_rad_s=(5000.0, 8000.0, 9000.0),
        internal_model_beta_rad2_s2=(4e7, 9e7, 2e8),
        internal_model_correction=False,
    )
    c = ContinuousUDE.realise(p)
    d = p.discretise()
    n = c.a.shape[0]
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n] = c.a
    aug[:n, n] = c.b_y
    aug[:n, n + 1] = c.b_v
    e = expm(aug * p.sample_period_s)
    np.testing.assert_allclose(d.phi, e[:n, :n], atol=1e-13)
    np.testing.assert_allclose(d.gamma_y, e[:n, n], rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(d.gamma_v, e[:n, n + 1], rtol=1e-10, atol=1e-20)


def test_the_internal_model_correction_leaves_the_feedback_path_alone():
    # Only the v-path (the reference's) changes: phi, the y-path and the command's output
    # matrices are those of the uncorrected controller, so the loop's poles are too.
    kw = dict(
        internal_model_harmonics=(1, 3),
        internal_model_alpha_rad_s=(5000.0, 8000.0),
        internal_model_beta_rad2_s2=(4e7, 9e7),
    )
    on = ControllerParameters(**kw).discretise()
    off = ControllerParameters(**kw, internal_model_correction=False).discretise()
    for name in ('phi', 'gamma_y', 'c', 'gamma_aw'):
        np.testing.assert_array_equal(getattr(on, name), getattr(off, name), err_msg=name)
    assert on.d_y == off.d_y and on.d_v == off.d_v
    assert on.gamma_v[0] == off.gamma_v[0]  # the integrator: F = 1 at DC
    assert 0 < np.max(np.abs(on.gamma_v - off.gamma_v)) < 1e-2 * np.max(np.abs(off.gamma_v))


def test_time_domain_disturbance_at_w_is_rejected():
    # Theorem 6: a sinusoidal u_d at w leaves no steady error (nominal plant, 1-sample delay).
    f = 1100.0
    p = paper(f)
    ts = p.sample_period_s
    steps = 4000
    t = np.arange(steps) * ts
    amp = 1.0  # u_d amplitude in m/s
    dist = amp * np.sin(2 * np.pi * f * t) / p.first_order_gain_m_per_v_s
    zero = lambda tt: np.zeros_like(tt)  # noqa: E731
    res = simulate(nominal(p, 1), p, zero, steps=steps, engine='compiled', disturbance=dist)
    early = np.max(np.abs(res.position_m[:200]))
    late = np.max(np.abs(res.position_m[-500:]))
    assert early > 1e-6 * amp  # the disturbance does move the output at first
    assert late < 1e-6 * amp * 1e-2  # and is gone: below |Hd| = -120 dB, with margin


def test_tracking_on_nominal_plant_matches_reference_model():
    # On the nominal plant (with the 1-sample delay) y follows the reference model at w; what
    # is left is the first-order-hold error of the discrete y_m, bounded by the linear
    # interpolation error of the sine, A (w T_s)^2 / 8 = 0.6 nm at 1100 Hz.
    f = 1100.0
    p = paper(f)
    ref = Sine(f)
    res = simulate(nominal(p, 1), p, ref, steps=5000)
    bound = ref.amplitude_m * (2 * math.pi * f * p.sample_period_s) ** 2 / 8
    assert np.max(np.abs(res.tracking_error_m[-1000:])) < bound
    assert np.max(np.abs(res.tracking_error_m[:100])) > 10 * bound  # the transient is not
