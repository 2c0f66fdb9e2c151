#!/usr/bin/env python3
"""Bag throughput next to what a competent user would pick instead, measured in one run.

Each part prints one ``baseline:`` line saying what it is compared against, then one line per
implementation; the summary at the end gives ours / baseline (rates: > 1 = ours faster).

write     ``--messages`` pre-serialised std_msgs/Float64 payloads (built once with rosbags'
          ``serialize_cdr``, 10 us apart) written to a finished file by: our ``BagWriter.write``;
          ``mcap.writer.Writer.add_message`` (768 KiB chunks, no compression, as rosbag2);
          ``rosbags.rosbag2.Writer`` (MCAP storage, version 9).  Same bytes, same times; each
          file's message count is checked.
read      the file our writer wrote, read back to one float64 array by: our ``read_bag``;
          ``mcap``'s ``make_reader(f).iter_messages()`` + ``np.frombuffer`` per message;
          rosbags' ``AnyReader`` (raw messages) + ``np.frombuffer`` per message.  The three
          arrays must equal what was written.
ros       end to end through ROS (one process, one EventsExecutor): a publisher node sends
          ``--ros-samples`` samples of the lockstep loop's four topics (/clock, reference,
          displacement, voltage) as pre-serialised bytes in bursts; recorders: ours
          (``recorder_node`` with ``BagWriter``), raw subscriptions whose callbacks call
          ``mcap.writer.Writer.add_message``, and raw subscriptions that only count (rclpy's
          ceiling).  Recorded counts must equal the published ones.
analysis  a lockstep bag of ``--samples`` samples as the recorder writes it (the loop's topics
          one message per sample, the controller's diagnostics in batches if this version
          batches them), from an offline ``simulate``: ``analysis.bagrun.analyze(path)`` in
          this process (after a warm-up on a small bag) and ``ude-piezo analyze BAG --json`` as
          a fresh process (imports included).  Target: in-process <= 1 s at 1e6 samples.
crash     a child process writes the loop's topics with ``BagWriter`` (defaults: 768 KiB
          chunks, 1 s flush interval) at full speed and paced at 3500 msg/s (a wall-clock run at
          500 Hz), is SIGKILLed after ``--crash-s`` s, and ``recover`` rewrites the file; the
          child counts what it handed to the writer in a shared page, so the fraction recovered
          is exact.
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import numpy as np  # noqa: E402

FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'
CHUNK_SIZE = 768 * 1024
REPO = Path(__file__).resolve().parents[1]
CORE = (
    ('/clock', CLOCK),
    ('/reference', FLOAT64),
    ('/displacement', FLOAT64),
    ('/voltage', FLOAT64),
)


def store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def float64_payloads(values: np.ndarray) -> list[bytes]:
    """CDR payloads by rosbags' serializer (what rclpy would hand a raw subscription)."""
    st = store()
    cls = st.types[FLOAT64]
    return [bytes(st.serialize_cdr(cls(data=v), FLOAT64)) for v in values.tolist()]


