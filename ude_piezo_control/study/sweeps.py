"""The studies: every controller side by side, error against frequency, a robustness map.

Each returns a JSON-able dict (the ``--json`` output of ``ude-piezo compare`` / ``sweep``).
The sweeps run on worker processes (:func:`~ude_piezo_control.study.pool.run_pool`); every run
is long enough for its window to give a stability verdict
(:func:`~ude_piezo_control.study.cases.run_duration_s`).
"""

from __future__ import annotations

from typing import Any, Sequence

from ..config import RunConfig
from ..core.errors import ParameterError
from ..core.plant import PlantParameters
from ..core.reference import ReferenceParameters
from ..progress import ProgressBar
from .cases import MIN_PERIODS, NOTES, check_frequencies, result_row, run_design
from .designs import CONTROLLERS, Design, Designer, check_controllers
from .pool import run_pool

__all__ = [
    'MAP_DAMPING',
    'MAP_RESONANCE_FACTORS',
    'NOMINAL_RESONANCE_HZ',
    'SWEEP_FREQUENCIES_HZ',
    'compare',
    'frequency_sweep',
    'robustness_map',
]

#: Default grid of the frequency sweep, Hz (10 Hz .. 2 kHz; 1450 Hz = 50 % of fn).
SWEEP_FREQUENCIES_HZ = (
    10.0,
    20.0,
    50.0,
    100.0,
    200.0,
    300.0,
    500.0,
    700.0,
    900.0,
    1100.0,
    1300.0,
    1450.0,
    1700.0,
    2000.0,
)
#: Default grid of the robustness map: damping ratios and resonance factors (x 2900 Hz).
MAP_DAMPING = (0.03, 0.05, 0.08, 0.1, 0.12, 0.15, 0.2, 0.3)
MAP_RESONANCE_FACTORS = (0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
NOMINAL_RESONANCE_HZ = 2900.0


# --- compare ----------------------------------------------------------------------------------


def compare(
    cfg: RunConfig,
    frequencies_hz: Sequence[float],
    *,
    duration_s: float = 0.5,
    controllers: Sequence[str] = CONTROLLERS,
    tuned_mode: str = 'tune',
    progress: bool = False,
) -> dict[str, Any]:
    """Every controller at every frequency: one row per pair (JSON-able dict).

    Returns
    -------
    dict
        ``rows`` (controller, frequency_hz, rms_error_m, max_abs_error_m, rma,
        rms_ref_error_m, stable, ...), ``controllers``, ``frequencies_hz``, ``preset``,
        ``duration_s``, ``designs`` (the origin of each design), ``notes``.
    """
    controllers = check_controllers(controllers)
    freqs = check_frequencies(frequencies_hz)
    designer = Designer(cfg, tuned_mode=tuned_mode)
    rows, designs = [], {}
    total = len(controllers) * len(freqs)
    with ProgressBar('compare', total=total, unit='run', enabled=progress) as bar:
        for c in controllers:
            for f in freqs:
                d = designer.design(c, f)
                designs[f'{c}@{f:g}'] = d.source
                m = run_design(cfg.plant, cfg.reference, d, duration_s, lengthen=True)
                rows.append(result_row(m))
                bar.advance()
    return {
        'command': 'compare',
        'preset': cfg.preset,
        'duration_s': float(duration_s),
        'controllers': controllers,
        'frequencies_hz': freqs,
        'rows': rows,
        'designs': designs,
        'notes': NOTES,
    }


# --- frequency sweep --------------------------------------------------------------------------


def _sweep_task(
    task: tuple[PlantParameters, ReferenceParameters, Design, float],
) -> dict[str, Any]:
    plant, ref, design, duration = task
    return result_row(run_design(plant, ref, design, duration, lengthen=True))


def frequency_sweep(
    cfg: RunConfig,
    frequencies_hz: Sequence[float] = SWEEP_FREQUENCIES_HZ,
    *,
    controllers: Sequence[str] = CONTROLLERS,
    duration_s: float = 0.2,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """RMS e_m, e_r (and max, RMA) against reference frequency for each controller.

    Each run lasts ``duration_s``, lengthened if needed so that its window gives a stability
    verdict (:func:`~ude_piezo_control.study.cases.run_duration_s`: at least
    :data:`~ude_piezo_control.study.cases.MIN_PERIODS` periods and 10 ms, after the start-up
    transient). The tuned UDE uses a tuned file when one matches, else the nearest one
    rescaled (:func:`~ude_piezo_control.study.designs.rescale_design`); each row's ``source``
    says which.
    """
    controllers = check_controllers(controllers)
    freqs = sorted(set(check_frequencies(frequencies_hz)))
    designer = Designer(cfg, tuned_mode='rescale')
    tasks = [
        (cfg.plant, cfg.reference, designer.design(c, f), float(duration_s))
        for c in controllers
        for f in freqs
    ]
    rows = run_pool(_sweep_task, tasks, workers=workers, desc='frequency sweep', progress=progress)
    return {
        'command': 'sweep',
        'preset': cfg.preset,
        'duration_s': float(duration_s),
        'min_periods': MIN_PERIODS,
        'controllers': controllers,
        'frequencies_hz': freqs,
        'rows': rows,
        'workers': workers,
        'notes': NOTES,
    }


# --- robustness map ---------------------------------------------------------------------------


def _map_task(task: tuple[PlantParameters, ReferenceParameters, Design, float]) -> dict[str, Any]:
    plant, ref, design, duration = task
    assert design.ude is not None
    m = run_design(plant, ref, design, duration, lengthen=True, with_linear=False)
    simulated = m['stable']
    stable = False if not m['linear_stable'] else simulated
    reason = (
        f'linear loop unstable: closed-loop pole at |z| = {m["max_abs_pole"]:.6f}'
        if not m['linear_stable']
        else m['stable_reason']
    )
    return {
        'damping_ratio': plant.damping_ratio,
        'resonance_frequency_hz': plant.resonance_frequency_hz,
        'max_abs_pole': m['max_abs_pole'],
        'linear_stable': m['linear_stable'],
        'simulated_stable': simulated,
        'simulated_reason': m['stable_reason'],
        'stable': stable,
        'stable_reason': reason,
        'rms_error_m': m['rms_error_m'],
        'rma': m['rma'],
        'rms_ref_error_m': m['rms_ref_error_m'],
        'duration_s': m['duration_s'],
    }


def robustness_map(
    cfg: RunConfig,
    frequency_hz: float,
    *,
    damping: Sequence[float] = MAP_DAMPING,
    resonance_factors: Sequence[float] = MAP_RESONANCE_FACTORS,
    designs: Sequence[str] = ('ude:paper', 'ude:tuned'),
    duration_s: float = 0.2,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Stability and RMS e_m over damping ratio x resonance frequency for UDE designs.

    A cell is ``stable`` when the linear loop is stable at the slopes spanning the
    hysteresis's operating range for the reference (the points ``ude-piezo design`` checks:
    :func:`~ude_piezo_control.analysis.linear.linear_stability`) *and* the nonlinear
    simulation is (the metrics' rule, ``simulated_stable``; None when it cannot decide). Each
    run is long enough for the rule to decide
    (:func:`~ude_piezo_control.study.cases.run_duration_s`).
    """
    for d in designs:
        if d not in ('ude:paper', 'ude:tuned', 'ude:conventional'):
            raise ParameterError(
                'design', d, 'the map is for UDE designs: ude:paper, ude:tuned, ude:conventional'
            )
    f = check_frequencies([frequency_hz])[0]
    zs = [float(z) for z in damping]
    fs = [float(x) for x in resonance_factors]
    designer = Designer(cfg, tuned_mode='rescale')
    chosen = {d: designer.design(d, f) for d in designs}
    tasks = []
    for d in designs:
        for z in zs:
            for x in fs:
                p = cfg.plant.replace(
                    damping_ratio=z, resonance_frequency_hz=x * NOMINAL_RESONANCE_HZ
                )
                tasks.append((p, cfg.reference, chosen[d], float(duration_s)))
    cells = run_pool(
        _map_task, tasks, workers=workers, desc=f'robustness map {f:g} Hz', progress=progress
    )
    maps: dict[str, Any] = {}
    i = 0
    for d in designs:
        grid = []
        for _ in zs:
            grid.append(cells[i : i + len(fs)])
            i += len(fs)
        maps[d] = {
            'source': chosen[d].source,
            'cells': grid,
            'presets_stable': _presets_stable(grid, zs, fs),
        }
    return {
        'command': 'sweep --robustness',
        'preset': cfg.preset,
        'frequency_hz': f,
        'damping_ratios': zs,
        'resonance_factors': fs,
        'resonance_frequencies_hz': [x * NOMINAL_RESONANCE_HZ for x in fs],
        'duration_s': float(duration_s),
        'maps': maps,
        'workers': workers,
    }


def _presets_stable(
    grid: list[list[dict[str, Any]]], zs: list[float], fs: list[float]
) -> bool | None:
    """Every cell with 0.05 <= zeta <= 0.2 and 0.8 <= fn factor <= 1.2 stable.

    False if one of them is not; None if there is none or one is undecided.
    """
    inside = [
        grid[i][j]['stable']
        for i, z in enumerate(zs)
        for j, x in enumerate(fs)
        if 0.05 - 1e-12 <= z <= 0.2 + 1e-12 and 0.8 - 1e-12 <= x <= 1.2 + 1e-12
    ]
    if not inside or (None in inside and False not in inside):
        return None
    return all(inside)
