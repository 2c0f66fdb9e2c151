"""The disturbance estimate u_d^ against the true lumped disturbance of the simulated stage.

Oracle: the paper, not our controller. Eq. (5) defines the lumped disturbance seen through the
controller's model b / (s + a) as u_d = dy/dt + a y - b u; we compute it from the stage's own
state x = [y, dy/dt] (the resonance's state vector) and the controller's command u_k. Eq. (8)
says the UDE estimates it as u_d^ = g_f * u_d. So the controller's ``disturbance_estimate``
must equal u_d filtered by the designed G_f; at the internal-model frequencies n w, where
G_f(j n w) = 1, the two agree in sign, gain and phase.

Tolerances (derivation)
-----------------------
The discrete controller is the zero-order-hold equivalent of eq. (9). Solving its two paths for
u_d^ = -a_m y_m + b_m r + k e + a y - b u gives u_d^ = H_u(z) u + H_y(z) y with
H_u = 1/K_v - b and H_y = a - k - K_y/K_v (K_y, K_v: U/Y and U/V). At z = exp(j n w T) the
internal-model pole makes K_y and K_v infinite; their ratio is the ratio of the residues, and
ZOH multiplies both residues of one pole by the same factor (exp(pT) - 1)/p, so
H_u = -b and H_y = a + j n w exactly, as in continuous time. In the periodic steady state the
n w components of the sampled signals therefore obey U_d^(nw) = (a + j n w) Y(nw) - b U(nw),
i.e. U_d^ = G_f(j n w) U_d with G_f(j n w) = 1, up to:

1. the sensor quantiser: the controller sees y + q with |q| <= LSB/2; over whole periods the
   least-squares amplitude of q is at most LSB, so |dU_d^| <= |a + j n w| LSB;
2. the time-domain filter (``scipy.signal.lsim`` of the continuous G_f, input linear between
   samples): the interpolation scales a sine by sinc^2(wT/2) ~ 1 - (wT)^2 / 12;
3. the start-up transient, decaying with the roots of D (>= 1000 rad/s for the paper's filter,
   >= 217 rad/s for the tuned one); the windows start after 40 and 250 ms, exp(-40) and
   exp(-54): negligible.

So |U_d^ / (G_f U_d) - 1| <= eps = |a + j n w| LSB / |U_d| + (n w T)^2 / 12, which bounds the
gain error by eps and the phase error by asin(eps) (a few 1e-3: the stage's u_d is ~0.2 m/s
at 1 um). A sign error of the b u term changes u_d^ by 2 b u (~0.7 m/s): ratio ~ -3.
"""

import math

import numpy as np
import pytest
from oracle_helpers import REPO, paper_loop_of, sine_coefficients, tf_coefficients

from ude_piezo_control.config import build_config
from ude_piezo_control.core.plant import Plant, PlantParameters
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters

TS = 1.0e-5


def lumped_disturbance(plant_params, res):
    """u_d,k = dy/dt(t_k) + a y(t_k) - b u_k from the stage's own state (eq. 5)."""
    plant = Plant(plant_params.model())
    x = np.empty((res.steps, 2))
    for i, u in enumerate(res.command_v):
        x[i] = plant._x  # the resonance's state [y, dy/dt] at t_k, before u_k is applied
        plant.step(float(u))
    # The replayed stage is the stage of the run (same command sequence, same model).
    np.testing.assert_array_equal(x[:, 0], res.position_m)
    return x


def run(pp, cp, f, steps, engine):
    res = simulate(pp, cp, Sine(f), steps=steps, engine=engine)
    assert np.array_equal(res.command_v, res.unsaturated_command_v), 'saturated: not eq. (5)'
    x = lumped_disturbance(pp, res)
    a, b = cp.first_order_pole_rad_s, cp.first_order_gain_m_per_v_s
    ud = x[:, 1] + a * x[:, 0] - b * res.command_v
    return res, ud


def tolerance(cp, pp, omega, ud_amp):
    lsb = pp.sensor_resolution_m
    return (
        abs(cp.first_order_pole_rad_s + 1j * omega) * lsb / abs(ud_amp) + (omega * TS) ** 2 / 12.0
    )


def check(ratio, eps, what):
    assert ratio.real > 0.0, f'{what}: u_d^ has the wrong sign (ratio {ratio:.4g})'
    assert abs(abs(ratio) - 1.0) <= eps, f'{what}: gain {abs(ratio):.6f}, tolerance {eps:.2e}'
    phase = math.degrees(abs(np.angle(ratio)))
    bound = math.degrees(math.asin(min(eps, 1.0)))
    assert phase <= bound, f'{what}: phase {phase:.4f} deg, tolerance {bound:.4f} deg'


