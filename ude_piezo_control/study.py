"""Comparison of controllers and sweeps (reference frequency; damping x resonance), offline.

Controllers (all on the same plant, loop, saturation and metrics; DESIGN.md 5):

- ``paper-ude``: the configured UDE controller, by default the paper's gains (Section IV.B)
  with G_f of eq. (33) at the reference frequency;
- ``tuned-ude``: the auto-tuned design of :func:`~ude_piezo_control.design.tune.tune`, read
  from ``config/tuned_<preset>_<f>hz.yaml`` (or ``tuned_default_<f>hz.yaml``: the tuner makes
  designs robust over every preset) when one matches the frequency; otherwise ``compare``
  runs the tuner, and the sweeps *rescale* the nearest tuned design (see
  :func:`rescale_design`), which is stated in every result as its ``source``;
- ``conventional-ude``: first-order G_f (:func:`~ude_piezo_control.baselines.conventional_ude`);
- ``pid``: Ziegler-Nichols PID on the linear model
  (:func:`~ude_piezo_control.baselines.pid_baseline`);
- ``inverse-pi+pi``: inverse-PI feedforward + PI feedback
  (:func:`~ude_piezo_control.baselines.inverse_pi_baseline`).

e_m = y_m - y uses the UDE's reference model y_m for every controller (the baselines have
none), e_r = y_r - y is the raw tracking error; the metrics are those of
:func:`~ude_piezo_control.analysis.metrics.tracking_metrics` over the steady-state window.

Sweeps run the compiled kernels in worker processes (2 by default: both cores), with tqdm
progress bars on stderr.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .analysis.metrics import decidable_duration_s, plant_input_limits_v, tracking_metrics
from .baselines import (
    BaselineDesign,
    conventional_ude,
    inverse_pi_baseline,
    pid_baseline,
    simulate_baseline,
)
from .config import ConfigError, RunConfig, build_config
from .core.errors import ParameterError
from .core.plant import PlantParameters
from .core.reference import ReferenceParameters
from .core.simulate import simulate
from .core.ude import ControllerParameters

CONTROLLERS = ('paper-ude', 'tuned-ude', 'conventional-ude', 'pid', 'inverse-pi+pi')
LABELS = {
    'paper-ude': 'UDE, paper gains (eq. 33)',
    'tuned-ude': 'UDE, tuned',
    'conventional-ude': 'UDE, first-order G_f',
    'pid': 'PID (Ziegler-Nichols)',
    'inverse-pi+pi': 'inverse-PI FF + PI',
}
METRICS = ('rms_error_m', 'max_abs_error_m', 'rma', 'rms_ref_error_m')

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
#: Every sweep and map run is long enough for a stability verdict: its window holds at least
#: this many reference periods (and 10 ms; :func:`run_duration_s`).
MIN_PERIODS = 10
#: ... and starts after this many time constants of the slowest closed-loop pole.
SETTLE_TIME_CONSTANTS = 8.0

Progress = Callable[[int, str], Any]


# --- designs ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Design:
    """One controller at one frequency: a UDE parameter set or a baseline, and its origin."""

    controller: str
    frequency_hz: float
    ude: ControllerParameters | None = None
    baseline: BaselineDesign | None = None
    source: str = ''


def tuned_dirs() -> list[Path]:
    """Where tuned YAML files are looked for: ./config, the source tree, the install share."""
    here = Path(__file__).resolve().parent
    return [
        Path.cwd() / 'config',
        here.parent / 'config',
        Path(sys.prefix) / 'share' / 'ude_piezo_control' / 'config',
    ]


def tuned_yaml(
    preset: str, frequency_hz: float, dirs: Sequence[Path] | None = None
) -> Path | None:
    """The tuned design file for ``preset`` (else ``default``) at ``frequency_hz``, if any."""
    for d in dirs if dirs is not None else tuned_dirs():
        for name in dict.fromkeys((preset, 'default')):
            p = d / f'tuned_{name}_{frequency_hz:g}hz.yaml'
            if p.is_file():
                return p
    return None


def tuned_files(dirs: Sequence[Path] | None = None) -> dict[float, Path]:
    """Every ``tuned_default_<f>hz.yaml`` found, by frequency (first directory wins)."""
    out: dict[float, Path] = {}
    for d in dirs if dirs is not None else tuned_dirs():
        for p in sorted(d.glob('tuned_default_*hz.yaml')) if d.is_dir() else []:
            try:
                f = float(p.name[len('tuned_default_') : -len('hz.yaml')])
            except ValueError:
                continue
            out.setdefault(f, p)
    return out


def load_controller(path: Path) -> ControllerParameters:
    """The controller of a ROS parameter file (checked like every config file)."""
    return build_config('default', [path]).controller


def rescale_design(
    params: ControllerParameters, frequency_hz: float, plant: PlantParameters
) -> ControllerParameters:
    """Move a tuned design to another reference frequency.

    k and alpha are kept; each resonator keeps its damping: alpha_n scales with f and beta_n
    with f^2 (the factor (s^2 + (n w)^2) / (s^2 + alpha_n s + beta_n) keeps its shape on a
    log-frequency axis); harmonics that :func:`~ude_piezo_control.design.tune.default_harmonics`
    would not use at the new frequency (n f above half the lowest resonance of the robustness
    set) are dropped. This is *not* a tuned design; results say so.
    """
    from .design.tune import default_harmonics

    ratio = frequency_hz / params.internal_model_frequency_hz
    allowed = set(default_harmonics(frequency_hz, plant))
    keep = [i for i, n in enumerate(params.internal_model_harmonics) if n in allowed]
    return params.replace(
        internal_model_frequency_hz=float(frequency_hz),
        internal_model_harmonics=tuple(params.internal_model_harmonics[i] for i in keep),
        internal_model_alpha_rad_s=tuple(
            params.internal_model_alpha_rad_s[i] * ratio for i in keep
        ),
        internal_model_beta_rad2_s2=tuple(
            params.internal_model_beta_rad2_s2[i] * ratio**2 for i in keep
        ),
    )


def tuned_design(
    cfg: RunConfig,
    frequency_hz: float,
    *,
    mode: str = 'tune',
    tune_budget: int = 120,
    tune_time_limit_s: float = 30.0,
    dirs: Sequence[Path] | None = None,
) -> Design:
    """The tuned UDE at ``frequency_hz``: a matching YAML, else tune() or a rescaled design.

    ``mode`` is ``'tune'`` (run :func:`~ude_piezo_control.design.tune.tune`) or
    ``'rescale'`` (:func:`rescale_design` of the tuned file nearest in log-frequency).
    """
    ts = cfg.sample_period_s
    path = tuned_yaml(cfg.preset, frequency_hz, dirs)
    if path is not None:
        p = load_controller(path)
        _check_period(p, ts, path)
        return Design('tuned-ude', frequency_hz, ude=p, source=f'tuned file {_short(path)}')
    if mode == 'tune':
        from .design.tune import tune

        p, info = tune(cfg, frequency_hz, budget=tune_budget, time_limit_s=tune_time_limit_s)
        state = 'feasible' if info['feasible'] else 'NOT feasible (initial design)'
        return Design(
            'tuned-ude',
            frequency_hz,
            ude=p,
            source=f'tune(budget={tune_budget}, {tune_time_limit_s:g} s): {state}',
        )
    files = tuned_files(dirs)
    if not files:
        raise ConfigError(
            'no tuned_default_<f>hz.yaml found in '
            + ', '.join(str(d) for d in (dirs or tuned_dirs()))
        )
    f0 = min(files, key=lambda f: abs(math.log(f / frequency_hz)))
    base = load_controller(files[f0])
    _check_period(base, ts, files[f0])
    return Design(
        'tuned-ude',
        frequency_hz,
        ude=rescale_design(base, frequency_hz, cfg.plant),
        source=f'rescaled from {_short(files[f0])}',
    )


def _short(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _check_period(p: ControllerParameters, ts: float, where: Path) -> None:
    if not math.isclose(p.sample_period_s, ts, rel_tol=1e-12):
        raise ParameterError(
            'sample_period_s',
            p.sample_period_s,
            f'{where} is for another sample period than the plant ({ts})',
        )


class Designer:
    """Builds every controller's design for one configuration (rules evaluated once)."""

    def __init__(
        self,
        cfg: RunConfig,
        *,
        tuned_mode: str = 'tune',
        tune_budget: int = 120,
        tune_time_limit_s: float = 30.0,
    ) -> None:
        self.cfg = cfg
        self.tuned_mode = tuned_mode
        self.tune_budget = tune_budget
        self.tune_time_limit_s = tune_time_limit_s
        self._cache: dict[str, Any] = {}

    def _once(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def design(self, controller: str, frequency_hz: float) -> Design:
        """The design of ``controller`` at ``frequency_hz``."""
        cfg, f = self.cfg, float(frequency_hz)
        if controller == 'paper-ude':
            return Design(
                controller,
                f,
                ude=cfg.controller.replace(internal_model_frequency_hz=f),
                source="configured controller (default: the paper's gains, Section IV.B)",
            )
        if controller == 'tuned-ude':
            return tuned_design(
                cfg,
                f,
                mode=self.tuned_mode,
                tune_budget=self.tune_budget,
                tune_time_limit_s=self.tune_time_limit_s,
            )
        if controller == 'conventional-ude':
            p, info = self._once('conv', lambda: conventional_ude(cfg.plant, cfg.controller))
            return Design(
                controller,
                f,
                ude=p.replace(internal_model_frequency_hz=f),
                source=(
                    f'k = {p.error_gain_per_s:.4g} 1/s, '
                    f'T_f = {info["filter_time_constant_s"] * 1e6:.4g} us'
                    ' (widest first-order G_f with 6 dB / 30 deg margins)'
                ),
            )
        if controller == 'pid':
            b = self._once('pid', lambda: pid_baseline(cfg.plant))
            return Design(controller, f, baseline=b, source=b.rule)
        if controller == 'inverse-pi+pi':
            b = self._once('ipi', lambda: inverse_pi_baseline(cfg.plant))
            return Design(controller, f, baseline=b, source=b.rule)
        raise ParameterError('controller', controller, 'must be one of ' + ', '.join(CONTROLLERS))


def check_controllers(names: Iterable[str]) -> list[str]:
    """Validate controller names (order kept, duplicates dropped)."""
    out = []
    for n in names:
        if n not in CONTROLLERS:
            raise ParameterError('controller', n, 'must be one of ' + ', '.join(CONTROLLERS))
        if n not in out:
            out.append(n)
    return out


# --- one run ----------------------------------------------------------------------------------


def run_duration_s(
    duration_s: float,
    frequency_hz: float,
    sample_period_s: float = 1.0e-5,
    max_abs_pole: float | None = None,
) -> float:
    """``duration_s``, lengthened until the window can give a stability verdict.

    The window (second half, whole periods) holds at least :data:`MIN_PERIODS` reference
    periods and 10 ms (:func:`~ude_piezo_control.analysis.metrics.decidable_duration_s`), and,
    when the slowest closed-loop pole ``max_abs_pole`` (< 1) is given, it starts only after
    :data:`SETTLE_TIME_CONSTANTS` of its time constants -T_s / ln|z|: the start-up transient
    has died out (the verdict would otherwise be "not settled", None).
    """
    d = float(duration_s)
    if max_abs_pole is not None and 0.0 < max_abs_pole < 1.0:
        tau = -sample_period_s / math.log(max_abs_pole)
        d = max(d, 2.0 * SETTLE_TIME_CONSTANTS * tau)
    return decidable_duration_s(d, sample_period_s, 1.0 / float(frequency_hz))


def design_linear_stability(
    plant: PlantParameters, reference: ReferenceParameters, design: Design
) -> dict[str, Any] | None:
    """``linear_stable`` and ``max_abs_pole`` of a UDE design on ``plant`` (None: baseline)."""
    from .design.linear import linear_stability

    if design.ude is None:
        return None
    ref = reference.replace(waveform='sine', frequency_hz=design.frequency_hz)
    return linear_stability(RunConfig(plant, design.ude, ref))


def run_design(
    plant: PlantParameters,
    reference: ReferenceParameters,
    design: Design,
    duration_s: float,
    *,
    lengthen: bool = False,
    with_linear: bool = True,
) -> dict[str, Any]:
    """Simulate one design on ``plant`` (compiled core) and return its metrics.

    For a UDE design, ``linear_stable`` and ``max_abs_pole`` come from the design code
    (:func:`design_linear_stability`) and an unstable linear loop makes ``stable`` false;
    with ``with_linear=False`` both keys are still reported but ``stable`` is the
    simulation's verdict alone. ``lengthen``: the run lasts :func:`run_duration_s` (a window
    that can decide). Saturation is judged at the plant's input limits (narrowed by the UDE's
    own command limits where tighter).
    """
    ref = reference.replace(waveform='sine', frequency_hz=design.frequency_hz).build()
    linear = design_linear_stability(plant, reference, design)
    if lengthen:
        duration_s = run_duration_s(
            duration_s,
            design.frequency_hz,
            plant.sample_period_s,
            linear['max_abs_pole'] if linear else None,
        )
    limits = (plant.input_voltage_min_v, plant.input_voltage_max_v)
    if design.ude is not None:
        res = simulate(plant, design.ude, ref, duration_s)
        limits = plant_input_limits_v(limits, (design.ude.voltage_min_v, design.ude.voltage_max_v))
    elif design.baseline is not None:
        res = simulate_baseline(plant, design.baseline, ref, duration_s)
    else:
        raise ParameterError('design', design.controller, 'has neither a UDE nor a baseline')
    m = tracking_metrics(
        res.reference_m,
        res.reference_model_m,
        res.measurement_m,
        res.command_v,
        res.sample_period_s,
        limits,
        ref.period_s,
        design.frequency_hz,
        lsb_m=plant.sensor_resolution_m or 1.2e-9,
        noise_std_m=plant.sensor_noise_std_m,
        linear=linear if with_linear else None,
    )
    if linear is not None:
        m.update(linear_stable=linear['linear_stable'], max_abs_pole=linear['max_abs_pole'])
    m.update(
        controller=design.controller,
        source=design.source,
        duration_s=res.steps * res.sample_period_s,
    )
    return m


def _row(m: dict[str, Any]) -> dict[str, Any]:
    keys = (
        ('controller', 'frequency_hz')
        + METRICS
        + (
            'stable',
            'stable_reason',
            'linear_stable',
            'max_abs_pole',
            'max_abs_ref_error_m',
            'duration_s',
            'window_s',
            'source',
        )
    )
    return {k: m[k] for k in keys}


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
    freqs = _check_frequencies(frequencies_hz)
    designer = Designer(cfg, tuned_mode=tuned_mode)
    rows, designs = [], {}
    bar = _bar(len(controllers) * len(freqs), 'compare', progress)
    for c in controllers:
        for f in freqs:
            d = designer.design(c, f)
            designs[f'{c}@{f:g}'] = d.source
            rows.append(_row(run_design(cfg.plant, cfg.reference, d, duration_s, lengthen=True)))
            bar.update(1)
    bar.close()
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


NOTES = [
    'e_m = y_m - y against the UDE reference model y_m (FOH of eq. 2, a_m = b_m = 50000 pi) '
    'for every controller; the baselines have no reference model of their own.',
    'e_r = y_r - y against the raw reference (floor |1 - H_m(jw)| A / sqrt(2) for a loop '
    'that tracks y_m exactly).',
    'metrics over the steady-state window: the second half of the run, whole periods.',
]


def _check_frequencies(freqs: Sequence[float]) -> list[float]:
    out = []
    for f in freqs:
        f = float(f)
        if not (math.isfinite(f) and f > 0.0):
            raise ParameterError('frequency_hz', f, 'must be > 0')
        out.append(f)
    if not out:
        raise ParameterError('frequencies', [], 'give at least one frequency')
    return out


def _fmt(x: Any, scale: float, unit: str, width: int = 10) -> str:
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
        return f'{"inf":>{width}s}'
    return f'{x * scale:{width}.2f}{unit}'


def format_compare(result: dict[str, Any]) -> str:
    """The compare table: controller x frequency x (RMS e_m, max |e_m|, RMA, RMS e_r)."""
    head = (
        f'{"controller":28s}{"f / Hz":>8s}{"RMS e_m":>13s}{"max |e_m|":>13s}{"RMA":>10s}'
        f'{"RMS e_r":>13s}{"stable":>8s}'
    )
    lines = [
        f'controllers on the {result["preset"]} plant, {result["duration_s"]:g} s per run '
        '(longer where the window needs it; metrics over the steady-state window)',
        head,
        '-' * len(head),
    ]
    for r in result['rows']:
        lines.append(
            f'{LABELS.get(r["controller"], r["controller"]):28s}'
            f'{r["frequency_hz"]:8g}{_fmt(r["rms_error_m"], 1e9, " nm")}'
            f'{_fmt(r["max_abs_error_m"], 1e9, " nm")}{_fmt(r["rma"], 100, " %", 8)}'
            f'{_fmt(r["rms_ref_error_m"], 1e9, " nm")}'
            f'{_verdict(r["stable"]):>8s}'
        )
    lines.append('')
    odd = [r for r in result['rows'] if r['stable'] is not True]
    if odd:
        lines.append('not stable:')
        lines += [
            f'  {r["controller"]} at {r["frequency_hz"]:g} Hz: {r["stable_reason"]}' for r in odd
        ]
    lines += ['designs:'] + [f'  {k}: {v}' for k, v in result['designs'].items()]
    lines += ['notes:'] + [f'  {n}' for n in result['notes']]
    return '\n'.join(lines)


def _verdict(stable: bool | None) -> str:
    return 'yes' if stable else ('NO' if stable is False else '?')


# --- worker pool ------------------------------------------------------------------------------


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, desc: str, progress: bool) -> Any:
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit='run', file=sys.stderr, leave=False)


