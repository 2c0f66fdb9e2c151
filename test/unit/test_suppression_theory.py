"""The harmonic suppression's models against theory (core/suppression.py, issue 15).

Expected values come from python-control, scipy or a hand calculation, never from a second
copy of the package's equations:

- PS, the closed loop's response from a command added at the controller's output to the
  position, against python-control (the plant's linear stage as ``control.c2d`` ZOH of
  w_n^2 / (s^2 + 2 zeta w_n s + w_n^2), the amplifier gain, a hysteresis slope and z^-D; the
  controller's y-path as a state space of its realisation; ``control.feedback``) and against
  a sinusoid injected into the simulated loop;
- the UDE-aware feedforward: the coefficients (c_ym, c_rt) = ((a_m - a) / b, -b_m / b), the
  command difference they make (-(y_m' + a y_m) / b, with the reference model's FOH from
  scipy), what the UDE's own command is on the first-order model (its exact discrete inverse,
  tending to (r' + a r) / b), and the tracking of the design model from the first periods
  (a bound from the central differences' and the hold's O((w T_s)^2) errors).
"""

from __future__ import annotations

import dataclasses
import math

import control as ct
import numpy as np
import pytest
from scipy.signal import cont2discrete, lfilter

from ude_piezo_control.config import build_config
from ude_piezo_control.core.controller import LinearController
from ude_piezo_control.core.design_model import static_gain_range_m_per_v
from ude_piezo_control.core.plant import PlantModel, PlantParameters
from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers, simulate
from ude_piezo_control.core.suppression import HarmonicSuppression, command_response
from ude_piezo_control.core.ude import ControllerParameters

TUNED_1100 = 'config/tuned_default_1100hz.yaml'
TUNED_100 = 'config/tuned_default_100hz.yaml'


def tuned(name: str, *overrides: str) -> ControllerParameters:
    """A shipped design, both parts of the suppression off unless ``overrides`` say so."""
    off = ['harmonic_suppression.feedforward=false', 'harmonic_suppression.learning=false']
    return build_config(files=[name], overrides=off + list(overrides)).controller


def linear_plant(**fields: object) -> PlantParameters:
    """A stage without play operators (its PI model is the linear term alone), no quantiser."""
    base: dict[str, object] = {
        'hysteresis_thresholds_v': (),
        'hysteresis_weights_m_per_v': (),
        'hysteresis_rate_coefficient_s': 0.0,
        'sensor_resolution_m': 0.0,
    }
    base.update(fields)
    return PlantParameters(**base)


def ps_python_control(
    controller: ControllerParameters,
    fn_hz: float,
    zeta: float,
    gain_v_per_v: float,
    slope_m_per_v: float,
    delay_samples: int,
    freqs_hz: np.ndarray,
) -> np.ndarray:
    """y = P (f + C_y y), P = ZOH(resonance) G slope z^-D, closed by control.feedback (at
    ``freqs_hz`` in increasing order: python-control sorts them)."""
    assert np.all(np.diff(freqs_hz) > 0)
    ts = controller.sample_period_s
    wn = 2.0 * math.pi * fn_hz
    # state space throughout: the transfer-function form of a 7-state loop with poles on the
    # unit circle loses digits (1e-1 at 7 Hz for the 100 Hz design)
    stage = ct.c2d(ct.ss(ct.tf([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn])), ts, 'zoh')
    delay = ct.ss(ct.tf([1.0], [1.0] + [0.0] * delay_samples, ts))
    plant = stage * (gain_v_per_v * slope_m_per_v) * delay
    z = controller.discretise().realisation()
    c_y = ct.ss(z.phi, z.gamma_y.reshape(-1, 1), z.c.reshape(1, -1), z.d_y, ts)
    loop = ct.feedback(plant, c_y, sign=+1)
    resp = ct.frequency_response(loop, 2.0 * math.pi * np.asarray(freqs_hz, dtype=float))
    return np.asarray(resp.complex).ravel()


