"""Which controllers a study runs, and where their designs come from.

Controllers (all on the same plant, loop, saturation and metrics; DESIGN.md 5):

- ``ude:paper``: the configured UDE controller, by default the paper's gains (Section IV.B)
  with G_f of eq. (33) at the reference frequency;
- ``ude:tuned``: the auto-tuned design of :func:`~ude_piezo_control.design.tune.tune`, read
  from ``tuned_<preset>_<f>hz.yaml`` (or ``tuned_default_<f>hz.yaml``: the tuner makes
  designs robust over every preset) in the package's ``config/`` when one matches the
  frequency; otherwise ``compare`` runs the tuner, and the sweeps *rescale* the nearest tuned
  design (:func:`rescale_design`), which every result states as its ``source``;
- ``ude:suppressed``: the tuned design with the harmonic suppression on (both parts,
  :mod:`~ude_piezo_control.core.suppression`), its design model and suppression settings
  those of the configured controller (so ``--set design_model.<key>=...`` makes the
  suppression's model wrong while the plant stays);
- ``ude:conventional``: first-order G_f (:func:`~ude_piezo_control.baselines.conventional_ude`);
- ``pid``: Ziegler-Nichols PID on the linear model
  (:func:`~ude_piezo_control.baselines.pid_baseline`);
- ``inverse-pi+pi``: inverse-PI feedforward + PI feedback
  (:func:`~ude_piezo_control.baselines.inverse_pi_baseline`).

The tuned files are the package's own (:func:`tuned_dirs`), never the working directory's: a
``config/`` folder wherever the command happens to run neither hides nor replaces them. A
caller that wants other files passes ``dirs`` explicitly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from ..baselines import BaselineDesign, conventional_ude, inverse_pi_baseline, pid_baseline
from ..config import ConfigError, RunConfig, build_config
from ..core.errors import ParameterError
from ..core.ude import ControllerParameters

__all__ = [
    'CONTROLLERS',
    'RENAMED',
    'Design',
    'Designer',
    'LABELS',
    'check_controllers',
    'controller_type_and_design',
    'load_controller',
    'rescale_design',
    'suppressed',
    'tuned_design',
    'tuned_dirs',
    'tuned_files',
    'tuned_yaml',
    'with_frequency',
]

PACKAGE = 'ude_piezo_control'
#: The rows a study runs, named ``type`` or ``type:design`` (types: `core.controllers`).
CONTROLLERS = (
    'ude:paper',
    'ude:tuned',
    'ude:suppressed',
    'ude:conventional',
    'pid',
    'inverse-pi+pi',
)
#: The names these rows had before types and designs were told apart.
RENAMED = {
    'paper-ude': 'ude:paper',
    'tuned-ude': 'ude:tuned',
    'conventional-ude': 'ude:conventional',
}


def controller_type_and_design(name: str) -> tuple[str, str]:
    """('ude', 'paper') for ``ude:paper``; a type alone has its one design, ``default``."""
    kind, _, design = name.partition(':')
    return kind, design or 'default'


LABELS = {
    'ude:paper': 'UDE, paper gains (eq. 33)',
    'ude:tuned': 'UDE, tuned',
    'ude:suppressed': 'UDE, tuned + suppression',
    'ude:conventional': 'UDE, first-order G_f',
    'pid': 'PID (Ziegler-Nichols)',
    'inverse-pi+pi': 'inverse-PI FF + PI',
}


@dataclass(frozen=True)
class Design:
    """One controller at one frequency: a UDE parameter set or a baseline, and its origin."""

    controller: str
    frequency_hz: float
    ude: ControllerParameters | None = None
    baseline: BaselineDesign | None = None
    source: str = ''


# --- the package's config/ --------------------------------------------------------------------


def _package_root() -> Path:
    """The directory of the imported ``ude_piezo_control`` package."""
    return Path(__file__).resolve().parents[1]


def _checkout_config() -> Path | None:
    """``config/`` of the source checkout the package is imported from (None if installed)."""
    root = _package_root().parent
    manifest = root / 'package.xml'
    if not (manifest.is_file() and (root / 'config').is_dir()):
        return None
    if f'<name>{PACKAGE}</name>' not in manifest.read_text(encoding='utf-8'):
        return None
    return root / 'config'


def _installed_config() -> Path | None:
    """``share/ude_piezo_control/config`` of the installed distribution that was imported.

    The distribution is the one whose recorded files hold the imported package (a pip
    install records its data files beside its modules), so another copy on ``sys.path``
    cannot lend its files.
    """
    from importlib import metadata

    here = _package_root() / '__init__.py'
    for dist in metadata.distributions(name=PACKAGE):
        files = list(dist.files or ())
        if not any(Path(str(dist.locate_file(f))).resolve() == here for f in files):
            continue
        for f in files:
            if f.parts[-4:-1] == ('share', PACKAGE, 'config') and f.name.endswith('.yaml'):
                return Path(str(dist.locate_file(f))).resolve().parent
    return None


def _ament_config() -> Path | None:
    """``config/`` of the package's share directory in the ament index (colcon installs)."""
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        share = Path(get_package_share_directory(PACKAGE))
    except (LookupError, OSError, ValueError):  # not indexed; AMENT_PREFIX_PATH unset
        return None
    return share / 'config' if (share / 'config').is_dir() else None


