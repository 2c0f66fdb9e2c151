"""What the three nodes share: QoS, parameters from the core's specs, gated publishers, main().

QoS of the loop topics (``reference``, ``displacement``, ``voltage``, the controller's
diagnostics and ``/clock`` as published by the plant): RELIABLE, VOLATILE, KEEP_LAST with
depth ``LOOP_QOS_DEPTH`` on both ends. In lockstep at most one sample per topic is in flight,
so the depth only matters in wall-clock mode and for recorders; reliable because a lost sample
would stall the lockstep loop (KEEP_LAST never blocks the publisher: a subscriber that falls
``depth`` samples behind loses the oldest, which the controller's and the recorder's counters
reveal). Best effort can be chosen with the ``qos_reliability`` parameter.

A publisher or subscription elsewhere whose QoS cannot match ours (a best-effort sensor-data
publisher against our reliable subscription) is not silent: :class:`FaultReporter` turns the
incompatible-QoS event into an error in the log and on ``~/fault`` (std_msgs/String, reliable,
transient local: a late subscriber gets the last report), naming the topic and both policies.

Parameters keep their declared types: an integer given for a float parameter (``-p k:=100000``
or a run-time set) is stored as a DOUBLE. ``run_node`` handles SIGINT/SIGTERM itself: the spin
loop ends, the node's final report is written and published while the context is still up, and
the process exits 0 (or the node's own exit code), without a traceback.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import sys
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence, TypeVar

from ..core.errors import ParameterError
from ..core.params import ParameterSet, Spec, parameter_name, parameter_names, specs

#: A parameter set of one component (validated_change returns the same class).
PS = TypeVar('PS', bound=ParameterSet)

LOOP_QOS_DEPTH = 10000
KNOWN_NODES = (
    'piezo_plant',
    'reference_generator',
    'ude_controller',
    'loop_recorder',
    'excitation_source',
)
MODES = ('lockstep', 'wallclock')


def ensure_localhost() -> None:
    """Keep DDS discovery on loopback unless the user chose otherwise (DESIGN.md 1)."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def loop_qos(reliability: str = 'reliable', depth: int = LOOP_QOS_DEPTH) -> Any:
    """The QoS profile of the loop topics (module notes)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = {'reliable': ReliabilityPolicy.RELIABLE, 'best_effort': ReliabilityPolicy.BEST_EFFORT}[
        reliability
    ]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=rel,
        durability=DurabilityPolicy.VOLATILE,
    )


@dataclass(frozen=True)
class NodeOptions:
    """Parameters every node of the graph has besides its component's own."""

    mode: str = 'lockstep'
    qos_reliability: str = 'reliable'


COMMON_SPECS: dict[str, tuple[Any, Spec]] = {
    'mode': (
        'lockstep',
        Spec(
            'Timing: lockstep (simulated time on /clock) or wallclock',
            read_only=True,
            choices=MODES,
        ),
    ),
    'qos_reliability': (
        'reliable',
        Spec(
            'Reliability of the loop topics: reliable or best_effort',
            read_only=True,
            choices=('reliable', 'best_effort'),
        ),
    ),
}


def _descriptor(name: str, default: Any, spec: Spec) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    bounds = spec.bound_text()
    # Arrays and floats are dynamically typed: ROS cannot type an empty list (YAML [] arrives as
    # a byte array) and rejects `k: 100000` for a double, while the CLI reads the same file;
    # our own validation converts and checks every value anyway.
    desc = ParameterDescriptor(
        name=name,
        description=(spec.description + ('' if bounds == 'no bound' else f' ({bounds})')),
        read_only=spec.read_only,
        dynamic_typing=isinstance(default, tuple) or isinstance(default, float),
    )
    scalar = default[0] if isinstance(default, tuple) and default else default
    if isinstance(default, tuple) and not default:
        scalar = None
    lo = spec.minimum if spec.minimum is not None else None
    hi = spec.maximum if spec.maximum is not None else None
    if (lo is not None or hi is not None) and not isinstance(scalar, (bool, str)):
        # ROS ranges are inclusive; strict bounds are enforced by the node's own check.
        if isinstance(scalar, int) or (isinstance(default, tuple) and not default):
            desc.integer_range = [
                IntegerRange(
                    from_value=int(lo) if lo is not None else -(2**62),
                    to_value=int(hi) if hi is not None else 2**62,
                    step=0,
                )
            ]
        else:
            desc.floating_point_range = [
                FloatingPointRange(
                    from_value=float(lo) if lo is not None else -sys.float_info.max,
                    to_value=float(hi) if hi is not None else sys.float_info.max,
                    step=0.0,
                )
            ]
    if spec.choices:
        desc.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return desc


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _is_float_field(default: Any) -> bool:
    return isinstance(default, float) or (
        isinstance(default, tuple) and (not default or isinstance(default[0], float))
    )


