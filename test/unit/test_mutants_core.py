"""Tests written to kill surviving mutants of the numerical core (docs/mutation.md).

Each expected value comes from a hand calculation or scipy, never from a second copy of our
equations: the plant's discrete matrices from ``scipy.signal.cont2discrete``, the first sample of
the play operators from their definition (eq. 31 with "operators starting at 0").
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Step
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters


def resonance_zoh(fn_hz: float, zeta: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    wn = 2.0 * math.pi * fn_hz
    a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    b = np.array([[0.0], [wn * wn]])
    phi, gamma, *_ = cont2discrete((a, b, np.array([[1.0, 0.0]]), np.zeros((1, 1))), ts, 'zoh')
    return phi, gamma.reshape(-1)


def first_pi_output(
    v: float, thresholds: tuple[float, ...], weights: tuple[float, ...], a0: float
) -> float:
    """PI output of the very first input sample: w_i(0) = max(v - r_i, min(v + r_i, 0))."""
    return a0 * v + sum(a * max(v - r, min(v + r, 0.0)) for r, a in zip(thresholds, weights))


@pytest.mark.parametrize('engine', ['compiled', 'python'])
@pytest.mark.parametrize('amplitude_m', [3e-6, -1.5e-6])
def test_first_sample_without_dac_delay_moves_the_stage_by_gamma_times_h0(
    engine: str, amplitude_m: float
) -> None:
    """With no DAC delay the first command acts at once: y_1 = gamma_0 h(10 u_0), x_0 = 0.

    Kills a sign flip in the kernel's first-sample branch of the play operators (with the usual
    one-sample delay that sample is always u = 0 and the branch contributes nothing).
    """
    ts = 1e-5
    plant = preset('default', input_delay_samples=0, sensor_resolution_m=0.0)
    ctrl = ControllerParameters(sample_period_s=ts)
    res = simulate(plant, ctrl, Step(amplitude_m, 0.0, 0.0), steps=3, engine=engine)
    u0 = float(res.command_v[0])
    assert u0 != 0.0
    v0 = plant.amplifier_gain * min(max(u0, plant.input_voltage_min_v), plant.input_voltage_max_v)
    assert abs(v0) > plant.hysteresis_thresholds_v[1]  # at least two operators leave zero
    h0 = first_pi_output(
        v0,
        plant.hysteresis_thresholds_v,
        plant.hysteresis_weights_m_per_v,
        plant.hysteresis_linear_gain_m_per_v,
    )
    _, gamma = resonance_zoh(plant.resonance_frequency_hz, plant.damping_ratio, ts)
    assert res.position_m[0] == 0.0
    assert res.position_m[1] == pytest.approx(gamma[0] * h0, rel=1e-9)


def test_a_held_input_keeps_every_play_operator_after_a_fast_rise() -> None:
    """Eq. (31): w_k = w_{k-1} when v_k = v_{k-1}, even though the threshold shrank.

    One operator, r = 1 V, beta such that the rise 0 -> 10 V in one sample adds 2 V: the rise
    leaves w = 10 - (1 + 2) = 7; holding 10 V keeps 7 (the rate is zero, but no bound acts
    without motion), so y = a0 10 + a1 7. Treating the hold as a rise would give w = 9.
    """
    from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii

    ts = 1e-5
    beta = 2.0 / (10.0 / ts)
    pi = PrandtlIshlinskii(HysteresisParameters((1.0,), (0.5,), 0.25, beta), ts)
    y = pi.run([0.0, 10.0, 10.0, 10.0])
    assert pi.operator_outputs == (7.0,)
    assert y.tolist() == pytest.approx(
        [0.0, 0.25 * 10 + 0.5 * 7, 0.25 * 10 + 0.5 * 7, 0.25 * 10 + 0.5 * 7], rel=1e-12
    )


def test_chirp_holds_the_final_frequency_after_its_sweep() -> None:
    """phi(t) = 2 pi (f0 T + (f1 - f0) T / 2 + f1 (t - T)) for t > T, by hand.

    f0 = 100 Hz, f1 = 200 Hz, T = 10.5 ms: at t = T + 1.25 ms the phase is 1.825 turns.
    """
    from ude_piezo_control.core.reference import Chirp

    ref = Chirp(100.0, 200.0, 0.0105, amplitude_m=1.0, offset_m=0.0)
    t = 0.0105 + 0.00125
    turns = 100.0 * 0.0105 + 0.5 * 100.0 * 0.0105 + 200.0 * 0.00125
    assert turns == pytest.approx(1.825)
    assert float(ref(t)) == pytest.approx(math.sin(2.0 * math.pi * turns), abs=1e-9)
    # instantaneous frequency after T is f1 (central difference of the phase)
    h = 1e-7
    rate = (math.asin(float(ref(t + h))) - math.asin(float(ref(t - h)))) / (2 * h)
    expected = 2.0 * math.pi * 200.0 * math.cos(2.0 * math.pi * turns)
    assert rate * math.sqrt(1 - float(ref(t)) ** 2) == pytest.approx(expected, rel=1e-4)


def test_divergence_monitor_trips_after_the_documented_number_of_samples() -> None:
    """max(1, ceil(divergence_time_s / T_s)) consecutive samples with |r - y| > bound (class
    notes): 50 us at 10 us is 5 samples; a sample back within the bound starts the count again;
    |r - y| equal to the bound is not beyond it."""
    from ude_piezo_control.core.ude import ControllerWatchdog, DivergenceMonitor

    mon = DivergenceMonitor(
        ControllerWatchdog(divergence_bound_m=1e-6, divergence_time_s=5e-5), 1e-5
    )
    assert mon.update(0.0, 0.0) is False
    assert [mon.update(2e-6, 0.0) for _ in range(4)] == [False] * 4
    assert mon.update(1e-6, 0.0) is False  # exactly at the bound: the count starts again
    assert [mon.update(0.0, 2e-6) for _ in range(5)] == [False] * 4 + [True]
    mon.reset()
    assert mon.update(0.0, 2e-6) is False
    for time_s, needed in ((0.0, 1), (4.5e-5, 5), (1e-5, 1), (2.0000001e-5, 3)):
        mon = DivergenceMonitor(
            ControllerWatchdog(divergence_bound_m=1e-6, divergence_time_s=time_s), 1e-5
        )
        assert mon.update(0.0, 0.0) is False  # within the bound (arms a watchdog with a grace)
        trips = [mon.update(5e-6, 0.0) for _ in range(needed)]
        assert trips == [False] * (needed - 1) + [True], time_s


def test_retune_with_the_same_order_keeps_the_controller_states() -> None:
    """UDEController.retune: 'the state vector is kept when the order is unchanged'."""
    from ude_piezo_control.core.ude import UDEController

    ctrl = UDEController(ControllerParameters().discretise())
    for k in range(50):
        ctrl.update(1e-6, 0.5e-6 * (k % 3))
    before = ctrl.state
    ctrl.retune(ControllerParameters(error_gain_per_s=150000.0).discretise())
    assert ctrl.state == before
    ctrl.retune(
        ControllerParameters(
            internal_model_harmonics=(1, 3),
            internal_model_alpha_rad_s=(5000.0, 5000.0),
            internal_model_beta_rad2_s2=(8e6, 8e6),
        ).discretise()
    )
    assert ctrl.state[0] == before[0]  # the integrator is kept
    assert ctrl.state[1:-1] == (0.0,) * 4  # the resonators start again
    assert ctrl.state[-1] == before[-1]  # y_m


@pytest.mark.parametrize('threshold', [-1.0, math.nan, math.inf])
def test_play_operator_thresholds_must_be_finite_and_non_negative(threshold: float) -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.hysteresis import HysteresisParameters

    with pytest.raises(ParameterError) as info:
        HysteresisParameters((threshold,), (1e-8,), 0.0)
    assert info.value.field == 'thresholds_v[0]'


def test_sensor_noise_is_numpy_default_rng_in_blocks_of_4096() -> None:
    """NoiseSource: seeded white noise drawn in blocks of NOISE_BLOCK = 4096 (its docstring)."""
    from ude_piezo_control.core.plant import NoiseSource

    std, seed = 2e-9, 7
    rng = np.random.default_rng(seed)
    expected = np.concatenate([rng.standard_normal(4096), rng.standard_normal(4096)]) * std
    got = NoiseSource(std, seed).take(5000)
    assert got.tolist() == expected[:5000].tolist()
    assert NoiseSource(0.0, seed).take(3).tolist() == [0.0, 0.0, 0.0]
    # take() in pieces and next() one by one continue the same sequence.
    a = NoiseSource(std, seed)
    pieces = [a.take(1000), np.array([a.next() for _ in range(3100)]), a.take(900)]
    assert np.concatenate(pieces).tolist() == expected[:5000].tolist()


def test_the_papers_sine_and_other_phases_by_hand() -> None:
    """y_r = offset + A sin(2 pi f t + phase); default 1 + sin(w t - pi/2) um (Section IV.B)."""
    from ude_piezo_control.core.reference import Sine

    f = 100.0
    paper = Sine(f)
    for t, expected in ((0.0, 0.0), (0.25 / f, 1e-6), (0.5 / f, 2e-6), (0.75 / f, 1e-6)):
        assert float(paper(t)) == pytest.approx(expected, abs=1e-15)
    plain = Sine(f, amplitude_m=1.0, offset_m=0.0, phase_rad=0.0)
    assert float(plain(0.25 / f)) == pytest.approx(1.0)
    assert float(plain(0.125 / f)) == pytest.approx(math.sqrt(0.5))


def test_the_triangle_by_hand() -> None:
    """Bottom at t = 0, top at half a period, linear between (offset .. offset + 2 A)."""
    from ude_piezo_control.core.reference import Triangle

    tri = Triangle(50.0, amplitude_m=1.0, offset_m=3.0)
    period = 1.0 / 50.0
    for frac, expected in (
        (0.0, 3.0),
        (0.125, 3.5),
        (0.25, 4.0),
        (0.5, 5.0),
        (0.75, 4.0),
        (0.875, 3.5),
    ):
        assert float(tri(frac * period)) == pytest.approx(expected), frac


def test_samples_from_rows_are_time_then_value() -> None:
    from ude_piezo_control.core.reference import sampled_from_rows

    ref = sampled_from_rows([(0.0, 5.0), (1.0, 7.0), (3.0, 3.0)])
    assert ref.times_s == (0.0, 1.0, 3.0)
    assert ref.values_m == (5.0, 7.0, 3.0)
    assert float(ref(0.5)) == 6.0
    assert float(ref(2.0)) == 5.0


@pytest.mark.parametrize('duration', [0.0, -1e-3, math.nan])
def test_a_duration_must_be_positive(duration: float) -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.simulate import step_count

    with pytest.raises(ParameterError) as info:
        step_count(duration, 1e-5)
    assert info.value.field == 'duration_s'
    assert step_count(1e-5, 1e-5) == 1
    assert step_count(2.4e-5, 1e-5) == 2


def test_the_papers_filter_is_eq_33() -> None:
    """1 - G_f = s (s^2 + w^2) / ((s + 1000)(s^2 + 1800 pi s + 810000 pi^2)), w = 2 pi f."""
    from ude_piezo_control.core.filters import UDEFilter

    f = 1100.0
    w = 2.0 * math.pi * f
    gf = UDEFilter.paper(f)
    for s in (1j * w, 1j * 2 * w, 1j * 300.0, -50.0 + 2000j, 10.0):
        expected = (s * (s * s + w * w)) / (
            (s + 1000.0) * (s * s + 1800.0 * math.pi * s + 810000.0 * math.pi**2)
        )
        assert complex(gf.one_minus_gf(s)) == pytest.approx(expected, rel=1e-12, abs=1e-15)
    assert complex(gf.gf(1j * w)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize('ts', [0.0, -1e-5, math.nan])
def test_the_play_operators_need_a_positive_sample_period(ts: float) -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii

    with pytest.raises(ParameterError) as info:
        PrandtlIshlinskii(HysteresisParameters((1.0,), (1e-8,), 0.0), ts)
    assert info.value.field == 'sample_period_s'


def test_sampled_samples_must_be_finite() -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.reference import Sampled

    for times, values in (((0.0, math.nan), (1.0, 2.0)), ((0.0, 1.0), (1.0, math.inf))):
        with pytest.raises(ParameterError) as info:
            Sampled(times, values)
        assert info.value.field == 'times_s'


def test_a_samples_waveform_without_a_loader_is_refused_naming_the_file() -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.reference import ReferenceParameters

    with pytest.raises(ParameterError) as info:
        ReferenceParameters(waveform='samples', samples_file='r.csv').build()
    assert info.value.field == 'samples_file'


def test_simulate_needs_a_duration_or_a_step_count() -> None:
    from ude_piezo_control.core.errors import ParameterError

    with pytest.raises(ParameterError) as info:
        simulate(preset('default'), ControllerParameters(), Step())
    assert info.value.field == 'duration_s'


def test_the_documented_timeouts_of_the_safety_parameters() -> None:
    """README, bad input and faults: plant silent > 0.5 s, controller silent > 0.2 s."""
    from ude_piezo_control.core.safety import ControllerSafety, PlantSafety

    assert ControllerSafety().measurement_timeout_s == 0.5
    assert PlantSafety().command_timeout_s == 0.2


@pytest.mark.parametrize('state_v', [1.5e6, -1.5e6, 0.9e6])
def test_a_controller_state_beyond_1e6_v_is_a_fault(state_v: float) -> None:
    """UDEController.fault: a state beyond EXPLODING_V = 1e6 V (four decades beyond any
    amplifier input, its docstring) has exploded; below it nothing is reported."""
    from ude_piezo_control.core.ude import UDEController

    ctrl = UDEController(ControllerParameters().discretise())
    ctrl.update(0.0, 0.0)
    ctrl._x = ctrl._x[:1] + (state_v,) + ctrl._x[2:]
    reason = ctrl.fault()
    if abs(state_v) > 1e6:
        assert reason is not None and 'x[1]' in reason
    else:
        assert reason is None


def test_sampled_names_the_first_time_that_does_not_increase() -> None:
    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.core.reference import Sampled

    with pytest.raises(ParameterError) as info:
        Sampled((0.0, 1.0, 1.0, 0.5), (0.0, 0.0, 0.0, 0.0))
    assert info.value.field == 'times_s[2]'


def test_a_one_step_simulation_gives_one_sample() -> None:
    res = simulate(preset('default'), ControllerParameters(), Step(), steps=1)
    assert res.steps == 1
    assert res.measurement_m.tolist() == [0.0]


def test_the_step_waveform_from_reference_parameters() -> None:
    from ude_piezo_control.core.reference import ReferenceParameters

    ref = ReferenceParameters(
        waveform='step', amplitude_m=2e-6, offset_m=1e-6, step_time_s=1e-3
    ).build_unclipped()
    assert [float(ref(t)) for t in (0.0, 0.999e-3, 1e-3, 2e-3)] == [1e-6, 1e-6, 3e-6, 3e-6]


@pytest.mark.parametrize('u', [1e6, -1e6])
def test_a_command_of_exactly_1e6_v_is_a_fault(u: float) -> None:
    from ude_piezo_control.core.ude import UDEController

    ctrl = UDEController(ControllerParameters().discretise())
    ctrl.update(0.0, 0.0)
    ctrl.unsaturated_command = u
    reason = ctrl.fault()
    assert reason is not None and 'command' in reason
