"""Output-feedback UDE tracking control of a piezoelectric nanopositioning stage.

The Python API, for notebooks and scripts (every name is imported on first use, so
``import ude_piezo_control`` stays cheap for the nodes and the CLI):

- configuration: `build_config` (preset < files < frequency < ``--set``-style overrides),
  `RunConfig`, `PlantParameters`, `ControllerParameters`, `ReferenceParameters`;
- offline runs: `simulate` (every signal as arrays, `SimulationResult`) and `simulate_run`
  (the metrics dict of ``ude-piezo simulate --json``, computed as the run goes);
- design: `design_report` (margins, poles, harmonics of a design, as ``ude-piezo design``);
- comparison: `compare` (controllers x frequencies, as ``ude-piezo compare``);
- bags: `read_bag` (per-topic arrays), `load_run` / `analyze` (a recorded run and its metrics,
  as ``ude-piezo analyze``), `fig6` (the paper's Fig. 6 of recorded runs, as a PNG).

SI units everywhere (m, V, s, Hz).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = '0.1.0'

#: Public name -> the module that defines it.
_API = {
    'build_config': 'ude_piezo_control.config',
    'RunConfig': 'ude_piezo_control.config',
    'PlantParameters': 'ude_piezo_control.core.plant',
    'ControllerParameters': 'ude_piezo_control.core.ude',
    'ReferenceParameters': 'ude_piezo_control.core.reference',
    'simulate': 'ude_piezo_control.core.simulate',
    'SimulationResult': 'ude_piezo_control.core.simulate',
    'simulate_run': 'ude_piezo_control.analysis.runs',
    'design_report': 'ude_piezo_control.design.report',
    'compare': 'ude_piezo_control.study',
    'read_bag': 'ude_piezo_control.bag.reader',
    'load_run': 'ude_piezo_control.analysis.bagrun',
    'analyze': 'ude_piezo_control.analysis.bagrun',
    'fig6': 'ude_piezo_control.analysis.figures',
}

__all__ = ['__version__', *_API]


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
