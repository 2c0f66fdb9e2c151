"""Design report of a UDE controller on a linearised plant: poles, margins, H_d, condition (25).

The loop analysed is the one :func:`~ude_piezo_control.core.simulate.simulate` runs, linearised
(:func:`~ude_piezo_control.analysis.linear.closed_loop`): the resonance discretised exactly (ZOH),
the one-sample DAC delay, the discrete controller at T_s, and the PI hysteresis replaced by a
gain (its small-signal slope g, metres per piezo volt, times the amplifier gain). Saturation and
quantisation are left out. LTI work (state space, frequency responses, margins) is done with
python-control (``control.ss``, ``control.stability_margins``) on the discrete open loop.

Hysteresis gain
---------------
The slope of the PI model (eq. 32) depends on where the input is on its branch. Right after a
reversal only the operators of zero threshold move: slope a_0 + sum_{r_i = 0} a_i. After the input
has travelled 2 r_i from the reversal, operator i moves too; on a long monotone branch all of
them do: slope a_0 + sum a_i. So the loop is analysed over a *range* of gains, not one point:

- ``operating`` (the default): from the slope after a reversal up to the slope at the end of a
  branch as long as the configured reference makes it. The branch length Delta v (piezo volts)
  solves a_0 Dv + sum a_i max(0, Dv - 2 r_i) = peak-to-peak displacement (2 x amplitude for a
  sine or triangle). The rate-dependent part of the thresholds (beta |dv/dt|) only raises them,
  so ignoring it errs on the safe side (more operators counted as moving).
- ``large_signal``: the whole range a_0 + a_1 .. a_0 + sum a_i, i.e. any amplitude. Reported
  as a second verdict (``large_signal_stable``) with a warning when it fails.

Sign convention of the open loop
--------------------------------
The controller's y-path u = K_y(z) y closes a loop u -> z^-d g P(z) -> y -> K_y -> u with
characteristic equation 1 - K_y z^-d g P = 0; the open loop L = -K_y z^-d g P is therefore the
ordinary negative-feedback loop broken at the plant input (1 + L = 0), which is what
``control.stability_margins`` expects.

H_d
---
y / u_d with u_d entering as in eq. (5) (y' = -a y + b u + u_d): an input-equivalent disturbance
u_d / b volts, i.e. g u_d / b at the input of the linear stage, so H_d = (y/d) g / b with y/d
the disturbance response of the closed loop of design/linear.py. On the nominal plant b/(s + a)
this tends to (1 - G_f)/(s + k) of eq. (23).
"""

from __future__ import annotations

import math
import warnings as _warnings
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..analysis.linear import branch_travel_v, closed_loop, hysteresis_gain_range
from ..config import RunConfig
from ..core.plant import PlantModel
from ..core.ude import ControllerParameters, DiscreteUDE

#: Default robustness thresholds of a design (also the tuner's constraint).
GAIN_MARGIN_DB = 6.0
PHASE_MARGIN_DEG = 30.0


def _db(x: Any) -> Any:
    with np.errstate(divide='ignore'):
        return 20.0 * np.log10(np.abs(x))


# --- open loop (python-control) --------------------------------------------------------------


def open_loop(plant: PlantModel, controller: DiscreteUDE, hysteresis_gain_m_per_v: float) -> Any:
    """The discrete open loop L = -K_y z^-d g P broken at the plant input (``control.ss``)."""
    import control

    ts = plant.sample_period_s
    k = control.ss(
        controller.phi,
        controller.gamma_y.reshape(-1, 1),
        controller.c.reshape(1, -1),
        [[controller.d_y]],
        ts,
    )
    g = plant.amplifier_gain * hysteresis_gain_m_per_v
    p = control.ss(
        plant.phi, (plant.gamma * g).reshape(-1, 1), plant.c.reshape(1, -1), [[0.0]], ts
    )
    loop = p * k
    for _ in range(plant.delay_samples):
        loop = loop * control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], ts)
    return -loop


