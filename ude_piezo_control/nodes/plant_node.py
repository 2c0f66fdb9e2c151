"""``piezo_plant``: the simulated P-753 stage as a ROS 2 node (thin wrapper of core.plant).

Topics (relative names; SI units, REP 103):

- subscribes ``voltage`` (std_msgs/Float64, V): the amplifier input command u_k;
- publishes ``displacement`` (std_msgs/Float64, m): the quantised sensor reading y_k;
- publishes ``/clock`` (rosgraph_msgs/Clock) in lockstep mode: t_k = k T_s;
- publishes ``~/deadline_misses`` (std_msgs/UInt64) in wall-clock mode, once a second;
- publishes ``~/fault`` (std_msgs/String, transient local): a lockstep stall (no command for a
  sample for ``STALL_REPORT_S``), a wall-clock command timeout, an incompatible QoS; an empty
  string when it is over.

Lockstep: the plant publishes t_k and y_k, waits for the command u_k, hands it to its DAC
queue, advances to k + 1 and publishes again: one sample per command, deterministic whatever
the machine's speed. Wall-clock: a timer samples at 1 / T_s; at each tick the newest command
is applied (if none arrived since the previous tick, the previous one is held and a deadline
miss is counted; samples before the first command ever arrives are counted apart, as start-up).

The amplifier limits (``input_voltage_min_v``/``input_voltage_max_v``) are read-only and enforced
here whatever the controller sends; a non-finite command is never applied (the previous one is
held and the event counted). ``safe_voltage_v`` must lie within them.

A lockstep plant whose controller stops answering re-ticks /clock every 0.5 s (a tick lost
before DDS matched everything would stall the loop); after ``STALL_REPORT_S`` it reports the
stall, and the final report says how often and how long the loop stood still. If its
``voltage`` subscription meets only incompatible publishers (QoS) and no command ever arrives,
it stops with exit status 1.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, UInt64

from ..core.errors import ParameterError
from ..core.plant import Plant, PlantParameters
from ..core.safety import PlantSafety
from ..core.supervision import CommandWatchdog
from .common import (
    FaultReporter,
    GatedPublisher,
    NodeParameter,
    check_overrides,
    declare_common,
    declare_component,
    float64_data,
    loop_qos,
    parameters_help,
    period_ns,
    run_node,
    set_parameters_result,
    validated_change,
)

NODE_NAME = 'piezo_plant'
#: Fields that define the shape of the simulation and cannot change while it runs.
FIXED_AT_RUN_TIME = ('hysteresis_thresholds_v',)
#: Lockstep: /clock is ticked again after this much wall time without a command, s.
STALL_RETICK_S = 0.5
#: Lockstep: a loop without a command for this long is reported as stalled, s.
STALL_REPORT_S = 1.0
#: Longest timeout and fastest ramp accepted by the amplifier's watchdog.
TIMEOUT_MAX_S = 3600.0
RAMP_MAX_V_PER_S = 1.0e6

PARAMETERS = (
    NodeParameter(
        'duration_s', 0.0, 'Stop after this much simulated time, s (0: run until stopped)'
    ),
    NodeParameter(
        'min_subscribers',
        1,
        'Matched subscriptions of displacement required '
        'before the first sample (2 when a recorder must see sample 0)',
    ),
    NodeParameter(
        'min_clock_subscribers',
        1,
        'Matched subscriptions of /clock required '
        'before the first sample (use_sim_time subscriptions count too)',
    ),
    NodeParameter(
        'autostart',
        True,
        'Start the loop as soon as the subscribers are matched '
        '(false: wait for a message on ~/start)',
    ),
    NodeParameter(
        'start_settle_s',
        0.5,
        'Wall time the matched subscriptions must hold '
        'before sample 0 (DDS may match the far end of a link a moment later and '
        'drop what came first), s',
    ),
)


def check_safety(params: PlantParameters, safety: PlantSafety) -> None:
    """The amplifier's watchdog against its hardware: raise ParameterError if it does not fit.

    ``safe_voltage_v`` within the input limits, timeout at most an hour, ramp at most 1e6 V/s.
    """
    lo, hi = params.input_voltage_min_v, params.input_voltage_max_v
    if not lo <= safety.safe_voltage_v <= hi:
        raise ParameterError(
            'safe_voltage_v',
            safety.safe_voltage_v,
            f'must lie within the amplifier input limits {lo} .. {hi} V',
        )
    if safety.command_timeout_s > TIMEOUT_MAX_S:
        raise ParameterError(
            'command_timeout_s', safety.command_timeout_s, f'must be <= {TIMEOUT_MAX_S}'
        )
    if safety.safe_ramp_v_per_s > RAMP_MAX_V_PER_S:
        raise ParameterError(
            'safe_ramp_v_per_s', safety.safe_ramp_v_per_s, f'must be <= {RAMP_MAX_V_PER_S}'
        )


def _declare_run_parameters(node: Any) -> tuple[float, int, int, bool, float]:
    dur, subs, clock_subs, autostart, settle = (p.declare(node) for p in PARAMETERS)
    if not (math.isfinite(dur) and dur >= 0.0):
        raise ParameterError('duration_s', dur, 'must be >= 0')
    if not (math.isfinite(settle) and settle >= 0.0):
        raise ParameterError('start_settle_s', settle, 'must be >= 0')
    for name, v in (('min_subscribers', subs), ('min_clock_subscribers', clock_subs)):
        if v < 0:
            raise ParameterError(name, v, 'must be >= 0')
    return float(dur), int(subs), int(clock_subs), bool(autostart), float(settle)


def _steady_clock() -> Any:
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


class PlantNode(Node):
    """The stage; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.options = declare_common(self)
        self.params: PlantParameters = declare_component(self, PlantParameters)
        self.safety: PlantSafety = declare_component(self, PlantSafety)
        check_safety(self.params, self.safety)
        self.fault_reporter = FaultReporter(self)
        self.faults = self.fault_reporter.faults
        self.errors: list[str] = []
        self.command_watchdog = CommandWatchdog(self.safety, self.params.sample_period_s)
        self._last_cmd_ns: int | None = None
        (self.duration_s, min_subs, clock_subs, autostart, self.settle_s) = (
            _declare_run_parameters(self)
        )
        self._min_subs, self._clock_subs = min_subs, clock_subs
        ts = self.params.sample_period_s
        self.period_ns = period_ns(ts)
        self.total_steps = (
            0 if self.duration_s == 0.0 else max(1, int(round(self.duration_s / ts)))
        )
        self.plant = Plant(self.params.model())
        self._pending: PlantParameters | None = None
        self.changes_applied: list[tuple[int, dict[str, Any]]] = []
        self.nonfinite_commands = 0
        self.deadline_misses = 0
        self.startup_samples = 0
        self.ticks = 0
        self.commands_received = 0
        self.finished = False
        self.exit_code = 0
        self.on_finished: Callable[[], None] | None = None
        qos = loop_qos(self.options.qos_reliability)
        self._y = Float64()
        self._clock_msg = Clock()
        self._last_cmd = 0.0
        self._fresh = False
        fr = self.fault_reporter
        self.pub_y = GatedPublisher(self, Float64, 'displacement', qos, min_subs, fr)
        self.sub_u = self.create_subscription(
            Float64,
            'voltage',
            self._on_voltage,
            qos,
            event_callbacks=fr.subscription_events('voltage', qos),
            raw=True,  # the serialized message: read by float64_data (nodes.common)
        )
        self.lockstep = self.options.mode == 'lockstep'
        self.started = False
        self.stall_resends = 0
        self.stalls: list[tuple[int, float]] = []  # (sample, wall seconds) of each stall
        self._progress_mark = -1
        self._progress_ns = time.monotonic_ns()
        self._stall_reported = False
        if self.lockstep:
            self.pub_clock = GatedPublisher(self, Clock, '/clock', qos, clock_subs, fr)
            # A /clock tick lost before DDS matched everything would stall the loop: tick
            # again (the reference ignores repeated ticks; y_k is never re-sent).
            self._stall_timer = self.create_timer(
                STALL_RETICK_S, self._check_stall, clock=_steady_clock()
            )
        else:
            self.pub_misses = self.create_publisher(UInt64, '~/deadline_misses', 10)
            self._misses_msg = UInt64()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self)
        if autostart:
            self.start()
        else:
            from std_msgs.msg import Empty

            self._start_sub = self.create_subscription(
                Empty, '~/start', lambda _msg: self.start(), 10
            )

    def start(self) -> None:
        """Begin the run once the graph is connected and has settled.

        Lockstep: publish sample 0; wall clock: start the sampling timer.
        """
        if self.started or getattr(self, '_start_timer', None) is not None:
            return
        self._settled_since: int | None = None
        if self._connected() and self.settle_s == 0.0:
            self._begin()
            return
        self._start_timer = self.create_timer(0.01, self._try_start, clock=_steady_clock())

    def _connected(self) -> bool:
        # min_subscribers 0 also waives the controller (tests of a plant on its own).
        ok = self.pub_y.publisher.get_subscription_count() >= self._min_subs and (
            self._min_subs == 0 or self.sub_u.get_publisher_count() >= 1
        )
        if self.lockstep:
            ok = ok and self.pub_clock.publisher.get_subscription_count() >= self._clock_subs
        return ok

    def _try_start(self) -> None:
        now = time.monotonic_ns()
        if not self._connected():
            self._settled_since = None
            return
        if self._settled_since is None:
            self._settled_since = now
        if (now - self._settled_since) * 1e-9 >= self.settle_s:
            self._start_timer.cancel()
            self.destroy_timer(self._start_timer)
            self._begin()

    def _begin(self) -> None:
        self.started = True
        if self.lockstep:
            self._publish_sample()
        else:
            self._timer = self.create_timer(self.params.sample_period_s, self._on_tick)
            self._report_timer = self.create_timer(1.0, self._publish_misses)

    def _check_stall(self) -> None:
        k = self.plant.step_index
        now = time.monotonic_ns()
        self._check_qos(now)
        if k != self._progress_mark:
            if self._stall_reported:
                self._stall_reported = False
                stalled_s = (now - self._progress_ns) * 1e-9
                self.fault_reporter.clear(
                    f'commands are back after a stall of about '
                    f'{stalled_s:.1f} s at sample {self._progress_mark}'
                )
            self._progress_mark, self._progress_ns = k, now
            return
        if not (self.started and not self.finished and self.pub_clock.open):
            self._progress_ns = now  # not running: not a stall
            return
        self.stall_resends += 1
        self.pub_clock.publish(self._clock_msg)
        stalled_s = (now - self._progress_ns) * 1e-9
        if stalled_s >= STALL_REPORT_S and not self._stall_reported:
            self._stall_reported = True
            self.stalls.append((k, stalled_s))
            self.fault_reporter.report(
                f'lockstep stall: no command for sample {k} for {stalled_s:.1f} s: the '
                f'controller does not answer on {self.sub_u.topic_name} (re-ticking /clock '
                f'every {STALL_RETICK_S} s)'
            )
        elif self._stall_reported:
            self.stalls[-1] = (k, stalled_s)

    def _check_qos(self, now: int) -> None:
        # Lockstep: commands that meet only incompatible publishers never arrive.
        since = self.fault_reporter.starved.get('voltage')
        if (
            since is None
            or self.commands_received
            or self.finished
            or (now - since) * 1e-9 <= STALL_REPORT_S
        ):
            return
        reason = (
            'no command on voltage within '
            f'{STALL_REPORT_S} s of an incompatible QoS: stopping; '
            + '; '.join(self.fault_reporter.incompatible.values())
        )
        self.errors.append(reason)
        self.fault_reporter.report(reason)
        self.exit_code = 1
        self._finish()

    # -- lockstep ---------------------------------------------------------------------
    def _publish_sample(self) -> None:
        t = self.plant.step_index * self.period_ns
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(t, 1_000_000_000)
        self.pub_clock.publish(self._clock_msg)
        self._y.data = self.plant.measurement
        self.pub_y.publish(self._y)

    def _on_voltage(self, msg: bytes) -> None:
        self.commands_received += 1
        u = float64_data(msg)
        if not math.isfinite(u):
            self.nonfinite_commands += 1
            u = self._last_cmd
        self._last_cmd = u
        if not self.lockstep:
            self._fresh = True
            self._last_cmd_ns = time.monotonic_ns()
            if self.command_watchdog.command_back():
                self.fault_reporter.clear('commands are back: following the controller again')
            return
        if self.finished:
            return
        self._apply_pending()
        self.plant.step(u)
        if self.total_steps and self.plant.step_index >= self.total_steps:
            self._finish()
            return
        self._publish_sample()

    # -- wall clock -------------------------------------------------------------------
    def _on_tick(self) -> None:
        if self.finished:
            return
        if self.commands_received == 0:
            self.startup_samples += 1  # the loop is not closed yet: not a miss
        elif not self._fresh:
            self.deadline_misses += 1
        self._fresh = False
        self.ticks += 1
        self._apply_pending()
        self._watchdog()
        if self.ticks > 1:
            self.plant.step(self._last_cmd)
        self._y.data = self.plant.measurement
        self.pub_y.publish(self._y)
        if self.total_steps and self.ticks >= self.total_steps:
            self._finish()

    def _watchdog(self) -> None:
        # The amplifier's own protection: no command for too long, ramp to the safe input.
        if self._last_cmd_ns is None:
            return
        silent_s = (time.monotonic_ns() - self._last_cmd_ns) * 1e-9
        self._last_cmd, first = self.command_watchdog.held_command(self._last_cmd, silent_s)
        if first:
            self.fault_reporter.report(
                f'no command for {silent_s:.3f} s (timeout '
                f'{self.safety.command_timeout_s} s): ramping to '
                f'{self.safety.safe_voltage_v} V'
            )

    def _publish_misses(self) -> None:
        self._misses_msg.data = self.deadline_misses
        self.pub_misses.publish(self._misses_msg)

    # -- parameters -------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Any]) -> Any:
        try:
            new = validated_change(self._pending or self.params, params)
            safety = validated_change(self.safety, params)
            check_safety(new, safety)
            if new is not self.params:
                new.model()
        except (ParameterError, ValueError) as exc:  # LinAlgError is a ValueError
            return set_parameters_result(False, str(exc))
        for name in FIXED_AT_RUN_TIME:
            if len(getattr(new, name)) != len(getattr(self.params, name)):
                return set_parameters_result(
                    False, f'{name}: the number of play operators is fixed while running'
                )
        self.safety = self.command_watchdog.safety = safety
        if new is not self.params:
            self._pending = new
        return set_parameters_result(True)

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        new, self._pending = self._pending, None
        changed = {k: v for k, v in new.as_dict().items() if v != self.params.as_dict()[k]}
        self.plant.retune(new.model())
        self.params = new
        self.changes_applied.append((self.plant.step_index, changed))
        self.get_logger().info(
            f'parameters applied at sample {self.plant.step_index}: '
            + ', '.join(f'{k}={v}' for k, v in changed.items())
        )

    # -- end --------------------------------------------------------------------------
    def _finish(self) -> None:
        self.finished = True
        if self.on_finished is not None:
            self.on_finished()

    def final_report(self) -> None:
        text = (
            f'{self.get_name()}: {self.plant.step_index} samples, '
            f'{self.commands_received} commands, {self.deadline_misses} deadline '
            f'misses, {self.nonfinite_commands} non-finite commands ignored'
        )
        if self.lockstep and self.stalls:
            longest = max(s for _, s in self.stalls)
            text += (
                f'; stalled {len(self.stalls)} time(s) (controller not answering), '
                f'longest about {longest:.1f} s, at samples '
                + ', '.join(str(k) for k, _ in self.stalls)
            )
            if self._stall_reported:
                text += f'; ended stalled at sample {self.plant.step_index}'
        if self.errors:
            text += f'; error: {self.errors[0]}'
        sys.stderr.write(text + '\n')
        if not self.lockstep:
            # Sent while the context is up; wait (briefly) until subscribers have it.
            from rclpy.duration import Duration

            self._publish_misses()
            self.pub_misses.wait_for_all_acked(Duration(seconds=0.5))


def make_node(node_name: str = NODE_NAME, **node_kwargs: Any) -> PlantNode:
    """Create the plant node (rclpy must be initialised in the node's context)."""
    return PlantNode(node_name, **node_kwargs)


HELP_PARAMETERS = parameters_help((PlantParameters, PlantSafety), PARAMETERS)


def main(argv: list[str] | None = None) -> int:
    """Executable ``plant_node``; ends by itself after ``duration_s`` when it is set."""
    return run_node(make_node, argv, __doc__ or '', HELP_PARAMETERS)


if __name__ == '__main__':
    sys.exit(main())
