"""``reference_generator``: publishes y_r(t) on ``reference`` (std_msgs/Float64, m).

Lockstep: for every /clock tick t_k = k T_s it publishes r_k = y_r(k T_s), evaluated exactly as
the offline simulator evaluates it (in blocks of samples, same expression), so the graph is
sample-exact. A tick that is not one sample after the previous one (a plant with another sample
period, or a lost tick) is reported as an error and the generator stops: a mismatched loop is
never run silently. Wall-clock: a timer at 1 / T_s publishes y_r(t - t_0).

Faults (an incompatible QoS on /clock or on ``reference``) are reported on ``~/fault``
(std_msgs/String, transient local) and in the log; in lockstep a generator whose /clock
subscription meets only incompatible publishers stops with exit status 1 when no tick arrives
within ``NO_TICK_TIMEOUT_S``. The amplifier limits of a shared ``/**`` section
(``input_voltage_min_v``/``input_voltage_max_v``) are accepted and ignored here.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from ..config import load_samples_csv
from ..core.errors import ParameterError
from ..core.reference import Reference, ReferenceParameters, SignalSamples
from .common import (
    ClockTicks,
    FaultReporter,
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

NODE_NAME = 'reference_generator'
BLOCK = 1024
#: Lockstep: with /clock incompatible (QoS), the generator stops if no tick came for this long.
NO_TICK_TIMEOUT_S = 1.0
#: Parameters of a shared /** section that belong to plant and controller.
SHARED_KEYS = ('use_sim_time', 'input_voltage_min_v', 'input_voltage_max_v')
PARAMETERS = (min_subscribers_parameter(what='reference'),)


class ReferenceNode(Node):
    """The reference generator; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.options = declare_common(self)
        self.params: ReferenceParameters = declare_component(self, ReferenceParameters)
        self.reference: Reference = self.params.build(load_samples_csv)
        ts = self.params.sample_period_s
        self.period_ns = period_ns(ts)
        self.published = 0
        self.ticks = ClockTicks(self.period_ns)
        self.clipped_blocks = 0
        self.errors: list[str] = []
        self.finished = False
        self.exit_code = 0
        self.samples = self._new_samples()
        self._msg = Float64()
        qos = loop_qos(self.options.qos_reliability)
        self.fault_reporter = FaultReporter(self)
        self.faults = self.fault_reporter.faults
        self.pub = GatedPublisher(
            self,
            Float64,
            'reference',
            qos,
            declare_min_subscribers(self, what='reference'),
            self.fault_reporter,
        )
        if self.options.mode == 'lockstep':
            self.sub = self.create_subscription(
                Clock,
                '/clock',
                self._on_clock,
                qos,
                event_callbacks=self.fault_reporter.subscription_events('/clock', qos),
                raw=True,  # the serialized Clock: read by clock_ns (nodes.common)
            )
            self._qos_timer = self.create_timer(0.25, self._check_qos, clock=_steady_clock())
        else:
            self._t0: int | None = None
            self._timer = self.create_timer(ts, self._on_tick)
            self._on_tick()  # r(0) is there before the plant's first sample
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self, SHARED_KEYS)

    def _check_qos(self) -> None:
        import time

        since = self.fault_reporter.starved.get('/clock')
        if (
            since is None
            or self.ticks.last is not None
            or self.finished
            or (time.monotonic_ns() - since) * 1e-9 <= NO_TICK_TIMEOUT_S
        ):
            return
        self._fail(
            f'no /clock tick within {NO_TICK_TIMEOUT_S} s of an incompatible QoS: '
            'stopping; ' + '; '.join(self.fault_reporter.incompatible.values())
        )

    def value_at(self, k: int) -> float:
        """r_k = y_r(k T_s), computed in blocks exactly as ``simulate`` does."""
        return self.samples.value_at(k)

    def _new_samples(self) -> SignalSamples:
        return SignalSamples(
            self.reference, self.params.sample_period_s, BLOCK, on_block=self._check_travel
        )

    def _check_travel(self, t: np.ndarray) -> None:
        exceeds = getattr(self.reference, 'exceeds', None)  # only a Clipped reference
        if exceeds is not None and exceeds(t):
            self.clipped_blocks += 1
            self.get_logger().warning(
                f'the reference leaves the travel {self.params.travel_min_m}..'
                f'{self.params.travel_max_m} m near t = {t[0]:.6g} s: clipped',
                throttle_duration_sec=1.0,
            )

    def _on_clock(self, msg: bytes) -> None:
        if self.finished:
            return
        try:
            k = self.ticks.next(clock_ns(msg))
        except ValueError as exc:
            self._fail(
                f'{exc}: the plant and the reference disagree on the sample period, or a '
                'tick was lost'
            )
            return
        if k is None:
            return  # the plant ticked again after a stall: answered
        self._msg.data = self.value_at(k)
        self.pub.publish(self._msg)
        self.published += 1

    def _on_tick(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self._t0 is None:
            self._t0 = now
        self._msg.data = float(self.reference(np.float64((now - self._t0) * 1e-9)))
        self.pub.publish(self._msg)
        self.published += 1

    def _fail(self, reason: str) -> None:
        self.errors.append(reason)
        self.fault_reporter.report(reason)
        self.finished = True
        self.exit_code = 1
        on_finished = getattr(self, 'on_finished', None)
        if on_finished is not None:
            on_finished()  # the executable ends with status 1 and the reason in its log

    def _on_set_parameters(self, params: list[Any]) -> Any:
        try:
            new = validated_change(self.params, params)
            ref = new.build(load_samples_csv) if new is not self.params else self.reference
        except (ParameterError, ValueError) as exc:
            return set_parameters_result(False, str(exc))
        # Applied before the next sample: the callback runs between message callbacks.
        self.params, self.reference = new, ref
        self.samples = self._new_samples()
        return set_parameters_result(True)

    def final_report(self) -> None:
        text = f'{self.get_name()}: {self.published} samples published'
        if self.ticks.repeated:
            text += f', {self.ticks.repeated} repeated /clock ticks ignored'
        if self.errors:
            text += f'; error: {self.errors[0]}'
        sys.stderr.write(text + '\n')


def make_node(node_name: str = NODE_NAME, **node_kwargs: Any) -> ReferenceNode:
    """Create the reference node."""
    return ReferenceNode(node_name, **node_kwargs)


def _steady_clock() -> Any:
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


HELP_PARAMETERS = parameters_help((ReferenceParameters,), PARAMETERS)


def main(argv: list[str] | None = None) -> int:
    """Executable ``reference_node``."""
    return run_node(make_node, argv, __doc__ or '', HELP_PARAMETERS)


if __name__ == '__main__':
    sys.exit(main())