def _as_declared_type(param: Any, float_names: set[str]) -> Any:
    """The parameter with integers converted to DOUBLE (arrays: DOUBLE_ARRAY) if declared so."""
    from rclpy.parameter import Parameter

    if param.name not in float_names:
        return param
    t = param.type_
    if t == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if t == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def _keep_declared_types(node: Any, names: set[str]) -> None:
    # Floats are declared with dynamic typing (module notes); a pre-set callback converts an
    # integer set later, so the parameter stays DOUBLE.
    known: set[str] | None = getattr(node, '_ude_float_parameters', None)
    if known is None:
        known = set()
        node._ude_float_parameters = known
        node.add_pre_set_parameters_callback(
            lambda params: [_as_declared_type(p, known) for p in params]
        )
    known.update(names)


def declare_component(node: Any, cls: type[ParameterSet], prefix: str = '') -> Any:
    """Declare every field of ``cls`` as a ROS parameter and build the validated object.

    ``prefix``: the parameters are named ``prefix + field`` (e.g. ``reference_ahead.``).
    Raises :class:`ParameterError` (field, value, bound) when the values given at start
    (``--params-file``, ``-p``, overrides) are invalid. Float parameters keep the DOUBLE type
    whatever number is given (module notes).
    """
    from rclpy.parameter import Parameter

    values = {}
    floats = {prefix + parameter_name(f) for f, _ in specs(cls) if _is_float_field(f.default)}
    overrides = node._parameter_overrides  # noqa: SLF001 (rclpy has no public hook)
    for f, spec in specs(cls):
        default, name = f.default, prefix + parameter_name(f)
        if name in overrides:  # -p k:=100000 arrives as an INTEGER: declare it a DOUBLE
            overrides[name] = _as_declared_type(overrides[name], floats)
        if isinstance(default, tuple) and not default:
            p = node.declare_parameter(
                name, Parameter.Type.DOUBLE_ARRAY, _descriptor(name, default, spec)
            )
        else:
            p = node.declare_parameter(name, _ros_value(default), _descriptor(name, default, spec))
        values[parameter_name(f)] = _from_ros(p.value)
    _keep_declared_types(node, floats)
    try:
        return cls.from_mapping(values)
    except ParameterError as exc:
        if not prefix:
            raise
        raise ParameterError(prefix + exc.field, exc.value, exc.bound) from None


def declare_min_subscribers(
    node: Any, name: str = 'min_subscribers', default: int = 1, what: str = 'the loop topic'
) -> int:
    """Declare how many matched subscriptions a gated publisher waits for (read-only)."""
    value = min_subscribers_parameter(name, default, what).declare(node)
    if not isinstance(value, int) or value < 0:
        raise ParameterError(name, value, 'must be an integer >= 0')
    return value


def declare_common(node: Any) -> NodeOptions:
    """Declare ``mode`` and ``qos_reliability`` (read-only)."""
    out = {}
    for name, (default, spec) in COMMON_SPECS.items():
        value = node.declare_parameter(name, default, _descriptor(name, default, spec)).value
        spec.check(name, value)
        out[name] = value
    return NodeOptions(**out)


