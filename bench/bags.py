#!/usr/bin/env python3
"""Bag throughput: our recorder and bag reader next to mcap-ros2-support, measured in one run.

Three comparisons, each implementation timed in this process on the same data, and a summary
table with ours / baseline ratios at the end (for rates: ours / baseline, >1 = ours faster;
for times: baseline / ours, >1 = ours faster). The signals are those of an offline
``simulate`` of the default configuration (100 kHz, 1100 Hz sine), one message per loop topic
per sample: ``/clock`` (rosgraph_msgs/Clock, t_k = k T_s) and six std_msgs/Float64 topics.

1. Recorder throughput, messages/s.

   (a) End to end through ROS, one process, one ``Context``, one ``EventsExecutor``: a publisher
       node publishes pre-serialised CDR bytes (``publish(bytes)``) on the 7 loop topics with
       ``loop_qos()``, sample by sample, in bursts of at most ``--burst`` samples per topic; after
       each burst the executor is spun until the recorder has received everything published,
       so no KEEP_LAST queue overflows. Recorded counts (the recorder's and the finished file's)
       must equal the published ones. The clock runs from the first publish to the closed
       file. Recorders:

       - ours: ``recorder_node.make_node(writer=BagWriter(...), keep=False)`` (raw
         subscriptions, payload bytes into ``BagWriter.write``);
       - baseline: a node with the same topics, QoS and lockstep log times whose subscriptions
         are *not* raw: rclpy deserialises each message into its Python class, and the callback
         hands it to ``mcap_ros2.writer.Writer.write_message``, which serialises it again
         (no compression, 768 KiB chunks, as rosbag2 and our writer; CRCs on);
       - context: a raw-subscription node that only counts (the harness's ceiling).

   (b) The write path alone: ``BagWriter.write`` of pre-serialised payloads vs
       ``mcap_ros2.writer.Writer.write_message`` of pre-built message objects (rclpy's
       std_msgs/Float64 and rosgraph_msgs/Clock), the same values and times, 7 topics
       interleaved sample by sample, including ``close`` / ``finish``.

2. Analysis time of an ``ude-piezo experiment``-style bag of ``--samples`` samples of each of
   the 7 loop topics (run info of ``node_parameters``, channels with the recorder's QoS, messages
   interleaved sample by sample with lockstep log times), written with ``BagWriter``:
   ``ude_piezo_control.analysis.bagrun.analyze(path)`` (which reads the 6 Float64 loop topics)
   vs ``mcap_ros2.reader.read_ros2_messages`` over the same file decoding every message (all 7
   topics) and collecting the values of each topic into a numpy array. Both are warmed up on
   a small bag first; the decoded arrays are checked against the simulated signals.

Bag size: the full 1e6 samples (7e6 messages, 394 MiB; ``--samples 1000000``) make the
baseline decoder alone take about 130 s on the 2-core machine this was written on (ours: about
48 s), and the whole script over 4 minutes; the default is therefore ``--samples 500000``
(3.5e6 messages, 5 s of simulated time), with ``--ros-samples 30000`` and ``--write-samples
100000``, which keeps the whole script under 3 minutes there. The sizes used are printed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

# Discovery must stay on loopback (DESIGN.md 1); set before rclpy is imported anywhere.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

import numpy as np  # noqa: E402

CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
FLOAT64_TYPE = 'std_msgs/msg/Float64'
CHUNK_SIZE = 768 * 1024  # rosbag2's default and BagWriter's
#: Loop topic -> SimulationResult field, in the order one lockstep sample publishes them.
SIGNAL_OF = {
    '/clock': None,
    '/displacement': 'measurement_m',
    '/reference': 'reference_m',
    '/voltage': 'command_v',
    '/ude_controller/reference_model': 'reference_model_m',
    '/ude_controller/tracking_error': 'tracking_error_m',
    '/ude_controller/disturbance_estimate': 'disturbance_estimate',
}


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
class Signals:
    """The loop topics' values, times and CDR payloads for ``steps`` samples."""

    def __init__(self, steps: int) -> None:
        from ude_piezo_control.config import build_config
        from ude_piezo_control.core.simulate import simulate
        from ude_piezo_control.nodes.recorder_node import DEFAULT_TOPICS
        from ude_piezo_control.runs import build_reference

        self.cfg = build_config('default', [], [], None)
        self.topics = tuple(DEFAULT_TOPICS)
        assert {t for t, _ in self.topics} == set(SIGNAL_OF)
        self.types = dict(self.topics)
        t0 = time.perf_counter()
        self.result = simulate(
            self.cfg.plant, self.cfg.controller, build_reference(self.cfg), steps=steps
        )
        self.sim_s = time.perf_counter() - t0
        self.steps = steps
        self.period_ns = round(self.cfg.sample_period_s * 1e9)
        self.times = np.arange(steps, dtype=np.int64) * self.period_ns
        self.order = list(SIGNAL_OF)  # publication order within a sample

    def values(self, topic: str) -> np.ndarray:
        """Float64 data of a topic (the clock: its time in ns)."""
        name = SIGNAL_OF[topic]
        return self.times if name is None else getattr(self.result, name)

    def payloads(self, n: int) -> dict[str, list[bytes]]:
        """CDR payloads of the first ``n`` samples of every topic."""
        from ude_piezo_control.bag.cdr import encode_clock_ns, encode_float64_many

        out = {}
        for topic in self.order:
            if SIGNAL_OF[topic] is None:
                out[topic] = [encode_clock_ns(int(t)) for t in self.times[:n]]
            else:
                out[topic] = encode_float64_many(self.values(topic)[:n])
        return out

    def messages(self, n: int) -> dict[str, list[Any]]:
        """rclpy message objects of the first ``n`` samples of every topic."""
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64

        out: dict[str, list[Any]] = {}
        for topic in self.order:
            if SIGNAL_OF[topic] is None:
                msgs = []
                for t in self.times[:n].tolist():
                    m = Clock()
                    m.clock.sec, m.clock.nanosec = divmod(t, 1_000_000_000)
                    msgs.append(m)
                out[topic] = msgs
            else:
                out[topic] = [Float64(data=v) for v in self.values(topic)[:n].tolist()]
        return out


