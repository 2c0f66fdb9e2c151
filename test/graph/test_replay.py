"""Replay: recorded messages drive a live graph, arrive complete, or the command says they did not.

A recorded reference drives a live controller + plant; a bag replays into a bag; every message
reaches a subscriber written here with plain rclpy, or ``ude-piezo replay`` says it did not.

The delivery tests run the installed ``ude-piezo replay`` as a child process, so that its exit
path (the moment the writer's unacknowledged samples would die with it) is part of the test.
Expected payloads come from rosbags' reader, not from ours.
"""

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ude_piezo_control.bag.cdr import FLOAT64, typestore
from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.bag.writer import BagWriter
from ude_piezo_control.config import build_config
from ude_piezo_control.nodes import replay_node
from ude_piezo_control.nodes.experiment import experiment_run
from ude_piezo_control.nodes.graph import InProcessGraph, node_parameters

DURATION = 0.02  # 2000 samples
N_SAMPLES = 20000
START_NS = 1_700_000_000_000_000_000
# Names no loop graph uses: a graph of another test run that shares the domain cannot match.
REFERENCE = '/replay_test/reference'
DISPLACEMENT = '/replay_test/displacement'
#: Lockstep bags hold sample 0, then the rest after this gap: /clock ticks of a foreign plant
#: (simulated seconds from 0) can make only sample 0 due.
GAP_NS = 10**6 * 10**9
UDE_PIEZO = Path(sys.executable).with_name('ude-piezo')


@pytest.fixture
def recorded(tmp_path, domain_id):
    cfg = build_config(frequency_hz=1100.0)
    bag = tmp_path / 'original'
    metrics = experiment_run(cfg, DURATION, bag_dir=str(bag), domain_id=domain_id)
    return cfg, bag, metrics


def attach(g, node):
    g.executor.add_node(node)
    g.nodes.append(node)


def test_recorded_reference_drives_live_controller_and_plant(recorded, domain_id):
    cfg, bag, _ = recorded
    params = node_parameters(cfg, DURATION, 'lockstep', True, True)
    # No reference generator: /clock goes to the replay and the recorder.
    params['piezo_plant']['min_clock_subscribers'] = 2
    with InProcessGraph(
        params, domain_id=domain_id, nodes=('recorder', 'controller', 'plant')
    ) as g:
        replay = replay_node.make_node(
            replay_node.topics_from_bag(str(bag), ['/reference']),
            mode='lockstep',
            min_subscribers=2,
            context=g.context,
        )
        attach(g, replay)
        g.run_until_finished(60.0)
        c = g.recorder.counts
        g.spin_until(
            lambda: (
                min(c[t] for t in ('/reference', '/displacement', '/voltage')) >= 2000
                and c['/ude_controller/diagnostics'] >= 2
            ),  # the second block: once the loop idles
            5.0,
        )
        live = g.recorder.payloads
        original = read_bag(str(bag), keep_payloads=True)
        for topic in ('/reference', '/displacement', '/voltage', '/ude_controller/diagnostics'):
            assert live[topic] == list(original.topics[topic].payloads), topic
        assert replay.published['/reference'] == 2000
        assert g.spin_until(lambda: replay.finished, 30.0)
        assert replay.ok, replay.report()


def test_bag_replayed_into_recorder_gives_identical_messages(recorded, domain_id):
    _, bag, _ = recorded
    original = read_bag(str(bag), keep_payloads=True)
    topics = replay_node.topics_from_bag(str(bag), list(original.topics))
    with InProcessGraph({}, domain_id=domain_id, nodes=('recorder',)) as g:
        replay = replay_node.make_node(topics, mode='fast', min_subscribers=1, context=g.context)
        attach(g, replay)
        assert g.spin_until(lambda: replay.finished, 60.0)
        assert replay.ok, replay.report()
        assert g.spin_until(
            lambda: all(g.recorder.counts[t] >= original.topics[t].count for t in original.topics),
            10.0,
        )
        for topic, data in original.topics.items():
            assert g.recorder.payloads[topic] == list(data.payloads), topic
            # Every sample; the diagnostics in two blocks of 1000.
            assert data.count == (2 if topic == '/ude_controller/diagnostics' else 2000)


def test_unknown_topic_is_refused(recorded):
    _, bag, _ = recorded
    from ude_piezo_control.bag.errors import BagError

    with pytest.raises(BagError, match='no topic /nonexistent'):
        replay_node.topics_from_bag(str(bag), ['/nonexistent'])


# -- delivery to subscribers written here ---------------------------------------------------------


def value(k):
    """Distinct values whose order a subscriber cannot get right by accident."""
    return 1e-6 * np.sin(0.003 * k) + k * 1e-12