def clock_payloads(times_ns: np.ndarray) -> list[bytes]:
    st = store()
    clock, stamp = st.types[CLOCK], st.types['builtin_interfaces/msg/Time']
    return [
        bytes(st.serialize_cdr(clock(clock=stamp(sec=t // 10**9, nanosec=t % 10**9)), CLOCK))
        for t in times_ns.tolist()
    ]


def file_counts(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None, path
    topic = {c.id: c.topic for c in summary.channels.values()}
    return {topic[c]: n for c, n in summary.statistics.channel_message_counts.items()}


def best_of(repeats: int, run: Callable[[int], float]) -> float:
    return min(run(r) for r in range(repeats))


# --------------------------------------------------------------------------------------------
def bench_write(n: int, repeats: int, tmp: Path) -> tuple[dict[str, float], Path, np.ndarray]:
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as RosbagsWriter

    from ude_piezo_control.bag.writer import BagWriter

    values = np.sin(np.arange(n) * 1e-3) * 1e-6
    payloads = float64_payloads(values)
    times = (np.arange(n, dtype=np.int64) * 10_000).tolist()
    pairs = list(zip(times, payloads))
    print(
        'baseline: mcap.writer.Writer.add_message (768 KiB chunks, uncompressed) and '
        'rosbags.rosbag2.Writer (MCAP, v9), the same pre-serialised bytes and times'
    )

    def ours(rep: int) -> float:
        d = tmp / f'w-ours-{rep}'
        t0 = time.perf_counter()
        with BagWriter(d) as w:
            w.add_topic('/displacement', FLOAT64)
            write = w.write
            for t, p in pairs:
                write('/displacement', p, t, t)
        return time.perf_counter() - t0

    def mcap(rep: int) -> float:
        path = tmp / f'w-mcap-{rep}.mcap'
        t0 = time.perf_counter()
        with open(path, 'wb') as f:
            w = McapWriter(f, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
            w.start('ros2', 'bench')
            schema = w.register_schema(FLOAT64, 'ros2msg', b'float64 data\n')
            channel = w.register_channel('/displacement', 'cdr', schema)
            add = w.add_message
            for t, p in pairs:
                add(channel, t, p, t)
            w.finish()
        elapsed = time.perf_counter() - t0
        assert file_counts(path) == {'/displacement': n}
        path.unlink()
        return elapsed

    def rosbags(rep: int) -> float:
        d = tmp / f'w-rosbags-{rep}'
        t0 = time.perf_counter()
        with RosbagsWriter(d, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conn = w.add_connection('/displacement', FLOAT64, typestore=store())
            write = w.write
            for t, p in pairs:
                write(conn, t, p)
        elapsed = time.perf_counter() - t0
        assert file_counts(next(d.glob('*.mcap'))) == {'/displacement': n}
        shutil.rmtree(d)
        return elapsed

    rates = {}
    for name, run in (('ours', ours), ('mcap', mcap), ('rosbags', rosbags)):
        s = best_of(repeats, run)
        rates[name] = n / s
        print(f'  write {name:8s} {n} msgs in {s:6.2f} s = {n / s:9.0f} msg/s', flush=True)
    kept = tmp / 'w-ours-0'
    for rep in range(1, repeats):
        shutil.rmtree(tmp / f'w-ours-{rep}')
    assert file_counts(kept / 'w-ours-0_0.mcap') == {'/displacement': n}
    return rates, kept, values


def bench_read(path: Path, values: np.ndarray, repeats: int) -> dict[str, float]:
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from ude_piezo_control.bag.reader import read_bag

    n = values.size
    print(
        'baseline: mcap make_reader(f).iter_messages() + np.frombuffer per message; rosbags '
        'AnyReader raw messages + np.frombuffer per message (same file, every value checked)'
    )

    def ours(_: int) -> float:
        t0 = time.perf_counter()
        got = read_bag(path)['/displacement'].values
        elapsed = time.perf_counter() - t0
        assert got is not None and np.array_equal(got, values)
        return elapsed

    def mcap(_: int) -> float:
        t0 = time.perf_counter()
        with open(next(path.glob('*.mcap')), 'rb') as f:
            got = np.array(
                [
                    np.frombuffer(m.data, '<f8', 1, 4)[0]
                    for _s, _c, m in make_reader(f).iter_messages()
                ]
            )
        elapsed = time.perf_counter() - t0
        assert np.array_equal(got, values)
        return elapsed

    def rosbags(_: int) -> float:
        t0 = time.perf_counter()
        with AnyReader([path]) as reader:
            got = np.array(
                [np.frombuffer(raw, '<f8', 1, 4)[0] for _c, _t, raw in reader.messages()]
            )
        elapsed = time.perf_counter() - t0
        assert np.array_equal(got, values)
        return elapsed

    rates = {}
    for name, run in (('ours', ours), ('mcap', mcap), ('rosbags', rosbags)):
        s = best_of(repeats, run)
        rates[name] = n / s
        print(f'  read  {name:8s} {n} msgs in {s:6.2f} s = {n / s:9.0f} msg/s', flush=True)
    return rates


# --------------------------------------------------------------------------------------------
def bench_ros(n: int, burst: int, repeats: int, domain_id: int, tmp: Path) -> dict[str, float]:
    import rclpy
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ude_piezo_control.bag.cdr import decode
    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.nodes import recorder_node
    from ude_piezo_control.nodes.common import loop_qos

    print(
        'baseline: raw subscriptions of the same topics and QoS whose callbacks call '
        'mcap.writer.Writer.add_message (768 KiB chunks, uncompressed); ceiling: raw '
        'subscriptions that only count'
    )
    times = np.arange(1, n + 1, dtype=np.int64) * 10_000
    cols = {
        '/clock': clock_payloads(times),
        '/reference': float64_payloads(np.cos(times * 1e-9)),
        '/displacement': float64_payloads(np.sin(times * 1e-9)),
        '/voltage': float64_payloads(np.sin(times * 2e-9)),
    }
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    source = Node('bench_bag_source', context=context)
    pubs = {
        t: source.create_publisher(recorder_node.message_class(ty), t, loop_qos())
        for t, ty in CORE
    }
    executor = EventsExecutor(context=context)
    executor.add_node(source)

    def raw_recorder(name: str, add: Any) -> Any:
        node = Node(name, context=context)
        node.counts = {t: 0 for t, _ in CORE}
        node.subscriptions_by_topic = {}
        state = {'now': 0}
        for t, ty in CORE:
            cid = add[1](t, ty) if add else 0

            def cb(data: bytes, t: str = t, cid: int = cid, clock: bool = ty == CLOCK) -> None:
                if clock:
                    state['now'] = decode(data, CLOCK)
                node.counts[t] += 1
                if add:
                    add[0](cid, state['now'], data, state['now'])

            node.subscriptions_by_topic[t] = node.create_subscription(
                recorder_node.message_class(ty), t, cb, loop_qos(), raw=True
            )
        return node

    def run(rec: Any, close: Callable[[], None]) -> float:
        executor.add_node(rec)
        deadline = time.perf_counter() + 20
        while not all(s.get_publisher_count() for s in rec.subscriptions_by_topic.values()) or (
            not all(p.get_subscription_count() for p in pubs.values())
        ):
            assert time.perf_counter() < deadline, 'no match'
            executor.spin_once(timeout_sec=0.01)
        order = [(pubs[t].publish, cols[t]) for t, _ in CORE]
        published = 0
        t0 = time.perf_counter()
        for start in range(0, n, burst):
            stop = min(n, start + burst)
            for k in range(start, stop):
                for publish, col in order:
                    publish(col[k])
            published += (stop - start) * len(order)
            deadline = time.perf_counter() + 30
            while sum(rec.counts.values()) < published:
                assert time.perf_counter() < deadline, f'stalled at {rec.counts}'
                executor.spin_once(timeout_sec=0.01)
        close()
        elapsed = time.perf_counter() - t0
        executor.remove_node(rec)
        rec.destroy_node()
        assert dict(rec.counts) == {t: n for t, _ in CORE}, rec.counts
        return published / elapsed

    def mcap_recorder(path: Path) -> tuple[Any, Callable[[], None]]:
        f = open(path, 'wb')
        mw = McapWriter(f, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
        mw.start('ros2', 'bench')
        schemas = {
            ty: mw.register_schema(ty, 'ros2msg', store().generate_msgdef(ty)[0].encode())
            for ty in (CLOCK, FLOAT64)
        }

        def channel(t: str, ty: str) -> int:
            return mw.register_channel(t, 'cdr', schemas[ty])

        def finish() -> None:
            mw.finish()
            f.close()

        return raw_recorder('bench_mcap_recorder', (mw.add_message, channel)), finish

    best: dict[str, float] = {}
    try:
        for rep in range(repeats):
            d = tmp / f'ros-ours-{rep}'
            writer = BagWriter(d)
            rec = recorder_node.make_node(
                topics=CORE,
                writer=writer,
                keep=False,
                context=context,
                parameter_overrides=[Parameter('mode', value='lockstep')],
            )
            rates = {'ours': run(rec, writer.close)}
            assert file_counts(writer.path) == {t: n for t, _ in CORE}
            shutil.rmtree(d)
            path = tmp / f'ros-mcap-{rep}.mcap'
            node, finish = mcap_recorder(path)
            rates['mcap'] = run(node, finish)
            assert file_counts(path) == {t: n for t, _ in CORE}
            path.unlink()
            rates['ceiling'] = run(raw_recorder('bench_counting_recorder', None), lambda: None)
            for k, v in rates.items():
                print(f'  ros   {k:8s} run {rep + 1}: {v:9.0f} msg/s ({4 * n} msgs)', flush=True)
                best[k] = max(best.get(k, 0.0), v)
    finally:
        executor.shutdown()
        source.destroy_node()
        context.try_shutdown()
    return best


# --------------------------------------------------------------------------------------------
def write_lockstep_bag(n: int, directory: Path) -> Path:
    """A lockstep bag of ``n`` samples as our recorder writes it, from an offline simulate."""
    from rclpy.serialization import serialize_message

    from ude_piezo_control import __version__, topics
    from ude_piezo_control.analysis.runs import build_reference, run_parameters
    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.config import build_config
    from ude_piezo_control.core.simulate import simulate
    from ude_piezo_control.nodes.graph import node_parameters

    cfg = build_config('default', [], [], None)
    res = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=n)
    period = round(cfg.sample_period_s * 1e9)
    t = (np.arange(n, dtype=np.int64) * period).tolist()
    batched = hasattr(topics, 'DIAGNOSTICS_TOPIC')
    cols = [
        ('/clock', clock_payloads(np.asarray(t))),
        ('/reference', float64_payloads(res.reference_m)),
        ('/displacement', float64_payloads(res.measurement_m)),
        ('/voltage', float64_payloads(res.command_v)),
    ]
    diag = [res.reference_model_m, res.tracking_error_m, res.disturbance_estimate]
    names = [
        '/ude_controller/reference_model',
        '/ude_controller/tracking_error',
        '/ude_controller/disturbance_estimate',
    ]
    if not batched:
        cols += [(name, float64_payloads(v)) for name, v in zip(names, diag)]
    params = node_parameters(cfg, n * cfg.sample_period_s, 'lockstep', True, True)
    with BagWriter(directory) as w:
        w.write_run_info(run_parameters(cfg, params), __version__)
        for name, _ in cols:
            w.add_topic(name, CLOCK if name == '/clock' else FLOAT64)  # QoS: none known
        batcher = None
        if batched:
            from std_msgs.msg import Float64MultiArray, MultiArrayDimension

            from ude_piezo_control.diagnostics import DEFAULT_BATCH_SAMPLES, DiagnosticsBatcher

            w.add_topic(topics.DIAGNOSTICS_TOPIC, topics.DIAGNOSTICS_TYPE)
            now = [0]
            batcher = DiagnosticsBatcher(
                lambda m: w.write(topics.DIAGNOSTICS_TOPIC, serialize_message(m), now[0], now[0]),
                Float64MultiArray,
                MultiArrayDimension,
                DEFAULT_BATCH_SAMPLES,
            )
            rows = np.column_stack(diag).tolist()
        write = w.write
        for k, tk in enumerate(t):
            for name, col in cols:
                write(name, col[k], tk, tk)
            if batcher is not None:
                now[0] = tk
                batcher.add(k, *rows[k])
        if batcher is not None:
            batcher.flush()
    return directory


def bench_analysis(n: int, tmp: Path) -> dict[str, float]:
    from ude_piezo_control.analysis.bagrun import analyze

    print(
        'baseline: none (a target: in-process <= 1 s at 1e6 samples); beside it the CLI, '
        '`ude-piezo analyze BAG --json`, as a fresh process'
    )
    analyze(write_lockstep_bag(2000, tmp / 'warm'))
    t0 = time.perf_counter()
    bag = write_lockstep_bag(n, tmp / 'lockstep')
    mib = sum(p.stat().st_size for p in bag.iterdir()) / 2**20
    print(f'  bag of {n} samples ({mib:.0f} MiB) written in {time.perf_counter() - t0:.1f} s')
    t0 = time.perf_counter()
    m = analyze(bag)
    inproc = time.perf_counter() - t0
    assert m['steps'] == n, m['steps']
    cli = [sys.executable, '-m', 'ude_piezo_control.cli', 'analyze', str(bag), '--json']
    t0 = time.perf_counter()
    out = subprocess.run(cli, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)['rms_error_m'] == m['rms_error_m']
    print(
        f'  analysis of {n} samples: in process {inproc:.2f} s (target <= 1 s at 1e6), '
        f'`ude-piezo analyze` {wall:.2f} s wall; rms e {m["rms_error_m"]:.4g} m',
        flush=True,
    )
    shutil.rmtree(bag)
    return {'in_process_s': inproc, 'cli_s': wall}


# --------------------------------------------------------------------------------------------
CHILD = textwrap.dedent("""
    import mmap, struct, sys, time
    from ude_piezo_control.bag.writer import BagWriter
    directory, counter, rate = sys.argv[1], sys.argv[2], float(sys.argv[3])
    with open(counter, 'r+b') as f:
        shared = mmap.mmap(f.fileno(), 8)
    topics = ['/clock', '/reference', '/displacement', '/voltage']
    w = BagWriter(directory)
    for t in topics:
        w.add_topic(t, 'std_msgs/msg/Float64')
    w.write_run_info({'crash_bench': True}, '0')
    payloads = [bytes(b'\\0\\1\\0\\0' + struct.pack('<d', float(k))) for k in range(1000)]
    t0, k = time.perf_counter(), 0
    while True:
        for t in topics:
            w.write(t, payloads[k % 1000], 10_000 * k)
        k += 1
        struct.pack_into('<Q', shared, 0, 4 * k)
        if rate:
            while time.perf_counter() < t0 + 4 * k / rate:
                time.sleep(0.0005)
""")


def bench_crash(seconds: float, tmp: Path) -> dict[str, dict[str, float]]:
    from ude_piezo_control.bag.reader import read_bag
    from ude_piezo_control.bag.recover import recover

    print(
        'baseline: none (what a SIGKILL costs): messages handed to BagWriter (counted in a '
        'shared page) against what `recover` gets back'
    )
    out: dict[str, dict[str, float]] = {}
    for label, rate in (('full speed', 0.0), ('3500 msg/s', 3500.0)):
        d = tmp / f'crash-{int(rate)}'
        counter = tmp / f'counter-{int(rate)}'
        counter.write_bytes(bytes(8))
        child = subprocess.Popen(
            [sys.executable, '-c', CHILD, str(d), str(counter), str(rate)], cwd=REPO
        )
        try:
            time.sleep(seconds)
        finally:
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
        with open(counter, 'r+b') as f:
            written = struct.unpack('<Q', mmap.mmap(f.fileno(), 8)[:8])[0]
        report = recover(d)
        back = read_bag(d)
        got = back.message_count
        assert got == report.total_recovered and back.parameters == {'crash_bench': True}
        lost = written - got
        print(
            f'  crash {label:10s}: {written} msgs handed to the writer in {seconds:g} s, '
            f'{got} recovered ({100 * got / max(written, 1):.2f} %), {lost} lost '
            f'({lost * 43 / 1024:.0f} KiB of records, {lost / max(written / seconds, 1):.2f} s '
            f'of recording); run info recovered',
            flush=True,
        )
        out[label] = {'written': written, 'recovered': got}
        shutil.rmtree(d)
    return out


# --------------------------------------------------------------------------------------------
def positive(text: str) -> int:
    value = int(float(text))
    if value < 1:
        raise argparse.ArgumentTypeError(f'{text}: must be >= 1')
    return value


def main(argv: list[str] | None = None) -> int:
    doc = __doc__ or ''
    ap = argparse.ArgumentParser(
        description=doc.splitlines()[0],
        epilog='\n'.join(doc.splitlines()[2:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument('--messages', type=positive, default=1_000_000, help='write/read size')
    ap.add_argument('--samples', type=positive, default=1_000_000, help='analysis bag samples')
    ap.add_argument('--ros-samples', type=positive, default=30_000, help='samples through ROS')
    ap.add_argument('--burst', type=positive, default=1000, help='samples per burst (<= 1000)')
    ap.add_argument('--repeats', type=positive, default=2, help='best of this many')
    ap.add_argument('--crash-s', type=float, default=3.3, help='seconds before the SIGKILL')
    ap.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 216)))
    ap.add_argument('--tmpdir', metavar='DIR', help='where the bags go (removed at the end)')
    parts = ('write', 'read', 'ros', 'analysis', 'crash')
    ap.add_argument('--only', choices=parts, action='append', help='run only this part')
    args = ap.parse_args(argv)
    if args.burst > 1000:
        ap.error('--burst must be <= 1000 (the loop QoS keeps 10000 per topic)')
    todo = args.only or list(parts)
    t_start = time.perf_counter()
    summary = []
    with tempfile.TemporaryDirectory(prefix='bench-bags-', dir=args.tmpdir) as name:
        tmp = Path(name)
        if 'write' in todo or 'read' in todo:
            print('write', flush=True)
            w, path, values = bench_write(args.messages, args.repeats, tmp)
            summary.append(f'write ours/mcap {w["ours"] / w["mcap"]:.2f}, ')
            summary[-1] += f'ours/rosbags {w["ours"] / w["rosbags"]:.2f}'
            if 'read' in todo:
                print('read', flush=True)
                r = bench_read(path, values, args.repeats)
                summary.append(f'read  ours/mcap {r["ours"] / r["mcap"]:.1f}, ')
                summary[-1] += f'ours/rosbags {r["ours"] / r["rosbags"]:.1f}'
        if 'ros' in todo:
            print('ros', flush=True)
            ros = bench_ros(args.ros_samples, args.burst, args.repeats, args.domain_id, tmp)
            summary.append(
                f'ros   ours/mcap {ros["ours"] / ros["mcap"]:.2f}, '
                f'ours/ceiling {ros["ours"] / ros["ceiling"]:.2f}'
            )
        if 'analysis' in todo:
            print('analysis', flush=True)
            a = bench_analysis(args.samples, tmp)
            summary.append(
                f'analysis {a["in_process_s"]:.2f} s in process '
                f'({"meets" if a["in_process_s"] <= 1.0 else "misses"} <= 1 s), '
                f'CLI {a["cli_s"]:.2f} s'
            )
        if 'crash' in todo:
            print('crash', flush=True)
            c = bench_crash(args.crash_s, tmp)
            summary.append(
                'crash recovered '
                + ', '.join(
                    f'{k} {100 * v["recovered"] / max(v["written"], 1):.1f} %'
                    for k, v in c.items()
                )
            )
    print('\nsummary (ours / baseline; > 1 = ours faster)')
    for line in summary:
        print('  ' + line)
    print(f'total wall time {time.perf_counter() - t_start:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