def phasor(x: np.ndarray, k: np.ndarray, f_hz: float, ts: float) -> complex:
    """X with x = Re(X exp(j w t_k)) over whole periods of f (t_k = k T_s, absolute)."""
    return complex(2.0 * np.mean(x * np.exp(-2j * math.pi * f_hz * ts * k)))


# --- 1. PS: the command response --------------------------------------------------------------


@pytest.mark.parametrize('config', [TUNED_1100, TUNED_100, None])
@pytest.mark.parametrize(
    'plant_fields',
    [
        {},  # the default stage: the hysteresis as the mean of its smallest and largest slope
        {'damping_ratio': 0.05, 'resonance_frequency_hz': 2320.0, 'input_delay_samples': 2},
        {'hysteresis_thresholds_v': (), 'hysteresis_weights_m_per_v': ()},
        {'input_delay_samples': 0, 'amplifier_gain': 7.5},
    ],
    ids=['default', 'wrong-stage-delay-2', 'linear', 'no-delay'],
)
def test_command_response_is_the_closed_loop_of_python_control(config, plant_fields):
    """PS(f) = P / (1 - P C_y) with P from control.c2d and C_y from the realisation's matrices.

    The hysteresis slope is taken by hand: the mean of a_0 G (after a reversal only the linear
    term acts) and (a_0 + sum a_i) G (every operator moving).
    """
    params = ControllerParameters() if config is None else tuned(config)
    plant = PlantParameters(**plant_fields)
    a0, weights = plant.hysteresis_linear_gain_m_per_v, plant.hysteresis_weights_m_per_v
    slope = a0 + 0.5 * sum(weights)
    f0 = params.internal_model_frequency_hz
    # anywhere but at the internal model's poles (PS = 0 there, C_y infinite)
    freqs = np.sort([7.0, 0.37 * f0, 1.61 * f0, 2.47 * f0, 1013.0, 2900.0, 3450.0, 17000.0])
    expected = ps_python_control(
        params,
        plant.resonance_frequency_hz,
        plant.damping_ratio,
        plant.amplifier_gain,
        slope,
        plant.input_delay_samples,
        freqs,
    )
    got = command_response(params, plant, freqs)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=0.0)


def test_command_response_vanishes_at_the_internal_model_harmonics():
    """The UDE's resonators hold e = 0 at n f0: an added command there moves nothing.

    PS at n f0 + delta goes to zero like delta (1e-6 m/V at the even harmonics); exactly at n f0
    the controller's C_y is infinite (the resonator's pole is on the unit circle).
    """
    params = tuned(TUNED_100)  # internal model 100, 300, 500 Hz
    plant = PlantParameters()
    away = np.abs(command_response(params, plant, [200.0, 400.0, 600.0]))
    assert np.all(away > 1e-6)
    for n in params.internal_model_harmonics:
        f = n * params.internal_model_frequency_hz
        near = np.abs(command_response(params, plant, [f + 1e-3, f + 1e-4]))
        assert near[0] < 1e-3 * away.min()
        assert near[1] == pytest.approx(near[0] / 10.0, rel=0.05)  # linear in the detuning


@pytest.mark.parametrize('delay', [1, 2])
@pytest.mark.parametrize('f_hz', [250.0, 1000.0, 2500.0])
def test_command_response_is_what_an_injected_sine_does_in_the_simulated_loop(delay, f_hz):
    """A sine added to the controller's output of the simulated loop (linear stage, no
    quantiser, r = 0): the steady-state Fourier component of y over whole periods is PS f.

    The frequencies are not internal-model harmonics (1100 Hz); 2500 Hz is near the resonance.
    """
    params = tuned(TUNED_1100)
    plant = linear_plant(input_delay_samples=delay)
    g = plant.amplifier_gain * plant.hysteresis_linear_gain_m_per_v
    # without play operators the stage's PI model is its linear term: one slope
    assert static_gain_range_m_per_v(plant) == pytest.approx((g, g), rel=1e-15)
    ts = params.sample_period_s
    steps, window = 20000, 10000  # the loop's slowest mode (5 ms) gone; 25..250 whole periods
    k = np.arange(steps, dtype=float)
    amplitude_v = 0.05
    loop = ClosedLoop(plant, params, reference=lambda t: 0.0 * t)
    out = signal_buffers(steps, ts)
    loop.advance(out, feedforward=amplitude_v * np.sin(2.0 * math.pi * f_hz * ts * k))
    assert np.array_equal(out.command_v, out.unsaturated_command_v)  # linear throughout
    y = phasor(out.measurement_m[-window:], k[-window:], f_hz, ts)
    f = -1j * amplitude_v  # A sin(w t) = Re(-j A exp(j w t))
    ps = command_response(params, plant, [f_hz])[0]
    assert abs(y / (ps * f)) == pytest.approx(1.0, abs=1e-6)
    assert abs(np.angle(y / (ps * f))) < 1e-6


