#!/usr/bin/env python3
"""Lockstep steps/s of our ROS graph next to a bare rclpy loop with the same message pattern.

The "ceiling" is a bare three-node rclpy loop that reproduces our graph's traffic exactly but
does no work in its callbacks (it forwards constants, reusing its message objects):

  piezo_plant          (use_sim_time false, the clock source) publishes /clock (Clock, t_k) and
                       displacement (Float64); on each voltage message it publishes the next pair
  reference_generator  (use_sim_time true: rclpy's TimeSource adds a depth-1 /clock subscription)
                       subscribes /clock, publishes reference (Float64) per tick
  ude_controller       (use_sim_time true) pairs displacement and reference FIFO, publishes
                       voltage and ~/reference_model, ~/tracking_error, ~/disturbance_estimate

so per step 1 Clock + 6 Float64 publications and 2 TimeSource /clock deliveries; every loop
topic uses ude_piezo_control.nodes.common.loop_qos() (reliable, volatile, keep_last 1000).

Both loops are timed by the same harness, without a recorder: the nodes are created, the harness
waits until every loop topic is matched, then the plant is started and the clock runs until the
plant has run its N samples ((a) one process: all three nodes on one EventsExecutor; (b) three
processes: from the start message until the plant process exits by itself). The two
implementations alternate, and the medians are reported with ours / bare as a ratio.
"""

from __future__ import annotations

import argparse
import os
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
CLOCK_SUBSCRIBERS = 3  # reference's own /clock + the TimeSource ones of reference and controller
TARGET_RATIO = 0.8


# --------------------------------------------------------------------------------------------
# The bare loop: same names, topics, QoS, message types and use_sim_time; trivial callbacks.
# --------------------------------------------------------------------------------------------
def make_bare_nodes(
    steps: int, context: Any = None, roles: tuple[str, ...] = ('reference', 'controller', 'plant')
) -> dict[str, Any]:
    """Create the bare nodes named in ``roles`` (rclpy initialised in ``context``)."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    from ude_piezo_control.nodes.common import loop_qos

    qos = loop_qos()
    sim_time = [Parameter('use_sim_time', value=True)]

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
            self.sub_u = self.create_subscription(Float64, 'voltage', self._on_u, qos)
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
            super().__init__('reference_generator', context=context, parameter_overrides=sim_time)
            self.published = 0
            self._msg = Float64(data=2.0e-6)
            self.pub = self.create_publisher(Float64, 'reference', qos)
            self.sub = self.create_subscription(Clock, '/clock', self._on_clock, qos)

        def _on_clock(self, msg: Any) -> None:
            self.pub.publish(self._msg)
            self.published += 1

    class BareController(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__('ude_controller', context=context, parameter_overrides=sim_time)
            self.samples = 0
            self._ny = 0
            self._nr = 0
            self._u = Float64(data=3.0)
            self._ym = Float64(data=2.0e-6)
            self._e = Float64(data=1.0e-6)
            self._d = Float64(data=0.5)
            self.pub_u = self.create_publisher(Float64, 'voltage', qos)
            self.pub_ym = self.create_publisher(Float64, '~/reference_model', qos)
            self.pub_e = self.create_publisher(Float64, '~/tracking_error', qos)
            self.pub_d = self.create_publisher(Float64, '~/disturbance_estimate', qos)
            self.sub_y = self.create_subscription(Float64, 'displacement', self._on_y, qos)
            self.sub_r = self.create_subscription(Float64, 'reference', self._on_r, qos)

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
            self.pub_ym.publish(self._ym)
            self.pub_e.publish(self._e)
            self.pub_d.publish(self._d)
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


def _our_params(steps: int, autostart: bool) -> dict[str, dict[str, Any]]:
    from ude_piezo_control.config import build_config
    from ude_piezo_control.nodes.graph import node_parameters

    cfg = build_config()
    period_ns = round(cfg.sample_period_s * 1e9)
    if period_ns != SAMPLE_PERIOD_NS:
        raise SystemExit(
            f'configured T_s = {period_ns} ns, this bench assumes {SAMPLE_PERIOD_NS} ns'
        )
    params = node_parameters(
        cfg, steps * cfg.sample_period_s, 'lockstep', recording=False, autostart=autostart
    )
    # The harness waits until every link is matched on both ends before timing (as for the
    # bare loop): the plant's own start-up settle time is not part of the loop's rate.
    params['piezo_plant']['start_settle_s'] = 0.0
    return params


def run_ours_one_process(
    steps: int, domain_id: int, timeout_s: float, profile: str | None = None
) -> float:
    from ude_piezo_control.nodes.graph import InProcessGraph

    params = _our_params(steps, autostart=False)
    with InProcessGraph(
        params, domain_id=domain_id, nodes=('reference', 'controller', 'plant')
    ) as g:
        p, r, c = g.plant, g.reference, g.controller

        def matched() -> bool:
            return (
                p.pub_clock.publisher.get_subscription_count() >= CLOCK_SUBSCRIBERS
                and p.pub_y.publisher.get_subscription_count() >= 1
                and r.pub.publisher.get_subscription_count() >= 1
                and c.pub_u.publisher.get_subscription_count() >= 1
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
        return wall


def run_bare_one_process(
    steps: int, domain_id: int, timeout_s: float, profile: str | None = None
) -> float:
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    nodes: dict[str, Any] = {}
    try:
        nodes = make_bare_nodes(steps, context=ctx)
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
                    'bare': lambda n, d, t: run_bare_one_process(n, d, t),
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
        rates: dict[str, list[float]] = {'ours': [], 'bare': []}
        for rep in range(args.repeats):
            order = ('ours', 'bare') if rep % 2 == 0 else ('bare', 'ours')
            for impl in order:
                domain = args.domain_base + dom + (0 if impl == 'ours' else 1)
                wall = runners[impl](steps, domain, timeout)
                rates[impl].append(steps / wall)
                print(
                    f'  {name:34s} {impl:4s} run {rep + 1}: {steps} steps in {wall:7.3f} s '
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
        f'Lockstep steps/s, medians of {args.repeats} alternating runs '
        '(ours: plant/reference/controller nodes; bare: same message pattern, trivial '
        'callbacks)'
    )
    head = (
        f'{"configuration":34s}{"steps":>7s}{"ours":>10s}{"bare":>10s}{"ours/bare":>11s}'
        f'{"target":>8s}'
    )
    print(head)
    print('-' * len(head))
    for name, steps, rates in rows:
        o = statistics.median(rates['ours'])
        b = statistics.median(rates['bare'])
        ratio = o / b
        verdict = 'met' if ratio >= TARGET_RATIO else 'MISSED'
        print(f'{name:34s}{steps:7d}{o:10.0f}{b:10.0f}{ratio:11.2f}{verdict:>8s}')
    print(f'target: ours / bare >= {TARGET_RATIO}')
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
