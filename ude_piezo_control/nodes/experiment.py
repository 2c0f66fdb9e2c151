"""``ude-piezo experiment``: run the ROS graph, record it, and compute the run's metrics."""

from __future__ import annotations

from typing import Any

from ..analysis.runs import (
    build_reference,
    fundamental_period_s,
    input_limits_v,
    ramp_period_s,
    reference_frequency_hz,
    run_parameters,
    run_stability_inputs,
    wallclock_metrics,
)
from ..config import RunConfig


def experiment_run(
    cfg: RunConfig,
    duration_s: float,
    *,
    mode: str = 'lockstep',
    processes: bool = False,
    bag_dir: str | None = None,
    domain_id: int | None = None,
) -> dict[str, Any]:
    """Run the ROS graph, optionally record it, and return the metrics of the run.

    The keys are those of :func:`simulate_run` plus ``steps_per_s``, ``mode``,
    ``processes``, ``recorded`` (messages per topic), ``bag`` and, in wall-clock mode,
    ``deadline_misses``. Lockstep metrics are computed as the run goes (the recorder feeds a
    `~ude_piezo_control.analysis.streaming.TrackingAccumulator`): memory independent of the
    duration, the same numbers as the whole traces give.
    """
    from .. import __version__
    from ..analysis.streaming import TrackingAccumulator
    from ..core.simulate import step_count
    from .graph import SignalStream, node_parameters, run_graph

    ref = build_reference(cfg)
    stream = None
    if mode == 'lockstep':
        steps = step_count(duration_s, cfg.sample_period_s)
        stream = SignalStream(
            TrackingAccumulator(
                steps,
                cfg.sample_period_s,
                input_limits_v(cfg),
                fundamental_period_s(ref),
                reference_frequency_hz(cfg),
                ramp_period_s(cfg),
            )
        )

    writer = None
    if bag_dir is not None:
        from ..bag.writer import BagWriter

        writer = BagWriter(bag_dir)
        writer.write_run_info(
            run_parameters(cfg, node_parameters(cfg, duration_s, mode, True, not processes)),
            __version__,
        )
    try:
        run = run_graph(
            cfg,
            duration_s,
            mode=mode,
            processes=processes,
            domain_id=domain_id,
            writer=writer,
            stream=stream,
        )
    finally:
        if writer is not None:
            writer.close()
    sig = run.signals
    if stream is not None:
        acc = stream.accumulator
        inputs = run_stability_inputs(cfg, acc.reference_extent_m)
        inputs.pop('voltage_limits_v')  # the accumulator counted saturation with input_limits_v
        m = acc.metrics(**inputs)
    else:
        m = wallclock_metrics(cfg, sig, ref)
        m['deadline_misses'] = run.deadline_misses
        m['startup_samples'] = run.startup_samples
    m.update(
        preset=cfg.preset,
        controller_type=cfg.controller_type,
        waveform=cfg.reference.waveform,
        mode=mode,
        processes=processes,
        steps_per_s=run.steps_per_s,
        wall_s=run.wall_s,
        recorded=run.counts,
        bag=bag_dir,
        duration_s=run.steps * cfg.sample_period_s,
    )
    return m


def excite_run(
    cfg: RunConfig,
    excitation: Any,
    duration_s: float,
    *,
    bag_dir: str,
    domain_id: int | None = None,
    mode: str = 'lockstep',
) -> dict[str, Any]:
    """Drive the simulated stage open loop with ``excitation`` and record it.

    The plant of ``cfg`` and an ``excitation_source`` node (`ExcitationParameters`) run in one
    process; the recorder writes ``/clock``, ``/voltage`` and ``/displacement`` to ``bag_dir``
    (the run info holds both nodes' parameters). Returns the counts, the crest factor, the
    wall time and the bag.

    ``lockstep``: every sample exchanged (`GraphError` if a message was lost). ``wallclock``:
    the plant samples on its timer and the excitation publishes on its own, as against an
    outside stage driver; there is no /clock, commands and displacements are paired by log
    time in ``identify``, and the plant's deadline misses are returned. At 100 kHz rclpy
    cannot keep up (DESIGN.md): give a sample period it can (e.g. 1 ms).
    """
    from .. import __version__
    from ..bag.writer import BagWriter
    from ..core.simulate import step_count
    from .graph import GraphError, InProcessGraph, node_parameters

    ts = cfg.sample_period_s
    if abs(excitation.sample_period_s - ts) > 1e-15:
        excitation = excitation.replace(sample_period_s=ts)
    if mode not in ('lockstep', 'wallclock'):
        raise ValueError(f"mode must be 'lockstep' or 'wallclock', not {mode!r}")
    lockstep = mode == 'lockstep'
    steps = step_count(duration_s, ts)
    plant = node_parameters(cfg, duration_s, mode, True, True)['piezo_plant']
    # The recorder hears displacement; in lockstep excitation and recorder hear /clock.
    plant.update(min_subscribers=1, min_clock_subscribers=2 if lockstep else 0, start_settle_s=0.0)
    exc = dict(excitation.as_dict(), mode=mode, qos_reliability='reliable')
    exc['min_subscribers'] = 2  # the plant and the recorder
    params = {'piezo_plant': plant, 'excitation_source': exc}
    writer = BagWriter(bag_dir)
    try:
        writer.write_run_info({'nodes': params, 'preset': cfg.preset}, __version__)
        with InProcessGraph(
            params,
            mode=mode,  # the recorder's too: wall-clock log times, not /clock's
            domain_id=domain_id,
            writer=writer,
            nodes=('recorder', 'excitation', 'plant'),
        ) as g:
            rec, plant_node = g.recorder, g.plant
            assert rec is not None and plant_node is not None
            wall = g.run_until_finished(60.0 + (steps / 500.0 if lockstep else duration_s))
            if lockstep:
                g.spin_until(lambda: min(rec.counts.values()) >= steps, 5.0)
            else:
                assert g.excitation is not None
                g.excitation.stop()  # no commands after the plant's last sample
                g.spin_until(lambda: False, 0.2)  # what is still in flight
            counts = dict(rec.counts)
            misses = getattr(plant_node, 'deadline_misses', None)
    finally:
        writer.close()
    extra: dict[str, Any] = {}
    if lockstep:
        want = {t: steps + (plant_node.stall_resends if t == '/clock' else 0) for t in counts}
        if counts != want:
            raise GraphError(f'messages lost: recorded {counts}, published {want}')
    else:
        extra = {'mode': mode, 'deadline_misses': misses}
    return {
        **extra,
        'steps': steps,
        'sample_period_s': ts,
        'wall_s': wall,
        'recorded': counts,
        'signal': excitation.signal,
        'crest_factor': excitation.build().crest_factor(),
        'bag': bag_dir,
    }
