"""What the nodes do around a controller and a plant, sample by sample, without ROS.

The nodes (``nodes/controller_node.py``, ``nodes/plant_node.py``) receive messages, publish and
log; the decisions are made here, in plain classes tested without rclpy
(``test/unit/test_supervision.py``):

- :class:`SamplePairer`: lockstep pairs the k-th measurement with the k-th reference, in
  arrival order, whichever comes first;
- :class:`InputGuard`: a measurement outside [measurement_min_m, measurement_max_m] (or not
  finite) is refused; a reference outside the travel is clipped, a non-finite one replaced by
  the last valid one (:mod:`~ude_piezo_control.core.safety`);
- :class:`Supervisor`: one sample of the controller (and its feedforward) under the watchdog:
  a refused measurement holds the previous command; a controller fault, a command slew beyond
  its bound or a diverging e_r trips it (states reset, the safe voltage from then on) until
  :meth:`Supervisor.rearm`, which restarts from the measurement with the reference ramped to
  it;
- :class:`CommandWatchdog`: the amplifier's own protection in the plant (no command for
  ``command_timeout_s``: ramp to the safe voltage).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Callable

from .safety import ControllerSafety, PlantSafety
from .ude import DivergenceMonitor


class SamplePairer:
    """Pairs measurements and references in arrival order (lockstep)."""

    def __init__(self) -> None:
        self._ys: deque[float] = deque()
        self._rs: deque[float] = deque()

    def measurement(self, y: float) -> tuple[float, float] | None:
        """A measurement arrived: the (r, y) pair it completes, or None (it waits)."""
        if self._rs:
            return self._rs.popleft(), y
        self._ys.append(y)
        return None

    def reference(self, r: float) -> tuple[float, float] | None:
        """A reference arrived: the (r, y) pair it completes, or None (it waits)."""
        if self._ys:
            return r, self._ys.popleft()
        self._rs.append(r)
        return None

    @property
    def waiting_measurements(self) -> int:
        """Measurements that wait for their reference."""
        return len(self._ys)


class InputGuard:
    """Validation of the controller's inputs (module notes); counts what it refused."""

    def __init__(self, safety: ControllerSafety) -> None:
        self.safety = safety
        self.bad_measurements = 0
        self.bad_references = 0
        self.clipped_references = 0
        self.last_valid_r: float | None = None

    def measurement_ok(self, y: float) -> bool:
        """True if ``y`` may reach the controller (else it is counted as bad)."""
        s = self.safety
        if s.measurement_min_m <= y <= s.measurement_max_m:  # NaN fails
            return True
        self.bad_measurements += 1
        return False

    def reference(self, r: float) -> tuple[float, str | None]:
        """(the reference to use, what was done: None, 'clipped' or 'nonfinite')."""
        s = self.safety
        if s.reference_min_m <= r <= s.reference_max_m:  # NaN fails
            self.last_valid_r = r
            return r, None
        if not math.isfinite(r):
            self.bad_references += 1
            last = self.last_valid_r
            return (s.reference_min_m if last is None else last), 'nonfinite'
        self.clipped_references += 1
        r = min(max(r, s.reference_min_m), s.reference_max_m)
        self.last_valid_r = r
        return r, 'clipped'

    @property
    def refused(self) -> int:
        """Input messages refused so far (bad measurements and non-finite references)."""
        return self.bad_measurements + self.bad_references