@pytest.mark.parametrize('engine', ['compiled', 'python'])
@pytest.mark.parametrize('f', [100.0, 1100.0])
def test_estimate_is_gf_filtered_true_disturbance_paper_gains(f, engine):
    """Default stage, paper's gains: u_d^ vs lsim(G_f, u_d) at the reference frequency."""
    from scipy import signal

    pp = PlantParameters()
    cp = ControllerParameters(internal_model_frequency_hz=f)
    window = 1000  # whole periods: one at 100 Hz, eleven at 1100 Hz
    assert window * TS * f == pytest.approx(round(window * TS * f), abs=1e-9)
    start = 4000  # 40 ms
    res, ud = run(pp, cp, f, start + window, engine)
    t = res.time_s
    num, den = tf_coefficients(paper_loop_of(cp).gf)
    _, ud_f, _ = signal.lsim((num, den), ud, t)
    w = 2.0 * math.pi * f
    win = slice(start, start + window)
    est = sine_coefficients(res.disturbance_estimate[win], t[win], [w])[0]
    filt = sine_coefficients(ud_f[win], t[win], [w])[0]
    check(est / filt, tolerance(cp, pp, w, filt), f'{f:g} Hz, {engine}')
    # The estimate is not trivially small: it is the lumped disturbance of this stage.
    assert abs(filt) > 0.05


@pytest.mark.parametrize('engine', ['compiled', 'python'])
def test_estimate_at_each_internal_model_harmonic_tuned_design(engine):
    """Tuned 100 Hz design (internal model at 100, 300, 500 Hz): u_d^ = G_f u_d at each."""
    cfg = build_config(files=[str(REPO / 'config' / 'tuned_default_100hz.yaml')])
    pp, cp = cfg.plant, cfg.controller
    assert cp.internal_model_harmonics == (1, 3, 5)
    f = cp.internal_model_frequency_hz
    start, window = 25000, 1000  # 250 ms (alpha = 217 rad/s), then one 100 Hz period
    res, ud = run(pp, cp, f, start + window, engine)
    t = res.time_s[start:]
    gf = paper_loop_of(cp).gf
    omegas = [n * 2.0 * math.pi * f for n in cp.internal_model_harmonics]
    est = sine_coefficients(res.disturbance_estimate[start:], t, omegas)
    true = sine_coefficients(ud[start:], t, omegas)
    for n, w, e, u in zip(cp.internal_model_harmonics, omegas, est, true, strict=True):
        g = complex(gf(1j * w))
        assert abs(g - 1.0) < 1e-6  # eq. (10): G_f(j n w) = 1
        eps = abs(cp.first_order_pole_rad_s + 1j * w) * pp.sensor_resolution_m / abs(u)
        check(e / (g * u), eps, f'harmonic {n} ({n * f:g} Hz), {engine}')


@pytest.mark.parametrize('engine', ['compiled', 'python'])
def test_estimate_satisfies_the_control_law_every_sample(engine):
    """Eq. (9) is eq. (7) with u_d replaced by its estimate: b u = -a_m y_m + b_m y_r + k e + a y
    - u_d^. With y_m computed here by python-control (the reference model (2) discretised by
    first-order hold, as the design states), y the sensor reading, e = y_m - y and u the
    controller's command, every sample must satisfy it, start-up included; rounding of terms
    below 1 m/s leaves < 1e-9 m/s. (At the internal-model frequency e is rejected, so the test
    above cannot see the k e term; this one can: k e ~ 1e-3 m/s here.)
    """
    import control as ct
    from scipy import signal

    pp = PlantParameters()
    cp = ControllerParameters(internal_model_frequency_hz=1100.0)
    res = simulate(pp, cp, Sine(1100.0), steps=3000, engine=engine)
    hm = ct.ss(ct.c2d(paper_loop_of(cp).hm, TS, 'foh'))
    ym = np.ravel(signal.dlsim((hm.A, hm.B, hm.C, hm.D, TS), res.reference_m)[1])
    y, r, u = res.measurement_m, res.reference_m, res.unsaturated_command_v
    a, b, k = cp.first_order_pole_rad_s, cp.first_order_gain_m_per_v_s, cp.error_gain_per_s
    am, bm = cp.reference_model_pole_rad_s, cp.reference_model_gain_rad_s
    rhs = -am * ym + bm * r + k * (ym - y) + a * y - res.disturbance_estimate
    np.testing.assert_allclose(b * u, rhs, rtol=0, atol=1e-9)
    assert np.max(np.abs(k * (ym - y))) > 1e-3  # the k e term is there to be seen
