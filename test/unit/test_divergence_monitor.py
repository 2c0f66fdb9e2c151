"""The divergence monitor counted by hand from its documented rule (core/ude.py).

With T_s = 10 us, divergence_time_s = 50 us and divergence_grace_s = 100 us the rule gives
samples_needed = ceil(50 / 10) = 5 and grace_samples = ceil(100 / 10) = 10: an error beyond the
bound from the first sample on is ignored for the 10 grace samples, arms the monitor at sample
11, and trips it at sample 10 + 5 = 15 (1-based), both after construction and after reset().
"""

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
