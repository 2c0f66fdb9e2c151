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
"""

from __future__ import annotations

import sys
from collections import deque
from typing import Any

from ..core.errors import ParameterError
from ..core.ude import ControllerParameters, UDEController
from .common import (GatedPublisher, declare_common, declare_component, declare_min_subscribers,
                     loop_qos, period_ns, run_node,
                     set_parameters_result, validated_change)

NODE_NAME = 'ude_controller'
#: The clock check runs at sample CHECK_AT and every CHECK_MASK + 1 samples after it.
CHECK_AT = 64
CHECK_MASK = 0xFFFF
#: Samples of slack between /clock (best effort, depth 1) and our own count.
CLOCK_TOLERANCE = 4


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
            self.diagnostics = bool(self.declare_parameter(
                'publish_diagnostics', True, ParameterDescriptor(
                    description='Publish y_m, e and the disturbance estimate every sample',
                    read_only=True)).value)
            self.controller = UDEController(self.params.discretise())
            self._pending: ControllerParameters | None = None
            self.changes_applied: list[tuple[int, dict[str, Any]]] = []
            self.samples = 0
            self.errors: list[str] = []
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
            self.add_on_set_parameters_callback(self._on_set_parameters)

        def _on_y(self, msg: Any) -> None:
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
            self._u.data = c.update(r, y)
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
            now = self.get_clock().now().nanoseconds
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

        def _on_set_parameters(self, params: list[Any]) -> Any:
            try:
                new = validated_change(self._pending or self.params, params)
                if new is not self.params:
                    new.discretise()
            except ParameterError as exc:
                return set_parameters_result(False, str(exc))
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
    return run_node(make_node, argv)


if __name__ == '__main__':
    sys.exit(main())
