"""``loop_recorder``: records the loop's topics generically (serialized CDR, as rosbag2 does).

Every topic is subscribed with ``raw=True``: the payload bytes go unchanged into a rosbag2 bag
directory (``bag_directory``; MCAP in rosbag2's format, see ``ude_piezo_control.bag``) and/or
are kept in memory for the run's analysis. Receive times: in lockstep the simulated time of the
latest /clock tick (the recorder subscribes /clock itself), otherwise the wall clock.
The recorder counts what it received per topic; whoever started the run compares those counts
with what was published. A topic's channel is written at its first message (or, for a topic that
got none, when the node is destroyed or closes its own bag), with the QoS profiles its
publishers offer as the graph shows them then (`offered_qos`): a driver node of the user's own
is recorded with its own QoS, not the recorder's. A SIGKILLed recorder loses at most the
writer's open chunk: 768 KiB of message records or one second of recording, whichever is less
(``BagWriter.flush_interval_s``, checked on every message and by a steady-clock timer every
`FLUSH_CHECK_S`).
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

from rclpy.node import Node

from ..bag.cdr import CLOCK, decode
from ..topics import LOOP_TOPIC_TYPES
from .common import NodeParameter, declare_common, loop_qos, parameters_help, run_node

NODE_NAME = 'loop_recorder'
PARAMETERS = (
    NodeParameter('bag_directory', '', 'Bag directory to create (default: a new runs/run-<time>)'),
)

#: The loop's topics as seen from the root namespace, with their types.
DEFAULT_TOPICS = LOOP_TOPIC_TYPES


def offered_qos(node: Node, topic: str) -> list[Any]:
    """The QoS profiles that ``topic``'s publishers offer, as ``node`` sees them in the graph
    (rosbag2's ``offered_qos_profiles``), as rosbags ``Qos``; DDS discovery does not carry the
    history and depth, which rmw reports as unknown and 0, and so they are recorded. None
    known (an empty list) if the graph cannot be asked (a context already shut down)."""
    from rosbags import interfaces as i

    def span(duration: Any) -> Any:
        return i.QosTime(*divmod(int(duration.nanoseconds), 1_000_000_000))

    try:
        found = node.get_publishers_info_by_topic(topic)
    except Exception:  # noqa: BLE001 - a node being torn down: no publisher known
        found = []
    out = []
    for info in found:
        q = info.qos_profile
        out.append(
            i.Qos(
                i.QosHistory(int(q.history)),
                int(q.depth),
                i.QosReliability(int(q.reliability)),
                i.QosDurability(int(q.durability)),
                span(q.deadline),
                span(q.lifespan),
                i.QosLiveliness(int(q.liveliness)),
                span(q.liveliness_lease_duration),
                bool(q.avoid_ros_namespace_conventions),
            )
        )
    return out


def message_class(type_name: str) -> Any:
    """Import the Python class of ``pkg/msg/Name``."""
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


#: How often (steady clock, s) the recorder lets its writer close a chunk that is old enough.
FLUSH_CHECK_S = 0.25

#: Pass as ``writer`` to let the node open (and close) its own bag at ``bag_directory``.
OWN_WRITER = object()


class RecorderNode(Node):
    """A recorder of ``topics`` ((name, type) pairs; default: the loop's topics).

    ``writer`` is an open :class:`~ude_piezo_control.bag.writer.BagWriter` (or None);
    ``keep`` keeps every payload in memory (``payloads``) for analysis; ``sink(topic, payload,
    log_time_ns)`` is called with every message received (e.g. to compute metrics as the run
    goes, in memory independent of its length).
    """

    def __init__(
        self,
        node_name: str = NODE_NAME,
        topics: tuple[tuple[str, str], ...] | None = None,
        writer: Any = None,
        keep: bool = True,
        sink: Any = None,
        **node_kwargs: Any,
    ) -> None:
        super().__init__(node_name, **node_kwargs)
        options = declare_common(self)  # validated before any file is opened
        rel = options.qos_reliability
        self.lockstep = options.mode == 'lockstep'
        self.topics = tuple(topics or DEFAULT_TOPICS)
        self.owns_writer = writer is OWN_WRITER
        self.writer = self._open_own_bag() if self.owns_writer else writer
        self.keep = keep
        self.sink = sink
        self.counts = {name: 0 for name, _ in self.topics}
        self.payloads: dict[str, list[bytes]] = {name: [] for name, _ in self.topics}
        self.times: dict[str, list[int]] = {name: [] for name, _ in self.topics}
        self.now_ns = 0
        self.finished = False
        self.exit_code = 0
        qos = loop_qos(rel)
        self.subscriptions_by_topic = {}
        self.channels: set[str] = set()  # topics whose channel the bag has
        for name, type_name in self.topics:
            cb = (
                self._clock_callback(name)
                if type_name == 'rosgraph_msgs/msg/Clock'
                else self._callback(name)
            )
            self.subscriptions_by_topic[name] = self.create_subscription(
                message_class(type_name), name, cb, qos, raw=True
            )
        if self.writer is not None and hasattr(self.writer, 'flush_if_due'):
            # A stalled loop must not keep its last samples in the open chunk forever.
            from rclpy.clock import Clock, ClockType

            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(FLUSH_CHECK_S, self._flush_if_due, clock=steady)

    def _open_own_bag(self) -> Any:
        from .. import __version__
        from ..bag.writer import BagWriter
        from ..config import default_bag_dir

        directory = PARAMETERS[0].declare(self) or default_bag_dir()
        self.bag_directory = directory
        bag = BagWriter(directory)
        bag.write_run_info({'recorder': self.get_fully_qualified_name()}, __version__)
        self.get_logger().info(f'recording into {directory}')
        return bag

    def _flush_if_due(self) -> None:
        from ..bag.errors import BagError

        if not self.writer.closed and self.writer.error is None:
            try:
                self.writer.flush_if_due()
            except BagError:
                pass  # kept as writer.error: the next write or the graph runner reports it

    def matched(self) -> dict[str, int]:
        """Publishers matched to each subscription."""
        return {n: s.get_publisher_count() for n, s in self.subscriptions_by_topic.items()}

    def open_channels(self, *names: str) -> None:
        """Give the bag the channels of ``names`` (default: every topic) that it lacks."""
        if self.writer is None or self.writer.closed or self.writer.error is not None:
            return  # a failed writer is reported by whoever runs the recorder
        from ..bag.errors import BagError

        for name, type_name in self.topics:
            if name not in self.channels and (not names or name in names):
                try:
                    self.writer.add_topic(name, type_name, offered_qos(self, name))
                except BagError:
                    return  # kept as writer.error (a full disk): the run's owner reports it
                self.channels.add(name)

    def destroy_node(self) -> None:
        self.open_channels()  # a topic without messages is in the bag all the same
        super().destroy_node()

    def _store(self, name: str, data: bytes, t: int) -> None:
        if name not in self.channels:
            self.open_channels(name)
        self.counts[name] += 1
        if self.keep:
            self.payloads[name].append(data)
            self.times[name].append(t)
        if self.sink is not None:
            self.sink(name, data, t)
        if self.writer is not None:
            self.writer.write(name, data, t, t)

    def _callback(self, name: str) -> Any:
        def cb(data: bytes) -> None:
            t = self.now_ns if self.lockstep else self.get_clock().now().nanoseconds
            self._store(name, data, t)

        return cb

    def _clock_callback(self, name: str) -> Any:
        def cb(data: bytes) -> None:
            self.now_ns = decode(data, CLOCK)
            t = self.now_ns if self.lockstep else self.get_clock().now().nanoseconds
            self._store(name, data, t)

        return cb

    def final_report(self) -> None:
        sys.stderr.write(
            f'{self.get_name()}: ' + ', '.join(f'{k} {v}' for k, v in self.counts.items()) + '\n'
        )
        if self.owns_writer and self.writer is not None:
            self.open_channels()
            self.writer.close()
            sys.stderr.write(f'{self.get_name()}: bag closed: {self.bag_directory}\n')


#: The factory the graph runners and the tests call (the class itself).
make_node = RecorderNode


HELP_PARAMETERS = parameters_help((), PARAMETERS)


def main(argv: list[str] | None = None) -> int:
    """Executable ``recorder_node``: records the loop into ``bag_directory``."""
    return run_node(
        lambda: make_node(writer=OWN_WRITER, keep=False), argv, __doc__ or '', HELP_PARAMETERS
    )


if __name__ == '__main__':
    sys.exit(main())
