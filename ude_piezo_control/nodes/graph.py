"""Run the three nodes as a ROS 2 graph, in one process or one process per node.

In one process every node shares one ``Context`` and one ``EventsExecutor`` (about 14x faster
than the single-threaded executor here, DESIGN.md 2); with ``processes=True`` each node is its
own process started from its executable, and this process runs only the recorder. Either way
the recorder captures every sample of the loop topics, the counts are checked against what the
loop must have published, and the signals come back as arrays for the metrics.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml
from numpy.typing import NDArray

from ..config import RunConfig
from ..core.params import parameter_names
from ..core.reference import ReferenceParameters
from ..core.simulate import step_count
from ..topics import DIAGNOSTICS_TOPIC, SIGNAL_TOPICS, diagnostics_mode, loop_topics
from .common import ensure_localhost

FloatArray = NDArray[np.float64]

#: Set to keep the node logs of a process-mode run (their directory is printed).
KEEP_LOGS_ENV = 'UDE_PIEZO_KEEP_LOGS'
#: A process-mode run whose recorder sees no new command for this long has stalled.
STALL_TIMEOUT_S = 10.0
EXECUTABLES = {
    'plant': 'plant_node',
    'reference': 'reference_node',
    'controller': 'controller_node',
}


class GraphError(RuntimeError):
    """The graph run failed (timeout, lost messages, a node's error); the message says why."""


class RunInterrupted(GraphError):
    """The run was stopped by SIGINT or SIGTERM (see `stop_on_signals`).

    Attributes
    ----------
    signal_number : int
        The signal that stopped it.
    counts : dict of str to int
        Messages the recorder had received per topic when it stopped.
    """

    def __init__(self, signal_number: int, counts: dict[str, int]) -> None:
        name = signal.Signals(signal_number).name
        loop = [n for t, n in counts.items() if t in SIGNAL_TOPICS.values()]
        done = min(loop) if loop else 0
        super().__init__(f'stopped by {name} after {done} complete samples')
        self.signal_number = signal_number
        self.counts = dict(counts)

    @property
    def exit_status(self) -> int:
        """128 + the signal number (130 for SIGINT, 143 for SIGTERM), as shells report it."""
        return 128 + self.signal_number


_stop_signal: list[int] = []
#: Called on a stop signal: each wakes a spin that would otherwise wait for the run's end.
_wakers: list[Any] = []


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """While active, SIGINT and SIGTERM stop a graph run between two spins (within 0.2 s).

    The handler only notes the signal; the run loops raise `RunInterrupted`, so no callback is
    cut short (a KeyboardInterrupt inside a publish would leave a traceback and a sample half
    sent) and the caller can close the bag normally.  Main thread only.
    """
    previous = {}

    def note(signum: int, _frame: Any) -> None:
        _stop_signal.append(signum)
        for wake in list(_wakers):
            wake()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, note)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _stop_signal.clear()


def _check_stop(recorder: Any) -> None:
    if _stop_signal:
        counts = dict(recorder.counts) if recorder is not None else {}
        raise RunInterrupted(_stop_signal[0], counts)


def _check_writer(writer: Any) -> None:
    """Stop the run with the bag writer's error (e.g. a full disk) as one line."""
    error = getattr(writer, 'error', None)
    if error is not None:
        raise GraphError(str(error))


@dataclass
class GraphRun:
    """Result of one graph run."""

    signals: dict[str, FloatArray]
    steps: int
    wall_s: float
    counts: dict[str, int]
    expected: int
    deadline_misses: int = 0
    startup_samples: int = 0
    stall_resends: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        """Loop samples per wall-clock second."""
        return self.steps / self.wall_s if self.wall_s > 0 else math.nan