def tuned_dirs() -> list[Path]:
    """Where the package's tuned YAML files are looked for, in this order.

    1. the source checkout's ``config/`` when the package is imported from a checkout;
    2. the installed distribution's ``share/ude_piezo_control/config`` (pip);
    3. ``config/`` of the share directory the ament index gives (a colcon install).

    The working directory plays no part. Missing places are left out.
    """
    out: list[Path] = []
    for d in (_checkout_config(), _installed_config(), _ament_config()):
        if d is not None and d.resolve() not in out:
            out.append(d.resolve())
    return out


def tuned_yaml(
    preset: str, frequency_hz: float, dirs: Sequence[Path] | None = None
) -> Path | None:
    """The tuned design file for ``preset`` (else ``default``) at ``frequency_hz``, if any.

    ``dirs`` replaces :func:`tuned_dirs` (the first directory with a match wins).
    """
    for d in dirs if dirs is not None else tuned_dirs():
        for name in dict.fromkeys((preset, 'default')):
            p = Path(d) / f'tuned_{name}_{frequency_hz:g}hz.yaml'
            if p.is_file():
                return p
    return None


def tuned_files(dirs: Sequence[Path] | None = None) -> dict[float, Path]:
    """Every ``tuned_default_<f>hz.yaml`` found, by frequency (first directory wins)."""
    out: dict[float, Path] = {}
    for d in dirs if dirs is not None else tuned_dirs():
        d = Path(d)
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


# --- tuned designs ----------------------------------------------------------------------------


def rescale_design(params: ControllerParameters, frequency_hz: float) -> ControllerParameters:
    """Move a tuned design to another reference frequency.

    k and alpha are kept; each resonator keeps its damping: alpha_n scales with f and beta_n
    with f^2 (the factor (s^2 + (n w)^2) / (s^2 + alpha_n s + beta_n) keeps its shape on a
    log-frequency axis); harmonics that :func:`~ude_piezo_control.design.tune.default_harmonics`
    would not use at the new frequency (n f above half the lowest resonance of the robustness
    set around the design model's resonance) are dropped. This is *not* a tuned design;
    results say so.
    """
    from ..design.tune import default_harmonics

    ratio = frequency_hz / params.internal_model_frequency_hz
    allowed = set(default_harmonics(frequency_hz, params.resonance_frequency_hz))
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
    ``dirs`` replaces :func:`tuned_dirs`.
    """
    ts = cfg.sample_period_s
    path = tuned_yaml(cfg.preset, frequency_hz, dirs)
    if path is not None:
        p = load_controller(path)
        _check_period(p, ts, path)
        return Design('ude:tuned', frequency_hz, ude=p, source=f'tuned file {_short(path)}')
    if mode == 'tune':
        from ..design.tune import tune

        p, info = tune(cfg, frequency_hz, budget=tune_budget, time_limit_s=tune_time_limit_s)
        state = 'feasible' if info['feasible'] else 'NOT feasible (initial design)'
        return Design(
            'ude:tuned',
            frequency_hz,
            ude=p,
            source=f'tune(budget={tune_budget}, {tune_time_limit_s:g} s): {state}',
        )
    searched = list(dirs) if dirs is not None else tuned_dirs()
    files = tuned_files(searched)
    if not files:
        raise ConfigError(
            'no tuned_default_<f>hz.yaml found in '
            + (', '.join(str(d) for d in searched) or "the package's config (none found)")
        )
    f0 = min(files, key=lambda f: abs(math.log(f / frequency_hz)))
    base = load_controller(files[f0])
    _check_period(base, ts, files[f0])
    return Design(
        'ude:tuned',
        frequency_hz,
        ude=rescale_design(base, frequency_hz),
        source=f'rescaled from {_short(files[f0])}',
    )


def _short(path: Path) -> str:
    """``path`` for a result's ``source``: relative when under the working directory."""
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