def margin_grid_hz(
    plant: PlantModel, controller: DiscreteUDE, points: int = 4000
) -> NDArray[np.float64]:
    """Log grid from 1 Hz to just below Nyquist, kept off the internal-model frequencies."""
    nyq = 0.5 / plant.sample_period_s
    f = np.logspace(0.0, math.log10(0.9995 * nyq), points)
    fim = [
        om / (2.0 * math.pi) for om in controller.params.filter().internal_model_frequencies_rad_s
    ]
    for fi in fim:
        # An exact grid hit would evaluate L at its pole.
        hit = np.abs(f - fi) < 1e-9 * fi
        f[hit] *= 1.0 + 1e-7
    return f


def loop_margins(loop: Any, frequency_hz: NDArray[np.float64]) -> dict[str, Any]:
    """Gain and phase margins of a discrete open loop from python-control (frd method).

    The response is evaluated from the state space on ``frequency_hz`` (accurate, unlike the
    transfer-function coefficients, which span 1e5..1e20) and handed to
    ``control.stability_margins`` as (mag, phase, omega); each crossing it finds is then
    re-evaluated on the state space, and phase crossings where L is not negative real are
    dropped (wraps of the phase near the internal-model poles).

    Returns
    -------
    dict
        ``gain_margin_db`` (smallest upward margin, +inf if none), ``gain_reduction_margin_db``
        (largest downward one, -inf if none), ``phase_margin_deg`` (smallest |PM| over all
        gain crossings: the smallest phase rotation, either way, that puts a crossing on -1;
        the loop has poles on the unit circle, so the sign of one crossing's PM says little),
        crossover frequencies in Hz, and all crossings (signed PM).
    """
    import control

    w = 2.0 * np.pi * np.asarray(frequency_hz, float)
    resp = loop.frequency_response(w)
    h = np.asarray(resp.complex).reshape(-1)
    mag = np.abs(h)
    phase = np.unwrap(np.angle(h)) * 180.0 / np.pi
    with _warnings.catch_warnings():
        _warnings.simplefilter('ignore')
        _, _, _, w180, wc, _ = control.stability_margins(
            (mag, phase, w), returnall=True, method='frd'
        )
    ts = loop.dt
    w180 = np.asarray(w180, float)
    wc = np.asarray(wc, float)
    # z = -1 is a phase crossing the grid cannot reach.
    lz = complex(np.asarray(loop(-1.0)).reshape(-1)[0])
    l180 = np.array(
        [complex(np.asarray(loop(np.exp(1j * x * ts))).reshape(-1)[0]) for x in w180],
        dtype=complex,
    )
    keep = (l180.real < 0.0) & (np.abs(l180.imag) <= 1e-3 * np.abs(l180) + 1e-300)
    w180, l180 = w180[keep], l180[keep]
    if lz.real < 0.0 and abs(lz.imag) < 1e-9 * max(abs(lz), 1e-300):
        w180 = np.append(w180, math.pi / ts)
        l180 = np.append(l180, lz)
    lc = np.array(
        [complex(np.asarray(loop(np.exp(1j * x * ts))).reshape(-1)[0]) for x in wc], dtype=complex
    )
    gm = 1.0 / np.abs(l180) if l180.size else np.zeros(0)
    pm = np.remainder(np.angle(lc, deg=True), 360.0) - 180.0 if lc.size else np.zeros(0)
    up = gm > 1.0
    down = gm < 1.0
    out: dict[str, Any] = {
        'gain_margin_db': float(_db(np.min(gm[up]))) if up.any() else math.inf,
        'phase_crossover_hz': float(w180[up][np.argmin(gm[up])] / (2 * np.pi))
        if up.any()
        else None,
        'gain_reduction_margin_db': float(_db(np.max(gm[down]))) if down.any() else -math.inf,
        'phase_margin_deg': float(np.min(np.abs(pm))) if pm.size else math.inf,
        'gain_crossover_hz': float(wc[np.argmin(np.abs(pm))] / (2 * np.pi)) if pm.size else None,
        'phase_crossings': [
            {'hz': float(x / (2 * np.pi)), 'gain_margin_db': float(_db(g))}
            for x, g in zip(w180, gm)
        ],
        'gain_crossings': [
            {'hz': float(x / (2 * np.pi)), 'phase_margin_deg': float(p)} for x, p in zip(wc, pm)
        ],
    }
    return out