def node_parameters(
    cfg: RunConfig,
    duration_s: float,
    mode: str,
    recording: bool,
    autostart: bool,
    qos_reliability: str = 'reliable',
) -> dict[str, dict[str, Any]]:
    """ROS parameters of each node ({node name: {name: value}}) for this run."""
    ros = {n: body['ros__parameters'] for n, body in cfg.as_ros_parameters().items()}
    common = {'mode': mode, 'qos_reliability': qos_reliability}
    # /clock subscriptions: the reference's own and the recorder's. Lockstep nodes run without
    # use_sim_time: a TimeSource would add one /clock delivery per node and sample, and the
    # reference generator checks every tick against the sample period itself.
    clock_subs = 1 + (1 if recording else 0)
    ros['piezo_plant'].update(
        common,
        duration_s=float(duration_s),
        min_subscribers=2 if recording else 1,
        min_clock_subscribers=clock_subs,
        autostart=autostart,
        # one process: one DDS participant, matched at once
        start_settle_s=0.0 if autostart else 0.5,
    )
    ahead = int(getattr(cfg.controller, 'lookahead_samples', 0)) > 0 or getattr(
        cfg.controller, 'feedforward', False
    )
    if mode == 'lockstep' and ahead:
        # The feedforward reads the reference ahead: the controller evaluates the reference
        # generator's own definition (nodes.controller_node notes).
        ref = ros['reference_generator']
        ros['ude_controller']['reference_ahead_source'] = 'definition'
        for name in parameter_names(ReferenceParameters):
            if name in ref:
                ros['ude_controller']['reference_ahead.' + name] = ref[name]
    extra = 1 if recording else 0
    ros['reference_generator'].update(common, use_sim_time=False, min_subscribers=1 + extra)
    ros['ude_controller'].update(
        common,
        use_sim_time=False,
        min_subscribers=1 + extra,
        min_diagnostics_subscribers=extra,
        diagnostics=diagnostics_mode('auto', mode),
    )
    return ros


def run_topics(params: dict[str, dict[str, Any]]) -> tuple[tuple[str, str], ...]:
    """The topics a run with these node parameters publishes (what its recorder records).

    Without a controller among them: every topic a loop may publish.
    """
    from ..topics import EXCITATION_TOPIC_TYPES, LOOP_TOPIC_TYPES

    if 'excitation_source' in params:
        return EXCITATION_TOPIC_TYPES
    ctrl = params.get('ude_controller')
    if ctrl is None:
        return LOOP_TOPIC_TYPES
    return loop_topics(diagnostics_mode(ctrl.get('diagnostics', 'auto'), ctrl['mode']))


def _overrides(values: dict[str, Any]) -> list[Any]:
    from rclpy.parameter import Parameter

    out = []
    for k, v in values.items():
        if isinstance(v, list) and not v:
            out.append(Parameter(k, Parameter.Type.BYTE_ARRAY, []))  # what YAML [] gives
        else:
            out.append(Parameter(k, value=v))
    return out


def _collect(recorder: Any, steps: int) -> dict[str, FloatArray]:
    from ..bag.cdr import decode_float64_many
    from ..diagnostics import ROW_FIELDS, decode_batches

    out = {}
    for name, topic in SIGNAL_TOPICS.items():
        chunks = recorder.payloads.get(topic)
        if chunks is None:
            continue  # not recorded in this run (batched diagnostics)
        out[name] = decode_float64_many(b''.join(chunks), len(chunks)) if chunks else np.zeros(0)
    batches = recorder.payloads.get(DIAGNOSTICS_TOPIC)
    if batches is not None:
        diag = decode_batches(batches)
        if diag.warnings:
            raise GraphError('; '.join(diag.warnings))
        for name in ROW_FIELDS[1:]:
            out[name] = getattr(diag, name)
    return out


class _DiagnosticSamples:
    """Samples held by the recorded diagnostics batches, counted as they arrive."""

    def __init__(self, recorder: Any) -> None:
        self._payloads = recorder.payloads.get(DIAGNOSTICS_TOPIC)
        self._seen = 0
        self.samples = 0

    def update(self) -> int:
        if self._payloads is not None and len(self._payloads) > self._seen:
            from ..diagnostics import rows_in

            new = self._payloads[self._seen :]
            self._seen += len(new)
            self.samples += sum(rows_in(p) for p in new)
        return self.samples


