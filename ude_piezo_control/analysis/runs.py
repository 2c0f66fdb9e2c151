"""The metrics of a run, whoever ran it: an offline simulation, the ROS graph, a bag.

``simulate_run`` runs the compiled loop and computes its metrics as it goes;
``metrics_of`` turns full traces or a streamed run into the dict ``ude-piezo simulate --json``
prints; ``run_stability_inputs`` is what the stability verdict needs from a configuration
(with the linear loop of `~ude_piezo_control.analysis.linear`); ``wallclock_metrics`` are
those of a wall-clock run from the controller's own diagnostics; ``run_parameters`` is the run
info a bag stores.
"""

from __future__ import annotations

import math
from typing import Any

from ..config import RunConfig, load_samples_csv
from ..core.reference import Reference
from ..core.simulate import SimulationResult
from .metrics import plant_input_limits_v, tracking_metrics
from .streaming import StreamedRun


def build_reference(cfg: RunConfig) -> Reference:
    """The reference of a run (CSV samples read here, outside the pure core)."""
    return cfg.reference.build(load_samples_csv)


def input_limits_v(cfg: RunConfig) -> tuple[float, float]:
    """Limits of the input the plant receives: amplifier saturation and controller clip."""
    p, c = cfg.plant, cfg.controller
    return plant_input_limits_v(
        (p.input_voltage_min_v, p.input_voltage_max_v), (c.voltage_min_v, c.voltage_max_v)
    )


def fundamental_period_s(reference: Reference) -> float | None:
    """The period of ``reference``: None when it has none.

    A multisine repeats with the greatest common divisor of its frequencies (taken as exact
    fractions with denominators up to 1000), not with its lowest one.
    """
    from fractions import Fraction

    from ..core.reference import Clipped, Multisine

    inner = reference.inner if isinstance(reference, Clipped) else reference
    if isinstance(inner, Multisine):
        g = Fraction(0)
        for f in inner.frequencies_hz:
            a, b = g, Fraction(f).limit_denominator(1000)
            while b:
                a, b = b, a % b
            g = a
        return 1.0 / float(g) if g > 0 else None
    return reference.period_s


def run_stability_inputs(cfg: RunConfig, reference_m: Any = None) -> dict[str, Any]:
    """The keyword arguments of :func:`tracking_metrics` that ``cfg`` determines.

    ``voltage_limits_v`` (:func:`input_limits_v`), ``lsb_m``, ``noise_std_m`` and
    ``linear`` (:func:`~ude_piezo_control.analysis.linear.linear_stability`). For a reference
    other than a sine or triangle, the hysteresis slopes are those of a branch as long as the
    motion: the extent of ``reference_m`` (the run's reference samples) together with the
    rest position 0 m the stage starts from; without samples, the whole range.
    """
    import numpy as np

    from .linear import linear_stability

    ptp = None
    if reference_m is not None and cfg.reference.waveform not in ('sine', 'triangle'):
        r = np.asarray(reference_m, dtype=float)
        r = r[np.isfinite(r)]
        if r.size:
            ptp = float(max(np.max(r), 0.0) - min(np.min(r), 0.0))
    return {
        'voltage_limits_v': input_limits_v(cfg),
        'lsb_m': cfg.plant.sensor_resolution_m or 1.2e-9,
        'noise_std_m': cfg.plant.sensor_noise_std_m,
        'linear': linear_stability(cfg, peak_to_peak_m=ptp),
    }


def reference_frequency_hz(cfg: RunConfig) -> float | None:
    """The reference frequency of a sine or triangle run (None for other waveforms)."""
    return cfg.reference.frequency_hz if cfg.reference.waveform in ('sine', 'triangle') else None


def ramp_period_s(cfg: RunConfig) -> float | None:
    """The period of a triangle reference (its ramps are measured), else None."""
    return 1.0 / cfg.reference.frequency_hz if cfg.reference.waveform == 'triangle' else None