# --- every controller -------------------------------------------------------------------------


class Designer:
    """Builds every controller's design for one configuration (rules evaluated once).

    ``tuned_mode``, ``tune_budget``, ``tune_time_limit_s`` and ``dirs`` go to
    :func:`tuned_design`.
    """

    def __init__(
        self,
        cfg: RunConfig,
        *,
        tuned_mode: str = 'tune',
        tune_budget: int = 120,
        tune_time_limit_s: float = 30.0,
        dirs: Sequence[Path] | None = None,
    ) -> None:
        self.cfg = cfg
        self.tuned_mode = tuned_mode
        self.tune_budget = tune_budget
        self.tune_time_limit_s = tune_time_limit_s
        self.dirs = dirs
        self._cache: dict[str, Any] = {}

    def _once(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def design(self, controller: str, frequency_hz: float) -> Design:
        """The design of ``controller`` at ``frequency_hz``."""
        cfg, f = self.cfg, float(frequency_hz)
        if controller == 'ude:paper':
            return Design(
                controller,
                f,
                ude=cfg.controller.replace(internal_model_frequency_hz=f),
                source="configured controller (default: the paper's gains, Section IV.B)",
            )
        if controller == 'ude:tuned':
            return tuned_design(
                cfg,
                f,
                mode=self.tuned_mode,
                tune_budget=self.tune_budget,
                tune_time_limit_s=self.tune_time_limit_s,
                dirs=self.dirs,
            )
        if controller == 'ude:suppressed':
            tuned = self.design('ude:tuned', f)
            assert tuned.ude is not None
            return Design(
                controller,
                f,
                ude=suppressed(tuned.ude, cfg.controller),
                source=tuned.source + ' + harmonic suppression (the configured design model)',
            )
        if controller == 'ude:conventional':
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


def suppressed(tuned: ControllerParameters, configured: Any) -> ControllerParameters:
    """``tuned``'s gains with both parts of the harmonic suppression on, the design model and
    the suppression's settings taken from ``configured`` (a UDE's parameters; other types
    give the defaults). The design model includes the UDE's own a and b: a configured
    ``design_model.first_order_*`` changes the row's loop gains too (the shipped tuned files
    keep the defaults, the paper's a and b)."""
    from ..core.design_model import DesignModelFields
    from ..core.suppression import SuppressionFields

    names = [f.name for f in dataclasses.fields(DesignModelFields)]
    names += [f.name for f in dataclasses.fields(SuppressionFields)]
    source = configured if isinstance(configured, ControllerParameters) else ControllerParameters()
    kept = {n: getattr(source, n) for n in names}
    kept.update(feedforward=True, learning=True)
    return tuned.replace(**kept)


def check_controllers(names: Iterable[str]) -> list[str]:
    """Validate controller names (order kept, duplicates dropped)."""
    out = []
    for n in names:
        if n in RENAMED:
            raise ParameterError('controller', n, f'is now called {RENAMED[n]!r} (type:design)')
        if n not in CONTROLLERS:
            raise ParameterError('controller', n, 'must be one of ' + ', '.join(CONTROLLERS))
        if n not in out:
            out.append(n)
    return out


def with_frequency(cfg: RunConfig, frequency_hz: float) -> RunConfig:
    """``cfg`` with the reference and internal-model frequency set to ``frequency_hz``."""
    f = float(frequency_hz)
    return dataclasses.replace(
        cfg,
        controller=cfg.controller.replace(internal_model_frequency_hz=f),
        reference=cfg.reference.replace(frequency_hz=f),
    )