def _from_ros(value: Any) -> Any:
    if value is None:
        return ()
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return tuple(value.tolist() if hasattr(value, 'tolist') else value)
    return value


def check_overrides(
    node: Any, tolerated: Sequence[str] = ('use_sim_time',), renamed: Mapping[str, str] = {}
) -> None:
    """Refuse parameters given for this node (params file, -p) that it does not have.

    rclpy ignores them silently; a misspelt key would then leave a default in place.
    ``renamed``: names of earlier versions, refused with the new name.
    """
    import difflib

    declared = set(node._parameters)  # noqa: SLF001 (rclpy keeps no public list)
    for name, p in node._parameter_overrides.items():  # noqa: SLF001
        if name in declared or name in tolerated or name.startswith('qos_overrides.'):
            continue
        close = difflib.get_close_matches(name, sorted(declared), n=1)
        hint = (
            f' (renamed to {renamed[name]!r})'
            if name in renamed
            else (f' (did you mean {close[0]!r}?)' if close else '')
        )
        raise ParameterError(name, p.value, f'unknown parameter of {node.get_name()}' + hint)


def check_params_files(argv: Sequence[str], known: Sequence[str]) -> list[str]:
    """Warnings for sections of --params-file files that name none of our nodes."""
    import difflib

    import yaml

    notes = []
    args = list(argv)
    for i, a in enumerate(args):
        if a == '--params-file' and i + 1 < len(args):
            path = args[i + 1]
            try:
                with open(path) as fh:
                    doc = yaml.safe_load(fh) or {}
            except (OSError, yaml.YAMLError) as exc:
                notes.append(f'{path}: cannot read: {exc}')
                continue
            for section in doc if isinstance(doc, dict) else ():
                name = str(section).lstrip('/')
                if name in ('**', '*') or name.split('/')[-1] in known:
                    continue
                close = difflib.get_close_matches(name.split('/')[-1], list(known), n=1)
                notes.append(
                    f'{path}: section {section!r} matches none of our nodes '
                    f'({", ".join(known)})' + (f'; did you mean {close[0]!r}?' if close else '')
                )
    return notes


def validated_change(current: PS, params: Sequence[Any]) -> PS:
    """Apply ROS parameter changes to a parameter object or raise ParameterError."""
    names = parameter_names(type(current))
    changes = {}
    for p in params:
        if p.name in names:
            changes[names[p.name]] = _from_ros(p.value)
    if not changes:
        return current
    return current.replace(**changes)


def set_parameters_result(ok: bool, reason: str = '') -> Any:
    """A rcl_interfaces SetParametersResult."""
    from rcl_interfaces.msg import SetParametersResult

    return SetParametersResult(successful=ok, reason=reason)


