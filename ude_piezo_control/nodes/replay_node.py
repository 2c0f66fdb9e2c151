"""Replay recorded messages from a bag, unchanged (serialized CDR), into a live graph.

Modes:

- ``lockstep``: driven by a live plant's /clock. For every tick t_k the recorded messages of
  sample k (log time t_k in a lockstep bag) are published; e.g. a recorded ``/reference`` stands
  in for the reference generator, and the run reproduces the recorded one.
- ``timed``: messages go out at their recorded log times scaled by ``rate`` (1.0 = as recorded),
  on a 1 ms timer (a 100 kHz recording is replayed in 1 ms bursts). With ``clock`` the bag's
  /clock messages are published as well.
- ``fast``: as fast as the subscribers acknowledge them, at most ``batch`` messages per topic
  per executor turn, so a recorder in the same executor drains between bursts.

Publishers wait for ``min_subscribers`` matched subscriptions per topic before the first
message (for at most ``match_timeout_s``, None: as long as it takes).

Delivery
--------
The publishers have the loop's QoS: RELIABLE, VOLATILE, KEEP_LAST ``LOOP_QOS_DEPTH``. A
KEEP_LAST writer whose history is full drops its oldest sample whether or not every reader has
acknowledged it, and a process that exits takes its unacknowledged samples with it. So per topic
at most ``ack_window`` samples (fewer than the history depth) go out beyond the last moment at
which ``Publisher.wait_for_all_acked`` said that every matched reliable subscription holds
everything; the replay then waits for that answer, in every mode (in timed mode it falls behind
the recorded times meanwhile, and says by how much; in lockstep the ticks' samples queue). After
the last sample it waits once more, and only then reports done. Without an answer for
``ack_timeout_s`` the topic stops with the reason.

What the acknowledgements cannot vouch for is reported as not delivered (:meth:`report`):
no subscription matched (an empty graph also answers "all acknowledged"); a subscription that
matched after the first sample (VOLATILE: it missed the earlier ones); one that left before
acknowledging everything; a best-effort subscription (it never acknowledges); one whose QoS is
incompatible with ours (it never matches). ``/clock`` (with ``clock``) is paced and reported
the same way, but fails the run only if someone subscribed. An acknowledged sample is in the
subscriber's DDS history: a KEEP_LAST subscriber whose callbacks fall more than its depth
behind its own reader still loses the oldest unread ones, which no publisher can see.

Acknowledgements travel in answer to the writer's heartbeats, which Fast DDS sends every 3 s
unless piggybacked, so a replay that waits for them would crawl; :func:`prompt_acknowledgements`
gives the writers of a process a short heartbeat period (the ``ude-piezo replay`` command uses
it). It changes timing only; delivery is decided by the acknowledgements either way.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSReliabilityPolicy
from rosgraph_msgs.msg import Clock

from .common import LOOP_QOS_DEPTH, loop_qos
from .recorder_node import message_class

#: Samples per topic sent beyond the last confirmed acknowledgement (below the history depth).
ACK_WINDOW = 1000
#: Heartbeat period that :func:`prompt_acknowledgements` gives the writers of a process.
HEARTBEAT_PERIOD_S = 0.005
_PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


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
        out.append(
            ReplayTopic(name, t.type_name, list(t.payloads or []), np.asarray(t.log_time_ns))
        )
    if names is not None:
        missing = sorted(set(names) - {t.name for t in out})
        if missing:
            from ..bag.errors import BagError

            info = bag.bag_info or {}
            known = sorted(
                t['topic_metadata']['name'] for t in info.get('topics_with_message_count', [])
            )
            raise BagError(
                path,
                'has no topic '
                + ', '.join(missing)
                + ('; it has ' + ', '.join(known) if known else ''),
            )
    return out


@contextlib.contextmanager
def prompt_acknowledgements(period_s: float = HEARTBEAT_PERIOD_S) -> Iterator[bool]:
    """Give the Fast DDS writers created inside a heartbeat period of ``period_s``.

    A Fast DDS profile file whose default data writer has that period is named in the
    environment for the duration of the block; Fast DDS reads it when this process creates its
    first participant, so enter the block before ``rclpy.init``. A profile file the user named
    is left alone (then the block does nothing). Yields whether the profile was installed.

    Notes
    -----
    Readers acknowledge in answer to heartbeats (RTPS 8.4.15); Fast DDS sends them every 3 s
    unless it piggybacks one on data, which for small messages is rare, so without this a
    sender that waits for acknowledgements waits seconds per window.
    """
    if any(os.environ.get(name) for name in _PROFILE_VARIABLES):
        yield False
        return
    nanosec = int(round(period_s * 1e9))
    text = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
        '  <data_writer profile_name="ude_piezo_replay" is_default_profile="true">\n'
        '    <times><heartbeatPeriod><sec>0</sec>'
        f'<nanosec>{nanosec}</nanosec></heartbeatPeriod></times>\n'
        '  </data_writer>\n'
        '</profiles>\n'
    )
    fd, path = tempfile.mkstemp(prefix='ude_piezo_replay_', suffix='.xml')
    try:
        with os.fdopen(fd, 'w') as handle:
            handle.write(text)
        for name in _PROFILE_VARIABLES:
            os.environ[name] = path
        yield True
    finally:
        for name in _PROFILE_VARIABLES:
            os.environ.pop(name, None)
        os.unlink(path)


@dataclass
class Delivery:
    """What one publisher sent and what its subscriptions confirmed.

    ``confirmed`` is the number of samples that ``wait_for_all_acked`` last vouched for (with at
    least one subscription matched); ``failure`` the reason the topic stopped early, if it did.
    """

    name: str
    total: int | None
    required: bool = True
    published: int = 0
    confirmed: int = 0
    blocked_since: float | None = None
    matched_at_start: int = 0
    matched_now: int = 0
    event_count: int = 0
    #: Matches ever made (the events' total_count) by the time the first sample may go out.
    baseline_total: int = 0
    total_seen: int = 0
    ever_matched: bool = False
    late_joins: int = 0
    first_late_after: int | None = None
    leaves: int = 0
    best_effort: int = 0
    incompatible: int = 0
    incompatible_policies: set[str] = field(default_factory=set)
    failure: str | None = None

    @property
    def pending(self) -> int:
        """Samples published since the last confirmation."""
        return self.published - self.confirmed

    @property
    def all_published(self) -> bool:
        """Every sample of the topic went out (always true for /clock)."""
        return self.total is None or self.published >= self.total

    @property
    def settled(self) -> bool:
        """Nothing more will change: stopped, or everything published and answered for."""
        if self.failure is not None:
            return True
        if not self.all_published:
            return False
        return self.pending == 0 or self.matched_now == 0

    def problems(self) -> list[str]:
        """Why delivery of this topic is not confirmed (empty: it is)."""
        out = []
        if self.failure is not None:
            out.append(self.failure)
        if self.incompatible:
            out.append(
                f'{self.incompatible} subscription(s) with QoS incompatible with ours '
                '(RELIABLE, VOLATILE, KEEP_LAST) got nothing: '
                + ', '.join(sorted(self.incompatible_policies))
            )
        if not self.ever_matched:
            if self.failure is None:
                out.append('no subscription matched')
        else:
            if self.late_joins:
                out.append(
                    f'{self.late_joins} subscription(s) matched after the first '
                    f'{self.first_late_after} samples had gone out and missed them '
                    '(raise --min-subscribers to wait for them)'
                )
            if self.leaves:
                out.append(f'{self.leaves} subscription(s) left before acknowledging everything')
            if self.best_effort:
                out.append(
                    f'{self.best_effort} best-effort subscription(s): best effort '
                    'sends no acknowledgements, delivery to them is unconfirmed'
                )
            if self.failure is None and self.confirmed < self.published:
                out.append(
                    f'{self.published - self.confirmed} of {self.published} not acknowledged'
                )
        if self.total is not None and self.published < self.total and self.failure is None:
            out.append(f'{self.total - self.published} never published')
        return out

    def line(self) -> str:
        """One line: published count and whether all were acknowledged."""
        of = '' if self.total is None else f' of {self.total}'
        head = f'{self.name}: published {self.published}{of}'
        problems = self.problems()
        if not problems:
            return (
                f'{head}, all acknowledged by the {self.matched_at_start} reliable '
                'subscription(s) matched throughout'
            )
        if not self.required and not self.ever_matched:
            return f'{head}, no subscription (not required)'
        return f'{head}, NOT all delivered: ' + '; '.join(problems)

    @property
    def ok(self) -> bool:
        """Delivery confirmed, or not asked for (/clock that nobody subscribed)."""
        if not self.required and not self.ever_matched and self.failure is None:
            return True
        return not self.problems()


class ReplayNode(Node):
    """A replay node for ``topics`` (see the module docstring for modes and delivery).

    Parameters
    ----------
    topics
        What to publish, from :func:`topics_from_bag`.
    mode
        ``lockstep``, ``timed`` or ``fast``.
    rate
        Time scale of the timed mode (> 0).
    clock
        Also publish /clock (timed and fast modes).
    batch
        Messages per topic per executor turn in fast mode.
    min_subscribers
        Matched subscriptions per topic before the first message.
    ack_window
        Samples per topic sent beyond the last confirmed acknowledgement, 1 ..
        ``LOOP_QOS_DEPTH - 1``.
    ack_timeout_s
        How long a full window (or the end) may wait for acknowledgement before the topic
        stops with that reason.
    match_timeout_s
        How long to wait for ``min_subscribers`` (None: as long as it takes).
    node_name, **node_kwargs
        Passed to ``rclpy.node.Node`` (e.g. ``context``).

    Returns
    -------
    Node
        With ``deliveries`` (:class:`Delivery` per topic), ``finished``, ``ok``, ``exit_code``
        (0 delivered, 1 not), :meth:`report` and an ``on_finished`` hook.
    """

    def __init__(
        self,
        topics: list[ReplayTopic],
        mode: str = 'lockstep',
        rate: float = 1.0,
        clock: bool = False,
        batch: int = 200,
        min_subscribers: int = 1,
        node_name: str = 'bag_replay',
        ack_window: int = ACK_WINDOW,
        ack_timeout_s: float = 10.0,
        match_timeout_s: float | None = None,
        **node_kwargs: Any,
    ) -> None:
        if mode not in ('lockstep', 'timed', 'fast'):
            raise ValueError(f'mode = {mode!r}: must be lockstep, timed or fast')
        if mode == 'timed' and not rate > 0:
            raise ValueError(f'rate = {rate!r}: must be > 0')
        if mode == 'lockstep' and clock:
            raise ValueError(
                'clock: in lockstep /clock comes from the live plant; publishing it '
                'is for the timed and fast modes'
            )
        if not 1 <= ack_window < LOOP_QOS_DEPTH:
            raise ValueError(
                f'ack_window = {ack_window!r}: must be in 1..{LOOP_QOS_DEPTH - 1} '
                "(below the publishers' history depth)"
            )
        if not ack_timeout_s > 0:
            raise ValueError(f'ack_timeout_s = {ack_timeout_s!r}: must be > 0')
        if match_timeout_s is not None and not match_timeout_s > 0:
            raise ValueError(f'match_timeout_s = {match_timeout_s!r}: must be > 0')
        if min_subscribers < 0:
            raise ValueError(f'min_subscribers = {min_subscribers!r}: must be >= 0')
        no_wait = Duration(nanoseconds=0)
        super().__init__(node_name, **node_kwargs)
        self._mode, self._rate, self._clock_on, self._batch = mode, rate, clock, batch
        self._min_subscribers, self._ack_window = min_subscribers, ack_window
        self._ack_timeout_s, self._match_timeout_s = ack_timeout_s, match_timeout_s
        self._no_wait = no_wait
        qos = loop_qos()
        self.topics = topics
        self.deliveries = [Delivery(t.name, len(t.payloads)) for t in topics]
        self.pubs = [
            self._publisher(message_class(t.type_name), t.name, qos, d)
            for t, d in zip(topics, self.deliveries)
        ]
        self.next = [0] * len(topics)
        self.due = [len(t.payloads) if self._mode == 'fast' else 0 for t in topics]
        self.published = {t.name: 0 for t in topics}
        self.finished = False
        self.exit_code = 0
        self.on_finished: Any = None
        self.started = False
        self.max_lag_s = 0.0
        self.first_publish_s: float | None = None
        self.done_s: float | None = None
        self._created_s = time.monotonic()
        self._clock_delivery: Delivery | None = None
        self._clock_pub = None
        self._clock_last: int | None = None
        if self._clock_on:
            self._clock_delivery = Delivery('/clock', None, required=False)
            self._clock_pub = self._publisher(Clock, '/clock', qos, self._clock_delivery)
        self._t0_log = min((int(t.log_time_ns[0]) for t in topics if t.payloads), default=0)
        if self._mode == 'lockstep':
            self._sub = self.create_subscription(Clock, '/clock', self._on_clock, qos)
        self._timer = self.create_timer(0.001, self._on_timer)
        self._wall0: int | None = None
        self._enough_since: float | None = None

    # -- publishers and what their subscriptions say ----------------------------------

    def _publisher(self, msg_type: Any, name: str, qos: Any, d: Delivery) -> Any:
        callbacks = PublisherEventCallbacks(
            matched=lambda info: self._on_matched(d, info),
            incompatible_qos=lambda info: self._on_incompatible(d, info),
        )
        return self.create_publisher(msg_type, name, qos, event_callbacks=callbacks)

    def _on_matched(self, d: Delivery, info: Any) -> None:
        was_settled = d.settled
        d.matched_now = d.event_count = info.current_count
        d.total_seen = info.total_count
        if info.current_count > 0:
            d.ever_matched = True
        if not self.started or self.finished:
            return
        # Since the previous event: `joined` new matches, of which some may have left again.
        joined = info.total_count_change
        left = joined - info.current_count_change
        if d.published == 0:
            d.matched_at_start = info.current_count  # nothing missed yet
            d.baseline_total = max(d.baseline_total, info.total_count)
            return
        # Late: matches beyond those made before the first sample. Counted from the totals,
        # not from this event's change: the event of a match made before the start can
        # arrive after it (a loaded machine), and is no late join.
        joined = max(0, info.total_count - d.baseline_total - d.late_joins)
        if joined > 0:
            d.late_joins += joined
            if d.first_late_after is None:
                d.first_late_after = d.published
            self.get_logger().warning(
                f'{d.name}: a subscription matched after {d.published} samples had '
                'gone out; it missed them'
            )
        if left > 0 and not was_settled:
            d.leaves += left
            self.get_logger().warning(
                f'{d.name}: a subscription left after {d.published} samples had gone out '
                f'({d.confirmed} confirmed)'
            )

    def _on_incompatible(self, d: Delivery, info: Any) -> None:
        from rclpy.qos import qos_policy_name_from_kind

        policy = qos_policy_name_from_kind(info.last_policy_kind)
        d.incompatible = max(d.incompatible, info.total_count)
        d.incompatible_policies.add(policy)
        self.get_logger().warning(
            f'{d.name}: a subscription requests QoS incompatible '
            f'with ours ({policy}); it will not match'
        )

    def _count_best_effort(self, d: Delivery, pub: Any) -> None:
        infos = self.get_subscriptions_info_by_topic(pub.topic_name)
        n = sum(1 for i in infos if i.qos_profile.reliability == QoSReliabilityPolicy.BEST_EFFORT)
        d.best_effort = max(d.best_effort, n)

    def _all(self) -> list[tuple[Delivery, Any]]:
        pairs = list(zip(self.deliveries, self.pubs))
        if self._clock_delivery is not None:
            pairs.append((self._clock_delivery, self._clock_pub))
        return pairs

    # -- pacing ----------------------------------------------------------------------

    def _ready(self) -> bool:
        if not self.started:
            now = time.monotonic()
            counts = [p.get_subscription_count() for p in self.pubs]
            enough = all(n >= self._min_subscribers for n in counts)
            if enough and self._enough_since is None:
                self._enough_since = now
            elif not enough:
                self._enough_since = None
            since = now if self._enough_since is None else self._enough_since
            # Start once the matched events have caught up with the counts, so that a
            # match made before the first sample is not taken for a late one (at most
            # 1 s: an RMW without matched events must not hang the replay).
            caught_up = all(
                d.event_count == pub.get_subscription_count() for d, pub in self._all()
            )
            self.started = enough and (caught_up or now - since > 1.0)
            if self.started:
                for d, pub in self._all():
                    d.matched_at_start = d.matched_now = pub.get_subscription_count()
                    d.ever_matched = d.matched_at_start > 0
                    # Matches present now whose events have not arrived yet are no late
                    # joins either.
                    pending = max(0, d.matched_at_start - d.event_count)
                    d.baseline_total = d.total_seen + pending
                    self._count_best_effort(d, pub)
            elif (
                self._match_timeout_s is not None
                and time.monotonic() - self._created_s > self._match_timeout_s
            ):
                for d, pub in zip(self.deliveries, self.pubs):
                    n = pub.get_subscription_count()
                    d.matched_now = n
                    d.ever_matched = n > 0
                    d.failure = (
                        f'only {n} of the {self._min_subscribers} subscription(s) asked '
                        f'for matched within {self._match_timeout_s:g} s; nothing sent'
                        if n < self._min_subscribers
                        else 'nothing sent (another topic lacked subscriptions)'
                    )
                self._finish()
        return self.started

    def _poll(self, d: Delivery, pub: Any) -> None:
        """Confirm what was sent if every matched reliable subscription acknowledged it."""
        if d.pending == 0 or not pub.wait_for_all_acked(self._no_wait):
            return
        # An empty graph also answers yes: that confirms nothing (and blocks nothing).
        d.matched_now = pub.get_subscription_count()
        if d.matched_now > 0:
            d.confirmed = d.published
        d.blocked_since = None

    def _wait(self, d: Delivery) -> None:
        """The window is shut (or the end reached) without acknowledgement: time it."""
        now = time.monotonic()
        if d.blocked_since is None:
            d.blocked_since = now
        elif now - d.blocked_since > self._ack_timeout_s:
            d.failure = (
                f'no acknowledgement of the last {d.pending} of {d.published} '
                f'samples within {self._ack_timeout_s:g} s (a subscription stalled?); '
                'stopped'
            )

    def _room(self, d: Delivery, pub: Any, want: int) -> int:
        """How many of ``want`` samples may go out now."""
        if want <= 0 or d.failure is not None:
            return 0
        if d.pending + want <= self._ack_window:
            return want
        self._poll(d, pub)
        if d.matched_now == 0:
            return want  # nobody to overwrite for (reported as not delivered)
        if d.pending + want <= self._ack_window:
            return want
        self._wait(d)
        return max(0, self._ack_window - d.pending)

    def _emit(self, i: int, limit: int | None) -> None:
        t = self.topics[i]
        d = self.deliveries[i]
        pub = self.pubs[i]
        j = self.next[i]
        want = self.due[i] - j
        if limit is not None:
            want = min(want, limit)
        n = self._room(d, pub, want)
        if n and self.first_publish_s is None:
            self.first_publish_s = time.monotonic()
        for k in range(j, j + n):
            pub.publish(t.payloads[k])
        self.next[i] = j + n
        d.published += n
        self.published[t.name] += n

    def _emit_clock(self, t_ns: int) -> None:
        d = self._clock_delivery
        if d is None or t_ns == self._clock_last:
            return
        if self._room(d, self._clock_pub, 1):
            assert self._clock_pub is not None
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(max(0, t_ns - self._t0_log), 10**9)
            self._clock_pub.publish(msg)
            self._clock_last = t_ns
            d.published += 1

    def _settle(self) -> None:
        """After the last sample: wait (each turn) for the final acknowledgement."""
        for d, pub in self._all():
            if d.all_published and d.failure is None and d.pending > 0:
                self._poll(d, pub)
                if d.pending > 0 and d.matched_now > 0:
                    self._wait(d)
        if all(d.settled for d, _ in self._all()):
            for d, pub in self._all():
                d.matched_now = pub.get_subscription_count()
                self._count_best_effort(d, pub)
            self._finish()

    def _finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.done_s = time.monotonic()
            self.exit_code = 0 if self.ok else 1
            if self.on_finished is not None:
                self.on_finished()

    # -- the modes -----------------------------------------------------------------

    def _on_clock(self, msg: Any) -> None:
        if self.finished or not self._ready():
            return
        t = self._t0_log + msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        for i, topic in enumerate(self.topics):
            self.due[i] = max(
                self.due[i], int(np.searchsorted(topic.log_time_ns, t, side='right'))
            )
            self._emit(i, None)

    def _on_timer(self) -> None:
        if self.finished or not self._ready():
            return
        for d, pub in self._all():
            if d.failure is None:
                self._poll(d, pub)  # keeps `confirmed` current for the report
        if self._mode == 'fast':
            for i in range(len(self.topics)):
                self._emit(i, self._batch)
            if self._clock_pub is not None:
                self._emit_clock(
                    max(
                        (
                            int(t.log_time_ns[self.next[i] - 1])
                            for i, t in enumerate(self.topics)
                            if self.next[i] > 0
                        ),
                        default=self._t0_log,
                    )
                )
        elif self._mode == 'timed':
            now = self.get_clock().now().nanoseconds
            if self._wall0 is None:
                self._wall0 = now
            upto = self._t0_log + int((now - self._wall0) * self._rate)
            if self._clock_pub is not None:
                self._emit_clock(upto)
            for i, topic in enumerate(self.topics):
                self.due[i] = int(np.searchsorted(topic.log_time_ns, upto, side='right'))
                self._emit(i, None)
                if self.next[i] < self.due[i]:
                    lag = (upto - int(topic.log_time_ns[self.next[i]])) / self._rate * 1e-9
                    self.max_lag_s = max(self.max_lag_s, lag)
        else:
            for i in range(len(self.topics)):
                self._emit(i, None)
        if all(d.all_published or d.failure is not None for d in self.deliveries):
            self._settle()

    # -- the answer ------------------------------------------------------------------

    @property
    def ok(self) -> bool:
        """Every required topic delivered, as far as acknowledgements can tell."""
        return self.finished and all(d.ok for d, _ in self._all())

    def report(self) -> list[str]:
        """Per topic one line (published, acknowledged or why not), then the timing."""
        lines = [d.line() for d, _ in self._all()]
        if self.first_publish_s is not None and self.done_s is not None:
            n = sum(d.published for d in self.deliveries)
            span = max(self.done_s - self.first_publish_s, 1e-9)
            lines.append(
                f'{n} messages in {span:.3f} s from the first sent to the end '
                f'({n / span:.0f} msg/s)'
            )
        if self._mode == 'timed' and self.max_lag_s > 0.002:
            lines.append(
                f'ran up to {self.max_lag_s * 1e3:.1f} ms behind the recorded '
                f'times (x{self._rate:g}) while waiting for acknowledgements'
            )
        return lines

    def final_report(self, stream: Any = None) -> None:
        """Write :meth:`report` (default: standard output)."""
        out = sys.stdout if stream is None else stream
        for line in self.report():
            out.write(f'{line}\n')
        out.flush()


#: The factory the graph runners and the tests call (the class itself).
make_node = ReplayNode