class SignalStream:
    """A lockstep run's signals fed to a metrics accumulator as the recorder receives them.

    Memory independent of the run's length: the reference, displacement and voltage values wait
    (8 bytes each) until the controller's diagnostics block for their samples arrives, then
    y_r, y_m, y and u of those samples go to ``accumulator.update`` (a
    `~ude_piezo_control.analysis.streaming.TrackingAccumulator`) and are dropped. The /clock
    ticks are checked as they come: re-sent ticks of a stalled plant are counted, a tick that
    goes backwards is another publisher's.
    """

    def __init__(self, accumulator: Any) -> None:
        from array import array

        self.accumulator = accumulator
        self._values = {t: array('d') for t in ('/reference', '/displacement', '/voltage')}
        self._ym = array('d')
        self.diagnostics_samples = 0
        self.blocks = 0
        self.problems: list[str] = []
        self.clock_resends = 0
        self._clock_backwards = 0
        self._last_tick: int | None = None

    def on_message(self, topic: str, payload: bytes, _log_time_ns: int) -> None:
        """The recorder's sink: one received message."""
        from .common import clock_ns, float64_data

        values = self._values.get(topic)
        if values is not None:
            values.append(float64_data(payload))
        elif topic == '/clock':
            tick = clock_ns(payload)
            if self._last_tick is not None:
                if tick == self._last_tick:
                    self.clock_resends += 1
                elif tick < self._last_tick:
                    self._clock_backwards += 1
            self._last_tick = tick
        elif topic == DIAGNOSTICS_TOPIC:
            self._on_block(payload)

    def _on_block(self, payload: bytes) -> None:
        from ..diagnostics import decode_block

        try:
            rows = decode_block(payload, self.blocks)
        except ValueError as exc:
            self.problems.append(str(exc))
            return
        self.blocks += 1
        want = np.arange(self.diagnostics_samples, self.diagnostics_samples + rows.shape[0])
        if not np.array_equal(rows[:, 0], want):
            self.problems.append(
                f'{DIAGNOSTICS_TOPIC}: block {self.blocks - 1} holds samples from '
                f'{rows[0, 0]:.0f}, expected {self.diagnostics_samples} (a block lost, or from '
                'another controller)'
            )
            return
        self._ym.frombytes(np.ascontiguousarray(rows[:, 1]).tobytes())
        self.diagnostics_samples += rows.shape[0]
        self.feed()

    def feed(self) -> None:
        """Hand every sample that has all its values to the accumulator."""
        r, y, u = (self._values[t] for t in ('/reference', '/displacement', '/voltage'))
        n = min(len(r), len(y), len(u), len(self._ym))
        if n == 0:
            return
        arrays = [np.frombuffer(a, dtype=np.float64, count=n).copy() for a in (r, self._ym, y, u)]
        self.accumulator.update(*arrays)
        for a in (r, y, u, self._ym):
            del a[:n]

    def update(self) -> int:
        """Samples of diagnostics received (for the recorded-counts check)."""
        return self.diagnostics_samples

    def finish(self) -> None:
        """Feed what the last block left waiting, once every count is in.

        The controller's last block and the last samples' values come from different
        publishers: the block may arrive before the final ``/voltage``, and nothing after it
        would hand those samples on.
        """
        self.feed()

    @property
    def foreign_clock(self) -> str | None:
        """Why /clock shows another publisher, or None."""
        if not self._clock_backwards:
            return None
        return (
            f'/clock went backwards {self._clock_backwards} time(s): another publisher of '
            '/clock shares this ROS domain (give the run its own --domain-id)'
        )


def _sample_counts(recorder: Any, diag: Any) -> dict[str, int]:
    """Recorded messages per topic, with the diagnostics batches counted in samples."""
    counts = dict(recorder.counts)
    if DIAGNOSTICS_TOPIC in counts:
        counts[DIAGNOSTICS_TOPIC] = diag.update()
    return counts


