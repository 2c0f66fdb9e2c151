#!/usr/bin/env python3
"""Lockstep steps/s of our ROS graph next to a minimal rclpy loop written here with plain rclpy.

The baseline is the smallest lockstep loop a competent rclpy user would write for this job:
three nodes, four topics, one subscriber each, trivial callbacks, nothing of ours:

  piezo_plant          publishes /clock (rosgraph_msgs/Clock, t_k) and displacement (Float64);
                       on each voltage message it publishes the next pair
  reference_generator  subscribes /clock, publishes reference (Float64) per tick
  ude_controller       pairs displacement and reference FIFO, publishes voltage (Float64)

all with reliable, volatile, keep-last-1000 QoS, no use_sim_time, EventsExecutor.  Ours is the
same three node names running our node classes with the shipped default configuration, as
``ude-piezo experiment`` runs them: the same four topics per sample (the controller's
diagnostics go out in blocks, see ude_piezo_control.topics), plus the plant model, the
controller, the reference, the input checks and watchdogs.

Configurations: (a) one process, all three nodes on one EventsExecutor; (a') the same with our
recorder in the process writing a bag (ours only: its rate against the minimal loop's shows what
recording costs; the bag's counts are checked); (b) three processes, timed from the start
message until the plant process exits by itself. The harness waits until every loop topic is
matched, then starts the plant; the implementations alternate, medians are reported.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

# Discovery must stay on loopback (DESIGN.md 1); set before rclpy is imported anywhere.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '150')

SAMPLE_PERIOD_NS = 10_000  # 10 us, the paper's 100 kHz (checked against the config below)
REAL_TIME_STEPS_PER_S = 100_000
CLOCK_SUBSCRIBERS = 1  # the reference generator's (no use_sim_time, no TimeSource)
TARGET_RATIO = 0.8


# --------------------------------------------------------------------------------------------
# The minimal loop: plain rclpy, four topics, one subscriber each, trivial callbacks.
# --------------------------------------------------------------------------------------------
def make_bare_nodes(
    steps: int,
    context: Any = None,
    roles: tuple[str, ...] = ('reference', 'controller', 'plant'),
    raw: bool = False,
) -> dict[str, Any]:
    """Create the bare nodes named in ``roles`` (rclpy initialised in ``context``).

    ``raw``: the subscriptions take serialized messages (``raw=True``, as ours do) instead of
    rclpy's message objects.
    """
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )

    class BarePlant(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__('piezo_plant', context=context)
            self.total_steps = steps
            self.k = 0
            self.started = False
            self.finished = False
            self.on_finished: Callable[[], None] | None = None
            self._clock_msg = Clock()
            self._y = Float64(data=1.0e-6)
            self.pub_clock = self.create_publisher(Clock, '/clock', qos)
            self.pub_y = self.create_publisher(Float64, 'displacement', qos)
            self.sub_u = self.create_subscription(Float64, 'voltage', self._on_u, qos, raw=raw)
            self._gate: Any = None

        def matched(self) -> bool:
            return (
                self.pub_clock.get_subscription_count() >= CLOCK_SUBSCRIBERS
                and self.pub_y.get_subscription_count() >= 1
                and self.sub_u.get_publisher_count() >= 1
            )

        def start(self) -> None:
            # Like our GatedPublisher: sample 0 goes out once the subscriptions are matched.
            if self.started:
                return
            if not self.matched():
                if self._gate is None:
                    self._gate = self.create_timer(0.002, self.start)
                return
            if self._gate is not None:
                self._gate.cancel()
                self.destroy_timer(self._gate)
                self._gate = None
            self.started = True
            self._publish()

        def _publish(self) -> None:
            self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(
                self.k * SAMPLE_PERIOD_NS, 1_000_000_000
            )
            self.pub_clock.publish(self._clock_msg)
            self.pub_y.publish(self._y)

        def _on_u(self, msg: Any) -> None:
            if self.finished:
                return
            self.k += 1
            if self.k >= self.total_steps:
                self.finished = True
                if self.on_finished is not None:
                    self.on_finished()
                return
            self._publish()

    class BareReference(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__('reference_generator', context=context)
            self.published = 0
            self._msg = Float64(data=2.0e-6)
            self.pub = self.create_publisher(Float64, 'reference', qos)
            self.sub = self.create_subscription(Clock, '/clock', self._on_clock, qos, raw=raw)

        def _on_clock(self, msg: Any) -> None:
            self.pub.publish(self._msg)
            self.published += 1

    class BareController(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__('ude_controller', context=context)
            self.samples = 0
            self._ny = 0
            self._nr = 0
            self._u = Float64(data=3.0)
            self.pub_u = self.create_publisher(Float64, 'voltage', qos)
            self.sub_y = self.create_subscription(
                Float64, 'displacement', self._on_y, qos, raw=raw
            )
            self.sub_r = self.create_subscription(Float64, 'reference', self._on_r, qos, raw=raw)

        def _on_y(self, msg: Any) -> None:
            if self._nr:
                self._nr -= 1
                self._compute()
            else:
                self._ny += 1

        def _on_r(self, msg: Any) -> None:
            if self._ny:
                self._ny -= 1
                self._compute()
            else:
                self._nr += 1

        def _compute(self) -> None:
            self.pub_u.publish(self._u)
            self.samples += 1

    makers = {'plant': BarePlant, 'reference': BareReference, 'controller': BareController}
    return {role: makers[role]() for role in roles}


def bare_role_main(role: str, steps: int) -> int:
    """One bare node in its own process (``--role``); the plant ends after ``steps``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    from std_msgs.msg import Empty

    rclpy.init()
    node = None
    try:
        node = make_bare_nodes(steps, roles=(role,))[role]
        executor = EventsExecutor()
        executor.add_node(node)
        done = Future()
        if role == 'plant':
            node.on_finished = lambda: done.done() or done.set_result(True)
            node._start_sub = node.create_subscription(
                Empty, '~/start', lambda _msg: node.start(), 10
            )
        # EventsExecutor.spin() never returns here (rclpy 7.1.6): spin towards a future.
        while rclpy.ok() and not done.done():
            executor.spin_until_future_complete(done, timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


# --------------------------------------------------------------------------------------------
# (a) one process, one EventsExecutor
# --------------------------------------------------------------------------------------------
def _spin_timed(executor: Any, plant: Any, timeout_s: float) -> float:
    """Start the plant and spin until it has run its samples; wall seconds from the start."""
    from rclpy.task import Future

    done = Future()
    plant.on_finished = lambda: done.done() or done.set_result(True)
    t0 = time.perf_counter()
    plant.start()
    deadline = t0 + timeout_s
    while not done.done():
        executor.spin_until_future_complete(done, timeout_sec=1.0)
        if time.perf_counter() > deadline:
            raise RuntimeError(f'timed out after {timeout_s:.0f} s')
    return time.perf_counter() - t0


def _spin_until(executor: Any, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.perf_counter() + timeout_s
    while not predicate():
        if time.perf_counter() > deadline:
            raise RuntimeError(f'timed out waiting for {what}')
        executor.spin_once(timeout_sec=0.01)


def _our_params(steps: int, autostart: bool, recording: bool = False) -> dict[str, dict[str, Any]]:
    from ude_piezo_control.config import build_config
    from ude_piezo_control.nodes.graph import node_parameters

    cfg = build_config()
    period_ns = round(cfg.sample_period_s * 1e9)
    if period_ns != SAMPLE_PERIOD_NS:
        raise SystemExit(
            f'configured T_s = {period_ns} ns, this bench assumes {SAMPLE_PERIOD_NS} ns'
        )
    params = node_parameters(
        cfg, steps * cfg.sample_period_s, 'lockstep', recording=recording, autostart=autostart
    )
    # The harness waits until every link is matched on both ends before timing (as for the
    # bare loop): the plant's own start-up settle time is not part of the loop's rate.
    params['piezo_plant']['start_settle_s'] = 0.0
    return params


def run_ours_one_process(
    steps: int,
    domain_id: int,
    timeout_s: float,
    profile: str | None = None,
    recording: bool = False,
) -> float:
    from ude_piezo_control.nodes.graph import InProcessGraph

    params = _our_params(steps, autostart=False, recording=recording)
    tmp = Path(tempfile.mkdtemp(prefix='ros_loop_bench_bag_'))
    writer = None
    nodes: tuple[str, ...] = ('reference', 'controller', 'plant')
    if recording:
        from ude_piezo_control.bag.writer import BagWriter

        writer = BagWriter(tmp / 'bag')
        nodes = ('recorder', *nodes)
    try:
        with InProcessGraph(params, domain_id=domain_id, nodes=nodes, writer=writer) as g:
            p, r, c = g.plant, g.reference, g.controller
            extra = 1 if recording else 0

            def subscribers(gated: Any) -> int:
                # a gated publisher's DDS publisher may not exist yet (the controller creates
                # its voltage publisher once its own subscriptions have matched)
                return -1 if gated.publisher is None else gated.publisher.get_subscription_count()

            def matched() -> bool:
                return (
                    subscribers(p.pub_clock) >= CLOCK_SUBSCRIBERS + extra
                    and subscribers(p.pub_y) >= 1 + extra
                    and subscribers(r.pub) >= 1 + extra
                    and subscribers(c.pub_u) >= 1 + extra
                    and p.sub_u.get_publisher_count() >= 1
                    and r.sub.get_publisher_count() >= 1
                    and c.sub_y.get_publisher_count() >= 1
                    and c.sub_r.get_publisher_count() >= 1
                )

            _spin_until(g.executor, matched, 20.0, 'our nodes to match')
            if profile:
                import cProfile

                prof = cProfile.Profile()
                prof.enable()
            wall = _spin_timed(g.executor, p, timeout_s)
            if profile:
                prof.disable()
                prof.dump_stats(profile)
            _check(
                p.plant.step_index == steps
                and c.samples == steps
                and r.published == steps
                and not r.errors,
                f'ours: plant {p.plant.step_index}, controller {c.samples}, reference '
                f'{r.published} of {steps} samples; errors {r.errors}',
            )
            if recording:
                rec = g.recorder
                _spin_until(
                    g.executor,
                    lambda: all(
                        rec.counts[t] >= steps
                        for t in ('/clock', '/reference', '/displacement', '/voltage')
                    ),
                    10.0,
                    'the recorder to catch up',
                )
                c.flush_diagnostics()
                counts = dict(rec.counts)
                _check(
                    all(
                        counts[t] == steps
                        for t in ('/clock', '/reference', '/displacement', '/voltage')
                    ),
                    f'recorder lost messages: {counts}',
                )
        return wall
    finally:
        if writer is not None:
            writer.close()
        shutil.rmtree(tmp, ignore_errors=True)


def run_bare_one_process(
    steps: int, domain_id: int, timeout_s: float, profile: str | None = None, raw: bool = False
) -> float:
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    nodes: dict[str, Any] = {}
    try:
        nodes = make_bare_nodes(steps, context=ctx, raw=raw)
        executor = EventsExecutor(context=ctx)
        for role in ('reference', 'controller', 'plant'):
            executor.add_node(nodes[role])
        p, r, c = nodes['plant'], nodes['reference'], nodes['controller']

        def matched() -> bool:
            return (
                p.matched()
                and r.pub.get_subscription_count() >= 1
                and c.pub_u.get_subscription_count() >= 1
                and r.sub.get_publisher_count() >= 1
                and c.sub_y.get_publisher_count() >= 1
                and c.sub_r.get_publisher_count() >= 1
            )

        _spin_until(executor, matched, 20.0, 'the bare nodes to match')
        if profile:
            import cProfile

            prof = cProfile.Profile()
            prof.enable()
        wall = _spin_timed(executor, p, timeout_s)
        if profile:
            prof.disable()
            prof.dump_stats(profile)
        _check(
            p.k == steps and c.samples == steps and r.published == steps,
            f'bare: plant {p.k}, controller {c.samples}, reference {r.published} '
            f'of {steps} samples',
        )
        return wall
    finally:
        for n in nodes.values():
            n.destroy_node()
        ctx.try_shutdown()


def _check(ok: bool, text: str) -> None:
    if not ok:
        raise RuntimeError('run incomplete: ' + text)


# --------------------------------------------------------------------------------------------
# (b) one process per node
# --------------------------------------------------------------------------------------------
GRAPH_TOPICS = {  # topic: (publishers, subscribers) every loop must have before it starts
    '/clock': (1, CLOCK_SUBSCRIBERS),
    '/displacement': (1, 1),
    '/reference': (1, 1),
    '/voltage': (1, 1),
}


def run_processes(
    impl: str, steps: int, domain_id: int, timeout_s: float, settle_s: float = 0.3
) -> float:
    """Three node processes; wall seconds from the start message until the plant exits."""
    import rclpy
    import yaml
    from rclpy.context import Context
    from std_msgs.msg import Empty

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    tmp = Path(tempfile.mkdtemp(prefix='ros_loop_bench_'))
    cmds: dict[str, list[str]] = {}
    if impl == 'ours':
        from ude_piezo_control.nodes.graph import EXECUTABLES, executable

        params = _our_params(steps, autostart=False)
        for role, node in (
            ('reference', 'reference_generator'),
            ('controller', 'ude_controller'),
            ('plant', 'piezo_plant'),
        ):
            f = tmp / f'{node}.yaml'
            f.write_text(yaml.safe_dump({node: {'ros__parameters': params[node]}}))
            cmds[role] = [executable(EXECUTABLES[role]), '--ros-args', '--params-file', str(f)]
    else:
        for role in ('reference', 'controller', 'plant'):
            cmds[role] = [
                sys.executable,
                os.path.abspath(__file__),
                '--role',
                role,
                '--steps',
                str(steps),
            ]
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = None
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Any] = {}
    try:
        node = rclpy.create_node('ros_loop_bench', context=ctx)
        starter = node.create_publisher(Empty, '/piezo_plant/start', 10)
        for role, cmd in cmds.items():
            logs[role] = open(tmp / f'{role}.log', 'wb')
            procs[role] = subprocess.Popen(
                cmd, env=env, stdout=logs[role], stderr=subprocess.STDOUT
            )
        deadline = time.perf_counter() + 60.0

        def ready() -> bool:
            return starter.get_subscription_count() >= 1 and all(
                node.count_publishers(t) >= np and node.count_subscribers(t) >= ns
                for t, (np, ns) in GRAPH_TOPICS.items()
            )

        while not ready():  # graph queries need no spinning
            for role, proc in procs.items():
                if proc.poll() is not None:
                    raise RuntimeError(f'{impl} {role} exited early: {_tail(tmp / f"{role}.log")}')
            if time.perf_counter() > deadline:
                raise RuntimeError(f'{impl}: timed out waiting for the nodes to connect')
            time.sleep(0.01)
        time.sleep(settle_s)  # the harness saw the graph; let the nodes' own matching finish
        t0 = time.perf_counter()
        starter.publish(Empty())
        try:
            code = procs['plant'].wait(timeout=timeout_s)  # harness sleeps: no CPU taken
        except subprocess.TimeoutExpired:
            raise RuntimeError(f'{impl}: timed out after {timeout_s:.0f} s') from None
        wall = time.perf_counter() - t0
        if code != 0:
            raise RuntimeError(f'{impl} plant exited with {code}: {_tail(tmp / "plant.log")}')
        for role in ('reference', 'controller'):
            if procs[role].poll() is not None:
                raise RuntimeError(f'{impl} {role} died: {_tail(tmp / f"{role}.log")}')
        return wall
    finally:
        from ude_piezo_control.nodes.graph import stop_processes

        stop_processes(procs)
        for f in logs.values():
            f.close()
        if node is not None:
            node.destroy_node()
        ctx.try_shutdown()
        if impl == 'ours' and procs:
            # Our plant reports its sample count on exit: check it ran them all.
            text = (tmp / 'plant.log').read_text(errors='replace')
            if f': {steps} samples, {steps} commands' not in text:
                sys.stderr.write(
                    f'warning: our plant log does not show {steps} samples: '
                    f'{text.strip()[-300:]}\n'
                )
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()


def _tail(path: Path) -> str:
    try:
        lines = path.read_text(errors='replace').strip().splitlines()
    except OSError:
        return '(no output)'
    return ' | '.join(lines[-3:]) if lines else '(no output)'


# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split('\n\n')[0],
        epilog=__doc__.split('\n\n', 1)[1] + "\nThe issue's target is ours / bare >= "
        f'{TARGET_RATIO}. Real time at the 100 kHz sample rate would need '
        f'{REAL_TIME_STEPS_PER_S} steps/s.',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        '--steps',
        type=int,
        default=20000,
        help='lockstep samples per run in one process (default 20000)',
    )
    ap.add_argument(
        '--process-steps',
        type=int,
        default=5000,
        help='lockstep samples per run with one process per node (default 5000)',
    )
    ap.add_argument(
        '--repeats',
        type=int,
        default=5,
        help='runs of each implementation per configuration, alternating ours and '
        'bare; medians are reported (default 5)',
    )
    ap.add_argument(
        '--only', choices=('one', 'processes'), help='run only one configuration (default: both)'
    )
    ap.add_argument(
        '--domain-base',
        type=int,
        default=150,
        help='ROS_DOMAIN_IDs base..base+3 are used (default 150)',
    )
    ap.add_argument(
        '--profile',
        metavar='PREFIX',
        help='also write cProfile stats of one extra one-process run of each '
        'implementation to PREFIX-ours.prof / PREFIX-bare.prof',
    )
    ap.add_argument(
        '--role', choices=('plant', 'reference', 'controller'), help=argparse.SUPPRESS
    )  # internal: one bare node in this process
    args = ap.parse_args(argv)
    if args.role:
        return bare_role_main(args.role, args.steps)
    if args.steps < 1 or args.process_steps < 1 or args.repeats < 1:
        ap.error('--steps, --process-steps and --repeats must be >= 1')

    configs = []
    if args.only in (None, 'one'):
        configs.append(
            (
                'one process, one EventsExecutor',
                args.steps,
                {
                    'ours': lambda n, d, t: run_ours_one_process(n, d, t),
                    'ours+rec': lambda n, d, t: run_ours_one_process(n, d, t, recording=True),
                    'bare': lambda n, d, t: run_bare_one_process(n, d, t),
                    'bare-raw': lambda n, d, t: run_bare_one_process(n, d, t, raw=True),
                },
                0,
            )
        )
    if args.only in (None, 'processes'):
        configs.append(
            (
                'three processes',
                args.process_steps,
                {
                    'ours': lambda n, d, t: run_processes('ours', n, d, t),
                    'bare': lambda n, d, t: run_processes('bare', n, d, t),
                },
                2,
            )
        )

    load = os.getloadavg()
    rows = []
    for name, steps, runners, dom in configs:
        timeout = 30.0 + steps / 200.0
        impls = list(runners)
        rates: dict[str, list[float]] = {impl: [] for impl in impls}
        for rep in range(args.repeats):
            order = impls if rep % 2 == 0 else impls[::-1]
            for impl in order:
                domain = args.domain_base + dom + (1 if impl.startswith('bare') else 0)
                wall = runners[impl](steps, domain, timeout)
                rates[impl].append(steps / wall)
                print(
                    f'  {name:34s} {impl:8s} run {rep + 1}: {steps} steps in {wall:7.3f} s '
                    f'= {steps / wall:8.0f} steps/s',
                    flush=True,
                )
        rows.append((name, steps, rates))

    if args.profile and args.only in (None, 'one'):
        run_ours_one_process(
            args.steps,
            args.domain_base,
            60.0 + args.steps / 200.0,
            profile=f'{args.profile}-ours.prof',
        )
        run_bare_one_process(
            args.steps,
            args.domain_base + 1,
            60.0 + args.steps / 200.0,
            profile=f'{args.profile}-bare.prof',
        )
        print(f'cProfile stats written to {args.profile}-ours.prof and {args.profile}-bare.prof')

    print()
    print(
        f'Lockstep steps/s, medians of {args.repeats} alternating runs. Baseline ("minimal"): '
        'plain rclpy, /clock + reference + displacement + voltage, one subscriber each, '
        'trivial callbacks, EventsExecutor. minimal-raw: the same with raw subscriptions (as '
        'ours have; a stronger baseline, not the target). ours: our three nodes; ours+rec: the '
        'same with our recorder writing a bag in the process (no target: rate and ratio shown)'
    )
    head = f'{"configuration":34s}{"impl":>9s}{"steps":>7s}{"steps/s":>10s}{"/minimal":>10s}'
    head += f'{"target":>8s}'
    print(head)
    print('-' * len(head))
    for name, steps, rates in rows:
        b = statistics.median(rates['bare'])
        print(f'{name:34s}{"minimal":>9s}{steps:7d}{b:10.0f}{1.0:10.2f}')
        for impl, r in rates.items():
            if impl == 'bare':
                continue
            o = statistics.median(r)
            ratio = o / b
            verdict = ('met' if ratio >= TARGET_RATIO else 'MISSED') if impl == 'ours' else '-'
            label = {'bare-raw': 'min-raw'}.get(impl, impl)
            print(f'{name:34s}{label:>9s}{steps:7d}{o:10.0f}{ratio:10.2f}{verdict:>8s}')
    print(f'target: ours / minimal >= {TARGET_RATIO}')
    print(
        f'real time at the 100 kHz sample rate would need {REAL_TIME_STEPS_PER_S} steps/s; '
        'ours runs at '
        + ', '.join(
            f'{statistics.median(r["ours"]) / REAL_TIME_STEPS_PER_S:.2f}x ({n})'
            for n, _, r in rows
        )
    )
    if any(n == 'three processes' for n, _, _ in rows):
        print(
            'three-process times run from the start message until the plant process has '
            'exited, so they include a fixed teardown (~0.2 s here; try --process-steps 1)'
        )
    print(f'load average before the runs: {load[0]:.2f} (other work on the machine adds noise)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