def _warm_up() -> None:
    """Compile (or load from cache) every kernel before the workers are forked."""
    from .core.plant import preset
    from .core.reference import Sine

    p = preset('default')
    simulate(p, ControllerParameters(), Sine(1100.0), steps=8)
    simulate_baseline(p, inverse_pi_baseline(p), Sine(1100.0), steps=8)


def run_pool(
    func: Callable[[Any], Any],
    tasks: Sequence[Any],
    *,
    workers: int = 2,
    desc: str = 'runs',
    progress: bool = True,
) -> list[Any]:
    """``[func(t) for t in tasks]`` on ``workers`` processes, results in task order."""
    if workers < 1:
        raise ParameterError('workers', workers, 'must be >= 1')
    bar = _bar(len(tasks), desc, progress)
    out: list[Any] = [None] * len(tasks)
    try:
        if workers == 1 or len(tasks) <= 1:
            for i, t in enumerate(tasks):
                out[i] = func(t)
                bar.update(1)
            return out
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        _warm_up()
        methods = mp.get_all_start_methods()
        ctx = mp.get_context('fork' if 'fork' in methods else 'spawn')
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
            futures = {ex.submit(func, t): i for i, t in enumerate(tasks)}
            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                bar.update(1)
        return out
    finally:
        bar.close()