def _clock_resends(ticks: list[int]) -> tuple[int, str | None]:
    """Re-sent ticks of a lockstep plant's /clock, and a problem if some are not its own.

    A stalled plant repeats its last tick; any other departure from one increasing sequence
    is a /clock of another publisher (another graph in the same ROS domain), which would
    otherwise pass for re-sends.
    """
    if not ticks:
        return 0, None
    t = np.asarray(ticks, dtype=np.int64)
    steps = np.diff(t)
    resends = int(np.count_nonzero(steps == 0))
    backwards = int(np.count_nonzero(steps < 0))
    if backwards:
        return resends, (
            f'/clock went backwards {backwards} time(s): another publisher of '
            '/clock shares this ROS domain (give the run its own --domain-id)'
        )
    return resends, None


def _check_counts(counts: dict[str, int], expected: int, resends: int) -> list[str]:
    problems = []
    for topic, n in counts.items():
        want = expected + (resends if topic == '/clock' else 0)
        if n != want:
            what = ' samples' if topic == DIAGNOSTICS_TOPIC else ''
            problems.append(f'{topic}: recorded {n}{what} of {want} published')
    return problems


def run_graph(
    cfg: RunConfig,
    duration_s: float,
    *,
    mode: str = 'lockstep',
    processes: bool = False,
    domain_id: int | None = None,
    timeout_s: float | None = None,
    writer: Any = None,
    qos_reliability: str = 'reliable',
    monitor: Any = None,
    stream: SignalStream | None = None,
) -> GraphRun:
    """Run the closed loop over ROS topics for ``duration_s`` of (simulated) time.

    Raises :class:`GraphError` if the run times out, a node fails, or the recorder did not get
    every message that was published. ``monitor(recorder, processes)`` (process mode only) is
    called on every turn of the supervising loop, e.g. to inject a fault. With ``stream``
    (lockstep only) the recorder keeps nothing in memory and the signals go to the stream's
    accumulator as they arrive (`GraphRun.signals` is then empty).
    """
    if stream is not None and mode != 'lockstep':
        raise ValueError('a SignalStream needs lockstep mode')
    ensure_localhost()
    if writer is not None:
        writer.defer_errors = True  # a failed write stops the run between spins, not mid-sample
    steps = step_count(duration_s, cfg.sample_period_s)
    if timeout_s is None:
        timeout_s = 60.0 + steps / 500.0  # generous: a stalled loop makes no progress at all
    params = node_parameters(
        cfg, duration_s, mode, True, autostart=not processes, qos_reliability=qos_reliability
    )
    if processes:
        return _run_processes(
            params, steps, mode, domain_id, timeout_s, writer, qos_reliability, monitor, stream
        )
    return _run_in_process(
        params, steps, mode, domain_id, timeout_s, writer, qos_reliability, stream
    )


