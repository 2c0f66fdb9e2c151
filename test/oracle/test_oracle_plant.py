"""The simulated stage against scipy.signal and against hysteresis computed by hand.

Linear part: with no play operators (the PI model reduced to its linear term a_0), no sensor
noise and no quantiser, the stage is amplifier -> a_0 -> w_n^2 / (s^2 + 2 zeta w_n s + w_n^2)
with the DAC delay and the amplifier's input clipping. scipy discretises the transfer function
in a realisation of its own (``tf2ss`` + ``cont2discrete``, ZOH) and ``dlsim`` runs it on the
same (delayed, clipped) input; ``lsim`` of the continuous system with a held input is a second,
independent route. Both must agree with the Plant stepper and with the compiled kernel.

Hysteresis: the published example of DESIGN.md 5 (seven play operators, input 4 sin(2 pi t),
operators starting at 0: peaks +-8.2056, values +-1.8456 where the input crosses zero) and
single play operators whose output on a triangle is a closed-form broken line; the rate term
on a constant-slope triangle is a constant widening beta |dv/dt| of the threshold.
"""

import math

import numpy as np
import pytest
from oracle_helpers import run_open_loop, scipy_stage, stage_response

from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii
from ude_piezo_control.core.plant import Plant, PlantParameters

TS = 1.0e-5


def linear_stage(**kw):
    return PlantParameters(
        hysteresis_thresholds_v=(),
        hysteresis_weights_m_per_v=(),
        sensor_resolution_m=0.0,
        sensor_noise_std_m=0.0,
        **kw,
    )