def fault_qos() -> Any:
    """QoS of ``~/fault``: reliable and transient local, so a late subscriber gets the last."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def _enum_name(value: Any) -> str:
    name = getattr(value, 'name', str(value))
    for prefix in ('RMW_QOS_POLICY_', 'RMW_QOS_POLICY_KIND_'):
        if name.startswith(prefix):
            name = name[len(prefix) :]
    return name


def _policy_value(profile: Any, kind: str) -> str:
    attr = {
        'RELIABILITY': 'reliability',
        'DURABILITY': 'durability',
        'HISTORY': 'history',
        'LIVELINESS': 'liveliness',
    }.get(kind)
    if attr is None:
        return f'another {kind.lower()}'
    return _enum_name(getattr(profile, attr)).upper()


def _endpoint_name(info: Any, peer: str) -> str:
    # Until the other participant's node names are discovered rmw reports placeholders.
    if 'UNKNOWN' in info.node_name:
        return f'a {peer} '
    return f'{peer} {info.node_namespace.rstrip("/")}/{info.node_name} '


class FaultReporter:
    """A node's ``~/fault`` topic: each report is logged as an error, kept and published.

    Also the incompatible-QoS handler of the node's loop topics (module notes): pass
    ``subscription_events(topic, qos)`` / ``publisher_events(topic, qos)`` as the
    ``event_callbacks`` of the subscription or publisher. ``incompatible`` holds the reports
    by topic; ``starved`` maps each of our subscriptions (by the name it was created with)
    that met an incompatible publisher to the monotonic time of the first such event.
    """

    def __init__(self, node: Any) -> None:
        from std_msgs.msg import String

        self.node = node
        self.faults: list[str] = []
        self.publisher = node.create_publisher(String, '~/fault', fault_qos())
        self._msg = String()
        self.incompatible: dict[str, str] = {}
        self.starved: dict[str, int] = {}

    def report(self, reason: str) -> None:
        """Log ``reason`` as an error, keep it in ``faults`` and publish it on ``~/fault``."""
        self.faults.append(reason)
        self.node.get_logger().error(reason)
        self._msg.data = reason
        self.publisher.publish(self._msg)

    def clear(self, note: str) -> None:
        """The fault is over: log ``note`` and publish an empty ``~/fault``."""
        self.node.get_logger().info(note)
        self._msg.data = ''
        self.publisher.publish(self._msg)

    def subscription_events(self, topic: str, qos: Any) -> Any:
        """Event callbacks of a subscription to ``topic`` with our ``qos``."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        return SubscriptionEventCallbacks(
            incompatible_qos=lambda info: self._incompatible(topic, qos, 'subscription', info)
        )

    def publisher_events(self, topic: str, qos: Any) -> Any:
        """Event callbacks of a publisher of ``topic`` with our ``qos``."""
        from rclpy.event_handler import PublisherEventCallbacks

        return PublisherEventCallbacks(
            incompatible_qos=lambda info: self._incompatible(topic, qos, 'publisher', info)
        )

    def _incompatible(self, topic: str, qos: Any, role: str, info: Any) -> None:
        import time

        node = self.node
        name = node.resolve_topic_name(topic)
        kind = _enum_name(info.last_policy_kind).upper()
        ours = _policy_value(qos, kind)
        if role == 'subscription':
            others = node.get_publishers_info_by_topic(name)
            verb, peer, effect = 'requests', 'publisher', 'none of its messages can arrive here'
        else:
            others = node.get_subscriptions_info_by_topic(name)
            verb, peer, effect = 'offers', 'subscription', 'it receives none of our messages'
        me = node.get_fully_qualified_name()
        found = [
            (_endpoint_name(o, peer), _policy_value(o.qos_profile, kind))
            for o in others
            if _endpoint_name(o, peer) != f'{peer} {me} '
            and _policy_value(o.qos_profile, kind) != ours
        ]
        theirs = (
            ', '.join(
                f'{who}offers {value}' if role == 'subscription' else f'{who}requests {value}'
                for who, value in found
            )
            or f'a {peer} has another {kind.lower()}'
        )
        reason = (
            f'incompatible QoS on {name}: our {role} {verb} {kind.lower()} {ours}, '
            f'but {theirs}: {effect}'
        )
        if kind == 'RELIABILITY' and found:
            reason += (
                f' (start our nodes with -p qos_reliability:='
                f'{found[0][1].lower()}, or make the {peer} {ours})'
            )
        if role == 'subscription':
            self.starved.setdefault(topic, time.monotonic_ns())
        if self.incompatible.get(name) == reason:
            return
        self.incompatible[name] = reason
        self.report(reason)


