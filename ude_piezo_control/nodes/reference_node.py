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
from std_msgs.msg import Float64

from ..config import load_samples_csv
from ..core.errors import ParameterError
from ..core.reference import Reference, ReferenceParameters
from .common import (
    FaultReporter,
    GatedPublisher,
    check_overrides,
    declare_common,
    declare_component,
    declare_min_subscribers,
    loop_qos,
    min_subscribers_parameter,
    parameters_help,
    run_node,
    set_parameters_result,
    validated_change,
)
from .signal_source import SignalSource

NODE_NAME = 'reference_generator'

#: Lockstep: with /clock incompatible (QoS), the generator stops if no tick came for this long.
NO_TICK_TIMEOUT_S = 1.0
#: Parameters of a shared /** section that belong to plant and controller.
SHARED_KEYS = ('use_sim_time', 'input_voltage_min_v', 'input_voltage_max_v')
PARAMETERS = (min_subscribers_parameter(what='reference'),)


class ReferenceNode(SignalSource):
    """The reference generator; see the module docstring."""

    signal_name = 'reference'

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.options = declare_common(self)
        self.params: ReferenceParameters = declare_component(self, ReferenceParameters)
        self.clipped_blocks = 0
        qos = loop_qos(self.options.qos_reliability)
        self.fault_reporter = FaultReporter(self)
        self.faults = self.fault_reporter.faults
        pub = GatedPublisher(
            self,
            Float64,
            'reference',
            qos,
            declare_min_subscribers(self, what='reference'),
            self.fault_reporter,
        )
        lockstep = self.options.mode == 'lockstep'
        self.start_signal(
            self.params.build(load_samples_csv),
            self.params.sample_period_s,
            pub,
            lockstep,
            qos,
            clock_events=self.fault_reporter.subscription_events('/clock', qos),
            on_block=self._check_travel,
            publish_first=True,  # wall clock: r(0) is there before the plant's first sample
        )
        if lockstep:
            self._qos_timer = self.create_timer(0.25, self._check_qos, clock=_steady_clock())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self, SHARED_KEYS)

    @property
    def reference(self) -> Reference:
        """y_r(t) as published."""
        return self.signal  # type: ignore[return-value]  # set from a Reference only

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
        self.fail(
            f'no /clock tick within {NO_TICK_TIMEOUT_S} s of an incompatible QoS: '
            'stopping; ' + '; '.join(self.fault_reporter.incompatible.values())
        )

    def _check_travel(self, t: np.ndarray) -> None:
        exceeds = getattr(self.signal, 'exceeds', None)  # only a Clipped reference
        if exceeds is not None and exceeds(t):
            self.clipped_blocks += 1
            self.get_logger().warning(
                f'the reference leaves the travel {self.params.travel_min_m}..'
                f'{self.params.travel_max_m} m near t = {t[0]:.6g} s: clipped',
                throttle_duration_sec=1.0,
            )

    def report_error(self, reason: str) -> None:
        self.fault_reporter.report(reason)

    def _on_set_parameters(self, params: list[Any]) -> Any:
        try:
            new = validated_change(self.params, params)
            ref = new.build(load_samples_csv) if new is not self.params else self.signal
        except (ParameterError, ValueError) as exc:
            return set_parameters_result(False, str(exc))
        # Applied before the next sample: the callback runs between message callbacks.
        self.params = new
        self.set_signal(ref)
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
