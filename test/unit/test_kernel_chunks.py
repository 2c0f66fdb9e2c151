"""The compiled kernel bit for bit against the Python steppers, chunk boundaries, refusals."""

import numpy as np
import pytest

from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.plant import PlantModel, preset
from ude_piezo_control.core.reference import Chirp, Sine, Step, Triangle
from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers, simulate
from ude_piezo_control.core.ude import ControllerParameters

FIELDS = (
    'reference_m',
    'measurement_m',
    'position_m',
    'command_v',
    'unsaturated_command_v',
    'reference_model_m',
    'tracking_error_m',
    'disturbance_estimate',
    'controller_state_max',
)

CASES = {
    'default': (preset('default'), ControllerParameters(), Sine(1100.0)),
    'noise': (
        preset('default', sensor_noise_std_m=2e-9, noise_seed=7),
        ControllerParameters(internal_model_frequency_hz=100.0),
        Sine(100.0),
    ),
    'no delay': (preset('default', input_delay_samples=0), ControllerParameters(), Sine(1100.0)),
    'delay 3': (
        preset('default', input_delay_samples=3),
        ControllerParameters(error_gain_per_s=5e4),
        Step(2e-6),
    ),
    'unstable': (preset('low-damping'), ControllerParameters(), Sine(1100.0)),
    'harmonics': (
        preset('default'),
        ControllerParameters(
            internal_model_harmonics=(1, 3),
            internal_model_alpha_rad_s=(5000.0, 9000.0),
            internal_model_beta_rad2_s2=(5e7, 2e8),
        ),
        Chirp(50.0, 1500.0, 0.05),
    ),
    'no quantiser': (
        preset('default', sensor_resolution_m=0.0),
        ControllerParameters(),
        Triangle(500.0),
    ),
}


def same_bits(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        assert np.array_equal(x.view(np.int64), y.view(np.int64)), f


@pytest.mark.parametrize('name', sorted(CASES))
def test_kernel_equals_python_steppers_bit_for_bit(name):
    # The plain-Python Plant / UDEController do the same operations in the same order.
    plant, ctrl, ref = CASES[name]
    a = simulate(plant, ctrl, ref, steps=20_000, engine='compiled')
    b = simulate(plant, ctrl, ref, steps=20_000, engine='python')
    same_bits(a, b)


def test_kernel_without_play_operators_with_disturbance_equals_python():
    plant = PlantModel.first_order(300.0, 0.8, 1e-5, 1)
    assert plant.hysteresis.operators == 0
    d = 1e-3 * np.sin(np.arange(20_000) * 0.01)
    a = simulate(plant, ControllerParameters(), Sine(100.0), steps=20_000, disturbance=d)
    b = simulate(
        plant, ControllerParameters(), Sine(100.0), steps=20_000, disturbance=d, engine='python'
    )
    same_bits(a, b)


@pytest.mark.parametrize('engine', ['compiled', 'python'])
def test_chunks_of_any_size_continue_exactly(engine):
    plant, ctrl, ref = CASES['noise']
    steps = 9_000 if engine == 'python' else 60_000
    choices = [1, 2, 7, 100, 1000] if engine == 'python' else [1, 2, 7, 100, 4096, 16385]
    whole = simulate(plant, ctrl, ref, steps=steps, engine=engine)
    loop = ClosedLoop(plant, ctrl, ref, engine=engine)
    out = signal_buffers(steps, loop.sample_period_s)
    rng = np.random.default_rng(5)
    start = 0
    sizes = []
    while start < steps:
        stop = min(steps, start + int(rng.choice(choices)))
        loop.advance(out, start, stop)
        sizes.append(stop - start)
        start = stop
    assert 1 in sizes and len(sizes) > 10
    for f in FIELDS[:-1]:
        assert np.array_equal(getattr(whole, f), getattr(out, f)), f
    assert np.array_equal(whole.controller_state_max, loop.controller_state_max)


def test_short_buffers_skip_the_extra_signals_only():
    plant, ctrl, ref = CASES['default']
    whole = simulate(plant, ctrl, ref, steps=5000)
    loop = ClosedLoop(plant, ctrl, ref)
    out = signal_buffers(1000, loop.sample_period_s, full=False)
    assert out.position_m.size == 0
    for k in range(5):
        loop.advance(out)
        sl = slice(1000 * k, 1000 * (k + 1))
        for f in ('reference_m', 'measurement_m', 'command_v', 'reference_model_m'):
            assert np.array_equal(getattr(whole, f)[sl], getattr(out, f)), f


def test_non_finite_plant_gives_non_finite_measurement():
    # IEEE arithmetic: a NaN input of the linear stage makes the position NaN, and a rounded
    # NaN is NaN. (Converting floor() to an integer turned it into a finite -1.1e10 m.)
    plant = preset('default')
    d = np.zeros(3000)
    d[1000] = np.nan
    res = simulate(plant, ControllerParameters(), Sine(1100.0), steps=3000, disturbance=d)
    assert np.all(np.isfinite(res.measurement_m[:1001]))
    assert np.all(np.isnan(res.position_m[1001:]))
    assert np.all(np.isnan(res.measurement_m[1001:]))


def test_full_traces_beyond_memory_refused_up_front():
    with pytest.raises(ParameterError, match=r'steps = .*GB of memory.*available'):
        simulate(preset('default'), ControllerParameters(), Sine(1100.0), steps=10**13)