def add_loop_topics(writer: Any, topics: tuple[tuple[str, str], ...]) -> None:
    """Register the loop topics as the recorder does (loop QoS, reliable)."""
    from ude_piezo_control.bag.qos import Qos
    from ude_piezo_control.nodes.common import LOOP_QOS_DEPTH

    for name, type_name in topics:
        writer.add_topic(name, type_name, Qos(depth=LOOP_QOS_DEPTH, reliability='reliable'))


class McapRos2Bag:
    """mcap-ros2-support's writer on one file, with a schema per loop type (the baseline)."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        from ude_piezo_control.bag.msgdefs import message_definition

        self.path = path
        self._file = open(path, 'wb')
        self.writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
        self.schemas = {
            t: self.writer.register_msgdef(t, message_definition(t))
            for t in (CLOCK_TYPE, FLOAT64_TYPE)
        }

    def close(self) -> None:
        self.writer.finish()
        self._file.close()


def file_counts(path: Path) -> dict[str, int]:
    """Messages per topic of a finished MCAP file, from its summary statistics."""
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None, path
    topic = {c.id: c.topic for c in summary.channels.values()}
    return {topic[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}


# --------------------------------------------------------------------------------------------
# 1a: end to end through ROS
# --------------------------------------------------------------------------------------------
class RosHarness:
    """One context, one EventsExecutor, a publisher node of the 7 loop topics."""

    def __init__(self, domain_id: int, topics: tuple[tuple[str, str], ...]) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.node import Node

        from ude_piezo_control.nodes.common import loop_qos
        from ude_piezo_control.nodes.recorder_node import message_class

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.topics = topics
        self.publisher_node = Node('bench_bag_publisher', context=self.context)
        self.publishers = {
            name: self.publisher_node.create_publisher(message_class(type_name), name, loop_qos())
            for name, type_name in topics
        }
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.publisher_node)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.perf_counter() + timeout_s
        while not predicate():
            if time.perf_counter() > deadline:
                raise RuntimeError(f'timed out after {timeout_s:g} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.01)

    def run(
        self,
        recorder: Any,
        payloads: dict[str, list[bytes]],
        order: list[str],
        burst: int,
        close: Callable[[], None],
    ) -> tuple[float, int]:
        """Publish every payload through ``recorder``; return (seconds, messages published).

        ``recorder`` has ``counts`` (topic -> received) and ``subscriptions_by_topic``.
        """
        self.executor.add_node(recorder)
        try:
            self.spin_until(
                lambda: (
                    all(p.get_subscription_count() == 1 for p in self.publishers.values())
                    and all(
                        s.get_publisher_count() >= 1
                        for s in recorder.subscriptions_by_topic.values()
                    )
                ),
                10.0,
                'the recorder to match every loop topic',
            )
            counts = recorder.counts
            fns = [self.publishers[t].publish for t in order]
            cols = [payloads[t] for t in order]
            n = len(cols[0])
            spin_once = self.executor.spin_once
            published = 0
            t0 = time.perf_counter()
            for start in range(0, n, burst):
                stop = min(n, start + burst)
                for k in range(start, stop):
                    for publish, col in zip(fns, cols):
                        publish(col[k])
                published += (stop - start) * len(fns)
                deadline = time.perf_counter() + 30.0
                while sum(counts.values()) < published:
                    if time.perf_counter() > deadline:
                        raise RuntimeError(
                            f'recorder stalled at {sum(counts.values())} of {published} messages'
                        )
                    spin_once(timeout_sec=0.01)
            close()
            elapsed = time.perf_counter() - t0
        finally:
            self.executor.remove_node(recorder)
            recorder.destroy_node()
        want = {t: n for t in order}
        if dict(recorder.counts) != want:
            raise RuntimeError(f'recorded {dict(recorder.counts)} != published {want}')
        return elapsed, published

    def close(self) -> None:
        self.publisher_node.destroy_node()
        self.context.try_shutdown()


def make_baseline_recorder(
    context: Any, topics: tuple[tuple[str, str], ...], bag: McapRos2Bag | None, node_name: str
) -> Any:
    """The baseline recorder: deserialised subscriptions into mcap_ros2's Writer.

    ``bag=None`` gives the counting-only ceiling node (raw subscriptions, no writer).
    """
    from rclpy.node import Node

    from ude_piezo_control.bag.cdr import decode_clock
    from ude_piezo_control.nodes.common import loop_qos
    from ude_piezo_control.nodes.recorder_node import message_class

    node = Node(node_name, context=context)
    node.counts = {name: 0 for name, _ in topics}
    node.now_ns = 0
    node.subscriptions_by_topic = {}
    qos = loop_qos()

    def callback(name: str, type_name: str) -> Callable[[Any], None]:
        counts = node.counts
        if bag is None:
            if type_name == CLOCK_TYPE:

                def cb(data: bytes) -> None:
                    sec, nsec = decode_clock(data)
                    node.now_ns = sec * 1_000_000_000 + nsec
                    counts[name] += 1
            else:

                def cb(data: bytes) -> None:
                    counts[name] += 1

            return cb
        write = bag.writer.write_message
        schema = bag.schemas[type_name]
        if type_name == CLOCK_TYPE:

            def cb(msg: Any) -> None:
                t = node.now_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
                counts[name] += 1
                write(name, schema, msg, t, t)
        else:

            def cb(msg: Any) -> None:
                t = node.now_ns
                counts[name] += 1
                write(name, schema, msg, t, t)

        return cb

    for name, type_name in topics:
        node.subscriptions_by_topic[name] = node.create_subscription(
            message_class(type_name), name, callback(name, type_name), qos, raw=bag is None
        )
    return node


def bench_ros(
    sig: Signals, n: int, burst: int, repeats: int, domain_id: int, tmp: Path
) -> dict[str, float]:
    """Messages/s of each recorder, best of ``repeats`` (the implementations alternate)."""
    from rclpy.parameter import Parameter

    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.nodes import recorder_node

    payloads = sig.payloads(n)
    harness = RosHarness(domain_id, sig.topics)
    best: dict[str, float] = {}
    try:
        for rep in range(repeats):
            for impl in ('ours', 'baseline', 'ceiling'):
                directory = tmp / f'ros-{impl}-{rep}'
                if impl == 'ours':
                    writer = BagWriter(directory)
                    rec = recorder_node.make_node(
                        writer=writer,
                        keep=False,
                        context=harness.context,
                        parameter_overrides=[Parameter('mode', value='lockstep')],
                    )
                    path, close = writer.path, writer.close
                elif impl == 'baseline':
                    directory.mkdir()
                    bag = McapRos2Bag(directory / 'baseline.mcap')
                    rec = make_baseline_recorder(
                        harness.context, sig.topics, bag, 'mcap_ros2_recorder'
                    )
                    path, close = bag.path, bag.close
                else:
                    rec = make_baseline_recorder(
                        harness.context, sig.topics, None, 'counting_recorder'
                    )
                    path, close = None, (lambda: None)
                elapsed, published = harness.run(rec, payloads, sig.order, burst, close)
                if path is not None:
                    got = file_counts(path)
                    if got != {t: n for t in sig.order}:
                        raise RuntimeError(
                            f'{impl}: the file holds {got}, {n} per topic published'
                        )
                    shutil.rmtree(directory)
                rate = published / elapsed
                print(
                    f'  [1a] {impl:8s} run {rep + 1}: {published} messages in {elapsed:6.2f} s '
                    f'= {rate:9.0f} msg/s (recorded == published'
                    + (', file counts checked)' if path is not None else ')'),
                    flush=True,
                )
                best[impl] = max(best.get(impl, 0.0), rate)
    finally:
        harness.close()
    return best


# --------------------------------------------------------------------------------------------
# 1b: the write path alone
# --------------------------------------------------------------------------------------------
def bench_write(sig: Signals, n: int, repeats: int, tmp: Path) -> dict[str, float]:
    """Messages/s of BagWriter.write vs mcap_ros2 Writer.write_message (best of ``repeats``)."""
    from ude_piezo_control.bag.writer import BagWriter

    order = sig.order
    times = sig.times[:n].tolist()
    payloads = sig.payloads(n)
    messages = sig.messages(n)
    pcols = [(t, payloads[t]) for t in order]
    best: dict[str, float] = {}
    total = n * len(order)
    for rep in range(repeats):
        # ours
        directory = tmp / f'write-ours-{rep}'
        t0 = time.perf_counter()
        writer = BagWriter(directory)
        add_loop_topics(writer, sig.topics)
        write = writer.write
        for k, t in enumerate(times):
            for topic, col in pcols:
                write(topic, col[k], t, t)
        writer.close()
        elapsed = time.perf_counter() - t0
        assert writer.counts == {t: n for t in order}, writer.counts
        shutil.rmtree(directory)
        best['ours'] = max(best.get('ours', 0.0), total / elapsed)
        print(
            f'  [1b] ours     run {rep + 1}: {total} messages in {elapsed:6.2f} s '
            f'= {total / elapsed:9.0f} msg/s',
            flush=True,
        )
        # baseline
        directory = tmp / f'write-baseline-{rep}'
        directory.mkdir()
        t0 = time.perf_counter()
        bag = McapRos2Bag(directory / 'baseline.mcap')
        mcols = [(t, bag.schemas[sig.types[t]], messages[t]) for t in order]
        write_message = bag.writer.write_message
        for k, t in enumerate(times):
            for topic, schema, col in mcols:
                write_message(topic, schema, col[k], t, t)
        bag.close()
        elapsed = time.perf_counter() - t0
        assert file_counts(bag.path) == {t: n for t in order}
        shutil.rmtree(directory)
        best['baseline'] = max(best.get('baseline', 0.0), total / elapsed)
        print(
            f'  [1b] baseline run {rep + 1}: {total} messages in {elapsed:6.2f} s '
            f'= {total / elapsed:9.0f} msg/s',
            flush=True,
        )
    return best


# --------------------------------------------------------------------------------------------
# 2: analysis of a recorded run
# --------------------------------------------------------------------------------------------
def write_experiment_bag(sig: Signals, n: int, directory: Path) -> Path:
    """A bag as ``ude-piezo experiment`` records it (lockstep), of the first ``n`` samples."""
    from ude_piezo_control import __version__
    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.nodes.graph import node_parameters
    from ude_piezo_control.runs import run_parameters

    duration = n * sig.cfg.sample_period_s
    payloads = sig.payloads(n)
    cols = [(t, payloads[t]) for t in sig.order]
    with BagWriter(directory) as writer:
        writer.write_run_info(
            run_parameters(sig.cfg, node_parameters(sig.cfg, duration, 'lockstep', True, True)),
            __version__,
        )
        add_loop_topics(writer, sig.topics)
        write = writer.write
        for k, t in enumerate(sig.times[:n].tolist()):
            for topic, col in cols:
                write(topic, col[k], t, t)
    del payloads, cols
    return writer.path


def baseline_decode(path: Path) -> dict[str, np.ndarray]:
    """Every message decoded by mcap-ros2-support, values collected per topic."""
    from mcap_ros2.reader import read_ros2_messages

    values: dict[str, list[Any]] = {}
    for m in read_ros2_messages(str(path)):
        msg = m.ros_msg
        topic = m.channel.topic
        col = values.get(topic)
        if col is None:
            col = values[topic] = []
        if m.schema.name == CLOCK_TYPE:
            col.append(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)
        else:
            col.append(msg.data)
    return {
        t: np.array(v, dtype=np.int64 if t == '/clock' else np.float64) for t, v in values.items()
    }


def bench_analysis(sig: Signals, n: int, tmp: Path) -> dict[str, Any]:
    from ude_piezo_control.analysis.bagrun import analyze

    # Warm-up on a small bag: imports, decoder construction, page cache of the code.
    small = write_experiment_bag(sig, min(n, 20_000), tmp / 'warmup')
    analyze(small.parent)
    baseline_decode(small)
    shutil.rmtree(small.parent)

    t0 = time.perf_counter()
    path = write_experiment_bag(sig, n, tmp / 'experiment')
    write_s = time.perf_counter() - t0
    size = path.stat().st_size
    print(
        f'  [2]  bag of {n} samples x {len(sig.order)} topics = {n * len(sig.order)} '
        f'messages, {size / 2**20:.0f} MiB, written in {write_s:.1f} s',
        flush=True,
    )

    t0 = time.perf_counter()
    metrics = analyze(path.parent)
    ours_s = time.perf_counter() - t0
    if metrics['recorded'] != {t: n for t in sig.order if t != '/clock'}:
        raise RuntimeError(f'analyze: recorded {metrics["recorded"]}')
    print(
        f'  [2]  ours     analyze(path): {ours_s:6.2f} s (rms error '
        f'{metrics["rms_error_m"]:.4g} m, {metrics["steps"]} steps)',
        flush=True,
    )

    t0 = time.perf_counter()
    arrays = baseline_decode(path)
    base_s = time.perf_counter() - t0
    for topic in sig.order:
        if not np.array_equal(arrays[topic], sig.values(topic)[:n]):
            raise RuntimeError(f'baseline decoded {topic} differently from what was written')
    print(
        f'  [2]  baseline read_ros2_messages: {base_s:6.2f} s (all {len(arrays)} topics, '
        'values equal to the written ones)',
        flush=True,
    )
    if base_s > 120:
        print(
            f'  [2]  note: the baseline took more than 2 minutes for {n} samples; '
            'use a smaller --samples',
            flush=True,
        )
    shutil.rmtree(path.parent)
    return {'ours_s': ours_s, 'baseline_s': base_s, 'messages': n * len(sig.order), 'bytes': size}


# --------------------------------------------------------------------------------------------
def positive(text: str) -> int:
    value = int(float(text))
    if value < 1:
        raise argparse.ArgumentTypeError(f'{text}: must be >= 1')
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog='\n'.join(__doc__.splitlines()[2:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        '--samples',
        type=positive,
        default=500_000,
        help='samples per topic of the analysis bag (7 topics; default %(default)s = '
        "5 s of simulated time at 100 kHz; the issue's 1000000 makes the "
        'baseline alone take > 2 min on 2 cores)',
    )
    ap.add_argument(
        '--ros-samples',
        type=positive,
        default=30_000,
        help='samples per topic published through ROS in 1a (default %(default)s)',
    )
    ap.add_argument(
        '--write-samples',
        type=positive,
        default=100_000,
        help='samples per topic written in 1b (default %(default)s)',
    )
    ap.add_argument(
        '--burst',
        type=positive,
        default=1000,
        help='samples per topic published between executor turns in 1a (at most '
        '1000; default %(default)s)',
    )
    ap.add_argument(
        '--repeats',
        type=positive,
        default=2,
        help='runs of each implementation in 1a and 1b, alternating; the best is '
        'reported (default %(default)s)',
    )
    ap.add_argument(
        '--domain-id',
        type=int,
        default=int(os.environ.get('ROS_DOMAIN_ID', 216)),
        help='ROS domain id for 1a (default $ROS_DOMAIN_ID or 216)',
    )
    ap.add_argument(
        '--tmpdir',
        metavar='DIR',
        help='where the temporary bags go (default: the system temp dir); removed at the end',
    )
    ap.add_argument(
        '--only',
        choices=('ros', 'write', 'analysis'),
        action='append',
        help='run only this part (repeatable; default all)',
    )
    args = ap.parse_args(argv)
    if args.burst > 1000:
        ap.error('--burst must be <= 1000 (the loop QoS keeps 10000 per topic)')
    parts = args.only or ['ros', 'write', 'analysis']

    steps = max(
        [
            args.samples if 'analysis' in parts else 1,
            args.ros_samples if 'ros' in parts else 1,
            args.write_samples if 'write' in parts else 1,
        ]
    )
    t_start = time.perf_counter()
    sig = Signals(steps)
    print(
        f'simulated {steps} steps of the default configuration '
        f'(T_s = {sig.cfg.sample_period_s * 1e6:g} us) in {sig.sim_s:.1f} s',
        flush=True,
    )
    print(
        f'settings: --samples {args.samples} --ros-samples {args.ros_samples} '
        f'--write-samples {args.write_samples} --burst {args.burst} '
        f'--repeats {args.repeats} --domain-id {args.domain_id}',
        flush=True,
    )
    if args.samples < 1_000_000 and 'analysis' in parts:
        print(
            f'note: analysis bag of {args.samples} samples per topic ({args.samples * 7} '
            "messages), not the issue's 1e6 (7e6 messages): at 1e6 the baseline decoder "
            'alone took ~130 s on 2 cores; pass --samples 1000000 for the full size',
            flush=True,
        )

    ros = write = analysis = None
    with tempfile.TemporaryDirectory(prefix='bench-bags-', dir=args.tmpdir) as tmp_name:
        tmp = Path(tmp_name)
        if 'ros' in parts:
            print('1a. recorder throughput through ROS', flush=True)
            ros = bench_ros(sig, args.ros_samples, args.burst, args.repeats, args.domain_id, tmp)
        if 'write' in parts:
            print('1b. write path alone', flush=True)
            write = bench_write(sig, args.write_samples, args.repeats, tmp)
        if 'analysis' in parts:
            print('2.  analysis of a recorded run', flush=True)
            analysis = bench_analysis(sig, args.samples, tmp)

    print()
    print('summary (ratio > 1: ours faster)')
    rows = []
    if ros is not None:
        rows.append(
            (
                f'1a recorder via ROS, msg/s ({args.ros_samples * 7} msgs)',
                f'{ros["ours"]:.0f}',
                f'{ros["baseline"]:.0f}',
                f'{ros["ours"] / ros["baseline"]:.2f}',
            )
        )
        rows.append(('   harness ceiling (counting only), msg/s', f'{ros["ceiling"]:.0f}', '', ''))
    if write is not None:
        rows.append(
            (
                f'1b write path, msg/s ({args.write_samples * 7} msgs)',
                f'{write["ours"]:.0f}',
                f'{write["baseline"]:.0f}',
                f'{write["ours"] / write["baseline"]:.2f}',
            )
        )
    if analysis is not None:
        rows.append(
            (
                f'2  analysis, s ({analysis["messages"]} msgs)',
                f'{analysis["ours_s"]:.2f}',
                f'{analysis["baseline_s"]:.2f}',
                f'{analysis["baseline_s"] / analysis["ours_s"]:.2f}',
            )
        )
    width = max(len(r[0]) for r in rows)
    print(f'{"":{width}s}  {"ours":>10s}  {"baseline":>10s}  {"ratio":>7s}')
    for label, ours, base, ratio in rows:
        print(f'{label:{width}s}  {ours:>10s}  {base:>10s}  {ratio:>7s}')
    print(
        'baseline: mcap-ros2-support (1a: deserialised subscriptions into '
        'mcap_ros2.writer.Writer; 1b: Writer.write_message of message objects; 2: '
        'read_ros2_messages, every message decoded)'
    )
    print(f'total wall time {time.perf_counter() - t_start:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
