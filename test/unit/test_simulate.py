"""The compiled kernel against the plain-Python steppers, boundedness, and the metrics."""

import numpy as np
import pytest

from ude_piezo_control.analysis.metrics import steady_state_window, tracking_metrics
from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Chirp, Sine, Step
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters

SIGNALS = [
    'measurement_m',
    'position_m',
    'command_v',
    'unsaturated_command_v',
    'reference_model_m',
    'tracking_error_m',
    'disturbance_estimate',
]


def assert_same(a, b, rel=1e-12):
    for name in SIGNALS:
        x, y = getattr(a, name), getattr(b, name)
        scale = max(np.ptp(x), np.finfo(float).tiny)
        assert np.max(np.abs(x - y)) <= rel * scale, name


@pytest.mark.parametrize(
    'case',
    [
        dict(plant=dict(), ctrl=dict(), ref=Sine(1100.0)),
        dict(
            plant=dict(sensor_noise_std_m=2e-9, noise_seed=7),
            ctrl=dict(internal_model_frequency_hz=100.0),
            ref=Sine(100.0),
        ),
        dict(plant=dict(input_delay_samples=0), ctrl=dict(), ref=Sine(1100.0)),
        dict(plant=dict(input_delay_samples=3), ctrl=dict(error_gain_per_s=5e4), ref=Step(2e-6)),
        dict(plant=dict(damping_ratio=0.05), ctrl=dict(), ref=Sine(1100.0)),  # unstable, saturates
        dict(
            plant=dict(),
            ctrl=dict(
                internal_model_harmonics=(1, 3),
                internal_model_alpha_rad_s=(5000.0, 9000.0),
                internal_model_beta_rad2_s2=(5e7, 2e8),
            ),
            ref=Chirp(50.0, 1500.0, 0.05),
        ),
    ],
)
def test_compiled_kernel_equals_python_stepper(case):
    plant = preset('default', **case['plant'])
    ctrl = ControllerParameters(**case['ctrl'])
    a = simulate(plant, ctrl, case['ref'], steps=6000, engine='compiled')
    b = simulate(plant, ctrl, case['ref'], steps=6000, engine='python')
    assert_same(a, b)
    np.testing.assert_allclose(a.controller_state_max, b.controller_state_max, rtol=1e-12)


def test_noise_is_seeded_and_changes_the_run():
    ctrl = ControllerParameters()
    a = simulate(
        preset('default', sensor_noise_std_m=2e-9, noise_seed=1), ctrl, Sine(1100.0), steps=3000
    )
    b = simulate(
        preset('default', sensor_noise_std_m=2e-9, noise_seed=1), ctrl, Sine(1100.0), steps=3000
    )
    c = simulate(
        preset('default', sensor_noise_std_m=2e-9, noise_seed=2), ctrl, Sine(1100.0), steps=3000
    )
    np.testing.assert_array_equal(a.measurement_m, b.measurement_m)
    assert not np.array_equal(a.measurement_m, c.measurement_m)


def test_measurement_is_quantised_to_the_sensor_lsb():
    res = simulate(preset('default'), ControllerParameters(), Sine(1100.0), steps=2000)
    lsb = 1.2e-9
    k = res.measurement_m / lsb
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    assert np.max(np.abs(res.measurement_m - res.position_m)) <= lsb / 2 * (1 + 1e-9)


def test_controller_states_bounded_over_a_million_steps():
    # A second copy of the internal model would grow linearly: 10x more steps, 10x larger max.
    plant = preset('default')
    ctrl = ControllerParameters(internal_model_frequency_hz=1100.0)
    short = simulate(plant, ctrl, Sine(1100.0), steps=100_000)
    long = simulate(plant, ctrl, Sine(1100.0), steps=1_000_000)
    assert np.all(np.isfinite(long.controller_state_max))
    assert np.all(long.controller_state_max <= 1.05 * short.controller_state_max)
    m = tracking_metrics(
        long.reference_m,
        long.reference_model_m,
        long.measurement_m,
        long.command_v,
        long.sample_period_s,
        (-2.0, 12.0),
        1 / 1100.0,
    )
    assert m['stable']


def test_paper_gains_on_default_plant():
    # DESIGN.md 5: stable; RMS e about 10 nm at 100 Hz and some tens of nm at 1100 Hz.
    out = {}
    for f in (100.0, 1100.0):
        res = simulate(
            preset('default'), ControllerParameters(internal_model_frequency_hz=f), Sine(f), 0.2
        )
        out[f] = tracking_metrics(
            res.reference_m,
            res.reference_model_m,
            res.measurement_m,
            res.command_v,
            res.sample_period_s,
            (-2.0, 12.0),
            1 / f,
            f,
        )
        assert out[f]['stable']
    assert 5e-9 < out[100.0]['rms_error_m'] < 20e-9
    assert 15e-9 < out[1100.0]['rms_error_m'] < 60e-9
    # e_r has the floor |1 - Hm(jw)| A / sqrt(2) = 31 nm at 1100 Hz from the model's lag.
    w, am = 2 * np.pi * 1100.0, 50000 * np.pi
    floor = abs(1 - am / (1j * w + am)) * 1e-6 / np.sqrt(2)
    assert floor == pytest.approx(31e-9, rel=0.05)
    assert out[1100.0]['rms_ref_error_m'] > 0.8 * floor


def test_low_damping_preset_is_unstable_with_paper_gains():
    res = simulate(preset('low-damping'), ControllerParameters(), Sine(1100.0), 0.05)
    m = tracking_metrics(
        res.reference_m,
        res.reference_model_m,
        res.measurement_m,
        res.command_v,
        res.sample_period_s,
        (-2.0, 12.0),
        1 / 1100.0,
    )
    assert not m['stable']


def test_window_is_second_half_in_whole_periods():
    w = steady_state_window(50_000, 1e-5, 1 / 1100.0)
    periods = w.duration_s * 1100.0
    assert periods == pytest.approx(round(periods), abs=1e-6)
    assert w.stop == 50_000
    assert 0.24 < w.duration_s <= 0.25
    assert steady_state_window(1000, 1e-5, None).start == 500


def test_metrics_by_hand():
    ts = 1e-5
    n = 4000  # a 20 ms window: long enough for a stability verdict (>= 10 ms, 10 blocks)
    yr = np.linspace(0.0, 2e-6, n)
    ym = yr.copy()
    y = ym - 1e-9 * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # e = +-1 nm
    u = np.zeros(n)
    m = tracking_metrics(yr, ym, y, u, ts, (-2.0, 12.0))
    assert m['rms_error_m'] == pytest.approx(1e-9)
    assert m['max_abs_error_m'] == pytest.approx(1e-9)
    assert m['rma'] == pytest.approx(1e-9 / np.ptp(yr[n // 2 :]))
    assert m['stable'] is True
    u[-1] = 12.0
    assert tracking_metrics(yr, ym, y, u, ts, (-2.0, 12.0))['stable'] is False
    # A 5 ms window decides nothing.
    short = tracking_metrics(yr[:1000], ym[:1000], y[:1000], u[:1000] * 0.0, ts, (-2.0, 12.0))
    assert short['stable'] is None and 'too short' in short['stable_reason']
