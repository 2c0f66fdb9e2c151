"""The compiled loop's shortcuts give the floats of the plain formulas, bit for bit.

The loop takes a few operations off its critical chain (kernel.py, Speed): the sensor's level
from a multiplication where it agrees with the division, the controller's saturation only
outside the limits, the amplifier's saturation not at all within the controller's, the DAC
queue as a shift register, the reference straight into the output. Each is checked here
against the formula it stands for, at the boundaries where a shortcut could differ.
"""

import math

import numpy as np
import pytest

from ude_piezo_control.core.kernel import controller_step, sense
from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Clipped, RampIn, Sine, Step, sample_into
from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers, simulate
from ude_piezo_control.core.ude import ControllerParameters


def bits(x):
    return np.asarray(x, dtype=np.float64).view(np.int64)


def reading(px, p_c, noise, res):
    """The sensor as written before: 0 + c_0 x_0 + c_1 x_1, plus noise, rounded."""
    y = 0.0
    for c, x in zip(p_c, px):
        y += c * x
    ytrue = y
    y = y + noise
    if res != 0.0:
        y = res * np.floor(y / res + 0.5)
    return ytrue, float(y)


def boundary_positions(res, rng):
    """Positions at, and a few ulps either side of, the rounding boundaries (k + 1/2) res."""
    k = np.concatenate([np.arange(-50, 50), rng.integers(-(10**6), 10**6, 200)])
    mid = (k + 0.5) * res
    out = [mid]
    for direction in (np.inf, -np.inf):
        x = mid
        for _ in range(3):
            x = np.nextafter(x, direction)
            out.append(x)
    return np.concatenate(out + [k * res, rng.uniform(-1e-3, 1e-3, 500)])


@pytest.mark.parametrize('res', [1.2e-9, 1.0e-9, 0.3e-9, 7.7e-12, 2.0**-30, 1e-300])
def test_sensor_reading_equals_the_division_formula_at_rounding_boundaries(res):
    rng = np.random.default_rng(11)
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, -5e-324]
    for y in list(boundary_positions(res, rng)) + specials:
        for px, p_c in (
            ((y, 0.0), (1.0, 0.0)),
            ((0.0, y), (0.0, 1.0)),
            ((y / 3.0, y), (3.0, 0.0)),
        ):
            for noise in (0.0, -0.0, 0.25 * res):
                has_noise = noise != 0.0 or math.copysign(1.0, noise) < 0
                got = sense(px, p_c, noise, has_noise, res)
                want = reading(px, p_c, noise if has_noise else 0.0, res)
                assert bits(got[0]) == bits(want[0]) and bits(got[1]) == bits(want[1]), (y, noise)


def test_sensor_without_rounding_reads_the_true_sum():
    for y in (0.0, -0.0, 1e-9, -3e-7, math.nan):
        for px in ((y, -0.0), (-0.0, -0.0), (y, y)):
            got = sense(px, (1.0, -1.0), 0.0, False, 0.0)
            want = reading(px, (1.0, -1.0), 0.0, 0.0)
            assert bits(got).tolist() == bits(want).tolist(), px


def coefficients(umin, umax):
    # m = 1: Phi, Gamma_y, Gamma_v, C, L, d_y, d_v, ref phi, g0, g1, prefilter p0, p1, q1,
    # v_ym, v_r, umin, umax, c_ym, c_rt
    return (
        (0.5,), (0.1,), (0.2,), (1.0,), (0.3,), 1.0, 0.0, 0.9, 0.05, 0.05,
        1.0, 0.0, 0.0, 1.0, 0.0, umin, umax, 0.0, 0.0,
    )  # fmt: skip


@pytest.mark.parametrize('limits', [(-2.0, 12.0), (0.0, 10.0), (-0.0, 0.0), (-5.0, -1.0)])
def test_controller_command_is_the_saturation_of_its_unsaturated_command(limits):
    umin, umax = limits
    cc = coefficients(umin, umax)
    values = [umin, umax, np.nextafter(umin, -np.inf), np.nextafter(umax, np.inf), 0.0, -0.0]
    values += list(np.linspace(-20.0, 20.0, 81)) + [math.inf, -math.inf, math.nan]
    for y in values:
        cmd, u, *_ = controller_step((0.0,), 0.0, 0.0, 0.0, 0.0, float(y), 0.0, False, cc)
        assert bits(cmd) == bits(min(max(u, umin), umax)), y


@pytest.mark.parametrize(
    'plant',
    [
        dict(input_voltage_max_v=8.0),  # narrower than the controller's: saturated again
        dict(input_voltage_min_v=-5.0, input_voltage_max_v=20.0),  # wider: never again
        dict(input_delay_samples=0),
        dict(input_delay_samples=3),
    ],
)
def test_amplifier_limits_and_dac_queue_compiled_equal_python(plant):
    # A large reference drives the command into its limits.
    p = preset('default', **plant)
    ctrl = ControllerParameters(internal_model_frequency_hz=1100.0)
    ref = Sine(1100.0, 6e-6, 6e-6)
    a = simulate(p, ctrl, ref, steps=6000)
    b = simulate(p, ctrl, ref, steps=6000, engine='python')
    if 'input_voltage_max_v' in plant:
        assert np.any(a.command_v != a.unsaturated_command_v)
    for f in ('measurement_m', 'position_m', 'command_v', 'unsaturated_command_v'):
        assert np.array_equal(bits(getattr(a, f)), bits(getattr(b, f))), f


def test_dac_queue_continues_across_chunks_of_one_and_two_samples():
    p = preset('default', input_delay_samples=3)
    ctrl = ControllerParameters()
    whole = simulate(p, ctrl, Step(2e-6), steps=3000)
    loop = ClosedLoop(p, ctrl, Step(2e-6))
    out = signal_buffers(3000, loop.sample_period_s)
    start = 0
    for n in [1, 1, 2, 1, 2, 2, 1, 5, 1] * 400:
        stop = min(3000, start + n)
        loop.advance(out, start, stop)
        start = stop
        if start == 3000:
            break
    assert start == 3000
    for f in ('measurement_m', 'command_v', 'position_m'):
        assert np.array_equal(bits(getattr(whole, f)), bits(getattr(out, f))), f


@pytest.mark.parametrize(
    'ref',
    [
        Sine(1100.0),
        Sine(1e-3, -3e-6, 2e-6, 6.2),
        Sine(1e6, 1e-5, 0.0, -6.0),
        Sine(123.456, 2e-6, 1e-6, 0.1),
        Clipped(Sine(1100.0, 3e-6, 1e-6), 0.0, 2e-6),
        RampIn(Sine(500.0), 0.01),  # no sample_into of its own: the times
    ],
)
@pytest.mark.parametrize('ts', [1e-5, 2e-5, 3.3e-6])
def test_sample_into_gives_the_floats_of_the_call_on_the_times(ref, ts):
    rng = np.random.default_rng(3)
    for k0 in [0, 1, 16383, 16384, 10**7, int(rng.integers(0, 2**40))]:
        n = int(rng.integers(1, 5000))
        want = np.asarray(ref(np.arange(k0, k0 + n, dtype=np.float64) * ts))
        buf = np.full(n + 1, np.nan)
        sample_into(ref, k0, ts, buf[1:])  # an unaligned view, as a chunk of the output
        assert np.array_equal(bits(buf[1:]), bits(want)), k0
