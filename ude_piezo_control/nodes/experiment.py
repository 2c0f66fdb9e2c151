"""``ude-piezo experiment``: run the ROS graph, record it, and compute the run's metrics."""

from __future__ import annotations

from typing import Any

from ..analysis.runs import (
    build_reference,
    fundamental_period_s,
    input_limits_v,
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