class Supervisor:
    """A controller (``update(r, y[, f])``, ``reset(y0)``, ``fault()``) under the watchdog.

    ``feedforward_input(r)`` (optional, with ``feedforward``): the input x_k the feedforward
    stepper gets for the reference r_k (the reference ahead, or r_k). ``suppression``
    (optional): the UDE's harmonic suppression (:mod:`~ude_piezo_control.core.suppression`),
    asked for f_k by the sample index k and told each computed sample's r_k and y_k.
    """

    def __init__(
        self,
        controller: Any,
        divergence: DivergenceMonitor,
        safety: ControllerSafety,
        sample_period_s: float,
        rearm_ramp_s: float,
        feedforward: Any = None,
        feedforward_input: Callable[[float], float] | None = None,
        suppression: Any = None,
    ) -> None:
        self.controller = controller
        self.divergence = divergence
        self.safety = safety
        self.sample_period_s = sample_period_s
        self.rearm_ramp_s = rearm_ramp_s
        self.feedforward = feedforward
        self.feedforward_input = feedforward_input or (lambda r: r)
        self.suppression = suppression
        #: The reason of the trip in force (None: running).
        self.tripped: str | None = None
        #: Command of the last sample (the safe voltage before any).
        self.held = safety.safe_voltage_v
        #: The last valid measurement (where a restart starts).
        self.last_y = 0.0
        self._ramp_n = 0  # samples of the re-arm ramp (0: none running)
        self._ramp_i = 0
        self._ramp_from = 0.0

    def step(self, r: float, y: float, y_valid: bool, k: int = 0) -> tuple[float, str, str | None]:
        """One sample k: (the command, what it is, the trip reason if this sample tripped).

        What it is: ``'computed'`` by the controller; ``'held'``, the previous command
        (``y_valid`` False: the states never see the sample); ``'safe'``, the safe voltage
        (tripped, before or at this sample: nothing computed).
        """
        if self.tripped is not None:
            self.held = self.safety.safe_voltage_v
            return self.held, 'safe', None
        ramping = self._ramp_n > 0
        if ramping:
            r = self._ramped(r)
        if not y_valid:
            return self.held, 'held', None
        self.last_y = y
        c = self.controller
        if self.suppression is not None:
            sup = self.suppression
            f = sup.value(k)
            u = c.update(r, y, f, sup.model_scale(k))
            if not ramping:  # a re-arm ramp is not the periodic reference: not learned from
                sup.observe(k, r, y)
        elif self.feedforward is None:
            u = c.update(r, y)
        else:
            u = c.update(r, y, self.feedforward.step(self.feedforward_input(r)))
        reason = c.fault()
        d = self.divergence
        if reason is None and d.slew(u):
            reason = (
                f'command slew: u changed by {d.slew_v:+.3g} V in one sample, beyond '
                f'command_slew_bound_v = {d.slew_bound_v:g} V (a loop going unstable)'
            )
        if reason is None and d.update(r, y):
            reason = (
                f'divergence: |e_r| = |r - y| = {abs(r - y):.3g} m beyond '
                f'divergence_bound_m = {d.bound_m:g} m for {d.count} samples '
                f'({d.count * self.sample_period_s:.3g} s; '
                f'divergence_time_s = {d.time_s:g} s)'
            )
        if reason is not None:
            self.trip(reason)
            self.held = self.safety.safe_voltage_v
            return self.held, 'safe', reason
        self.held = u
        return u, 'computed', None

    def trip(self, reason: str) -> None:
        """Stop computing: states reset, the safe voltage until :meth:`rearm`."""
        self.tripped = reason
        self.controller.reset()
        self._reset_feedforward()
        self.divergence.reset()

    def rearm(self) -> int | None:
        """Leave the tripped state: restart from zero states at the last measurement, the
        reference ramped from it over ``rearm_ramp_s``. The ramp's samples (None: was not
        tripped)."""
        if self.tripped is None:
            return None
        self.tripped = None
        y0 = self.last_y
        self.controller.reset(y0)
        self._reset_feedforward()
        if self.suppression is not None:
            # from the measurement, not the reference: the feedforward would drive the stage
            # to the reference past the ramp (and its operators start from rest), so it stays
            # off; the learning starts again after the ramp
            self.suppression.drop_reference()
        self.divergence.reset()
        self._ramp_n = round(self.rearm_ramp_s / self.sample_period_s)
        self._ramp_i, self._ramp_from = 0, y0
        return self._ramp_n

    def _reset_feedforward(self) -> None:
        if self.feedforward is not None:
            self.feedforward.reset()
        if self.suppression is not None:
            self.suppression.reset()  # what it learned is forgotten: it learns again

    def _ramped(self, r: float) -> float:
        i, n, y0 = self._ramp_i, self._ramp_n, self._ramp_from
        self._ramp_i = i + 1
        if i + 1 >= n:
            self._ramp_n = 0
        return y0 + (r - y0) * (i / n)


class CommandWatchdog:
    """The plant's amplifier protection: ramps its input to the safe voltage when commands stop."""

    def __init__(self, safety: PlantSafety, sample_period_s: float) -> None:
        self.safety = safety
        self.sample_period_s = sample_period_s
        self.timed_out = False

    def held_command(self, u: float, silent_s: float) -> tuple[float, bool]:
        """(the input to apply this sample after ``silent_s`` without a command, True if the
        timeout was reached just now)."""
        s = self.safety
        if silent_s <= s.command_timeout_s:
            return u, False
        first = not self.timed_out
        self.timed_out = True
        step = s.safe_ramp_v_per_s * self.sample_period_s
        target = s.safe_voltage_v
        return (min(u + step, target) if u < target else max(u - step, target)), first

    def command_back(self) -> bool:
        """A command arrived: True if that ends a timeout."""
        was, self.timed_out = self.timed_out, False
        return was