def write_foreign_bag(path, n=N_SAMPLES, period_ns=10_000):
    """REFERENCE as rosbags' own Writer writes it (100 kHz)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(REFERENCE, 'std_msgs/msg/Float64', typestore=store)
        for k in range(n):
            writer.write(
                conn,
                START_NS + k * period_ns,
                store.serialize_cdr(float64(data=value(k)), conn.msgtype),
            )
    return path


def write_our_bag(
    path, n=N_SAMPLES, period_ns=10_000, topics=(REFERENCE, DISPLACEMENT), gap_ns=0, last_gap_ns=0
):
    """Float64 topics written by our BagWriter, one message per topic per sample.

    ``gap_ns`` is added to the log times of all samples but the first, ``last_gap_ns`` to the
    last one's.
    """
    store = typestore()
    with BagWriter(path) as bag:
        for name in topics:
            bag.add_topic(name, 'std_msgs/msg/Float64')
        for k in range(n):
            t = (
                START_NS
                + k * period_ns
                + (gap_ns if k else 0)
                + (last_gap_ns if k == n - 1 else 0)
            )
            for j, name in enumerate(topics):
                y = store.serialize_cdr(store.types[FLOAT64](data=value(k) + j), FLOAT64)
                bag.write(name, bytes(y), t, t)
    return path


def rosbags_payloads(path):
    """{topic: [raw CDR bytes]} in log-time order, read by rosbags."""
    from rosbags.rosbag2 import Reader

    out = {}
    with Reader(path) as reader:
        for conn, _t, raw in reader.messages():
            out.setdefault(conn.topic, []).append(bytes(raw))
    return out


def outside_qos(reliable=True):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
        depth=10000,
    )


class Outside:
    """A plain rclpy node in its own context: raw subscriptions that keep every payload."""

    def __init__(self, domain, executor='single'):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.experimental import EventsExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('outside_subscriber', context=self.context)
        self.received = {}
        self.times = {}
        self.subs = {}
        self.executor = (
            EventsExecutor(context=self.context)
            if executor == 'events'
            else SingleThreadedExecutor(context=self.context)
        )
        self.executor.add_node(self.node)

    def subscribe(self, topic=REFERENCE, key=None, reliable=True):
        from std_msgs.msg import Float64

        key = key or topic
        self.received[key] = []
        self.times[key] = []

        def take(raw):
            self.received[key].append(bytes(raw))
            self.times[key].append(time.perf_counter())

        self.subs[key] = self.node.create_subscription(
            Float64, topic, take, outside_qos(reliable), raw=True
        )
        return self.subs[key]

    def unsubscribe(self, key):
        self.node.destroy_subscription(self.subs.pop(key))

    def spin(self, seconds=0.02):
        self.executor.spin_once(timeout_sec=seconds)

    def spin_until(self, predicate, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.spin(0.02)
        return True

    def close(self):
        # The executor first: a node still added to an EventsExecutor keeps its DDS endpoints
        # after destroy_node (found alive minutes later: this node's best-effort /reference
        # publisher met test_loopback's graph in the same domain).
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Lines:
    """A child's text stream read on a thread, so that a test can wait for a line."""

    def __init__(self, stream):
        self.lines = []
        self._queue = queue.Queue()
        self._closed = False
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            self._queue.put(line)
        self._queue.put(None)

    def _drain(self, timeout_s):
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            if item is None:
                self._closed = True
            else:
                self.lines.append(item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return

    def wait_for(self, pattern, timeout_s, between=None):
        """Wait until a line matches ``pattern``, calling ``between()`` meanwhile."""
        deadline = time.monotonic() + timeout_s
        while not any(re.search(pattern, line) for line in self.lines):
            if self._closed or time.monotonic() > deadline:
                return False
            if between is not None:
                between()
            self._drain(0.0 if between is not None else 0.05)
        return True

    def wait_closed(self, timeout_s):
        """Wait until the child closed the stream (everything it wrote has been read)."""
        deadline = time.monotonic() + timeout_s
        while not self._closed and time.monotonic() < deadline:
            self._drain(0.05)
        return self._closed

    def text(self):
        self._drain(0.0)
        return ''.join(self.lines)


class Child:
    """A child process whose standard output and error are read on threads."""

    def __init__(self, cmd, env=None):
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        self.out = Lines(self.proc.stdout)
        self.err = Lines(self.proc.stderr)

    def wait(self, timeout_s, between=None):
        """Exit status, calling ``between()`` while it runs; fails the test past the deadline."""
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None:
            left = deadline - time.monotonic()
            if left <= 0:
                self.close()
                pytest.fail(
                    f'{self.proc.args[:3]} still running after {timeout_s} s; '
                    f'stdout: {self.out.text()} stderr: {self.err.text()}'
                )
            if between is not None:
                between()
            else:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=left)
        self.out.wait_closed(5.0)
        self.err.wait_closed(5.0)
        return self.proc.returncode

    def close(self):
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            self.proc.kill()
        self.proc.wait(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def replay_cli(bag, domain, *args):
    """``ude-piezo replay BAG ...`` as the user runs it (the installed command)."""
    assert UDE_PIEZO.exists(), f'{UDE_PIEZO} missing: install the package (make test does)'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    return Child([str(UDE_PIEZO), 'replay', str(bag), '--domain-id', str(domain), *args], env)


def assert_complete(sub, expected, replay):
    """Every expected payload arrived once, in order, bytes equal."""
    for topic, payloads in expected.items():
        got = sub.received[topic]
        assert len(got) == len(payloads), (topic, len(got), replay.out.text())
        assert got == payloads, topic  # same bytes, same order


@pytest.mark.parametrize('bag_kind, executor', [('foreign', 'single'), ('ours', 'events')])
def test_fast_replay_reaches_a_reliable_subscriber_complete(
    tmp_path, domain_id, bag_kind, executor
):
    bag = (
        write_foreign_bag(tmp_path / 'foreign')
        if bag_kind == 'foreign'
        else write_our_bag(tmp_path / 'ours')
    )
    expected = rosbags_payloads(bag)
    assert all(len(p) == N_SAMPLES for p in expected.values())
    with Outside(domain_id, executor) as sub:
        for topic in expected:
            sub.subscribe(topic)
        with replay_cli(bag, domain_id, '--rate', '0') as replay:
            status = replay.wait(180.0, between=sub.spin)
            # Acknowledged means held by the subscriber's DDS reader: all of it is takeable
            # after the replay has gone.
            sub.spin_until(lambda: all(len(sub.received[t]) >= N_SAMPLES for t in expected), 30.0)
            assert status == 0, replay.out.text() + replay.err.text()
            assert_complete(sub, expected, replay)
            for topic in expected:
                assert (
                    f'{topic}: published {N_SAMPLES} of {N_SAMPLES}, all acknowledged by '
                    'the 1 reliable subscription(s)'
                ) in replay.out.text()


def test_timed_replay_follows_the_recorded_times_and_delivers_everything(tmp_path, domain_id):
    # The case: 100 kHz as recorded (--rate 1), 20000 samples per topic in 0.2 s,
    # and a last sample 1 s after the others, which a timed replay must hold back.
    pause_ns = 10**9
    bag = write_our_bag(tmp_path / 'ours', last_gap_ns=pause_ns)
    expected = rosbags_payloads(bag)
    with Outside(domain_id, 'events') as sub:
        for topic in expected:
            sub.subscribe(topic)
        with replay_cli(bag, domain_id, '--rate', '1') as replay:
            status = replay.wait(180.0, between=sub.spin)
            sub.spin_until(lambda: all(len(sub.received[t]) >= N_SAMPLES for t in expected), 30.0)
            assert status == 0, replay.out.text() + replay.err.text()
            assert_complete(sub, expected, replay)
    due_s = ((N_SAMPLES - 1) * 10_000 + pause_ns) * 1e-9
    for topic in expected:
        # Never early (the 1 ms timer may send up to 1 ms ahead; 1 ms more for scheduling).
        span = sub.times[topic][-1] - sub.times[topic][0]
        assert span >= due_s - 0.002, (topic, span, due_s)


@pytest.mark.parametrize(
    'args, says',
    [
        (
            ('--min-subscribers', '0'),
            'published 2000 of 2000, NOT all delivered: no subscription matched',
        ),
        (
            ('--match-timeout', '0.5'),
            r'published 0 of 2000, NOT all delivered: only 0 of the 1 '
            r'subscription\(s\) asked for matched within 0\.5 s',
        ),
    ],
    ids=['nobody-matched', 'match-timeout'],
)
def test_nobody_to_acknowledge_gives_exit_status_1(tmp_path, domain_id, args, says):
    bag = write_foreign_bag(tmp_path / 'foreign', n=2000)
    with replay_cli(bag, domain_id, '--rate', '0', *args) as replay:
        status = replay.wait(60.0)
    assert status == 1, replay.out.text() + replay.err.text()
    assert re.search(f'^{REFERENCE}: {says}', replay.out.text(), re.M), replay.out.text()
    assert f'ude-piezo replay: delivery not confirmed for {REFERENCE}' in replay.err.text()
    assert 'Traceback' not in replay.err.text()


STOPPABLE_SUBSCRIBER = """
import sys, time
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

ctx = Context()
rclpy.init(context=ctx, domain_id=int(sys.argv[1]))
node = rclpy.create_node('stoppable_subscriber', context=ctx)
count = [0]

def take(msg):
    count[0] += 1
    if count[0] == 1:
        print('first', flush=True)

node.create_subscription(Float64, sys.argv[2], take, QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST, depth=10000))
executor = SingleThreadedExecutor(context=ctx)
executor.add_node(node)
deadline = time.monotonic() + 120
while time.monotonic() < deadline:
    executor.spin_once(timeout_sec=0.1)
"""


class ClockDriver:
    """Plays the live plant of a lockstep replay: publishes /clock ticks (plain rclpy)."""

    def __init__(self, outside):
        from rosgraph_msgs.msg import Clock

        self._clock = Clock
        self.pub = outside.node.create_publisher(Clock, '/clock', outside_qos())

    def tick(self, t_ns):
        msg = self._clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
        self.pub.publish(msg)


def test_stalled_subscriber_gives_ack_timeout_in_lockstep(tmp_path, domain_id):
    n = 100
    bag = write_our_bag(tmp_path / 'ours', n=n, topics=(REFERENCE,), gap_ns=GAP_NS)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    with (
        Outside(domain_id) as outside,
        Child(
            [sys.executable, '-c', STOPPABLE_SUBSCRIBER, str(domain_id), REFERENCE], env
        ) as stalled,
    ):
        clock = ClockDriver(outside)
        with replay_cli(bag, domain_id, '--lockstep', '--ack-timeout', '1') as replay:
            # Tick 0 until the subscriber has sample 0: the replay is running and matched.
            assert stalled.out.wait_for(
                '^first', 60.0, between=lambda: (clock.tick(0), outside.spin(0.05))
            ), replay.err.text() + stalled.err.text()
            os.kill(stalled.proc.pid, signal.SIGSTOP)  # its DDS threads stop acknowledging
            clock.tick(GAP_NS + (n - 1) * 10_000)  # the rest of the samples are due
            status = replay.wait(60.0, between=outside.spin)
    out = replay.out.text()
    assert status == 1, out + replay.err.text()
    assert re.search(
        rf'{REFERENCE}: published {n} of {n}, NOT all delivered: no '
        rf'acknowledgement of the last (99|100) of {n} samples within 1 s',
        out,
    ), out
    assert f'delivery not confirmed for {REFERENCE}' in replay.err.text()


def test_late_and_leaving_subscriptions_are_reported(tmp_path, domain_id):
    n = 100
    bag = write_our_bag(tmp_path / 'ours', n=n, topics=(REFERENCE,), gap_ns=GAP_NS)
    expected = rosbags_payloads(bag)[REFERENCE]
    with Outside(domain_id) as sub:
        clock = ClockDriver(sub)
        sub.subscribe(REFERENCE, 'stays')
        sub.subscribe(REFERENCE, 'leaves')
        with replay_cli(bag, domain_id, '--lockstep', '--min-subscribers', '2') as replay:
            assert sub.spin_until(
                lambda: (
                    (clock.tick(0) or True)
                    and len(sub.received['stays'])
                    and len(sub.received['leaves'])
                ),
                60.0,
            )
            sub.unsubscribe('leaves')
            assert replay.err.wait_for(
                'a subscription left after 1 samples', 30.0, between=sub.spin
            )
            late = sub.subscribe(REFERENCE, 'late')
            assert replay.err.wait_for(
                'a subscription matched after 1 samples', 30.0, between=sub.spin
            )
            assert sub.spin_until(lambda: late.get_publisher_count() == 1, 30.0)
            clock.tick(GAP_NS + (n - 1) * 10_000)
            status = replay.wait(60.0, between=sub.spin)
            sub.spin_until(
                lambda: len(sub.received['stays']) >= n and len(sub.received['late']) >= n - 1,
                10.0,
            )
    out = replay.out.text()
    assert status == 1, out + replay.err.text()
    assert sub.received['stays'] == expected
    assert sub.received['late'] == expected[1:]
    assert '1 subscription(s) matched after the first 1 samples had gone out' in out, out
    assert '1 subscription(s) left before acknowledging everything' in out, out


def test_best_effort_subscription_is_not_claimed_delivered(tmp_path, domain_id):
    bag = write_foreign_bag(tmp_path / 'foreign', n=2000)
    with Outside(domain_id, 'events') as sub:
        sub.subscribe(REFERENCE, reliable=False)
        with replay_cli(bag, domain_id, '--rate', '0') as replay:
            status = replay.wait(60.0, between=sub.spin)
    out = replay.out.text()
    assert status == 1, out + replay.err.text()
    assert (
        f'{REFERENCE}: published 2000 of 2000, NOT all delivered: 1 best-effort '
        'subscription(s): best effort sends no acknowledgements'
    ) in out, out