class GatedPublisher:
    """Holds messages back until the publisher has ``min_subscribers`` matched subscriptions.

    A sample published before DDS has matched a subscription is lost (VOLATILE durability);
    in lockstep that would stall the loop at its first sample. Once the gate is open,
    ``publish`` *is* the rclpy publisher's own method: no cost per message afterwards.
    ``faults`` (a :class:`FaultReporter`) reports incompatible QoS of the topic.

    ``create_when`` (optional): the DDS publisher itself is created only once this is true
    (checked every 10 ms). The controller creates its ``voltage`` publisher once its own
    subscriptions have found their publishers: the plant, which starts the lockstep loop only
    when it sees that publisher, then cannot tick before the controller can hear the first
    reference and measurement (a reader that discovers a writer after its first sample never
    gets that sample, and the loop would stall at sample 0).
    """

    def __init__(
        self,
        node: Any,
        msg_type: Any,
        topic: str,
        qos: Any,
        min_subscribers: int = 1,
        faults: 'FaultReporter | None' = None,
        create_when: Callable[[], bool] | None = None,
    ) -> None:
        self._args = (msg_type, topic, qos, faults)
        self.publisher: Any = None
        self.min_subscribers = min_subscribers
        self.backlog: deque[Any] = deque()
        self._node = node
        self._timer: Any = None
        self._create_when = create_when
        self.open = False
        if create_when is None or create_when():
            self._create()
        else:
            self._timer = node.create_timer(0.01, self._retry, clock=_steady())

    def _create(self) -> None:
        msg_type, topic, qos, faults = self._args
        events = faults.publisher_events(topic, qos) if faults is not None else None
        self.publisher = self._node.create_publisher(msg_type, topic, qos, event_callbacks=events)
        if self.min_subscribers <= 0 and not self.backlog:
            self._open()

    def subscription_count(self) -> int:
        """Matched subscriptions (0 while the publisher is not created yet)."""
        return 0 if self.publisher is None else int(self.publisher.get_subscription_count())

    def _open(self) -> None:
        self.open = True
        self.publish = self.publisher.publish  # type: ignore[method-assign]

    def publish(self, msg: Any) -> None:
        """Publish now, or queue (a copy) until the gate opens."""
        if (
            self.publisher is not None
            and not self.backlog
            and self.publisher.get_subscription_count() >= self.min_subscribers
        ):
            self._open()
            self.publisher.publish(msg)
            return
        self.backlog.append(_copy(msg))
        if self._timer is None:
            # On the steady clock: with use_sim_time a ROS-time timer waits for /clock to
            # advance, which in lockstep waits for this very message (a start-up deadlock).
            self._timer = self._node.create_timer(0.002, self._retry, clock=_steady())

    def _retry(self) -> None:
        if self.publisher is None:
            if self._create_when is not None and not self._create_when():
                return
            self._create()
            if self.open:
                self._stop_timer()
                return
        if self.publisher.get_subscription_count() < self.min_subscribers:
            return
        while self.backlog:
            self.publisher.publish(self.backlog.popleft())
        self._open()
        self._stop_timer()

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._node.destroy_timer(self._timer)
            self._timer = None


def _steady() -> Any:
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


def _copy(msg: Any) -> Any:
    out = type(msg)()
    for slot in msg.get_fields_and_field_types():
        setattr(out, slot, getattr(msg, slot))
    return out


HELP_FOOTER = """
Parameters are ROS parameters: --ros-args --params-file FILE (config/*.yaml) or -p name:=value;
`ros2 param describe` (or the node's parameter services) lists each with its unit and range.
ROS_AUTOMATIC_DISCOVERY_RANGE defaults to LOCALHOST when unset: no DDS traffic leaves this
machine unless you set it (see the README for two machines). Ctrl-C (SIGINT) or SIGTERM ends
the node with its final report and exit status 0.
"""


@dataclass(frozen=True)
class NodeParameter:
    """A parameter a node declares besides its components' (for declaring and for --help)."""

    name: str
    default: Any
    description: str
    read_only: bool = True

    def declare(self, node: Any) -> Any:
        """Declare it on ``node`` and return its value."""
        from rcl_interfaces.msg import ParameterDescriptor

        overrides = node._parameter_overrides  # noqa: SLF001 (as in declare_component)
        floats = {self.name} if isinstance(self.default, float) else set()
        if self.name in overrides:
            overrides[self.name] = _as_declared_type(overrides[self.name], floats)
        value = node.declare_parameter(
            self.name,
            self.default,
            ParameterDescriptor(
                description=self.description, read_only=self.read_only, dynamic_typing=bool(floats)
            ),
        ).value
        _keep_declared_types(node, floats)
        return value


