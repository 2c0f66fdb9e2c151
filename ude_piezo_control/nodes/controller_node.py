"""``ude_controller``: the output-feedback UDE of eq. (9) as a ROS 2 node (wraps core.ude).

Topics (relative names; SI units):

- subscribes ``displacement`` (std_msgs/Float64, m) and ``reference`` (std_msgs/Float64, m);
- publishes ``voltage`` (std_msgs/Float64, V): the saturated command u_k;
- publishes ``~/reference_model`` (y_m, m), ``~/tracking_error`` (e = y_m - y, m) and
  ``~/disturbance_estimate`` (the UDE's estimate of u_d, m/s), one per sample, when
  ``publish_diagnostics`` is true.

Lockstep: measurements and references are paired in arrival order (the k-th of each), and u_k
is computed as soon as both are there. Wall-clock: every measurement is answered at once with
the newest reference (none is computed before the first reference arrives).

Bad input never reaches the controller states (``core.safety``): a non-finite or out-of-range
measurement makes the node hold its previous command; references are clipped to the travel.
Counts are published on ``~/bad_inputs`` (std_msgs/UInt64) and logged at a throttled rate; a
silent plant is reported on ``~/fault`` (std_msgs/String).
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from typing import Any

from ..core.errors import ParameterError
from ..core.safety import ControllerSafety
from ..core.ude import ControllerParameters, UDEController
from .common import (GatedPublisher, check_overrides, declare_common, declare_component,
                     declare_min_subscribers, loop_qos, period_ns, run_node,
                     set_parameters_result, validated_change)

NODE_NAME = 'ude_controller'
#: The clock check runs at sample CHECK_AT and every CHECK_MASK + 1 samples after it.
CHECK_AT = 64
CHECK_MASK = 0xFFFF
#: Samples of slack between /clock (best effort, depth 1) and our own count.
CLOCK_TOLERANCE = 4


def _wall_clock() -> Any:
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


def make_node(node_name: str = NODE_NAME, **node_kwargs: Any) -> Any:
    """Create the controller node."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.node import Node
    from std_msgs.msg import Float64

    class ControllerNode(Node):  # type: ignore[misc]
        """The controller; see the module docstring."""

        def __init__(self) -> None:
            super().__init__(node_name, **node_kwargs)
            self.options = declare_common(self)
            self.params: ControllerParameters = declare_component(self, ControllerParameters)
            self.safety: ControllerSafety = declare_component(self, ControllerSafety)
            self.diagnostics = bool(self.declare_parameter(
                'publish_diagnostics', True, ParameterDescriptor(
                    description='Publish y_m, e and the disturbance estimate every sample',
                    read_only=True)).value)
            self.controller = UDEController(self.params.discretise())
            self._pending: ControllerParameters | None = None
            self.changes_applied: list[tuple[int, dict[str, Any]]] = []
            self.samples = 0
            self.errors: list[str] = []
            self._warned_no_sim_time = False
            self._period_ns = period_ns(self.params.sample_period_s)
            self.finished = False
            self.exit_code = 0
            self._ys: deque[float] = deque()
            self._rs: deque[float] = deque()
            self._latest_r: float | None = None
            qos = loop_qos(self.options.qos_reliability)
            self._u = Float64()
            self._ym = Float64()
            self._e = Float64()
            self._d = Float64()
            self.pub_u = GatedPublisher(self, Float64, 'voltage', qos,
                                        declare_min_subscribers(self, what='voltage'))
            n_diag = declare_min_subscribers(self, 'min_diagnostics_subscribers', 0,
                                             'each diagnostics topic')
            if self.diagnostics:
                self.pub_ym = GatedPublisher(self, Float64, '~/reference_model', qos, n_diag)
                self.pub_e = GatedPublisher(self, Float64, '~/tracking_error', qos, n_diag)
                self.pub_d = GatedPublisher(self, Float64, '~/disturbance_estimate', qos, n_diag)
            self.lockstep = self.options.mode == 'lockstep'
            if self.lockstep:
                self.sub_y = self.create_subscription(Float64, 'displacement', self._on_y, qos)
                self.sub_r = self.create_subscription(Float64, 'reference', self._on_r, qos)
            else:
                self.sub_y = self.create_subscription(Float64, 'displacement', self._on_y_wall,
                                                      qos)
                self.sub_r = self.create_subscription(Float64, 'reference', self._on_r_wall,
                                                      qos)
            self.bad_measurements = 0
            self.bad_references = 0
            self.clipped_references = 0
            self.faults: list[str] = []
            self._last_valid_r: float | None = None
            self._held = self.safety.safe_voltage_v
            from std_msgs.msg import String, UInt64
            self.pub_bad = self.create_publisher(UInt64, '~/bad_inputs', 10)
            self.pub_fault = self.create_publisher(String, '~/fault', 10)
            self._bad_msg = UInt64()
            self._fault_msg = String()
            self._silent = False
            self._last_y_ns: int | None = None
            self._y_count = 0
            self._y_count_seen = 0
            self._watchdog = self.create_timer(0.05, self._check_plant, clock=_wall_clock())
            self.add_on_set_parameters_callback(self._on_set_parameters)
            check_overrides(self)

        # -- input validation -------------------------------------------------------------
        def _valid_y(self, y: float) -> bool:
            s = self.safety
            if math.isfinite(y) and s.measurement_min_m <= y <= s.measurement_max_m:
                return True
            self.bad_measurements += 1
            self.get_logger().warning(
                f'invalid measurement {y!r} m (valid: {s.measurement_min_m}..'
                f'{s.measurement_max_m}); holding {self._held} V '
                f'[{self.bad_measurements} so far]', throttle_duration_sec=1.0)
            self._publish_bad()
            return False

        def _clean_r(self, r: float) -> float:
            s = self.safety
            if not math.isfinite(r):
                self.bad_references += 1
                self.get_logger().warning(f'non-finite reference {r!r} ignored',
                                          throttle_duration_sec=1.0)
                self._publish_bad()
                return self._last_valid_r if self._last_valid_r is not None else s.reference_min_m
            if r < s.reference_min_m or r > s.reference_max_m:
                self.clipped_references += 1
                self.get_logger().warning(
                    f'reference {r!r} m outside the travel {s.reference_min_m}..'
                    f'{s.reference_max_m} m: clipped [{self.clipped_references} so far]',
                    throttle_duration_sec=1.0)
                r = min(max(r, s.reference_min_m), s.reference_max_m)
            self._last_valid_r = r
            return r

        def _publish_bad(self) -> None:
            self._bad_msg.data = self.bad_measurements + self.bad_references
            self.pub_bad.publish(self._bad_msg)

        # -- plant watchdog ---------------------------------------------------------------
        def _check_plant(self) -> None:
            # Counts, not time stamps, per sample: the watchdog notes when the count moved.
            now = time.monotonic_ns()
            if self._y_count != self._y_count_seen:
                self._y_count_seen = self._y_count
                self._last_y_ns = now
                if self._silent:
                    self._silent = False
                    self.get_logger().info('plant is back: control resumed')
                    self._fault_msg.data = ''
                    self.pub_fault.publish(self._fault_msg)
                return
            if self._last_y_ns is None:
                return
            silent_s = (now - self._last_y_ns) * 1e-9
            if silent_s <= self.safety.measurement_timeout_s or self._silent:
                return
            self._silent = True
            reason = f'plant silent for {silent_s:.3f} s (timeout ' \
                     f'{self.safety.measurement_timeout_s} s)'
            if not self.lockstep:
                self._u.data = self.safety.safe_voltage_v
                self.pub_u.publish(self._u)
                reason += f': published the safe voltage {self.safety.safe_voltage_v} V'
            self.faults.append(reason)
            self.get_logger().error(reason)
            self._fault_msg.data = reason
            self.pub_fault.publish(self._fault_msg)

        def _on_y(self, msg: Any) -> None:
            self._y_count += 1
            if self._rs:
                self._compute(self._rs.popleft(), msg.data)
            else:
                self._ys.append(msg.data)

        def _on_r(self, msg: Any) -> None:
            if self._ys:
                self._compute(msg.data, self._ys.popleft())
            else:
                self._rs.append(msg.data)

        def _on_y_wall(self, msg: Any) -> None:
            self._y_count += 1
            if self._latest_r is not None:
                self._compute(self._latest_r, msg.data)

        def _on_r_wall(self, msg: Any) -> None:
            self._latest_r = msg.data

        def _compute(self, r: float, y: float) -> None:
            if self.errors:
                return
            if self._pending is not None:
                self._apply_pending()
            if self.lockstep and (self.samples & CHECK_MASK) == CHECK_AT:
                self._check_clock()
            c = self.controller
            s = self.safety
            if not s.reference_min_m <= r <= s.reference_max_m:  # NaN fails too
                r = self._clean_r(r)
            self._last_valid_r = r
            if s.measurement_min_m <= y <= s.measurement_max_m or self._valid_y(y):
                self._held = self._u.data = c.update(r, y)
            else:
                self._u.data = self._held  # the states never see the bad sample
            self.pub_u.publish(self._u)
            if self.diagnostics:
                self._ym.data = c.reference_model
                self._e.data = c.tracking_error
                self._d.data = c.disturbance_estimate
                self.pub_ym.publish(self._ym)
                self.pub_e.publish(self._e)
                self.pub_d.publish(self._d)
            self.samples += 1

        def _check_clock(self) -> None:
            # The plant's /clock says t_k; our own count says k T_s: they disagree when the
            # plant samples with another period (the discretisation would then be wrong).
            clock = self.get_clock()
            if not getattr(clock, 'ros_time_is_active', False):
                if not self._warned_no_sim_time:
                    self._warned_no_sim_time = True
                    self.get_logger().warning(
                        'lockstep without use_sim_time: the sample period cannot be checked '
                        'against /clock (start with -p use_sim_time:=true)')
                return
            now = clock.now().nanoseconds
            k = self.samples
            if now == 0:
                return  # no /clock (a plant that does not publish one): nothing to compare
            if abs(now - k * self._period_ns) > CLOCK_TOLERANCE * self._period_ns:
                reason = (f'/clock is at {now} ns at sample {k}, but {k} samples of our '
                          f'T_s = {self._period_ns} ns are {k * self._period_ns} ns: the plant '
                          'runs with another sample period; stopping')
                self.errors.append(reason)
                self.get_logger().error(reason)
                self.exit_code = 1
                on_finished = getattr(self, 'on_finished', None)
                if on_finished is not None:
                    on_finished()  # the executable ends with status 1 and the reason

        def _on_set_parameters(self, params: list[Any]) -> Any:
            try:
                new = validated_change(self._pending or self.params, params)
                if new is not self.params:
                    new.discretise()
                safety = validated_change(self.safety, params)
            except (ParameterError, ValueError) as exc:  # LinAlgError is a ValueError
                return set_parameters_result(False, str(exc))
            self.safety = safety
            if new is not self.params:
                self._pending = new
            return set_parameters_result(True)

        def _apply_pending(self) -> None:
            new, self._pending = self._pending, None
            assert new is not None
            old = self.params.as_dict()
            changed = {k: v for k, v in new.as_dict().items() if v != old[k]}
            self.controller.retune(new.discretise())
            self.params = new
            self.changes_applied.append((self.samples, changed))
            self.get_logger().info(f'parameters applied at sample {self.samples}: '
                                   + ', '.join(f'{k}={v}' for k, v in changed.items()))

        def final_report(self) -> None:
            sys.stderr.write(f'{self.get_name()}: {self.samples} commands computed\n')

    return ControllerNode()


def main(argv: list[str] | None = None) -> int:
    """Executable ``controller_node``."""
    return run_node(make_node, argv, __doc__ or '')


if __name__ == '__main__':
    sys.exit(main())