# --- disturbance response --------------------------------------------------------------------


def disturbance_response(
    plant: PlantModel,
    controller: DiscreteUDE,
    hysteresis_gain_m_per_v: float,
    frequency_hz: Sequence[float] | NDArray[np.float64],
) -> NDArray[np.complex128]:
    """H_d = y / u_d of the discrete closed loop at ``frequency_hz`` (module notes)."""
    cl = closed_loop(plant, controller, hysteresis_gain_m_per_v)
    g = plant.amplifier_gain * hysteresis_gain_m_per_v
    b = controller.params.first_order_gain_m_per_v_s
    return np.asarray(cl.frequency_response(frequency_hz)[:, 1] * g / b)


def ideal_disturbance_response(
    params: ControllerParameters, frequency_hz: Any
) -> NDArray[np.complex128]:
    """(1 - G_f(s)) / (s + k) of eq. (23), continuous time."""
    s = 2j * np.pi * np.asarray(frequency_hz, float)
    return np.asarray(params.filter().one_minus_gf(s) / (s + params.error_gain_per_s))


# --- the report ------------------------------------------------------------------------------


def _gain_points(lo: float, hi: float, n: int) -> list[float]:
    if hi <= lo * (1.0 + 1e-12) or n <= 1:
        return [hi]
    return [float(x) for x in np.geomspace(lo, hi, n)]


def stable_gain_interval(
    plant: PlantModel,
    controller: DiscreteUDE,
    reference_gain: float,
    frequency_hz: NDArray[np.float64],
) -> list[float] | None:
    """Hysteresis gains [low, high] around a stable ``reference_gain`` keeping the loop stable.

    The loop gain enters linearly, so the boundaries are the reference gain times the gain
    margins at the phase crossings (the nearest above 1 and below 1); None if unstable there.
    """
    if not closed_loop(plant, controller, reference_gain).is_stable():
        return None
    m = loop_margins(open_loop(plant, controller, reference_gain), frequency_hz)
    gms = [10.0 ** (c['gain_margin_db'] / 20.0) for c in m['phase_crossings']]
    above = [x for x in gms if x > 1.0]
    below = [x for x in gms if x < 1.0]
    return [
        reference_gain * (max(below) if below else 0.0),
        reference_gain * (min(above) if above else math.inf),
    ]