def metrics_of(
    cfg: RunConfig, result: SimulationResult | StreamedRun, reference: Reference
) -> dict[str, Any]:
    """The metrics dict of ``ude-piezo simulate --json`` for a finished run.

    ``result`` holds the full traces (:func:`~ude_piezo_control.core.simulate.simulate`) or
    was computed streaming (:func:`~ude_piezo_control.analysis.streaming.run_streaming`): the
    same numbers either way.
    """
    if isinstance(result, SimulationResult):
        m = tracking_metrics(
            result.reference_m,
            result.reference_model_m,
            result.measurement_m,
            result.command_v,
            result.sample_period_s,
            period_s=fundamental_period_s(reference),
            frequency_hz=reference_frequency_hz(cfg),
            ramp_period_s=ramp_period_s(cfg),
            **run_stability_inputs(cfg, result.reference_m),
        )
    else:
        inputs = run_stability_inputs(cfg, result.accumulator.reference_extent_m)
        inputs.pop('voltage_limits_v')  # the accumulator counted saturation with input_limits_v
        m = result.accumulator.metrics(**inputs)
    m['preset'] = cfg.preset
    m['controller_type'] = cfg.controller_type
    m['waveform'] = cfg.reference.waveform
    m['controller_state_max'] = [
        float(x) if math.isfinite(x) else math.inf for x in result.controller_state_max
    ]
    return m


def simulate_run(
    cfg: RunConfig, duration_s: float, engine: str = 'compiled', trace: str | None = None
) -> dict[str, Any]:
    """Simulate ``cfg`` offline for ``duration_s`` and return its metrics.

    The metrics are computed streaming (memory independent of the duration); ``trace``: a
    ``.npy`` file for every signal of the run, written as it goes (refused up front when it
    would not fit on its disk).
    """
    from ..core.simulate import ClosedLoop, step_count
    from .streaming import TraceWriter, TrackingAccumulator, run_streaming

    ref = build_reference(cfg)
    loop = ClosedLoop(cfg.plant, cfg.controller, ref, engine=engine)  # type: ignore[arg-type]
    ts = loop.sample_period_s
    steps = step_count(duration_s, ts)
    acc = TrackingAccumulator(
        steps,
        ts,
        input_limits_v(cfg),
        fundamental_period_s(ref),
        reference_frequency_hz(cfg),
        ramp_period_s(cfg),
    )
    writer = None if trace is None else TraceWriter(trace, steps, ts)
    try:
        run = run_streaming(loop, steps, acc, writer)
    finally:
        if writer is not None:
            writer.close()
    m = metrics_of(cfg, run, ref)
    m['engine'] = engine
    m['duration_s'] = steps * ts
    if trace is not None:
        m['trace'] = trace
    return m


def run_parameters(cfg: RunConfig, params: dict[str, Any]) -> dict[str, Any]:
    """Everything an offline analysis needs to know about a run (stored in its bag)."""
    return {'nodes': params, 'preset': cfg.preset}


def wallclock_metrics(cfg: RunConfig, sig: dict[str, Any], ref: Reference) -> dict[str, Any]:
    """Metrics of a wall-clock run from the controller's own diagnostics (one per command).

    The controller answers each measurement it gets; its y_m and e = y_m - y are exact for
    those samples, so e is taken from ``tracking_error``, y = y_m - e, and y_r from the
    reference values the controller used are not recorded per command: e_r is left out (None).
    """
    import numpy as np

    ym = sig['reference_model_m']
    e = sig['tracking_error_m']
    n = min(ym.size, e.size, sig['command_v'].size)
    y = ym[:n] - e[:n]
    m = tracking_metrics(
        ym[:n],
        ym[:n],
        y,
        sig['command_v'][:n],
        cfg.sample_period_s,
        period_s=fundamental_period_s(ref),
        frequency_hz=cfg.reference.frequency_hz,
        **run_stability_inputs(cfg, ym[:n]),
    )
    m['rms_ref_error_m'] = None
    m['max_abs_ref_error_m'] = None
    m['startup_max_abs_ref_error_m'] = None  # e_r needs the reference of each command
    m['settling_time_s'] = None
    m['run_rms_ref_error_m'] = None
    m['rma'] = m['max_abs_error_m'] / float(np.ptp(ym[n // 2 : n])) if n > 1 else None
    m['steps'] = int(sig['measurement_m'].size)
    m['commands'] = int(n)
    return m
