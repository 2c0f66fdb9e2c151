"""Ten million offline samples at 1100 Hz: bounded states, no drift of the error statistics."""

import numpy as np

from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters


def test_ten_million_steps_bounded_without_drift():
    steps = 10_000_000
    ctrl = ControllerParameters(internal_model_frequency_hz=1100.0)
    res = simulate(
        preset('default', sensor_noise_std_m=1e-9, noise_seed=3), ctrl, Sine(1100.0), steps=steps
    )
    short = simulate(
        preset('default', sensor_noise_std_m=1e-9, noise_seed=3),
        ctrl,
        Sine(1100.0),
        steps=1_000_000,
    )
    assert np.all(np.isfinite(res.controller_state_max))
    # States bounded: their maxima over 1e7 samples are those of the first 1e6 (+ noise).
    assert np.all(res.controller_state_max <= 1.02 * short.controller_state_max)
    e = res.tracking_error_m
    first = e[1_000_000:2_000_000]  # after the start-up transient
    last = e[-1_000_000:]
    rms_first, rms_last = np.sqrt(np.mean(first**2)), np.sqrt(np.mean(last**2))
    assert abs(rms_last - rms_first) < 0.01 * rms_first
    assert abs(np.mean(last) - np.mean(first)) < 1e-10
    assert abs(np.max(np.abs(last)) - np.max(np.abs(first))) < 0.05 * np.max(np.abs(first))
    assert np.max(np.abs(res.command_v)) < 12.0
