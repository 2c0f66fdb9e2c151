"""The nodes' decisions without ROS (core.supervision): pairing, input checks, trip and re-arm,
the amplifier's ramp. Expected values are written out by hand from the documented rules."""

from __future__ import annotations

import math

import pytest

from ude_piezo_control.core.safety import ControllerSafety, PlantSafety
from ude_piezo_control.core.supervision import (
    CommandWatchdog,
    InputGuard,
    SamplePairer,
    Supervisor,
)
from ude_piezo_control.core.ude import ControllerWatchdog, DivergenceMonitor


def test_pairs_the_kth_measurement_with_the_kth_reference_whichever_comes_first():
    p = SamplePairer()
    assert p.measurement(1.0) is None and p.measurement(2.0) is None
    assert p.waiting_measurements == 2
    assert p.reference(10.0) == (10.0, 1.0)
    assert p.reference(20.0) == (20.0, 2.0)
    assert p.reference(30.0) is None  # now a reference waits
    assert p.measurement(3.0) == (30.0, 3.0)
    assert p.waiting_measurements == 0


def test_input_guard_refuses_measurements_and_clips_references():
    g = InputGuard(ControllerSafety())  # measurements -10..50 um, travel 0..38 um
    assert g.measurement_ok(1e-6) and not g.measurement_ok(math.nan)
    assert not g.measurement_ok(51e-6) and g.bad_measurements == 2
    assert g.reference(math.nan) == (0.0, 'nonfinite')  # no valid one yet: the travel's end
    assert g.reference(5e-6) == (5e-6, None)
    assert g.reference(40e-6) == (38e-6, 'clipped')
    assert g.reference(math.inf) == (38e-6, 'nonfinite')  # the last valid (clipped) one
    assert (g.bad_references, g.clipped_references, g.refused) == (2, 1, 4)


class Scripted:
    """A controller whose commands are given: u_k = script[k]; records reset calls."""

    def __init__(self, script):
        self.script, self.k, self.resets = list(script), 0, []

    def update(self, r, y, f=0.0):
        self.k += 1
        return self.script[self.k - 1] + f

    def reset(self, y0=0.0):
        self.resets.append(y0)

    def fault(self):
        return None


def _supervisor(script, ramp_s=3e-5, **wd):
    watchdog = ControllerWatchdog(**wd)
    mon = DivergenceMonitor(watchdog, 1e-5)
    c = Scripted(script)
    return Supervisor(c, mon, ControllerSafety(safe_voltage_v=0.5), 1e-5, ramp_s), c


def test_a_bad_measurement_holds_the_command_and_a_slew_trips_until_rearmed():
    sup, c = _supervisor([1.0, 1.05, 3.0, 2.0, 2.0, 2.0, 2.0])
    assert sup.step(1e-6, 1e-6, True) == (1.0, 'computed', None)
    assert sup.step(1e-6, math.nan, False) == (1.0, 'held', None)  # states never see it
    assert c.k == 1
    assert sup.step(1e-6, 1e-6, True) == (1.05, 'computed', None)
    u, what, reason = sup.step(1e-6, 2e-6, True)  # 1.05 -> 3.0 V: beyond 0.1 V a sample
    assert (u, what) == (0.5, 'safe') and reason.startswith('command slew: u changed by +1.95')
    assert c.resets == [0.0] and sup.tripped == reason
    assert sup.step(1e-6, 1e-6, True) == (0.5, 'safe', None)  # nothing computed
    assert c.k == 3
    assert sup.rearm() == 3  # 3e-5 s of ramp at 1e-5 s
    assert c.resets == [0.0, 2e-6]  # restarts at the last valid measurement
    assert sup.rearm() is None  # not tripped any more


def test_the_rearm_ramp_goes_from_the_measurement_to_the_reference():
    seen = []

    class Recorder(Scripted):
        def update(self, r, y, f=0.0):
            seen.append(r)
            return 0.0

    watchdog = ControllerWatchdog(command_slew_bound_v=0.0)
    sup = Supervisor(
        Recorder([]), DivergenceMonitor(watchdog, 1e-5), ControllerSafety(), 1e-5, 4e-5
    )
    sup.last_y = 2e-6
    sup.trip('test')
    assert sup.rearm() == 4
    for _ in range(6):
        sup.step(10e-6, 2e-6, True)
    # y0 + (r - y0) i / n for i = 0..3, then r itself
    assert seen == pytest.approx([2e-6, 4e-6, 6e-6, 8e-6, 10e-6, 10e-6], abs=1e-18)


def test_the_feedforward_gets_its_input_and_is_reset_on_a_trip():
    class Source:
        def __init__(self):
            self.inputs, self.resets = [], 0

        def step(self, x):
            self.inputs.append(x)
            return 0.25

        def reset(self):
            self.resets += 1

    src = Source()
    watchdog = ControllerWatchdog(command_slew_bound_v=0.0)
    c = Scripted([1.0, 1.0])
    sup = Supervisor(
        c, DivergenceMonitor(watchdog, 1e-5), ControllerSafety(), 1e-5, 0.0, src, lambda r: 2 * r
    )
    assert sup.step(3e-6, 3e-6, True) == (1.25, 'computed', None)
    assert src.inputs == [6e-6]
    sup.trip('test')
    assert src.resets == 1


def test_the_amplifier_ramps_to_the_safe_voltage_after_the_timeout():
    w = CommandWatchdog(
        PlantSafety(safe_voltage_v=0.0, command_timeout_s=0.2, safe_ramp_v_per_s=100.0), 1e-3
    )
    assert w.held_command(5.0, 0.1) == (5.0, False)
    assert w.held_command(5.0, 0.3) == (pytest.approx(4.9), True)  # 100 V/s x 1 ms
    assert w.held_command(4.9, 0.301) == (pytest.approx(4.8), False)  # reported once
    assert w.held_command(-0.05, 0.31) == (pytest.approx(0.0), False)  # never past the target
    assert w.command_back() and not w.command_back()