# --- 2. The UDE-aware feedforward -----------------------------------------------------------


def test_feedforward_model_coefficients_are_those_of_the_udes_model_feedforward():
    """(c_ym, c_rt) = ((a_m - a) / b, -b_m / b) with the feedforward on, (0, 0) with it off:
    c_ym y_m + c_rt rt = -(y_m' + a y_m) / b for the continuous reference model
    y_m' = -a_m y_m + b_m rt."""
    off = tuned(TUNED_1100)
    on = dataclasses.replace(off, feedforward=True)
    a, b = off.first_order_pole_rad_s, off.first_order_gain_m_per_v_s
    am, bm = off.reference_model_pole_rad_s, off.reference_model_gain_rad_s
    assert on.discretise().realisation().feedforward_model == pytest.approx(
        ((am - a) / b, -bm / b), rel=1e-14
    )
    assert off.discretise().realisation().feedforward_model == (0.0, 0.0)


def test_feedforward_on_subtracts_the_model_feedforward_sample_by_sample():
    """Two controllers, feedforward on (f_k = 0) and off, fed the same r and y: their states see
    only y and v, so inside the limits u*_on - u*_off = c_ym y_m + c_rt rt at every sample.

    On the trajectory path y_m = r, and rt is r through the inverse of the FOH reference model
    (scipy's ``cont2discrete(..., 'foh')`` of b_m / (s + a_m), inverted with ``lfilter``).
    In steady state the difference is -(r' + a r) / b: exactly at DC, and at w within the FOH
    inverse's estimate of r', whose error is O((w T_s)^2) of r' (1.8 (w T_s)^2 here).
    """
    off = tuned(TUNED_1100)
    on = dataclasses.replace(off, feedforward=True)
    a, b, ts = off.first_order_pole_rad_s, off.first_order_gain_m_per_v_s, off.sample_period_s
    am, bm = off.reference_model_pole_rad_s, off.reference_model_gain_rad_s
    f = 1100.0
    w = 2.0 * math.pi * f
    r0, amp = 1e-6, 1e-6
    n = 3000
    k = np.arange(n, dtype=float)
    r = r0 - amp * np.cos(w * ts * k)
    c_off = LinearController(off.discretise().realisation())
    c_on = LinearController(on.discretise().realisation())
    du, ym, sat = np.empty(n), np.empty(n), True
    for i in range(n):
        u_off = c_off.update(r[i], r[i])
        u_on = c_on.update(r[i], r[i], 0.0, True)  # the model term on (the feedforward acts)
        sat = sat and u_off == c_off.unsaturated_command and u_on == c_on.unsaturated_command
        du[i] = c_on.unsaturated_command - c_off.unsaturated_command
        ym[i] = c_on.reference_model
    assert sat  # inside the limits: no anti-windup term
    np.testing.assert_allclose(ym, r, rtol=0.0, atol=1e-18)  # the trajectory path: y_m = r

    (num,), den, _ = cont2discrete(([bm], [1.0, am]), ts, method='foh')  # (g1 z + g0)/(z - phi)
    rt = lfilter(den, num, r)  # the FOH model's inverse from rest
    expected = ((am - a) * r - bm * rt) / b
    np.testing.assert_allclose(du, expected, rtol=0.0, atol=1e-9 * np.max(np.abs(expected)))

    tail = slice(n - 1000, n)  # 11 whole periods
    d1, d0 = phasor(du[tail], k[tail], f, ts), float(np.mean(du[tail]))
    assert d0 == pytest.approx(-a * r0 / b, rel=1e-9)
    r1 = -amp  # r - r0 = Re(-A exp(j w t))
    target = -(1j * w + a) * r1 / b  # -(r' + a r) / b
    assert abs(d1 - target) <= 3.0 * (w * ts) ** 2 * abs(w * r1 / b)
    assert abs(d1 - target) >= 0.5 * (w * ts) ** 2 * abs(w * r1 / b)  # and it is O(T^2), not 0


