"""Replay recorded messages from a bag, unchanged (serialized CDR), into a live graph.

Modes:

- ``lockstep``: driven by a live plant's /clock. For every tick t_k the recorded messages of
  sample k (log time t_k in a lockstep bag) are published; e.g. a recorded ``/reference`` stands
  in for the reference generator, and the run reproduces the recorded one.
- ``timed``: messages go out at their recorded log times scaled by ``rate`` (1.0 = as recorded),
  on a 1 ms timer (a 100 kHz recording is replayed in 1 ms bursts). With ``clock`` the bag's
  /clock messages are published as well.
- ``fast``: as fast as the subscribers take them: bursts of ``batch`` messages per topic per
  executor turn, so a recorder in the same executor drains between bursts.

Publishers wait for ``min_subscribers`` matched subscriptions before the first message.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from .common import loop_qos
from .recorder_node import message_class


@dataclass
class ReplayTopic:
    """Recorded messages of one topic in log-time order."""

    name: str
    type_name: str
    payloads: list[bytes]
    log_time_ns: np.ndarray


def topics_from_bag(path: str, names: list[str] | None = None) -> list[ReplayTopic]:
    """Read the topics to replay (all but /clock by default) from a bag."""
    from ..bag.reader import read_bag

    bag = read_bag(path, topics=names, keep_payloads=True)
    out = []
    for name, t in bag.topics.items():
        if names is None and name == '/clock':
            continue
        out.append(ReplayTopic(name, t.type_name, list(t.payloads), np.asarray(t.log_time_ns)))
    if names is not None:
        missing = sorted(set(names) - {t.name for t in out})
        if missing:
            from ..bag.errors import BagError
            info = bag.bag_info or {}
            known = sorted(t['topic_metadata']['name']
                           for t in info.get('topics_with_message_count', []))
            raise BagError(path, 'has no topic ' + ', '.join(missing)
                           + ('; it has ' + ', '.join(known) if known else ''))
    return out


def make_node(topics: list[ReplayTopic], mode: str = 'lockstep', rate: float = 1.0,
              clock: bool = False, batch: int = 200, min_subscribers: int = 1,
              node_name: str = 'bag_replay', **node_kwargs: Any) -> Any:
    """Create a replay node for ``topics`` (see the module docstring for the modes)."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    from ..bag.cdr import encode_clock_ns

    if mode not in ('lockstep', 'timed', 'fast'):
        raise ValueError(f'mode = {mode!r}: must be lockstep, timed or fast')
    if mode == 'timed' and not rate > 0:
        raise ValueError(f'rate = {rate!r}: must be > 0')

    class ReplayNode(Node):  # type: ignore[misc]
        """See the module docstring."""

        def __init__(self) -> None:
            super().__init__(node_name, **node_kwargs)
            qos = loop_qos()
            self.topics = topics
            self.pubs = [self.create_publisher(message_class(t.type_name), t.name, qos)
                         for t in topics]
            self.next = [0] * len(topics)
            self.published = {t.name: 0 for t in topics}
            self.finished = False
            self.exit_code = 0
            self.on_finished: Any = None
            self.started = False
            self._clock_pub = self.create_publisher(Clock, '/clock', qos) if clock else None
            self._t0_log = min((int(t.log_time_ns[0]) for t in topics if t.payloads),
                               default=0)
            self._k = 0
            if mode == 'lockstep':
                self._sub = self.create_subscription(Clock, '/clock', self._on_clock, qos)
            else:
                self._timer = self.create_timer(0.001, self._on_timer)
            self._wall0: int | None = None

        def _ready(self) -> bool:
            if not self.started:
                self.started = all(p.get_subscription_count() >= min_subscribers
                                   for p in self.pubs)
            return self.started

        def _emit(self, i: int, upto_ns: int | None, limit: int | None) -> None:
            t = self.topics[i]
            j = self.next[i]
            n = len(t.payloads)
            pub = self.pubs[i]
            sent = 0
            while j < n and (upto_ns is None or t.log_time_ns[j] <= upto_ns) and \
                    (limit is None or sent < limit):
                pub.publish(t.payloads[j])
                j += 1
                sent += 1
            self.next[i] = j
            self.published[t.name] += sent

        def _done(self) -> bool:
            return all(self.next[i] >= len(t.payloads) for i, t in enumerate(self.topics))

        def _finish(self) -> None:
            if not self.finished:
                self.finished = True
                if self.on_finished is not None:
                    self.on_finished()

        def _on_clock(self, msg: Any) -> None:
            if self.finished or not self._ready():
                return
            t = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
            for i in range(len(self.topics)):
                self._emit(i, self._t0_log + t, None)
            if self._done():
                self._finish()

        def _on_timer(self) -> None:
            if self.finished or not self._ready():
                return
            if mode == 'fast':
                for i in range(len(self.topics)):
                    self._emit(i, None, batch)
                if self._clock_pub is not None:
                    self._publish_clock_until(max(
                        (int(t.log_time_ns[self.next[i] - 1]) for i, t in enumerate(self.topics)
                         if self.next[i] > 0), default=self._t0_log))
            else:
                now = self.get_clock().now().nanoseconds
                if self._wall0 is None:
                    self._wall0 = now
                upto = self._t0_log + int((now - self._wall0) * rate)
                if self._clock_pub is not None:
                    self._publish_clock_until(upto)
                for i in range(len(self.topics)):
                    self._emit(i, upto, None)
            if self._done():
                self._finish()

        def _publish_clock_until(self, t_ns: int) -> None:
            assert self._clock_pub is not None
            self._clock_pub.publish(encode_clock_ns(max(0, t_ns - self._t0_log)))

        def final_report(self) -> None:
            sys.stderr.write(f'{self.get_name()}: published ' + ', '.join(
                f'{k} {v}' for k, v in self.published.items()) + '\n')

    return ReplayNode()