# --- frequency sweep --------------------------------------------------------------------------


def _sweep_task(
    task: tuple[PlantParameters, ReferenceParameters, Design, float],
) -> dict[str, Any]:
    plant, ref, design, duration = task
    return _row(run_design(plant, ref, design, duration, lengthen=True))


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
    verdict (:func:`run_duration_s`: at least :data:`MIN_PERIODS` periods and 10 ms, after the
    start-up transient). The
    tuned UDE uses a tuned file when one matches, else the nearest one rescaled
    (:func:`rescale_design`); each row's ``source`` says which.
    """
    controllers = check_controllers(controllers)
    freqs = sorted(set(_check_frequencies(frequencies_hz)))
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


def sweep_series(result: dict[str, Any], key: str) -> dict[str, list[float]]:
    """{controller: [value at each frequency]} of one metric (inf when not finite).

    For ``stable``: 1.0 stable, 0.0 unstable, nan undecided (``stable`` None).
    """
    out: dict[str, list[float]] = {c: [] for c in result['controllers']}
    index = {(r['controller'], r['frequency_hz']): r for r in result['rows']}
    for c in result['controllers']:
        for f in result['frequencies_hz']:
            v = index[(c, f)][key]
            if key == 'stable':
                out[c].append(math.nan if v is None else float(bool(v)))
            else:
                out[c].append(float(v) if v is not None and math.isfinite(v) else math.inf)
    return out


def format_sweep(result: dict[str, Any]) -> str:
    """Tables of RMS e_m and RMS e_r (nm) and RMA (%) against frequency."""
    ctrls = result['controllers']
    lines = [
        f'frequency sweep on the {result["preset"]} plant ({result["duration_s"]:g} s per '
        f'run, longer where the window needs it to hold {result["min_periods"]} periods '
        f'and 10 ms); * = unstable, ? = undecided'
    ]
    for key, title, scale, unit in (
        ('rms_error_m', 'RMS e_m = y_m - y', 1e9, 'nm'),
        ('rms_ref_error_m', 'RMS e_r = y_r - y', 1e9, 'nm'),
        ('rma', 'RMA = max|e_m| / p-p y_r', 100.0, '%'),
    ):
        series = sweep_series(result, key)
        stable = sweep_series(result, 'stable')
        lines.append('')
        lines.append(f'{title} ({unit})')
        lines.append(f'{"f / Hz":>8s}' + ''.join(f'{c:>18s}' for c in ctrls))
        for i, f in enumerate(result['frequencies_hz']):
            cells = ''
            for c in ctrls:
                v = series[c][i]
                st = stable[c][i]
                mark = ' ' if st == 1.0 else ('?' if math.isnan(st) else '*')
                cells += (
                    f'{v * scale:17.2f}{mark}'
                    if math.isfinite(v)
                    else f'{"inf" + mark.strip():>18s}'
                )
            lines.append(f'{f:8g}{cells}')
    return '\n'.join(lines)


def plot_sweep(result: dict[str, Any], path: str | Path) -> Path:
    """PNG: RMS e_m, RMS e_r and RMA against frequency (log axes), one line per controller."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    f = np.array(result['frequencies_hz'])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for ax, (key, title, scale) in zip(
        axes,
        (
            ('rms_error_m', 'RMS e_m = y_m - y (nm)', 1e9),
            ('rms_ref_error_m', 'RMS e_r = y_r - y (nm)', 1e9),
            ('rma', 'RMA = max|e_m| / p-p (%)', 100.0),
        ),
    ):
        series = sweep_series(result, key)
        stable = sweep_series(result, 'stable')
        for c in result['controllers']:
            v = np.array(series[c]) * scale
            ok = np.array([s == 1.0 and math.isfinite(x) for s, x in zip(stable[c], v)])
            ax.plot(f[ok], v[ok], 'o-', ms=3, label=LABELS.get(c, c))
        if key == 'rms_error_m':
            ax.plot([100, 1100], [3.3, 22.2], 'k*', ms=10, label='paper, experiment')
        if key == 'rma':
            ax.axhline(2.0, color='k', ls='--', lw=0.8, label='target 2 %')
            ax.axvline(1450.0, color='grey', ls=':', lw=0.8)
        ax.set_xscale('log')
        ax.set_yscale('log')
        ax.set_xlabel('reference frequency (Hz)')
        ax.set_title(title)
        ax.grid(True, which='both', alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f'controllers on the {result["preset"]} plant (unstable runs not drawn)')
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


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
    designs: Sequence[str] = ('paper-ude', 'tuned-ude'),
    duration_s: float = 0.2,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Stability and RMS e_m over damping ratio x resonance frequency for UDE designs.

    A cell is ``stable`` when the linear loop is stable at the slopes spanning the
    hysteresis's operating range for the reference (the points ``ude-piezo design`` checks:
    :func:`~ude_piezo_control.design.linear.linear_stability`) *and* the nonlinear
    simulation is (the metrics' rule, ``simulated_stable``; None when it cannot decide). Each
    run is long enough for the rule to decide (:func:`run_duration_s`).
    """
    for d in designs:
        if d not in ('paper-ude', 'tuned-ude', 'conventional-ude'):
            raise ParameterError(
                'design', d, 'the map is for UDE designs: paper-ude, tuned-ude, conventional-ude'
            )
    f = _check_frequencies([frequency_hz])[0]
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


def format_map(result: dict[str, Any]) -> str:
    """One table per design: RMS e_m in nm per cell, or UNST."""
    lines = [
        f'robustness map at {result["frequency_hz"]:g} Hz: RMS e_m (nm) over damping ratio '
        f'(rows) x resonance frequency (columns); UNST = unstable, ? = undecided'
    ]
    for name, m in result['maps'].items():
        lines += [
            '',
            f'{LABELS.get(name, name)} ({m["source"]}); stable over zeta 0.05..0.2, '
            f'fn +-20 %: {_yes(m["presets_stable"])}',
            f'{"zeta":>6s}' + ''.join(f'{fn:>9.0f}' for fn in result['resonance_frequencies_hz']),
        ]
        for z, row in zip(result['damping_ratios'], m['cells']):
            cells = ''.join(
                f'{c["rms_error_m"] * 1e9:9.2f}'
                if c['stable']
                else f'{"UNST" if c["stable"] is False else "?":>9s}'
                for c in row
            )
            lines.append(f'{z:6.3g}{cells}')
    return '\n'.join(lines)


def _yes(x: bool | None) -> str:
    return 'n/a' if x is None else ('yes' if x else 'NO')


def plot_map(result: dict[str, Any], path: str | Path) -> Path:
    """PNG heat map per design: log10 RMS e_m, unstable cells marked."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = list(result['maps'])
    fig, axes = plt.subplots(1, len(names), figsize=(6.2 * len(names), 4.8), squeeze=False)
    zs, fns = result['damping_ratios'], result['resonance_frequencies_hz']
    vals = [
        c['rms_error_m'] * 1e9
        for m in result['maps'].values()
        for row in m['cells']
        for c in row
        if c['stable']
    ]
    lo, hi = (min(vals), max(vals)) if vals else (1.0, 10.0)
    im = None
    for ax, name in zip(axes[0], names):
        cells = result['maps'][name]['cells']
        data = np.array(
            [[c['rms_error_m'] * 1e9 if c['stable'] else np.nan for c in row] for row in cells]
        )
        im = ax.imshow(
            np.log10(data),
            origin='lower',
            aspect='auto',
            cmap='viridis',
            vmin=math.log10(lo),
            vmax=math.log10(max(hi, lo * 1.01)),
        )
        for i, row in enumerate(cells):
            for j, c in enumerate(row):
                text = f'{c["rms_error_m"] * 1e9:.1f}' if c['stable'] else 'UNST'
                ax.text(
                    j,
                    i,
                    text,
                    ha='center',
                    va='center',
                    fontsize=7,
                    color='white' if c['stable'] else 'red',
                )
        ax.set_xticks(range(len(fns)), [f'{x:.0f}' for x in fns], fontsize=8)
        ax.set_yticks(range(len(zs)), [f'{z:g}' for z in zs], fontsize=8)
        ax.set_xlabel('resonance frequency fn (Hz)')
        ax.set_ylabel('damping ratio zeta')
        # The target region: zeta 0.05 .. 0.2, fn +-20 %.
        zi = [i for i, z in enumerate(zs) if 0.05 - 1e-12 <= z <= 0.2 + 1e-12]
        fj = [
            j for j, x in enumerate(result['resonance_factors']) if 0.8 - 1e-12 <= x <= 1.2 + 1e-12
        ]
        if zi and fj:
            ax.add_patch(
                plt.Rectangle(
                    (fj[0] - 0.5, zi[0] - 0.5), len(fj), len(zi), fill=False, ec='orange', lw=2
                )
            )
        ax.set_title(f'{LABELS.get(name, name)} at {result["frequency_hz"]:g} Hz', fontsize=10)
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), label='log10 RMS e_m (nm)')
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def with_frequency(cfg: RunConfig, frequency_hz: float) -> RunConfig:
    """``cfg`` with the reference and internal-model frequency set to ``frequency_hz``."""
    f = float(frequency_hz)
    return dataclasses.replace(
        cfg,
        controller=cfg.controller.replace(internal_model_frequency_hz=f),
        reference=cfg.reference.replace(frequency_hz=f),
    )


__all__ = [
    'CONTROLLERS',
    'Design',
    'Designer',
    'LABELS',
    'MAP_DAMPING',
    'MAP_RESONANCE_FACTORS',
    'SWEEP_FREQUENCIES_HZ',
    'compare',
    'format_compare',
    'format_map',
    'format_sweep',
    'frequency_sweep',
    'plot_map',
    'plot_sweep',
    'rescale_design',
    'robustness_map',
    'run_design',
    'run_pool',
    'sweep_series',
    'tuned_design',
    'tuned_yaml',
    'with_frequency',
]
