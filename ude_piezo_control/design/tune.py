"""Auto-tuning of k and the UDE filter (alpha, alpha_n, beta_n) under a robustness margin.

Objective: log10 of RMS e_m + w_run RMS_run e_r (nm), where RMS e_m = y_m - y is over the
steady-state window of a short compiled :func:`~ude_piezo_control.core.simulate.simulate` of
the nominal plant (the nonlinear loop: hysteresis, saturation, quantisation, DAC delay),
reference y_r = offset + A sin(w t + phase) of the configuration at the tuning frequency (its
``ramp_in_s`` soft start too), and RMS_run e_r = y_r - y is over the *whole* run, start-up
included: with ``startup_weight`` w_run = 0 (the tuner before issue 14) the steady state alone
is scored and the tuned designs bought it with a 30x larger start-up error at 100 Hz.
With ``controller.reference_path = trajectory`` y_m = y_r and both terms are e_r.

The tuner follows the model it is given: the controller's *design model* (``design_model.*``,
:mod:`~ude_piezo_control.core.design_model`; by default the nominal P-753), never the preset's
numbers. The robustness set is built around the design model's resonance fn and damping zeta,
the hysteresis slopes are the design model's, and a, b of the first-order model are derived
from it by Remark 5 (:func:`~ude_piezo_control.core.design_model.first_order_model`; with
``first_order='keep'`` the configured a, b stay). The objective's simulation runs on the
configured plant: for a real stage, the identified model written as both plant and design model
(``ude-piezo identify --write-config``).

Constraint (the stated margin): on every plant of a robustness set (by default damping ratio
{1/3, 1, 4/3} x zeta x resonance {0.8, 1, 1.2} x fn: on the nominal model {0.05, 0.15, 0.2} x
{2320, 2900, 3480} Hz, which contains the presets default, low-damping, fn-low and fn-high) and
at every hysteresis slope of the large-signal range
a_0 + a_1 .. a_0 + sum a_i (three points), the linear loop of design/linear.py is stable, its
upward gain margin is >= ``gain_margin_db``, its downward gain margin (if any) <=
-``gain_margin_db``, and its phase margin (smallest |PM| over the gain crossings) >=
``phase_margin_deg``. Stability comes from the closed-loop eigenvalues; the margins, inside the
optimiser, from a vectorised frequency grid (fast); the result is checked once more with
python-control in :func:`~ude_piezo_control.design.report.design_report`.

Search: Nelder-Mead (scipy.optimize) on log-parameters,

    x = [log k, log alpha, (log sqrt(beta_n), log zeta_n) per harmonic],
    alpha_n = 2 zeta_n sqrt(beta_n),

from the best point of a small grid over k (the robustness knob) with a weak internal model
(:func:`initial_design`), with a fixed budget
of evaluations and a wall-clock limit (0: none). For a seed and a budget the search is
deterministic as long as the budget, not the wall clock, ends it (the report's ``stopped_by``
says which): two tunes are then comparable. Infeasible points score 10 + (size of the
violation), above every feasible one (log10 of the RMS error in nm), so the simplex is pushed
back inside.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..analysis.linear import closed_loop
from ..config import RunConfig, build_config
from ..core.design_model import ROBUST_SET, DesignModel, first_order_model
from ..core.errors import ParameterError
from ..core.plant import PlantParameters
from ..core.ude import ControllerParameters, DiscreteUDE
from .report import GAIN_MARGIN_DB, PHASE_MARGIN_DEG

#: w_run of the objective: the whole run's RMS e_r counts with this weight (module notes).
STARTUP_WEIGHT = 0.05

LOG_BOUNDS = {
    'k': (1.0e3, 1.0e6),
    'alpha': (1.0, 1.0e5),
    'wn': (50.0, 2.0e5),
    'zeta': (0.002, 5.0),
}


def model_plant(plant: PlantParameters, model: DesignModel) -> PlantParameters:
    """The stage as the design model describes it: its resonance, damping, hysteresis (rate
    independent) and amplifier gain; sample period, DAC delay and limits from ``plant``."""
    return plant.replace(
        resonance_frequency_hz=model.resonance_frequency_hz,
        damping_ratio=model.damping_ratio,
        hysteresis_thresholds_v=model.hysteresis_thresholds_v,
        hysteresis_weights_m_per_v=model.hysteresis_weights_m_per_v,
        hysteresis_linear_gain_m_per_v=model.hysteresis_linear_gain_m_per_v,
        hysteresis_rate_coefficient_s=0.0,
        amplifier_gain=model.amplifier_gain,
    )


def robust_plants(
    base: PlantParameters, cases: Sequence[tuple[float, float]] = ROBUST_SET
) -> list[PlantParameters]:
    """The plants of the robustness set: ``base``'s damping and resonance times the factors.

    ParameterError naming the design model's key when a factor takes it out of a plant's
    bounds (e.g. a damping ratio of 8 times 4/3)."""
    out = []
    for z, f in cases:
        try:
            out.append(
                base.replace(
                    damping_ratio=z * base.damping_ratio,
                    resonance_frequency_hz=f * base.resonance_frequency_hz,
                )
            )
        except ParameterError as exc:
            raise ParameterError(
                f'design_model.{exc.field}',
                getattr(base, exc.field, exc.value),
                f'the robustness set (x {z:.3g} damping, x {f:.3g} resonance) gives '
                f'{exc.value!r}, which {exc.bound}',
            ) from None
    return out


def large_signal_gains(plant: PlantParameters, points: int = 3) -> list[float]:
    """Slopes a_0 + a_1 .. a_0 + sum a_i (geometric), metres per piezo volt."""
    from .report import hysteresis_gain_range

    r = hysteresis_gain_range(plant, None)
    return [
        float(g)
        for g in np.geomspace(r['after_reversal_m_per_v'], r['monotone_branch_m_per_v'], points)
    ]


class _Loops:
    """Plant responses on a frequency grid, precomputed once for fast margin checks."""

    def __init__(self, plants: list[PlantParameters], gains: list[float], points: int = 1500):
        self.models = [p.model() for p in plants]
        self.gains = gains
        m0 = self.models[0]
        ts = m0.sample_period_s
        self.f = np.logspace(1.0, math.log10(0.999 * 0.5 / ts), points)
        self.z = np.exp(2j * np.pi * self.f * ts)
        self.p = []
        for m in self.models:
            n = m.order
            zi = self.z[:, None, None] * np.eye(n) - m.phi
            x = np.linalg.solve(zi, np.broadcast_to(m.gamma[:, None], (self.z.size, n, 1)))
            resp = (x[:, :, 0] @ m.c) * self.z ** (-m.delay_samples) * m.amplifier_gain
            self.p.append(resp)

    def controller_response(self, cd: DiscreteUDE) -> NDArray[np.complex128]:
        n = cd.order
        zi = self.z[:, None, None] * np.eye(n) - cd.phi
        x = np.linalg.solve(zi, np.broadcast_to(cd.gamma_y[:, None], (self.z.size, n, 1)))
        return np.asarray(x[:, :, 0] @ cd.c + cd.d_y)

    def check(self, cd: DiscreteUDE) -> dict[str, float]:
        """Worst max|z|, upward/downward gain margins (dB) and phase margin over the set."""
        ky = self.controller_response(cd)
        rho, gm_up, gm_down, pm = 0.0, math.inf, -math.inf, math.inf
        for model, p in zip(self.models, self.p):
            for g in self.gains:
                rho = max(rho, float(np.max(np.abs(closed_loop(model, cd, g).poles()))))
                ell = -ky * p * g
                mag = np.abs(ell)
                # Phase crossings: Im L changes sign with Re L < 0.
                s = np.sign(ell.imag)
                idx = np.nonzero((s[:-1] != s[1:]) & (ell.real[:-1] < 0.0) & (ell.real[1:] < 0.0))[
                    0
                ]
                for i in idx:
                    t = ell.imag[i] / (ell.imag[i] - ell.imag[i + 1])
                    m_c = math.exp((1 - t) * math.log(mag[i]) + t * math.log(mag[i + 1]))
                    gdb = -20.0 * math.log10(m_c)
                    if gdb > 0:
                        gm_up = min(gm_up, gdb)
                    else:
                        gm_down = max(gm_down, gdb)
                lm = np.log(mag)
                sc = np.sign(lm)
                for i in np.nonzero(sc[:-1] != sc[1:])[0]:
                    t = lm[i] / (lm[i] - lm[i + 1])
                    e = ell[i] + t * (ell[i + 1] - ell[i])
                    pm = min(pm, abs(abs(math.degrees(math.atan2(e.imag, e.real))) - 180.0))
        return {
            'max_abs_pole': rho,
            'gain_margin_db': gm_up,
            'gain_reduction_margin_db': gm_down,
            'phase_margin_deg': pm,
        }


def _encode(p: ControllerParameters) -> NDArray[np.float64]:
    x = [math.log(p.error_gain_per_s), math.log(p.filter_alpha_rad_s)]
    for a, b in zip(p.internal_model_alpha_rad_s, p.internal_model_beta_rad2_s2):
        wn = math.sqrt(b)
        x += [math.log(wn), math.log(a / (2.0 * wn))]
    return np.array(x)


def _decode(base: ControllerParameters, x: NDArray[np.float64]) -> ControllerParameters:
    def clip(v: float, key: str) -> float:
        lo, hi = LOG_BOUNDS[key]
        return float(min(max(math.exp(v), lo), hi))

    alphas, betas = [], []
    for i in range(len(base.internal_model_harmonics)):
        wn = clip(x[2 + 2 * i], 'wn')
        zeta = clip(x[3 + 2 * i], 'zeta')
        alphas.append(2.0 * zeta * wn)
        betas.append(wn * wn)
    return base.replace(
        error_gain_per_s=clip(x[0], 'k'),
        filter_alpha_rad_s=clip(x[1], 'alpha'),
        internal_model_alpha_rad_s=tuple(alphas),
        internal_model_beta_rad2_s2=tuple(betas),
    )


def tracking_rms(
    cfg: RunConfig, params: ControllerParameters, duration_s: float = 0.1
) -> dict[str, Any]:
    """Steady-state metrics of a compiled simulation of ``params`` on ``cfg.plant``."""
    from ..analysis.runs import simulate_run

    return simulate_run(dataclasses.replace(cfg, controller=params), duration_s)


def _config(cfg_or_preset: RunConfig | str, frequency_hz: float) -> RunConfig:
    if isinstance(cfg_or_preset, str):
        return build_config(cfg_or_preset, frequency_hz=frequency_hz)
    cfg = cfg_or_preset
    return dataclasses.replace(
        cfg,
        controller=cfg.controller.replace(internal_model_frequency_hz=float(frequency_hz)),
        reference=cfg.reference.replace(frequency_hz=float(frequency_hz)),
    )


def initial_design(base: ControllerParameters, harmonics: Sequence[int]) -> ControllerParameters:
    """A weak internal model: alpha = 200 rad/s and a narrow notch at each n w.

    With beta_n = (n w)^2 and a small alpha_n (zeta_n = 0.05) the factor
    (s^2 + (n w)^2) / (s^2 + alpha_n s + beta_n) is close to 1 away from n w, so the internal
    model hardly changes the loop there: a feasible start for the robustness set, found
    where the paper's filter (a double pole at 450 Hz) is not.
    """
    alphas, betas = [], []
    w = 2.0 * math.pi * base.internal_model_frequency_hz
    for n in harmonics:
        wn = n * w
        alphas.append(2.0 * 0.05 * wn)
        betas.append(wn * wn)
    return base.replace(
        filter_alpha_rad_s=200.0,
        internal_model_harmonics=tuple(int(n) for n in harmonics),
        internal_model_alpha_rad_s=tuple(alphas),
        internal_model_beta_rad2_s2=tuple(betas),
    )


def default_harmonics(
    frequency_hz: float,
    resonance_hz: float,
    robust_set: Sequence[tuple[float, float]] = ROBUST_SET,
) -> tuple[int, ...]:
    """Harmonics of 1, 3, 5 with n f below half the lowest resonance of the set around
    ``resonance_hz`` (the design model's; 1 always)."""
    fmin = min(f for _, f in robust_set) * resonance_hz
    return tuple(n for n in (1, 3, 5) if n == 1 or n * frequency_hz < 0.5 * fmin)


def tune(
    cfg_or_preset: RunConfig | str,
    frequency_hz: float,
    *,
    harmonics: Sequence[int] | None = None,
    gain_margin_db: float = GAIN_MARGIN_DB,
    phase_margin_deg: float = PHASE_MARGIN_DEG,
    robust_set: Sequence[tuple[float, float]] = ROBUST_SET,
    budget: int = 300,
    time_limit_s: float = 55.0,
    duration_s: float = 0.1,
    seed: int = 0,
    initial: ControllerParameters | None = None,
    startup_weight: float = STARTUP_WEIGHT,
    first_order: str = 'derive',
    _may_drop: bool = False,
) -> tuple[ControllerParameters, dict[str, Any]]:
    """Tune k, alpha, alpha_n, beta_n for a plant and reference frequency (module notes).

    Parameters
    ----------
    cfg_or_preset
        A configuration (plant, design model, reference amplitude/offset, a_m, b_m kept) or a
        preset name.
    frequency_hz
        Reference and internal-model frequency.
    harmonics
        Harmonics n of the internal model (eq. 10). Default (:func:`default_harmonics`):
        those of 1, 3, 5 with n f below half the lowest resonance of the robustness set; a
        resonator near or above the resonance cannot keep the margin while fn moves by
        +-20 % (measured: [1, 5] and [1, 3, 5] at 1100 Hz find no feasible point). If no
        point of the default set is found within the budget, the highest harmonic is dropped
        and the search run again with a budget of its own (``dropped_harmonics`` and
        ``attempts`` in the report), down to [1]; not after the wall-clock limit ended it.
    gain_margin_db, phase_margin_deg
        The robustness margin required on every plant of ``robust_set`` and every slope of the
        large-signal hysteresis range.
    budget, time_limit_s
        Evaluations of the objective (each one compiled simulation when feasible) and
        wall-clock limit, whichever comes first.
    seed
        Seeds the perturbation of the initial simplex (the search is deterministic for a seed,
        up to the wall-clock limit).
    startup_weight
        w_run of the objective (module notes); 0 scores the steady state only.
    first_order
        ``'derive'``: a, b from the design model by Remark 5; ``'keep'``: as configured.
    time_limit_s
        0: no wall-clock limit (the budget alone ends the search: reproducible).

    Returns
    -------
    (ControllerParameters, dict)
        The best feasible design and a report: RMS e_m before (paper / initial) and after,
        margins, evaluations, time, ``feasible``.
    """
    from scipy.optimize import minimize

    t0 = time.monotonic()
    cfg = _config(cfg_or_preset, frequency_hz)
    if first_order not in ('derive', 'keep'):
        raise ParameterError('first_order', first_order, "must be 'derive' or 'keep'")
    if not time_limit_s >= 0.0:
        raise ParameterError('time_limit_s', time_limit_s, 'must be >= 0 (0: no limit)')
    model = DesignModel.of(cfg.controller)
    configured = cfg.controller  # the paper's gains (or the file's) for the comparison
    if first_order == 'derive':
        # Remark 5: a is the bandwidth choice (the configured one is kept), b/a follows the
        # model's static gain, with the sign of the configured b (the plant gain's sign).
        a, b = first_order_model(model, pole_rad_s=configured.first_order_pole_rad_s)
        cfg = dataclasses.replace(
            cfg,
            controller=cfg.controller.replace(
                first_order_pole_rad_s=a,
                first_order_gain_m_per_v_s=math.copysign(b, configured.first_order_gain_m_per_v_s),
            ),
        )
    modelled = model_plant(cfg.plant, model)
    chosen = harmonics is None or _may_drop
    if harmonics is None:
        harmonics = default_harmonics(frequency_hz, model.resonance_frequency_hz, robust_set)
    plants = robust_plants(modelled, robust_set)
    loops = _Loops(plants, large_signal_gains(modelled))
    start = initial if initial is not None else initial_design(cfg.controller, harmonics)
    evals = {'n': 0}
    best: dict[str, Any] = {'score': math.inf, 'params': None, 'rms': math.inf, 'robust': None}

    def robust_violation(r: dict[str, float]) -> float:
        v = 0.0
        if r['max_abs_pole'] >= 1.0:
            v += 1.0 + 100.0 * (r['max_abs_pole'] - 1.0)
        v += max(0.0, gain_margin_db - r['gain_margin_db']) / gain_margin_db
        v += max(0.0, gain_margin_db + r['gain_reduction_margin_db']) / gain_margin_db
        v += max(0.0, phase_margin_deg - r['phase_margin_deg']) / phase_margin_deg
        return v

    def score(x: NDArray[np.float64]) -> float:
        evals['n'] += 1
        try:
            p = _decode(start, x)
            cd = p.discretise()
        except ValueError:
            return 1.0e3
        r = loops.check(cd)
        v = robust_violation(r)
        if v > 0.0:
            return 10.0 + v
        m = tracking_rms(cfg, p, duration_s)
        if not m['stable'] or not math.isfinite(m['rms_error_m']):
            return 10.0
        run_rms = m['run_rms_ref_error_m']
        if startup_weight > 0.0 and not (run_rms is not None and math.isfinite(run_rms)):
            return 10.0
        s = math.log10((m['rms_error_m'] + startup_weight * (run_rms or 0.0)) * 1e9)
        if s < best['score']:
            best.update(score=s, params=p, rms=m['rms_error_m'], robust=r, metrics=m)
        return s

    # Coarse grid over k (the robustness knob) for a feasible start.
    x0 = _encode(start)
    grid = []
    for k in np.geomspace(1.0e4, 3.0e5, 9):
        x = x0.copy()
        x[0] = math.log(k)
        grid.append((score(x), x))
    grid.sort(key=lambda t: t[0])
    xs = grid[0][1]
    rng = np.random.default_rng(seed)
    dim = xs.size
    simplex = [xs] + [
        xs + np.where(np.arange(dim) == i, 0.4, 0.0) + rng.normal(0.0, 0.05, dim)
        for i in range(dim)
    ]

    class _Stop(Exception):
        pass

    stopped = {'by': 'converged'}

    def guarded(x: NDArray[np.float64]) -> float:
        if evals['n'] >= budget:
            stopped['by'] = 'budget'
            raise _Stop
        if time_limit_s > 0.0 and time.monotonic() - t0 > time_limit_s:
            stopped['by'] = 'time limit'
            raise _Stop
        return score(x)

    try:
        minimize(
            guarded,
            xs,
            method='Nelder-Mead',
            options={
                'initial_simplex': np.array(simplex),
                'maxfev': budget,
                'xatol': 1e-3,
                'fatol': 1e-4,
            },
        )
    except _Stop:
        pass
    elapsed = time.monotonic() - t0
    paper = tracking_rms(
        cfg, configured.replace(internal_model_frequency_hz=float(frequency_hz)), duration_s
    )
    left_s = time_limit_s - elapsed if time_limit_s > 0.0 else math.inf
    if (
        best['params'] is None
        and chosen
        and len(harmonics) > 1
        and initial is None
        and stopped['by'] != 'time limit'
        and left_s > 0.0
    ):
        # The harmonics were the tuner's choice and its budget found no point that keeps the
        # margin: try again without the highest one (a resonator at n f costs margin; on a
        # lightly damped model 1, 3, 5 may find none). Not when the wall clock ended it.
        params, report = tune(
            cfg_or_preset,
            frequency_hz,
            harmonics=tuple(harmonics[:-1]),
            gain_margin_db=gain_margin_db,
            phase_margin_deg=phase_margin_deg,
            robust_set=robust_set,
            budget=budget,
            time_limit_s=left_s if time_limit_s > 0.0 else 0.0,
            duration_s=duration_s,
            seed=seed,
            startup_weight=startup_weight,
            first_order=first_order,
            _may_drop=True,
        )
        dropped = [int(n) for n in harmonics[len(harmonics) - 1 :]]
        report['dropped_harmonics'] = dropped + report.get('dropped_harmonics', [])
        report['evaluations'] += evals['n']
        report['elapsed_s'] += elapsed
        report['attempts'] = [
            {'harmonics': [int(n) for n in harmonics], 'stopped_by': stopped['by']},
            *report.get('attempts', []),
        ]
        return params, report
    if best['params'] is None:
        return start, {
            'feasible': False,
            'stopped_by': stopped['by'],
            'evaluations': evals['n'],
            'elapsed_s': elapsed,
            'frequency_hz': frequency_hz,
            'paper_rms_error_m': paper['rms_error_m'],
            'message': 'no design met the margin on the robustness set',
        }
    tuned = best['params']
    return tuned, {
        'feasible': True,
        'frequency_hz': frequency_hz,
        'harmonics': list(harmonics),
        'evaluations': evals['n'],
        'elapsed_s': elapsed,
        'stopped_by': stopped['by'],
        'seed': seed,
        'budget': budget,
        'first_order': first_order,
        'margin_rule': {
            'gain_margin_db': gain_margin_db,
            'phase_margin_deg': phase_margin_deg,
            'robust_set': [list(c) for c in robust_set],
            'robust_plants': [[p.damping_ratio, p.resonance_frequency_hz] for p in plants],
            'hysteresis_gains_m_per_v': loops.gains,
        },
        'robustness': best['robust'],
        'rms_error_m': best['rms'],
        'rma': best['metrics']['rma'],
        'rms_ref_error_m': best['metrics']['rms_ref_error_m'],
        'startup_max_abs_ref_error_m': best['metrics']['startup_max_abs_ref_error_m'],
        'settling_time_s': best['metrics']['settling_time_s'],
        'run_rms_ref_error_m': best['metrics']['run_rms_ref_error_m'],
        'startup_weight': startup_weight,
        'duration_s': duration_s,
        'paper_rms_error_m': paper['rms_error_m'],
        'paper_stable': paper['stable'],
        'controller': tuned.as_dict(),
    }


def _yaml_float(x: float) -> str:
    s = repr(float(x))
    if 'e' in s and '.' not in s.split('e')[0]:
        mant, ex = s.split('e')
        s = f'{mant}.0e{ex}'
    elif '.' not in s and 'e' not in s and 'inf' not in s and 'nan' not in s:
        s += '.0'
    return s


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return _yaml_float(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(_yaml_value(x) for x in v) + ']'
    return "'" + str(v).replace("'", "''") + "'"


def write_tuned_yaml(cfg: RunConfig, path: str | Path, *, comment: str = '') -> Path:
    """Write ``cfg`` as a ROS parameter file (layout of config/paper_1100hz.yaml).

    Nodes ``/**`` (sample period), ``reference_generator``, ``ude_controller``; floats always
    with a dot or an exponent with a dotted mantissa (``1.0e-05``) so that PyYAML and rclpy
    read them as doubles. The plant is not written (choose it with ``--preset``); the file
    loads back with ``build_config(files=[path])`` to the same ControllerParameters.
    """
    out = Path(path)
    lines = [f'# {line}' for line in (comment.splitlines() if comment else [])]
    lines += [
        '/**:',
        '  ros__parameters:',
        f'    sample_period_s: {_yaml_float(cfg.sample_period_s)}',
    ]
    for node, comp in (('reference_generator', cfg.reference), ('ude_controller', cfg.controller)):
        lines += [f'{node}:', '  ros__parameters:']
        sections: dict[str, list[str]] = {}
        for k, v in comp.as_dict().items():
            if k == 'sample_period_s':
                continue
            section, dot, name = k.rpartition('.')
            if dot:  # a section of its own (the design model): a nested mapping
                sections.setdefault(section, []).append(f'      {name}: {_yaml_value(v)}')
            else:
                lines.append(f'    {k}: {_yaml_value(v)}')
        for section, rows in sections.items():
            lines += [f'    {section}:', *rows]
    out.write_text('\n'.join(lines) + '\n')
    return out


__all__ = [
    'ROBUST_SET',
    'default_harmonics',
    'initial_design',
    'large_signal_gains',
    'model_plant',
    'robust_plants',
    'tracking_rms',
    'tune',
    'write_tuned_yaml',
]