class InProcessGraph:
    """The loop's nodes in one context on one EventsExecutor (used by runs and tests).

    Parameters
    ----------
    params
        {node name: {parameter: value}} as made by :func:`node_parameters`.
    nodes
        Which of 'recorder', 'reference', 'controller', 'excitation', 'plant' to create.
    """

    def __init__(
        self,
        params: dict[str, dict[str, Any]],
        *,
        mode: str = 'lockstep',
        domain_id: int | None = None,
        writer: Any = None,
        qos_reliability: str = 'reliable',
        nodes: tuple[str, ...] = ('recorder', 'reference', 'controller', 'plant'),
        recorder_sink: Any = None,
    ) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor

        from . import controller_node, excitation_node, plant_node, recorder_node, reference_node

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.nodes: list[Any] = []
        self.recorder = self.reference = self.controller = self.plant = None
        self.excitation = None
        makers = {
            'recorder': lambda: recorder_node.make_node(
                context=self.context,
                topics=run_topics(params),
                writer=writer,
                keep=recorder_sink is None,
                sink=recorder_sink,
                parameter_overrides=_overrides({'mode': mode, 'qos_reliability': qos_reliability}),
            ),
            'reference': lambda: reference_node.make_node(
                context=self.context, parameter_overrides=_overrides(params['reference_generator'])
            ),
            'controller': lambda: controller_node.make_node(
                context=self.context, parameter_overrides=_overrides(params['ude_controller'])
            ),
            'plant': lambda: plant_node.make_node(
                context=self.context, parameter_overrides=_overrides(params['piezo_plant'])
            ),
            'excitation': lambda: excitation_node.make_node(
                context=self.context, parameter_overrides=_overrides(params['excitation_source'])
            ),
        }
        try:
            for name in ('recorder', 'reference', 'controller', 'excitation', 'plant'):
                if name in nodes:
                    node = makers[name]()
                    setattr(self, name, node)
                    self.nodes.append(node)
            self.executor = EventsExecutor(context=self.context)
            for n in self.nodes:
                self.executor.add_node(n)
        except BaseException:
            self.close()
            raise

    def spin_until(self, predicate: Any, timeout_s: float) -> bool:
        """Spin until ``predicate()`` is true or ``timeout_s`` of wall time has passed."""
        deadline = time.perf_counter() + timeout_s
        while not predicate():
            left = deadline - time.perf_counter()
            if left <= 0:
                return False
            self._raise_node_errors()
            self.executor.spin_once(timeout_sec=min(0.05, left))
        return True

    def _check(self) -> None:
        """Raise for a stop signal, a failed bag writer or a node's own error."""
        _check_stop(self.recorder)
        if self.recorder is not None:
            _check_writer(self.recorder.writer)
        self._raise_node_errors()

    def _raise_node_errors(self) -> None:
        for node in (self.reference, self.controller, self.excitation):
            if node is not None and node.errors:
                raise GraphError(f'{node.get_name()}: {node.errors[0]}')

    def run_until_finished(self, timeout_s: float) -> float:
        """Spin until the plant has run its samples; return the wall time it took."""
        from rclpy.task import Future

        plant = self.plant
        assert plant is not None
        done = Future()
        plant.on_finished = lambda: done.done() or done.set_result(True)
        if plant.finished:
            done.set_result(True)
        t0 = time.perf_counter()
        deadline = t0 + timeout_s

        # A busy EventsExecutor does not return at its timeout: a stop signal completes the
        # future instead (the handler runs between two callbacks).
        def wake() -> None:
            if not done.done():
                done.set_result(False)

        _wakers.append(wake)
        try:
            while not done.done():
                self.executor.spin_until_future_complete(done, timeout_sec=0.2)
                self._check()
                if time.perf_counter() > deadline:
                    raise GraphError(
                        f'timed out after {timeout_s:.0f} s at sample {plant.plant.step_index}'
                    )
        finally:
            _wakers.remove(wake)
        self._check()  # a stop signal completes the future too
        return time.perf_counter() - t0

    def close(self) -> None:
        """Destroy the nodes and shut the context down."""
        for n in self.nodes:
            n.destroy_node()
        self.nodes = []
        self.context.try_shutdown()

    def __enter__(self) -> 'InProcessGraph':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _run_in_process(
    params: dict[str, dict[str, Any]],
    steps: int,
    mode: str,
    domain_id: int | None,
    timeout_s: float,
    writer: Any,
    qos_reliability: str,
    stream: SignalStream | None = None,
) -> GraphRun:
    with InProcessGraph(
        params,
        mode=mode,
        domain_id=domain_id,
        writer=writer,
        qos_reliability=qos_reliability,
        recorder_sink=None if stream is None else stream.on_message,
    ) as g:
        wall = g.run_until_finished(timeout_s)
        rec, plant, ref, ctrl = g.recorder, g.plant, g.reference, g.controller
        assert rec is not None and plant is not None and ref is not None and ctrl is not None
        if mode == 'lockstep':
            # Let the recorder drain what is already in flight (no new samples come; the
            # controller sends its last diagnostics block once the loop is idle).
            diag = stream if stream is not None else _DiagnosticSamples(rec)
            g.spin_until(
                lambda: not _short(_sample_counts(rec, diag), steps, plant.stall_resends), 5.0
            )
            problems = _check_counts(_sample_counts(rec, diag), steps, plant.stall_resends)
            if stream is not None:
                stream.finish()
                problems += stream.problems
        else:
            published = {
                '/displacement': plant.ticks,
                '/reference': ref.published,
                '/voltage': ctrl.samples,
            }
            g.spin_until(lambda: all(rec.counts[t] >= n for t, n in published.items()), 5.0)
            problems = [
                f'{t}: recorded {rec.counts[t]} of {n} published'
                for t, n in published.items()
                if rec.counts[t] != n
            ]
        if problems:
            raise GraphError('messages lost: ' + '; '.join(problems))
        return GraphRun(
            {} if stream is not None else _collect(rec, steps),
            steps,
            wall,
            dict(rec.counts),
            steps,
            plant.deadline_misses,
            plant.startup_samples,
            plant.stall_resends,
        )