def design_report(
    cfg: RunConfig,
    *,
    delta: float = 1e-6,
    band_hz: tuple[float, float] | None = None,
    hysteresis_gain: float | tuple[float, float] | None = None,
    harmonics: int = 7,
    gain_points: int = 5,
    gain_margin_db: float = GAIN_MARGIN_DB,
    phase_margin_deg: float = PHASE_MARGIN_DEG,
) -> dict[str, Any]:
    """Linear design report of ``cfg.controller`` on ``cfg.plant`` (JSON-able dict).

    Parameters
    ----------
    cfg
        Plant, controller and reference (the reference sets the operating gain range).
    delta
        Tolerance of condition (25): |H_d| <= 20 log10(delta) dB over ``band_hz``.
    band_hz
        (f1, f2) of condition (25); default: the internal-model frequency alone.
    hysteresis_gain
        A slope (m per piezo volt) or a (low, high) range; default: the operating range of
        :func:`hysteresis_gain_range`.
    harmonics
        |H_d| is reported at n f for n = 1 .. ``harmonics`` (below Nyquist).
    gain_points
        Gains sampled (geometrically) over the range, ends included.
    gain_margin_db, phase_margin_deg
        Thresholds below which a warning is given.

    Returns
    -------
    dict
        ``stable`` (every sampled gain), ``max_abs_pole``, worst ``gain_margin_db`` and
        ``phase_margin_deg``, ``points`` (per gain), ``stable_gain_interval_m_per_v``,
        ``large_signal_stable``, ``hd`` (per harmonic, dB), ``condition_25``, ``poles`` (of
        the worst point, [re, im]), ``warnings``.
    """
    plant_params, ctrl = cfg.plant, cfg.controller
    pm = plant_params.model()
    cd = ctrl.discretise()
    ranges = hysteresis_gain_range(plant_params, cfg.reference)
    if hysteresis_gain is None:
        lo, hi = ranges['operating_m_per_v']
        source = 'operating range of the reference'
    elif isinstance(hysteresis_gain, (tuple, list)):
        lo, hi = float(hysteresis_gain[0]), float(hysteresis_gain[1])
        source = 'given range'
    else:
        lo = hi = float(hysteresis_gain)
        source = 'given gain'
    if not (0.0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(f'hysteresis_gain: need 0 < low <= high, got {lo}, {hi}')
    grid = margin_grid_hz(pm, cd)
    points = []
    worst = None
    for g in _gain_points(lo, hi, gain_points):
        cl = closed_loop(pm, cd, g)
        poles = cl.poles()
        rho = float(np.max(np.abs(poles)))
        m = loop_margins(open_loop(pm, cd, g), grid)
        pt = {
            'gain_m_per_v': g,
            'max_abs_pole': rho,
            'stable': rho < 1.0,
            'gain_margin_db': m['gain_margin_db'],
            'phase_margin_deg': m['phase_margin_deg'],
            'gain_reduction_margin_db': m['gain_reduction_margin_db'],
            'gain_crossover_hz': m['gain_crossover_hz'],
            'phase_crossover_hz': m['phase_crossover_hz'],
        }
        points.append(pt)
        if worst is None or rho > worst[0]:
            worst = (rho, poles)
    assert worst is not None
    stable = all(p['stable'] for p in points)
    gm = min(p['gain_margin_db'] for p in points)
    pmg = min(p['phase_margin_deg'] for p in points)
    # Stable interval of gains, from a stable sampled point (python-control crossings).
    interval = None
    for p in sorted(points, key=lambda q: q['max_abs_pole']):
        if p['stable']:
            interval = stable_gain_interval(pm, cd, p['gain_m_per_v'], grid)
            break
    large = (ranges['after_reversal_m_per_v'], ranges['monotone_branch_m_per_v'])
    large_ok = bool(interval is not None and interval[0] < large[0] and large[1] < interval[1])
    # H_d at the harmonics (upper gain of the range).
    f0 = ctrl.internal_model_frequency_hz
    nyq = 0.5 / ctrl.sample_period_s
    ns = [n for n in range(1, harmonics + 1) if n * f0 < nyq]
    fs = np.array([n * f0 for n in ns])
    hd = disturbance_response(pm, cd, hi, fs)
    hd0 = ideal_disturbance_response(ctrl, fs)
    im = set(ctrl.internal_model_harmonics)
    hd_rows = [
        {
            'n': n,
            'frequency_hz': float(f),
            'hd_db': float(_db(x)),
            'ideal_hd_db': float(_db(y)),
            'internal_model': n in im,
        }
        for n, f, x, y in zip(ns, fs, hd, hd0)
    ]
    # Condition (25).
    f1, f2 = band_hz if band_hz is not None else (f0, f0)
    if not (0.0 < f1 <= f2 < nyq):
        raise ValueError(f'band_hz: need 0 < f1 <= f2 < {nyq}, got ({f1}, {f2})')
    fb = np.unique(np.concatenate([np.linspace(f1, f2, 2001), [f1, f2]]))
    hb = _db(disturbance_response(pm, cd, hi, fb))
    limit = 20.0 * math.log10(delta)
    i_max = int(np.argmax(hb))
    cond = {
        'delta': delta,
        'limit_db': limit,
        'band_hz': [f1, f2],
        'max_hd_db': float(hb[i_max]),
        'at_hz': float(fb[i_max]),
        'holds': bool(hb[i_max] <= limit),
    }
    warn = list(cfg.warnings())
    if not stable:
        bad = [p['gain_m_per_v'] for p in points if not p['stable']]
        warn.append(
            f'UNSTABLE on plant {cfg.preset!r}: closed-loop pole at |z| = '
            f'{worst[0]:.5f} > 1 for hysteresis slopes {min(bad):.4g}..{max(bad):.4g} '
            'm/V'
            + (f' (stable only for {interval[0]:.4g}..{interval[1]:.4g} m/V)' if interval else '')
        )
    else:
        if gm < gain_margin_db:
            warn.append(f'gain margin {gm:.2f} dB < {gain_margin_db} dB')
        if pmg < phase_margin_deg:
            warn.append(f'phase margin {pmg:.1f} deg < {phase_margin_deg} deg')
        if not large_ok:
            warn.append(
                'stable for this reference amplitude but not for every amplitude: '
                f'slopes {large[0]:.4g}..{large[1]:.4g} m/V (a0 + a1 .. a0 + sum a_i) '
                'leave the stable interval '
                + (f'{interval[0]:.4g}..{interval[1]:.4g} m/V' if interval else '')
            )
    if not cond['holds']:
        warn.append(
            f'condition (25) fails: |H_d| reaches {cond["max_hd_db"]:.1f} dB at '
            f'{cond["at_hz"]:.1f} Hz > {limit:.1f} dB'
        )
    wp = worst[1]
    return {
        'preset': cfg.preset,
        'plant': {
            'resonance_frequency_hz': plant_params.resonance_frequency_hz,
            'damping_ratio': plant_params.damping_ratio,
            'input_delay_samples': plant_params.input_delay_samples,
            'amplifier_gain': plant_params.amplifier_gain,
            'sample_period_s': plant_params.sample_period_s,
        },
        'controller': ctrl.as_dict(),
        'library': 'python-control ' + _control_version(),
        'hysteresis_gain': dict(ranges, analysed_m_per_v=[lo, hi], source=source),
        'stable': bool(stable),
        'max_abs_pole': float(worst[0]),
        'gain_margin_db': float(gm),
        'phase_margin_deg': float(pmg),
        'points': points,
        'stable_gain_interval_m_per_v': interval,
        'large_signal_stable': large_ok,
        'poles': [[float(z.real), float(z.imag)] for z in sorted(wp, key=lambda z: -abs(z))],
        'hd': hd_rows,
        'hd_gain_m_per_v': hi,
        'condition_25': cond,
        'harmonic_suppression': _suppression_report(ctrl, plant_params, warn),
        'warnings': warn,
    }


def _suppression_report(ctrl: Any, plant: Any, warn: list[str]) -> dict[str, Any] | None:
    """The harmonic suppression's design and its convergence condition (None: off)."""
    from ..core.plant import preset
    from ..core.suppression import (
        block_samples,
        learning_contraction,
        learning_design,
        q_filter,
    )

    if not (getattr(ctrl, 'feedforward', False) or getattr(ctrl, 'learning', False)):
        return None
    out: dict[str, Any] = {
        'feedforward': bool(ctrl.feedforward),
        'feedforward_lookahead_samples': ctrl.feedforward_lookahead_samples,
        'learning': bool(ctrl.learning),
    }
    if not ctrl.learning:
        return out
    d = learning_design(ctrl)
    on_plant = learning_contraction(ctrl, [plant], d)
    presets = {}
    for name in ('default', 'low-damping', 'fn-low', 'fn-high'):
        presets[name] = learning_contraction(ctrl, [preset(name)], d)[0]
    out.update(
        block_samples=block_samples(ctrl),
        harmonics=list(d.harmonics),
        dropped=list(d.dropped),
        reduced_q=[n for n, q, q0 in zip(d.harmonics, d.q, q_filter(ctrl, d.harmonics)) if q < q0],
        robust_set_contraction=d.worst,
        plant_contraction=on_plant[0],
        plant_contraction_at_hz=on_plant[1],
        preset_contraction=presets,
    )
    if on_plant[0] >= 1.0:
        warn.append(
            f'the learning does not converge on this plant: |Q (1 - L PS*/PS)| = '
            f'{on_plant[0]:.3f} >= 1 at {on_plant[1]:.0f} Hz (the design model is too far '
            'from the plant)'
        )
    return out


def _control_version() -> str:
    import control

    return str(control.__version__)


def jsonable(obj: Any) -> Any:
    """Replace non-finite floats by strings ('inf', '-inf', 'nan') for strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return 'nan' if math.isnan(obj) else ('inf' if obj > 0 else '-inf')
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def format_report(rep: dict[str, Any]) -> str:
    """Human-readable text of a :func:`design_report`."""
    lines = []
    p = rep['plant']
    hg = rep['hysteresis_gain']
    lines.append(
        f'plant {rep["preset"]}: fn {p["resonance_frequency_hz"]:.0f} Hz, zeta '
        f'{p["damping_ratio"]}, DAC delay {p["input_delay_samples"]} sample(s), '
        f'T_s {p["sample_period_s"]:.3g} s   [{rep["library"]}]'
    )
    lo, hi = hg['analysed_m_per_v']
    lines.append(
        f'hysteresis slope {lo * 1e6:.4f}..{hi * 1e6:.4f} um/V ({hg["source"]}); '
        f'after reversal {hg["after_reversal_m_per_v"] * 1e6:.4f}, monotone branch '
        f'{hg["monotone_branch_m_per_v"] * 1e6:.4f} um/V'
    )
    lines.append(
        f'{"slope um/V":>11} {"max|z|":>9} {"stable":>6} {"GM dB":>7} {"PM deg":>7} '
        f'{"f_pc Hz":>8} {"f_gc Hz":>8}'
    )
    for q in rep['points']:
        fpc = q['phase_crossover_hz']
        fgc = q['gain_crossover_hz']
        lines.append(
            f'{q["gain_m_per_v"] * 1e6:11.4f} {q["max_abs_pole"]:9.6f} '
            f'{"yes" if q["stable"] else "NO":>6} {q["gain_margin_db"]:7.2f} '
            f'{q["phase_margin_deg"]:7.1f} '
            f'{(f"{fpc:8.0f}" if fpc else "       -")} '
            f'{(f"{fgc:8.0f}" if fgc else "       -")}'
        )
    iv = rep['stable_gain_interval_m_per_v']
    lines.append(
        'stable for slopes '
        + (f'{iv[0] * 1e6:.4f}..{iv[1] * 1e6:.4f} um/V' if iv else '(none sampled)')
        + f'; every amplitude: {"yes" if rep["large_signal_stable"] else "no"}'
    )
    lines.append(
        'verdict: '
        + ('STABLE' if rep['stable'] else 'UNSTABLE')
        + f' (max|z| {rep["max_abs_pole"]:.6f}, GM {rep["gain_margin_db"]:.2f} dB, '
        f'PM {rep["phase_margin_deg"]:.1f} deg)'
    )
    lines.append('|H_d| at harmonics (dB, discrete loop / ideal eq. 23):')
    for r in rep['hd']:
        mark = ' (internal model)' if r['internal_model'] else ''
        lines.append(
            f'  n={r["n"]} {r["frequency_hz"]:8.1f} Hz  {r["hd_db"]:8.1f}  '
            f'{r["ideal_hd_db"]:8.1f}{mark}'
        )
    c = rep['condition_25']
    lines.append(
        f'condition (25), delta {c["delta"]:g} ({c["limit_db"]:.0f} dB) over '
        f'{c["band_hz"][0]:g}..{c["band_hz"][1]:g} Hz: '
        + ('holds' if c['holds'] else 'FAILS')
        + f' (max {c["max_hd_db"]:.1f} dB at {c["at_hz"]:.1f} Hz)'
    )
    hs = rep.get('harmonic_suppression')
    if hs is not None:
        lines.append(
            'harmonic suppression: feedforward '
            + (
                f'on ({hs["feedforward_lookahead_samples"]:g} samples ahead)'
                if hs['feedforward']
                else 'off'
            )
            + ', learning '
            + ('on' if hs['learning'] else 'off')
        )
        if hs['learning']:
            ns = hs['harmonics']
            lines.append(
                f'  learning: blocks of {hs["block_samples"]} samples, {len(ns)} harmonics '
                + (f'({ns[0]}..{ns[-1]})' if ns else '')
                + (f', left out {hs["dropped"]}' if hs['dropped'] else '')
                + (
                    f', Q lowered at {len(hs["reduced_q"])} near the resonance'
                    if hs['reduced_q']
                    else ''
                )
            )
            pc = ', '.join(f'{k} {v:.3f}' for k, v in hs['preset_contraction'].items())
            lines.append(
                '  convergence |Q_n (1 - L_n PS*_n / PS_n)| < 1: robustness set '
                f'{hs["robust_set_contraction"]:.3f}, this plant {hs["plant_contraction"]:.3f} '
                f'(at {hs["plant_contraction_at_hz"]:.0f} Hz); presets {pc}'
            )
    for w in rep['warnings']:
        lines.append('WARNING: ' + w)
    return '\n'.join(lines)


def plot_design(
    cfg: RunConfig, path: str, *, hysteresis_gain: float | None = None, delta: float | None = 1e-6
) -> str:
    """Bode magnitudes of 1 - G_f, 1/(s + k) and H_d (the paper's Fig. 6, 4th column) to a PNG.

    H_d is drawn twice: eq. (23) in continuous time, and the discrete loop on the plant at
    ``hysteresis_gain`` (default: the upper end of the operating range).
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    ctrl = cfg.controller
    pm = cfg.plant.model()
    cd = ctrl.discretise()
    g = (
        hysteresis_gain
        if hysteresis_gain is not None
        else hysteresis_gain_range(cfg.plant, cfg.reference)['operating_m_per_v'][1]
    )
    nyq = 0.5 / ctrl.sample_period_s
    f = np.logspace(0.0, math.log10(0.999 * nyq), 3000)
    fim = [om / (2 * math.pi) for om in ctrl.filter().internal_model_frequencies_rad_s]
    f = np.unique(np.concatenate([f, fim]))
    s = 2j * np.pi * f
    omg = ctrl.filter().one_minus_gf(s)
    lp = 1.0 / (s + ctrl.error_gain_per_s)
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    ax.semilogx(f, _db(omg), label='1 - G_f(s)')
    ax.semilogx(f, _db(lp), label='1/(s + k)')
    ax.semilogx(f, _db(omg * lp), label='H_d(s), eq. (23)')
    ax.semilogx(
        f,
        _db(disturbance_response(pm, cd, g, f)),
        '--',
        label=f'H_d discrete loop ({cfg.preset}, {g * 1e6:.3f} um/V)',
    )
    if delta:
        ax.axhline(
            20 * math.log10(delta), color='grey', lw=0.8, ls=':', label=f'20 log delta ({delta:g})'
        )
    for fi in fim:
        ax.axvline(fi, color='grey', lw=0.5)
    ax.set_xlabel('frequency (Hz)')
    ax.set_ylabel('magnitude (dB)')
    ax.set_ylim(-200, 40)
    ax.grid(True, which='both', lw=0.3)
    ax.legend(fontsize=8, loc='lower right')
    ax.set_title(
        f'UDE design at f = {ctrl.internal_model_frequency_hz:g} Hz, '
        f'k = {ctrl.error_gain_per_s:.3g} 1/s'
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = [
    'GAIN_MARGIN_DB',
    'PHASE_MARGIN_DEG',
    'branch_travel_v',
    'design_report',
    'disturbance_response',
    'format_report',
    'hysteresis_gain_range',
    'ideal_disturbance_response',
    'jsonable',
    'loop_margins',
    'margin_grid_hz',
    'open_loop',
    'plot_design',
    'stable_gain_interval',
]
