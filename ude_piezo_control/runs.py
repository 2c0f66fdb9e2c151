"""Glue between a :class:`~ude_piezo_control.config.RunConfig` and the core: build, run, measure."""

from __future__ import annotations

import math
from typing import Any

from .analysis.metrics import tracking_metrics
from .config import RunConfig, load_samples_csv
from .core.reference import Reference
from .core.simulate import SimulationResult, simulate


def build_reference(cfg: RunConfig) -> Reference:
    """The reference of a run (CSV samples read here, outside the pure core)."""
    return cfg.reference.build(load_samples_csv)


def metrics_of(cfg: RunConfig, result: SimulationResult, reference: Reference) -> dict[str, Any]:
    """The metrics dict of ``ude-piezo simulate --json`` for a finished run."""
    p = cfg.controller
    period = reference.period_s
    freq = cfg.reference.frequency_hz if cfg.reference.waveform in ('sine', 'triangle') \
        else None
    m = tracking_metrics(result.reference_m, result.reference_model_m, result.measurement_m,
                         result.command_v, result.sample_period_s,
                         (p.voltage_min_v, p.voltage_max_v), period, freq,
                         lsb_m=cfg.plant.sensor_resolution_m or 1.2e-9)
    m['preset'] = cfg.preset
    m['waveform'] = cfg.reference.waveform
    m['controller_state_max'] = [float(x) if math.isfinite(x) else math.inf
                                 for x in result.controller_state_max]
    return m


def simulate_run(cfg: RunConfig, duration_s: float, engine: str = 'compiled') -> dict[str, Any]:
    """Simulate ``cfg`` offline for ``duration_s`` and return its metrics."""
    ref = build_reference(cfg)
    result = simulate(cfg.plant, cfg.controller, ref, duration_s, engine=engine)  # type: ignore[arg-type]
    m = metrics_of(cfg, result, ref)
    m['engine'] = engine
    m['duration_s'] = result.steps * result.sample_period_s
    return m