def _short(counts: dict[str, int], steps: int, resends: int) -> bool:
    return any(n < steps + (resends if t == '/clock' else 0) for t, n in counts.items())


def executable(name: str) -> str:
    """Path of one of our executables: next to this Python, or on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise GraphError(f'executable {name!r} not found (is the package installed?)')
    return found


def _run_processes(
    params: dict[str, dict[str, Any]],
    steps: int,
    mode: str,
    domain_id: int | None,
    timeout_s: float,
    writer: Any,
    qos_reliability: str,
    monitor: Any = None,
    stream: SignalStream | None = None,
) -> GraphRun:
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Empty

    from . import recorder_node

    env = dict(os.environ)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    _remove_stale_graph_dirs()
    tmp = tempfile.mkdtemp(prefix=f'{GRAPH_DIR_PREFIX}{os.getpid()}_')
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Any] = {}
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    rec = None
    executor = None
    try:
        files = {}
        for node in ('piezo_plant', 'reference_generator', 'ude_controller'):
            path = Path(tmp) / f'{node}.yaml'
            path.write_text(yaml.safe_dump({node: {'ros__parameters': params[node]}}))
            files[node] = path
        rec = recorder_node.make_node(
            context=ctx,
            topics=run_topics(params),
            writer=writer,
            keep=stream is None,
            sink=None if stream is None else stream.on_message,
            parameter_overrides=_overrides({'mode': mode, 'qos_reliability': qos_reliability}),
        )
        starter = rec.create_publisher(Empty, '/piezo_plant/start', 10)
        for comp, node in (
            ('reference', 'reference_generator'),
            ('controller', 'ude_controller'),
            ('plant', 'piezo_plant'),
        ):
            logs[comp] = open(Path(tmp) / f'{node}.log', 'w+b')
            procs[comp] = subprocess.Popen(
                _dies_with_parent(
                    [
                        executable(EXECUTABLES[comp]),
                        '--ros-args',
                        '--params-file',
                        str(files[node]),
                    ]
                ),
                env=env,
                stdout=logs[comp],
                stderr=subprocess.STDOUT,
            )
        executor = EventsExecutor(context=ctx)
        executor.add_node(rec)
        t_start = time.perf_counter()
        deadline = t_start + timeout_s
        # Start once the recorder hears every loop topic and the plant hears the starter.
        # In wall-clock mode nothing publishes /clock.
        needed = [t for t, _ in rec.topics if mode == 'lockstep' or t != '/clock']
        while not (
            all(rec.matched()[t] >= 1 for t in needed) and starter.get_subscription_count() >= 1
        ):
            executor.spin_once(timeout_sec=0.01)
            _check_stop(rec)
            _check_alive(procs, logs, tmp)
            if time.perf_counter() > deadline:
                raise GraphError('timed out waiting for the nodes to connect')
        if not os.environ.get(KEEP_LOGS_ENV):
            # The nodes have read their parameter files and hold their logs open: nothing is
            # left behind even if this process is killed from here on.
            shutil.rmtree(tmp, ignore_errors=True)
        starter.publish(Empty())
        t0 = time.perf_counter()
        progress, progress_t = -1, t0
        while procs['plant'].poll() is None:
            executor.spin_once(timeout_sec=0.05)
            _check_stop(rec)
            _check_writer(writer)
            if monitor is not None:
                monitor(rec, procs)
            for comp in ('reference', 'controller'):
                if procs[comp].poll() is not None:
                    raise GraphError(
                        f'{EXECUTABLES[comp]} exited with status '
                        f'{procs[comp].returncode}: {_tail(logs[comp])}'
                    )
            now = time.perf_counter()
            done = rec.counts['/voltage']
            if done != progress:
                progress, progress_t = done, now
            elif now - progress_t > STALL_TIMEOUT_S:
                raise GraphError(
                    f'the loop stalled at sample {done} (no command for '
                    f'{STALL_TIMEOUT_S:.0f} s); recorder counts {rec.counts}; '
                    + '; '.join(f'{EXECUTABLES[c]}: {_tail(logs[c])}' for c in procs)
                )
            if now > deadline:
                raise GraphError(
                    f'timed out after {timeout_s:.0f} s; recorder counts {rec.counts}'
                )
        wall = time.perf_counter() - t0
        _check_stop(rec)
        if procs['plant'].returncode != 0:
            raise GraphError(
                f'plant_node exited with status {procs["plant"].returncode}: '
                f'{_tail(logs["plant"])}'
            )
        drain_until = time.perf_counter() + 10.0
        if mode == 'lockstep':
            diag = stream if stream is not None else _DiagnosticSamples(rec)
            while (
                _short(_sample_counts(rec, diag), steps, 0) and time.perf_counter() < drain_until
            ):
                executor.spin_once(timeout_sec=0.01)
            if stream is not None:
                resends, foreign = stream.clock_resends, stream.foreign_clock
            else:
                resends, foreign = _clock_resends(rec.times['/clock'])
            problems = _check_counts(_sample_counts(rec, diag), steps, resends)
            if foreign:
                problems.append(foreign)
            if stream is not None:
                stream.finish()
                problems += stream.problems
        else:
            # Wall clock: the plant publishes exactly `steps` samples; the other counts are
            # the nodes' own (commands answer the measurements they got, late or not).
            while rec.counts['/displacement'] < steps and time.perf_counter() < drain_until:
                executor.spin_once(timeout_sec=0.01)
            resends = 0
            n = rec.counts['/displacement']
            problems = [] if n == steps else [f'/displacement: recorded {n} of {steps}']
        if problems:
            raise GraphError('messages lost: ' + '; '.join(problems))
        signals = {} if stream is not None else _collect(rec, steps)
        return GraphRun(signals, steps, wall, dict(rec.counts), steps, 0, resends)
    except BaseException:
        # A failed or interrupted run: what a live controller still holds is part of the bag
        # too. The plant stops first (the loop goes idle and the controller sends its last
        # block), within DRAIN_S (less after a stop signal: the run must end within 1 s).
        if rec is not None and executor is not None:
            _drain_diagnostics(
                executor,
                rec,
                procs.get('plant'),
                procs.get('controller'),
                DRAIN_S / 2 if _stop_signal else DRAIN_S,
            )
        raise
    finally:
        stop_processes(procs)
        for f in logs.values():
            f.close()
        if rec is not None:
            rec.destroy_node()
        ctx.try_shutdown()
        if os.environ.get(KEEP_LOGS_ENV):
            sys.stderr.write(f'node logs kept in {tmp}\n')
        else:
            shutil.rmtree(tmp, ignore_errors=True)


#: Temporary directories of process-mode runs: ``<prefix><pid of the runner>_<random>``.
GRAPH_DIR_PREFIX = 'ude_piezo_graph_'


def _remove_stale_graph_dirs() -> None:
    """Remove the temporary directories of process-mode runs whose runner no longer exists.

    A runner removes its own directory once the nodes have started; only a runner killed while
    they were starting leaves one behind, and the next run clears it.
    """
    for path in Path(tempfile.gettempdir()).glob(f'{GRAPH_DIR_PREFIX}*_*'):
        pid_text = path.name[len(GRAPH_DIR_PREFIX) :].split('_', 1)[0]
        if not pid_text.isdigit() or Path(f'/proc/{pid_text}').exists():
            continue
        shutil.rmtree(path, ignore_errors=True)


#: Run in the child before the node's executable: the kernel sends it SIGTERM when this
#: process dies (PR_SET_PDEATHSIG survives exec), and it exits at once if this process is
#: already gone.
_TRAMPOLINE = (
    'import ctypes, os, signal, sys\n'
    'ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)\n'
    'os.getppid() == int(sys.argv[1]) or sys.exit(1)\n'
    'os.execv(sys.argv[2], sys.argv[2:])\n'
)


def _dies_with_parent(argv: list[str]) -> list[str]:
    """``argv`` wrapped so that the child is terminated when this process dies (Linux)."""
    if not sys.platform.startswith('linux'):
        return argv
    exe = argv[0]
    with open(exe, 'rb') as f:
        script = f.read(2) == b'#!'
    # A console script is a Python file: exec this interpreter on it (its shebang may not be
    # this interpreter).
    target = [sys.executable, exe, *argv[1:]] if script else argv
    return [sys.executable, '-c', _TRAMPOLINE, str(os.getpid()), *target]


#: After a process-mode run ends (or fails), a live controller's last diagnostics block is
#: received for at most this long (it sends it once the loop has been idle for 50 ms).
DRAIN_S = 1.0


def _drain_diagnostics(
    executor: Any, recorder: Any, plant: Any, controller: Any, limit_s: float
) -> None:
    """Stop the plant, then spin the recorder until a live controller's last block came."""
    if DIAGNOSTICS_TOPIC not in recorder.counts or controller is None:
        return
    if plant is not None and plant.poll() is None:
        plant.send_signal(signal.SIGINT)
    deadline = time.perf_counter() + limit_s
    seen, quiet_since = recorder.counts[DIAGNOSTICS_TOPIC], time.perf_counter()
    arrived = False
    while time.perf_counter() < deadline:  # a controller stopping now sends it as it exits
        executor.spin_once(timeout_sec=0.02)
        now = time.perf_counter()
        if recorder.counts[DIAGNOSTICS_TOPIC] != seen:
            seen, quiet_since, arrived = recorder.counts[DIAGNOSTICS_TOPIC], now, True
        elif arrived and now - quiet_since > 0.2:
            # Quiet after a block: done. Before one, wait to the limit (a loaded machine
            # took more than 0.2 s for the controller to notice the idle loop; a CI run lost
            # its last 499 samples so).
            return


def stop_processes(procs: dict[str, 'subprocess.Popen[bytes]'], timeout_s: float = 10.0) -> None:
    """Ctrl-C each process we started that still runs; kill (by its pid) what ignores it."""
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in procs.values():
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _check_alive(procs: dict[str, Any], logs: dict[str, Any], tmp: str) -> None:
    for comp, proc in procs.items():
        if proc.poll() is not None:
            raise GraphError(
                f'{EXECUTABLES[comp]} exited with status {proc.returncode} '
                f'before the run started: {_tail(logs[comp])}'
            )


def _tail(log: Any) -> str:
    """The last lines of a node's log (an open file shared with the node: read by pread, so
    the node's write position is not moved, and readable after its directory was removed)."""
    try:
        fd = log.fileno()
        size = os.fstat(fd).st_size
        start = max(0, size - 4096)
        text = os.pread(fd, size - start, start).decode('utf-8', errors='replace')
    except (OSError, ValueError):
        return '(no output)'
    lines = text.strip().splitlines()
    return ' | '.join(lines[-3:]) if lines else '(no output)'
