"""The divergence monitor counted by hand from its documented rule (core/ude.py).

With T_s = 10 us, divergence_time_s = 50 us and divergence_grace_s = 100 us the rule gives
samples_needed = ceil(50 / 10) = 5 and grace_samples = ceil(100 / 10) = 10: an error beyond the
bound from the first sample on is ignored for the 10 grace samples, arms the monitor at sample
11, and trips it at sample 10 + 5 = 15 (1-based), both after construction and after reset().
"""

import pytest

from ude_piezo_control.core.ude import ControllerWatchdog, DivergenceMonitor

TS = 1e-5


def first_trip(monitor: DivergenceMonitor, error_m: float, samples: int = 40) -> int | None:
    for k in range(1, samples + 1):
        if monitor.update(error_m, 0.0):
            return k
    return None


def test_an_error_beyond_the_bound_from_the_start_trips_after_grace_plus_time():
    watchdog = ControllerWatchdog(
        divergence_bound_m=2e-6, divergence_time_s=5e-5, divergence_grace_s=1e-4
    )
    monitor = DivergenceMonitor(watchdog, TS)
    assert (monitor.samples_needed, monitor.grace_samples) == (5, 10)
    assert first_trip(monitor, 3e-6) == 15
    monitor.reset()
    assert first_trip(monitor, -3e-6) == 15  # the same after a reset, either sign


def test_an_error_within_the_bound_arms_at_once():
    watchdog = ControllerWatchdog(
        divergence_bound_m=2e-6, divergence_time_s=5e-5, divergence_grace_s=1e-4
    )
    monitor = DivergenceMonitor(watchdog, TS)
    assert monitor.update(1e-6, 0.0) is False and monitor.armed
    assert first_trip(monitor, 3e-6) == 5


def test_the_slew_rule_counts_from_the_second_command_after_a_reset():
    monitor = DivergenceMonitor(ControllerWatchdog(command_slew_bound_v=0.1), TS)
    assert monitor.slew(5.0) is False  # the first command has nothing to differ from
    assert monitor.slew(5.1) is False  # 0.1 V is within the bound
    assert monitor.slew(4.95) is True and monitor.slew_v == pytest.approx(-0.15)
    monitor.reset()  # a re-arm: the next command follows the safe voltage, not counted
    assert monitor.slew(0.0) is False and monitor.slew(3.0) is True
    off = DivergenceMonitor(ControllerWatchdog(command_slew_bound_v=0.0), TS)
    assert off.slew(0.0) is False and off.slew(12.0) is False


def test_x20_gain_is_caught_before_the_stage_leaves_its_travel_by_1_um():
    """Offline, the node's rules on the core's steppers: the paper's 1100 Hz loop, k x20 at
    several phases of the reference; tripping to 0 V keeps y within 1 um of 0 .. 38 um."""
    from pathlib import Path

    import numpy as np

    from ude_piezo_control.config import build_config
    from ude_piezo_control.core.plant import Plant
    from ude_piezo_control.core.ude import UDEController

    config = Path(__file__).resolve().parents[2] / 'config' / 'paper_1100hz.yaml'
    cfg = build_config(files=[config])
    r = np.asarray(cfg.reference.build()(np.arange(4000) * TS), float)
    bad = cfg.controller.replace(error_gain_per_s=20 * cfg.controller.error_gain_per_s)
    for t0 in (1500, 1522, 1545, 1567):
        plant, ctrl = Plant(cfg.plant.model()), UDEController(cfg.controller.discretise())
        monitor = DivergenceMonitor(ControllerWatchdog(), TS)
        tripped = None
        y = np.empty(r.size)
        for k in range(r.size):
            if k == t0:
                ctrl.retune(bad.discretise())
            u = ctrl.update(float(r[k]), plant.measurement)
            if tripped is None and (monitor.slew(u) or monitor.update(r[k], plant.measurement)):
                tripped = k
            plant.step(0.0 if tripped is not None else u)
            y[k] = plant.position_m
        assert tripped is not None and tripped >= t0
        assert -1e-6 <= y.min() and y.max() <= 39e-6, (t0, y.min(), y.max())