def command_sequence(n, seed=7):
    """Smooth part, jumps and excursions beyond both amplifier limits (-2 .. 12 V)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    u = 5.0 + 6.0 * np.sin(2 * math.pi * 700.0 * t) + rng.uniform(-4.0, 4.0, n)
    u[n // 3 : n // 3 + 20] = 20.0
    u[n // 2 : n // 2 + 20] = -9.0
    return u


def scipy_oracle(pp, u):
    """Positions y_k from scipy: clip, delay by d samples, gain G a_0, then the stage."""
    applied = np.clip(u, pp.input_voltage_min_v, pp.input_voltage_max_v)
    d = pp.input_delay_samples
    applied = np.concatenate([np.zeros(d), applied[: u.size - d]])
    h = pp.amplifier_gain * pp.hysteresis_linear_gain_m_per_v * applied
    return stage_response(pp.resonance_frequency_hz, pp.damping_ratio, pp.sample_period_s, h), h


def run_stepper(pp, u):
    plant = Plant(pp.model())
    y = np.empty(u.size)
    for i, x in enumerate(u):
        y[i] = plant.measurement
        plant.step(float(x))
    return y


@pytest.mark.parametrize(
    'kw',
    [{}, {'input_delay_samples': 3}, {'resonance_frequency_hz': 2320.0, 'damping_ratio': 0.05}],
)
def test_linear_stage_equals_scipy_dlsim(kw):
    pp = linear_stage(**kw)
    u = command_sequence(3000)
    want, _ = scipy_oracle(pp, u)
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(run_stepper(pp, u), want, rtol=0, atol=1e-10 * scale)
    for engine in ('compiled', 'python'):
        res = run_open_loop(pp, u, engine)
        np.testing.assert_allclose(res.position_m, want, rtol=0, atol=1e-10 * scale)
        np.testing.assert_array_equal(res.position_m, res.measurement_m)  # no quantiser


def test_linear_stage_equals_continuous_lsim_with_held_input():
    """The ZOH is exact: lsim of the continuous system with a staircase input, at the samples."""
    from scipy import signal

    pp = linear_stage()
    u = command_sequence(2000)
    _, h = scipy_oracle(pp, u)
    wn = 2.0 * math.pi * pp.resonance_frequency_hz
    sys = signal.lti([wn * wn], [1.0, 2.0 * pp.damping_ratio * wn, wn * wn])
    t = np.arange(u.size) * TS
    _, y, _ = signal.lsim(sys, h, t, interp=False)
    res = run_open_loop(pp, u)
    np.testing.assert_allclose(res.position_m, y, rtol=0, atol=1e-9 * np.max(np.abs(y)))


def test_disturbance_input_adds_after_the_hysteresis_without_dac_delay():
    pp = linear_stage()
    n = 1500
    u = command_sequence(n)
    dist = 1e-7 * np.cos(2 * math.pi * 1300.0 * np.arange(n) * TS)
    _, h = scipy_oracle(pp, u)
    want = stage_response(pp.resonance_frequency_hz, pp.damping_ratio, TS, h + dist)
    for engine in ('compiled', 'python'):
        res = run_open_loop(pp, u, engine, disturbance=dist)
        np.testing.assert_allclose(res.position_m, want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


def test_quantiser_rounds_to_the_nearest_lsb():
    pp = PlantParameters(hysteresis_thresholds_v=(), hysteresis_weights_m_per_v=())
    u = command_sequence(1000)
    res = run_open_loop(pp, u)
    lsb = pp.sensor_resolution_m
    steps = res.measurement_m / lsb
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    assert np.max(np.abs(res.measurement_m - res.position_m)) <= 0.5 * lsb * (1 + 1e-9)


def test_scipy_stage_has_unit_dc_gain_and_the_stated_resonance():
    """Sanity of the oracle itself: |P| = 1 at DC, peak 1/(2 zeta sqrt(1 - zeta^2))."""
    st = scipy_stage(2900.0, 0.15, TS)

    def gain(w_rad_per_sample):
        z = np.exp(1j * w_rad_per_sample)
        x = np.linalg.solve(z * np.eye(2) - st.A, st.B)
        return abs((st.C @ x + st.D).item())

    assert gain(0.0) == pytest.approx(1.0, rel=1e-9)
    w = 2 * math.pi * 2900.0 * math.sqrt(1 - 2 * 0.15**2) * TS
    assert gain(w) == pytest.approx(1 / (2 * 0.15 * math.sqrt(1 - 0.15**2)), rel=2e-3)


# -- hysteresis --------------------------------------------------------------------------------

PUB_THRESHOLDS = tuple(0.45 * i for i in range(7))
PUB_WEIGHTS = (0.72, 0.6, 0.48, 0.36, 0.24, 0.12, 0.012)


def published_by_hand(t):
    """The published example's output from the branches of the play operators, by hand.

    Input v = 4 sin(2 pi t) from 0: on the loading quarter each operator is max(v - r, 0);
    afterwards every reversal is at +-4, so falling w = min(v + r, 4 - r) and rising
    w = max(v - r, -4 + r).
    """
    v = 4.0 * np.sin(2 * np.pi * t)
    rising = np.cos(2 * np.pi * t) > 0
    out = np.zeros_like(t)
    for r, a in zip(PUB_THRESHOLDS, PUB_WEIGHTS, strict=True):
        w = np.where(rising, np.maximum(v - r, -4.0 + r), np.minimum(v + r, 4.0 - r))
        w = np.where(t <= 0.25, np.maximum(v - r, 0.0), w)
        out += a * w
    return out


def test_published_example_by_the_stepper_and_by_hand():
    ts = 1e-4
    t = np.arange(0, 2.0 + ts / 2, ts)
    v = 4.0 * np.sin(2 * np.pi * t)
    pi = PrandtlIshlinskii(HysteresisParameters(PUB_THRESHOLDS, PUB_WEIGHTS, 0.0, 0.0), ts)
    y = pi.run(v)
    # The published figures (DESIGN.md 5).
    late = t >= 1.0
    assert y[late].max() == pytest.approx(8.2056, abs=5e-5)
    assert y[late].min() == pytest.approx(-8.2056, abs=5e-5)
    assert y[np.argmin(np.abs(t - 1.5))] == pytest.approx(1.8456, abs=5e-5)  # falling zero
    assert y[np.argmin(np.abs(t - 2.0))] == pytest.approx(-1.8456, abs=5e-5)  # rising zero
    # The whole waveform against the branches (turning samples excluded: the sampled input
    # does not reach +-4 exactly there, so the hand formula's reversal point differs).
    hand = published_by_hand(t)
    away = np.abs(np.abs(v) - 4.0) > 1e-3
    np.testing.assert_allclose(y[away], hand[away], rtol=0, atol=1e-6)


def triangle(n_ramp, amp, cycles):
    """0 -> amp in n_ramp samples, then amp -> -amp -> amp ..., constant slope amp / n_ramp."""
    up = np.arange(n_ramp + 1) * (amp / n_ramp)
    down = amp - np.arange(1, 2 * n_ramp + 1) * (amp / n_ramp)
    rise = -amp + np.arange(1, 2 * n_ramp + 1) * (amp / n_ramp)
    return np.concatenate([up] + [np.concatenate([down, rise])] * cycles)


def single_operator_by_hand(v, r, amp):
    """Play operator with threshold r (< amp) on `triangle`: a broken line, by hand."""
    w = np.empty_like(v)
    peak = int(np.argmax(v))
    w[: peak + 1] = np.maximum(v[: peak + 1] - r, 0.0)  # loading from w = 0
    dv = np.diff(v, prepend=v[0])
    for i in range(peak + 1, v.size):
        if dv[i] < 0:  # falling from +amp: flat at amp - r until v = amp - 2r
            w[i] = min(v[i] + r, amp - r)
        else:  # rising from -amp: flat at -amp + r until v = -amp + 2r
            w[i] = max(v[i] - r, -amp + r)
    return w


@pytest.mark.parametrize('beta', [0.0, 2.0e-6])
def test_single_play_operator_and_linear_term_by_hand(beta):
    amp, n_ramp, r, a1, a0 = 10.0, 50, 2.5, 0.3e-6, 0.2e-6
    v = triangle(n_ramp, amp, 3)
    # Constant slope: the rate term widens the threshold by beta * amp / n_ramp / T_s on every
    # sample after the first (a sampled triangle turns with the same |dv| per sample).
    r_eff = r + beta * (amp / n_ramp) / TS
    assert r_eff < amp / 2
    hand = a0 * v + a1 * single_operator_by_hand(v, r_eff, amp)
    pi = PrandtlIshlinskii(HysteresisParameters((r,), (a1,), a0, beta), TS)
    np.testing.assert_allclose(pi.run(v), hand, rtol=0, atol=1e-18)
    # The loop's corners, by hand: width 2 r_eff at mid input, height a1 (amp - r_eff) + a0 amp.
    assert pi.run(v).max() == pytest.approx(a0 * amp + a1 * (amp - r_eff), rel=1e-12)


@pytest.mark.parametrize('beta', [0.0, 2.0e-6])
def test_single_operator_through_the_stage(beta):
    """The stepper and the compiled kernel: G -> play operator + a_0 -> stage (scipy)."""
    amp_v, n_ramp, r, a1, a0, gain = 1.0, 50, 2.5, 0.3e-6, 0.2e-6, 10.0
    u = triangle(n_ramp, amp_v, 3)
    pp = PlantParameters(
        hysteresis_thresholds_v=(r,),
        hysteresis_weights_m_per_v=(a1,),
        hysteresis_linear_gain_m_per_v=a0,
        hysteresis_rate_coefficient_s=beta,
        amplifier_gain=gain,
        input_voltage_min_v=-5.0,
        input_voltage_max_v=5.0,
        sensor_resolution_m=0.0,
        input_delay_samples=1,
    )
    v = gain * u
    r_eff = r + beta * (gain * amp_v / n_ramp) / TS
    h = a0 * v + a1 * single_operator_by_hand(v, r_eff, gain * amp_v)
    h = np.concatenate([[0.0], h[:-1]])  # one sample of DAC delay
    want = stage_response(pp.resonance_frequency_hz, pp.damping_ratio, TS, h)
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(run_stepper(pp, u), want, rtol=0, atol=1e-10 * scale)
    for engine in ('compiled', 'python'):
        res = run_open_loop(pp, u, engine)
        np.testing.assert_allclose(res.position_m, want, rtol=0, atol=1e-10 * scale)


def test_first_sample_of_an_operator_follows_its_initial_condition():
    """F[v](0) = max(v0 - r, min(v0 + r, 0)): operators start at 0 (eq. 31 notes)."""
    pi = PrandtlIshlinskii(HysteresisParameters((0.0, 0.4, 2.0), (1.0, 1.0, 1.0), 0.5), TS)
    assert pi.step(1.0) == pytest.approx(0.5 * 1.0 + (1.0 - 0.0) + (1.0 - 0.4) + 0.0)
    pi.reset()
    assert pi.step(-1.0) == pytest.approx(-0.5 + (-1.0) + (-1.0 + 0.4) + 0.0)
