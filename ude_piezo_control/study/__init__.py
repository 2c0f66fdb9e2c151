"""Comparison of controllers and sweeps (reference frequency; damping x resonance), offline.

What ``ude-piezo compare`` and ``ude-piezo sweep`` run, by concern:

- :mod:`.designs`: which controllers exist (``ude:paper``, ``ude:tuned``,
  ``ude:conventional``, ``pid``, ``inverse-pi+pi``) and where each design comes from, the
  tuned files from the package's own ``config/`` (never the working directory's);
- :mod:`.cases`: one design simulated on one plant (compiled core) and its metrics;
- :mod:`.pool`: many cases on worker processes (2 by default: both cores);
- :mod:`.sweeps`: :func:`compare`, :func:`frequency_sweep`, :func:`robustness_map`;
- :mod:`.formatting`: their text tables;
- the figures are :mod:`ude_piezo_control.analysis.study_figures` (matplotlib only there);
  :func:`plot_sweep` and :func:`plot_map` here draw them with this package's labels.

Every name the package offered as ``ude_piezo_control.study`` before its split is here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..analysis import study_figures
from ..analysis.study_figures import sweep_series
from .cases import (
    METRICS,
    MIN_PERIODS,
    NOTES,
    SETTLE_TIME_CONSTANTS,
    design_linear_stability,
    run_design,
    run_duration_s,
)
from .designs import (
    CONTROLLERS,
    LABELS,
    Design,
    Designer,
    check_controllers,
    load_controller,
    rescale_design,
    tuned_design,
    tuned_dirs,
    tuned_files,
    tuned_yaml,
    with_frequency,
)
from .formatting import format_compare, format_map, format_sweep
from .pool import run_pool
from .sweeps import (
    MAP_DAMPING,
    MAP_RESONANCE_FACTORS,
    NOMINAL_RESONANCE_HZ,
    SWEEP_FREQUENCIES_HZ,
    compare,
    frequency_sweep,
    robustness_map,
)


def plot_sweep(result: dict[str, Any], path: str | Path) -> Path:
    """PNG of a frequency sweep (:func:`~ude_piezo_control.analysis.study_figures.plot_sweep`)."""
    return study_figures.plot_sweep(result, path, LABELS)


def plot_map(result: dict[str, Any], path: str | Path) -> Path:
    """PNG of a robustness map (:func:`~ude_piezo_control.analysis.study_figures.plot_map`)."""
    return study_figures.plot_map(result, path, LABELS)


__all__ = [
    'CONTROLLERS',
    'Design',
    'Designer',
    'LABELS',
    'MAP_DAMPING',
    'MAP_RESONANCE_FACTORS',
    'METRICS',
    'MIN_PERIODS',
    'NOMINAL_RESONANCE_HZ',
    'NOTES',
    'SETTLE_TIME_CONSTANTS',
    'SWEEP_FREQUENCIES_HZ',
    'check_controllers',
    'compare',
    'design_linear_stability',
    'format_compare',
    'format_map',
    'format_sweep',
    'frequency_sweep',
    'load_controller',
    'plot_map',
    'plot_sweep',
    'rescale_design',
    'robustness_map',
    'run_design',
    'run_duration_s',
    'run_pool',
    'sweep_series',
    'tuned_design',
    'tuned_dirs',
    'tuned_files',
    'tuned_yaml',
    'with_frequency',
]