def min_subscribers_parameter(
    name: str = 'min_subscribers', default: int = 1, what: str = 'the loop topic'
) -> NodeParameter:
    """How many matched subscriptions a gated publisher waits for (read-only)."""
    return NodeParameter(
        name,
        default,
        f'Matched subscriptions of {what} required before its '
        'first message (count a recorder that must see sample 0)',
    )


COMMON_PARAMETERS = tuple(
    NodeParameter(name, default, spec.description)
    for name, (default, spec) in COMMON_SPECS.items()
)


def _help_value(value: Any) -> str:
    if isinstance(value, tuple):
        return '[' + ', '.join(_help_value(v) for v in value) + ']'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value)
    return repr(value)


def parameters_help(
    components: Sequence[type],
    extras: Sequence[NodeParameter] = (),
    skip: Sequence[type] = (),
    common: bool = True,
) -> str:
    """The ``--help`` list of a node's parameters: name, default, description with unit, bounds.

    ``skip``: leave out the fields of these classes (listed already); ``common``
    False: without the parameters every node has.
    """
    rows = []
    skipped = {f.name for cls in skip for f, _ in specs(cls)}
    for cls in components:
        for f, spec in specs(cls):
            if f.name in skipped:
                continue
            bounds = spec.bound_text()
            text = spec.description + ('' if bounds == 'no bound' else f' ({bounds})')
            rows.append((parameter_name(f), f.default, text, spec.read_only))
    for p in (tuple(COMMON_PARAMETERS) if common else ()) + tuple(extras):
        rows.append((p.name, p.default, p.description, p.read_only))
    out = ['parameters (name = default: description, unit, bounds; [ro]: read-only):']
    for name, default, text, ro in rows:
        out.append(f'  {name} = {_help_value(default)}{" [ro]" if ro else ""}')
        words, line = text.split(), '      '
        for w in words:
            if len(line) + len(w) + 1 > 99:
                out.append(line.rstrip())
                line = '      '
            line += w + ' '
        out.append(line.rstrip())
    return '\n'.join(out)


class _StopRequest:
    """SIGINT/SIGTERM note the signal and wake the spin (no KeyboardInterrupt anywhere).

    A busy EventsExecutor does not return at its timeout, so the handler (which runs between
    two callbacks) also calls ``wake``, which completes the future the spin waits for.
    """

    def __init__(self) -> None:
        self.signal: int | None = None
        self.wake: Callable[[], Any] | None = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: Any) -> None:
        self.signal = signum
        if self.wake is not None:
            self.wake()


#: Longest time the spin loop takes to notice a signal, s.
SIGNAL_POLL_S = 0.2


def run_node(
    factory: Callable[..., Any],
    argv: Sequence[str] | None = None,
    help_text: str = '',
    parameters: str = '',
) -> int:
    """``main()`` of an executable: init, spin an EventsExecutor, report, destroy, shutdown.

    Invalid start-up parameters end the process with a one-line reason and exit status 2.
    ``-h``/``--help`` before ``--ros-args`` prints ``help_text`` and ``parameters`` and exits.
    SIGINT and SIGTERM end the spin loop; the node's ``final_report`` then runs (and may
    publish) while the context is still up; the exit status is the node's ``exit_code``.
    """
    args0 = list(sys.argv if argv is None else argv)
    user = args0[1 : args0.index('--ros-args')] if '--ros-args' in args0 else args0[1:]
    if '-h' in user or '--help' in user:
        name = os.path.basename(args0[0]) if args0 else 'node'
        text = (
            f'usage: {name} [--ros-args --params-file FILE | -p NAME:=VALUE ...]\n\n'
            + help_text.strip()
            + '\n\n'
            + (parameters.strip() + '\n' if parameters else '')
            + HELP_FOOTER
        )
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except BrokenPipeError:  # `--help | head`
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    stop = _StopRequest()  # before the slow imports: a signal during start-up is ours too
    ensure_localhost()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    args = list(sys.argv if argv is None else argv)
    for note in check_params_files(args, KNOWN_NODES):
        sys.stderr.write(f'{os.path.basename(args[0])}: warning: {note}\n')
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        from rclpy.exceptions import ParameterException

        try:
            node = factory()
        except (ParameterError, ParameterException, ValueError) as exc:
            # ValueError: also ConfigError (a samples file) and LinAlgError.
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            sys.stderr.write(f'{os.path.basename(args[0])}: error: invalid parameter: {text}\n')
            return 2
        executor = EventsExecutor()
        executor.add_node(node)
        done = Future()
        node.on_finished = lambda: done.done() or done.set_result(True)
        stop.wake = node.on_finished
        # EventsExecutor.spin() does not return here (rclpy 7.1.6): spin towards a future that
        # the node (or a stop signal) completes, in slices.
        while stop.signal is None and not done.done() and rclpy.ok():
            executor.spin_until_future_complete(done, timeout_sec=SIGNAL_POLL_S)
        code = int(getattr(node, 'exit_code', 0))
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            report = getattr(node, 'final_report', None)
            if report is not None:
                report()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