@pytest.mark.parametrize('delay', [0, 1])
def test_udes_own_command_on_the_first_order_model_is_the_model_feedforward(delay):
    """On the plant b/(s + a) itself (ZOH, no hysteresis), trajectory path, r = r0 + A sin: in
    steady state y = r at DC and f (the internal model, with its correction), so the UDE's
    command is the exact inverse of the discrete plant, r / P_d, with P_d(z) = (b/a)(1 - p) /
    (z - p) z^-D, p = exp(-a T_s) (the ZOH by hand): at DC a r0 / b, the model feedforward
    (y_m' + a y_m) / b exactly; at f the model feedforward (r' + a r) / b up to the hold's
    O(w T_s) (half a sample, plus D), shrinking with T_s.

    So the command the UDE already produces *is* (y_m' + a y_m) / b, the hold's error aside;
    the feedforward's c_ym y_m + c_rt rt takes exactly that out (previous test).
    """
    r0, amp, f = 1e-6, 1e-6, 1100.0
    w = 2.0 * math.pi * f

    def gap(ts: float) -> float:
        params = dataclasses.replace(tuned(TUNED_1100), sample_period_s=ts)
        a, b = params.first_order_pole_rad_s, params.first_order_gain_m_per_v_s
        plant = PlantModel.first_order(a, b, ts, delay)
        steps = int(round(0.2 / ts))  # 40 of the loop's slowest time constant (5 ms)
        window = int(round(55 / (f * ts)))  # the last 55 whole periods
        res = simulate(
            plant, params, lambda t: r0 + amp * np.sin(w * t - math.pi / 2), steps=steps
        )
        k = np.arange(steps, dtype=float)[-window:]
        u = res.command_v[-window:]
        assert np.max(np.abs(res.reference_m - res.measurement_m)[-window:]) < 1e-15
        z, p = complex(np.exp(1j * w * ts)), math.exp(-a * ts)
        p_d = (b / a) * (1.0 - p) / (z - p) * z ** (-delay)
        r1 = -amp  # r - r0 = Re(-A exp(j w t))
        assert float(np.mean(u)) == pytest.approx(a * r0 / b, rel=1e-9)
        u1 = phasor(u, k, f, ts)
        assert u1 == pytest.approx(r1 / p_d, rel=1e-8)
        return abs(u1 / ((1j * w + a) * r1 / b) - 1.0)

    coarse, fine = gap(1e-5), gap(2.5e-6)
    # O(w T_s): (D + 1/2) w T_s at first order (the hold's half sample and the DAC delay)
    for g, ts in ((coarse, 1e-5), (fine, 2.5e-6)):
        assert g < (delay + 1.0) * w * ts * 1.5
    assert fine < coarse / 3.0  # first order in T_s


