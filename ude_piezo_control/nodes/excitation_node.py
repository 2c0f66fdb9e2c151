"""``excitation_source``: publishes an open-loop excitation on ``voltage`` (std_msgs/Float64, V).

It stands where the controller stands, for identification runs (``ude-piezo excite``): the
stage is driven by u(t) of `~ude_piezo_control.core.excitation` and records its response.
Lockstep: for every /clock tick t_k = k T_s it publishes u_k = u(k T_s), evaluated in blocks of
samples (so a recorded run can be reproduced sample for sample offline); a tick that is not one
sample after the previous one stops it with an error. Wall-clock (an outside stage driver):
a timer at 1 / T_s publishes u(t - t_0). The command stays within the amplifier's input limits
(``input_voltage_min_v``/``input_voltage_max_v``, the ``/**`` section the plant reads), which
``ExcitationParameters`` checks at start and for every run-time change.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from ..core.errors import ParameterError
from ..core.excitation import Excitation, ExcitationParameters
from ..core.reference import SignalSamples
from .common import (
    ClockTicks,
    GatedPublisher,
    check_overrides,
    clock_ns,
    declare_common,
    declare_component,
    declare_min_subscribers,
    loop_qos,
    min_subscribers_parameter,
    parameters_help,
    period_ns,
    run_node,
    set_parameters_result,
    validated_change,
)

NODE_NAME = 'excitation_source'
BLOCK = 1024
PARAMETERS = (min_subscribers_parameter(what='voltage'),)


class ExcitationNode(Node):
    """The excitation source; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.options = declare_common(self)
        self.params: ExcitationParameters = declare_component(self, ExcitationParameters)
        self.signal: Excitation = self.params.build()
        self.period_ns = period_ns(self.params.sample_period_s)
        self.published = 0
        self.errors: list[str] = []
        self.finished = False
        self.exit_code = 0
        self.ticks = ClockTicks(self.period_ns)
        self.samples = SignalSamples(self.signal, self.params.sample_period_s, BLOCK)
        self._msg = Float64()
        qos = loop_qos(self.options.qos_reliability)
        self.pub = GatedPublisher(
            self, Float64, 'voltage', qos, declare_min_subscribers(self, what='voltage')
        )
        if self.options.mode == 'lockstep':
            self.sub = self.create_subscription(Clock, '/clock', self._on_clock, qos, raw=True)
        else:
            self._t0: int | None = None
            self._timer = self.create_timer(self.params.sample_period_s, self._on_tick)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self, ('use_sim_time',))

    def value_at(self, k: int) -> float:
        """u_k = u(k T_s), computed in blocks of samples."""
        return self.samples.value_at(k)

    def _on_clock(self, msg: bytes) -> None:
        if self.finished:
            return
        try:
            k = self.ticks.next(clock_ns(msg))
        except ValueError as exc:
            self._fail(
                f'{exc}: the plant and the excitation disagree on the sample period, or a '
                'tick was lost'
            )
            return
        if k is None:
            return  # the plant re-ticked after a stall: already answered
        self._msg.data = self.value_at(k)
        self.pub.publish(self._msg)
        self.published += 1

    def _on_tick(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self._t0 is None:
            self._t0 = now
        self._msg.data = float(self.signal(np.float64((now - self._t0) * 1e-9)))
        self.pub.publish(self._msg)
        self.published += 1

    def _fail(self, reason: str) -> None:
        self.errors.append(reason)
        self.get_logger().error(reason)
        self.finished = True
        self.exit_code = 1
        on_finished = getattr(self, 'on_finished', None)
        if on_finished is not None:
            on_finished()

    def _on_set_parameters(self, params: list[Any]) -> Any:
        try:
            new = validated_change(self.params, params)
            sig = new.build() if new is not self.params else self.signal
        except (ParameterError, ValueError) as exc:
            return set_parameters_result(False, str(exc))
        self.params, self.signal = new, sig
        self.samples = SignalSamples(sig, new.sample_period_s, BLOCK)  # from the new signal
        return set_parameters_result(True)

    def final_report(self) -> None:
        text = f'{self.get_name()}: {self.published} commands published'
        if self.errors:
            text += f'; error: {self.errors[0]}'
        sys.stderr.write(text + '\n')


def make_node(node_name: str = NODE_NAME, **node_kwargs: Any) -> ExcitationNode:
    """Create the excitation node."""
    return ExcitationNode(node_name, **node_kwargs)


HELP_PARAMETERS = parameters_help((ExcitationParameters,), PARAMETERS)


def main(argv: list[str] | None = None) -> int:
    """Executable ``excitation_node``."""
    return run_node(make_node, argv, __doc__ or '', HELP_PARAMETERS)


if __name__ == '__main__':
    sys.exit(main())