#: The loop's subscriptions take the serialized message (``raw=True``) and read it here: a
#: std_msgs/Float64 or rosgraph_msgs/Clock in little-endian CDR is 12 bytes, and reading them
#: with ``struct`` instead of rclpy's message objects saves about 2.5 us per message
#: (bench/ros_loop.py). Anything else (big-endian CDR from another machine) goes through
#: rclpy's own deserializer.
_LE_DOUBLE = struct.Struct('<d')
_LE_CLOCK = struct.Struct('<iI')


def float64_data(payload: bytes) -> float:
    """``data`` of a serialized std_msgs/Float64."""
    if len(payload) == 12 and payload[1] == 1:
        return float(_LE_DOUBLE.unpack_from(payload, 4)[0])
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64

    return float(deserialize_message(payload, Float64).data)


def clock_ns(payload: bytes) -> int:
    """The time of a serialized rosgraph_msgs/Clock, in ns."""
    if len(payload) == 12 and payload[1] == 1:
        sec, nsec = _LE_CLOCK.unpack_from(payload, 4)
        return int(sec) * 1_000_000_000 + int(nsec)
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    c = deserialize_message(payload, Clock).clock
    return int(c.sec) * 1_000_000_000 + int(c.nanosec)


class ClockTicks:
    """Lockstep /clock ticks as sample indices, for the nodes that answer every tick.

    Each tick must be the next sample, t_k = k T_s from k = 0; the last tick again is the
    plant's re-tick after a stall (counted in ``repeated``, already answered).
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        #: The last sample answered (None before the first tick).
        self.last: int | None = None
        self.repeated = 0

    def next(self, time_ns: int) -> int | None:
        """The sample of the tick at ``time_ns``, or None for a re-tick of the last one.

        Raises
        ------
        ValueError
            The tick is neither (another sample period, or a tick lost); the message says which
            sample was expected.
        """
        k, rem = divmod(time_ns, self.period_ns)
        expected = 0 if self.last is None else self.last + 1
        if rem == 0 and k == expected - 1:
            self.repeated += 1
            return None
        if rem or k != expected:
            raise ValueError(
                f'clock tick t = {time_ns} ns is not sample {expected} of T_s = '
                f'{self.period_ns} ns (k = {time_ns / self.period_ns:g})'
            )
        self.last = k
        return k


def sample_index(time_ns: int, period_ns: int) -> int | None:
    """k with t = k T_s exactly, or None when t is not on the sample grid."""
    k, rem = divmod(time_ns, period_ns)
    return k if rem == 0 else None


def period_ns(sample_period_s: float) -> int:
    """The sample period in integer nanoseconds (the grid of /clock)."""
    ns = round(sample_period_s * 1e9)
    if ns <= 0 or not math.isclose(ns, sample_period_s * 1e9, rel_tol=1e-9, abs_tol=1e-6):
        raise ParameterError(
            'sample_period_s', sample_period_s, 'must be a whole number of nanoseconds'
        )
    return ns