def feedforward_run(
    feedforward: bool, spacing: int | None = None, naive: bool = False, steps: int = 1000
) -> tuple[np.ndarray, ControllerParameters]:
    """(e_r, the controller's parameters) of the tuned 1100 Hz design on a plant equal to its
    design model (rate-independent hysteresis, the design model's resonance), no quantiser, a
    5 ms ramp-in, the feedforward 1.5 samples ahead (the DAC delay and half a sample of hold),
    its differences ``spacing`` samples either side (None: the default)."""
    overrides = [
        f'harmonic_suppression.feedforward={str(feedforward).lower()}',
        'harmonic_suppression.feedforward_lookahead_samples=1.5',
        'harmonic_suppression.learning=false',
        'reference.ramp_in_s=0.005',
        'plant.hysteresis_rate_coefficient_s=0.0',
        'plant.sensor_resolution_m=0.0',
    ]
    if spacing is not None:
        overrides.append(f'harmonic_suppression.feedforward_difference_samples={spacing}')
    cfg = build_config(files=[TUNED_1100], overrides=overrides)
    p, plant, ref = cfg.controller, cfg.plant, cfg.reference.build()
    for name in ('resonance_frequency_hz', 'damping_ratio', 'amplifier_gain'):
        assert getattr(plant, name) == getattr(p, name)
    assert plant.hysteresis_thresholds_v == p.hysteresis_thresholds_v
    assert plant.hysteresis_weights_m_per_v == p.hysteresis_weights_m_per_v
    out = signal_buffers(steps, p.sample_period_s)
    if not naive:
        ClosedLoop(plant, p, ref).advance(out)
    else:  # the same f_k added to a UDE whose own model feedforward stays in: (c_ym, c_rt) = 0
        sup = HarmonicSuppression(p, ref)
        f = np.concatenate([sup.values(k0) for k0 in range(0, steps + sup.block, sup.block)])
        z = dataclasses.replace(p.discretise().realisation(), feedforward_model=(0.0, 0.0))
        ClosedLoop(plant, z, ref).advance(out, feedforward=f[:steps])
    return out.reference_m - out.measurement_m, p


@pytest.mark.parametrize('spacing', [1, None], ids=['differences-1', 'differences-default'])
def test_feedforward_tracks_the_design_model_from_the_first_periods(spacing):
    """Plant = design model: the feedforward inverts hysteresis and resonance, the UDE adds
    nothing, so the error is what the inversion's discretisation leaves, from the start.

    Hand estimate for the sine of amplitude A at w (w T_s = 0.069, w / w_n = 0.38): the central
    differences m samples either side err by (w m T_s)^2 / 6 on r' and (w m T_s)^2 / 12 on r'',
    the hold of h_d (sampled half a sample into its interval by the 1.5-sample lookahead) by
    (w T_s)^2 / 24 on all of h_d (the sinc of the hold); with the terms' weights
    2 zeta w / w_n, (w / w_n)^2 and |h_d| / A that is 0.32 nm at A = 1 um for m = 1 (5.5 nm for
    m = 6). Over the first 11 periods (5 ms ramp-in) the error stays within 1.5 times that
    (measured 0.23 nm, and 3.3 nm for m = 6: the UDE's feedback only reduces it); without the
    feedforward it is the UDE's start-up error (0.72 um); with the same f_k added naively (the
    UDE's own model feedforward left in) the stage is driven twice and the error is as large
    (1.1 um).
    """
    e_on, p = feedforward_run(True, spacing)
    ts, fn, zeta = p.sample_period_s, p.resonance_frequency_hz, p.damping_ratio
    m = p.feedforward_difference_samples
    w, wn = 2.0 * math.pi * 1100.0, 2.0 * math.pi * fn
    ratio = w / wn
    h_d = abs(1.0 - ratio**2 + 2j * zeta * ratio)
    differences = (w * m * ts) ** 2 * (2.0 * zeta * ratio / 6.0 + ratio**2 / 12.0)
    estimate = 1e-6 * (differences + (w * ts) ** 2 * h_d / 24.0)
    if m == 1:
        assert estimate == pytest.approx(3.2e-10, rel=0.01)
    bound = 1.5 * estimate
    assert np.max(np.abs(e_on)) < bound
    assert np.max(np.abs(feedforward_run(False)[0])) > 30.0 * bound
    assert np.max(np.abs(feedforward_run(True, spacing, naive=True)[0])) > 30.0 * bound
