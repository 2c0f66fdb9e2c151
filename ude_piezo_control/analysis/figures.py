"""Figures of recorded runs in the style of the paper's Fig. 6 (matplotlib, only when asked).

Fig. 6 has one row per tracking frequency and four columns: (1) the output y with the
reference y_r (here also y_m), (2) the compensated hysteresis loop y vs y_r, (3) the tracking
error e = y_m - y and (4) the Bode magnitudes of 1 - G_f(s), 1/(s + k) and
H_d(s) = (1 - G_f(s))/(s + k) (eq. 23), whose value at the internal-model frequency bounds the
steady-state error (condition 25: |H_d(jw)| <= 20 log delta).

matplotlib is imported inside the functions and only through its object API (``Figure`` with an
Agg canvas): importing this module loads no matplotlib, and nothing touches pyplot's global
state or needs a display.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..core.controllers import type_of
from ..core.ude import ControllerParameters
from .bagrun import RecordedRun, run_metrics
from .metrics import steady_state_window

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = ['DELTA', 'design_magnitudes_db', 'fig6', 'fig6_figure']

#: Tolerance of disturbance attenuation of Section IV.B (condition 25: -120 dB).
DELTA = 1.0e-6
ROW_HEIGHT_IN = 4.0
WIDTH_IN = 16.0
DPI = 120


def _frequency_grid(ctrl: ControllerParameters, f_max_hz: float) -> NDArray[np.float64]:
    """Log grid from 1 Hz to ``f_max_hz``, dense around each internal-model frequency."""
    grid = [np.logspace(0.0, math.log10(f_max_hz), 1500)]
    for om in ctrl.filter().internal_model_frequencies_rad_s:
        f0 = om / (2.0 * math.pi)
        if f0 < f_max_hz:
            # Both sides of the notch, never exactly on it (|1 - G_f| = 0 there).
            rel = np.logspace(-6.0, -1.0, 200)
            grid += [f0 * (1.0 - rel), f0 * (1.0 + rel)]
    f = np.unique(np.concatenate(grid))
    return f[(f >= 1.0) & (f <= f_max_hz)]


def design_magnitudes_db(
    ctrl: ControllerParameters, frequency_hz: NDArray[np.float64]
) -> dict[str, NDArray[np.float64]]:
    """Magnitudes in dB of 1 - G_f(jw), 1/(jw + k) and H_d(jw) = (1 - G_f)/(jw + k).

    Parameters
    ----------
    ctrl : ControllerParameters
        The design (G_f of eq. 10/33 and the error gain k).
    frequency_hz : ndarray
        Where to evaluate them, Hz.

    Returns
    -------
    dict
        ``'one_minus_gf'``, ``'error_dynamics'``, ``'hd'``: arrays of dB (a zero of
        1 - G_f gives -inf).
    """
    s = 2j * math.pi * np.asarray(frequency_hz, dtype=np.float64)
    omg = np.asarray(ctrl.filter().one_minus_gf(s))
    err = 1.0 / (s + ctrl.error_gain_per_s)
    with np.errstate(divide='ignore'):
        return {
            name: 20.0 * np.log10(np.abs(v))
            for name, v in (('one_minus_gf', omg), ('error_dynamics', err), ('hd', omg * err))
        }


def _shown_slice(run: RecordedRun, n: int, periods: float) -> tuple[slice, slice]:
    """(window, shown): the steady-state window and its last ``periods`` periods."""
    w = steady_state_window(n, run.sample_period_s, run.period_s)
    start = w.start
    if run.period_s is not None:
        start = max(w.start, w.stop - int(round(periods * run.period_s / run.sample_period_s)))
    else:
        start = max(w.start, w.stop - 2000)
    return slice(w.start, w.stop), slice(start, w.stop)


def _row(axes: Sequence[Any], run: RecordedRun, periods: float) -> None:
    yr, ym, y = run.aligned()
    n = int(y.size)
    win, shown = _shown_slice(run, n, periods)
    m = run_metrics(run)
    ts = run.sample_period_s
    t_ms = np.arange(n) * ts * 1e3
    um, nm = 1e6, 1e9
    f_text = (
        f'f = {run.frequency_hz:g} Hz'
        if run.frequency_hz is not None
        else 'non-periodic reference'
    )
    rms = m['rms_error_m']
    rms_text = f'{rms * nm:.2f} nm' if rms is not None and math.isfinite(rms) else 'inf'

    ax = axes[0]
    if yr is not None:
        ax.plot(t_ms[shown], yr[shown] * um, color='0.55', lw=2.2, label='$y_r$')
    ax.plot(t_ms[shown], ym[shown] * um, color='tab:orange', lw=1.2, ls='--', label='$y_m$')
    ax.plot(t_ms[shown], y[shown] * um, color='tab:blue', lw=1.0, label='$y$')
    ax.set_xlabel('time $t$ (ms)')
    ax.set_ylabel('displacement ($\\mu$m)')
    ax.set_title(
        f'Output\n{f_text}'
        + (', wall clock: one sample per command' if run.mode == 'wallclock' else '')
    )
    plotted = [v[shown] for v in (yr, ym, y) if v is not None]
    top = max(float(np.max(v)) for v in plotted) * um
    bottom = min(float(np.min(v)) for v in plotted) * um
    ax.set_ylim(bottom - 0.05 * (top - bottom), top + 0.3 * (top - bottom))
    ax.legend(
        loc='upper center',
        ncol=3,
        fontsize=8,
        framealpha=0.85,
        handlelength=1.5,
        columnspacing=1.0,
    )

    ax = axes[1]
    x_ref, x_label = (yr, '$y_r$') if yr is not None else (ym, '$y_m$')
    ax.plot(x_ref[win] * um, y[win] * um, color='tab:blue', lw=1.0, label='$y$')
    lo, hi = float(np.min(x_ref[win]) * um), float(np.max(x_ref[win]) * um)
    ax.plot([lo, hi], [lo, hi], color='0.4', lw=0.8, ls=':', label=f'$y$ = {x_label}')
    ax.set_xlabel(f'reference {x_label} ($\\mu$m)')
    ax.set_ylabel('output $y$ ($\\mu$m)')
    ax.set_title(f'Compensated hysteresis loop\n{f_text}')
    ax.set_aspect('equal', adjustable='datalim')
    ax.legend(loc='upper left', fontsize=8, framealpha=0.85)

    ax = axes[2]
    e = ym - y
    rms_r = m.get('rms_ref_error_m')
    ref_text = ''
    if yr is not None:
        # e_r first: where the stage is against where it was told to be (README, metrics)
        ax.plot(
            t_ms[shown], (yr - y)[shown] * nm, color='tab:purple', lw=1.0, label='$e_r = y_r - y$'
        )
        if rms_r is not None and math.isfinite(rms_r):
            ref_text = f'RMS $e_r$ {rms_r * nm:.2f} nm, '
    ax.plot(t_ms[shown], e[shown] * nm, color='tab:red', lw=1.0, label='$e = y_m - y$')
    ax.axhline(0.0, color='0.6', lw=0.6)
    ax.set_xlabel('time $t$ (ms)')
    ax.set_ylabel('tracking error $e$ (nm)')
    rma = m.get('rma')
    rma_text = f', RMA {rma * 100:.2f} %' if rma is not None and math.isfinite(rma) else ''
    ax.set_title(f'Tracking error, {f_text}\n{ref_text}RMS {rms_text}{rma_text}')
    ax.legend(loc='upper right', fontsize=8, framealpha=0.85)

    ax = axes[3]
    ctrl = run.controller
    if not isinstance(ctrl, ControllerParameters):
        ax.text(
            0.5,
            0.5,
            f'a {type_of(ctrl)} run:\nno UDE design (1 - G_f, H_d) to show',
            ha='center',
            va='center',
            transform=ax.transAxes,
        )
        ax.set_axis_off()
        for a in axes[:3]:
            a.grid(True, lw=0.3, alpha=0.5)
        return
    f = _frequency_grid(ctrl, 0.5 / ts)
    mags = design_magnitudes_db(ctrl, f)
    ax.semilogx(f, mags['one_minus_gf'], color='tab:green', lw=1.2, label='$1 - G_f(s)$')
    ax.semilogx(
        f,
        mags['error_dynamics'],
        color='tab:purple',
        lw=1.2,
        label=f'$1/(s + k)$, k = {ctrl.error_gain_per_s:.3g}/s',
    )
    ax.semilogx(f, mags['hd'], color='black', lw=1.4, label='$H_d(s)$')
    ax.axhline(
        20.0 * math.log10(DELTA),
        color='0.5',
        lw=0.8,
        ls=':',
        label=f'20 log $\\delta$ = {20.0 * math.log10(DELTA):.0f} dB',
    )
    oms = ctrl.filter().internal_model_frequencies_rad_s
    for i, om in enumerate(oms):
        ax.axvline(
            om / (2.0 * math.pi),
            color='tab:red',
            lw=0.9,
            ls='--',
            label=(f'internal model {ctrl.internal_model_frequency_hz:g} Hz' if i == 0 else None),
        )
    if run.frequency_hz is not None and not any(
        math.isclose(run.frequency_hz, om / (2.0 * math.pi), rel_tol=1e-9) for om in oms
    ):
        ax.axvline(
            run.frequency_hz,
            color='tab:orange',
            lw=0.9,
            ls='-.',
            label=f'reference {run.frequency_hz:g} Hz',
        )
    finite = np.concatenate([v[np.isfinite(v)] for v in mags.values()])
    ax.set_ylim(max(float(np.min(finite)) - 10.0, -240.0), float(np.max(finite)) + 15.0)
    ax.set_xlim(float(f[0]), float(f[-1]))
    ax.set_xlabel('frequency (Hz)')
    ax.set_ylabel('magnitude (dB)')
    ax.set_title(
        f'Bode magnitude, $G_f$ designed for\n{ctrl.internal_model_frequency_hz:g} Hz (eq. 33)'
    )
    ax.grid(True, which='both', lw=0.3, alpha=0.5)
    ax.legend(loc='lower right', fontsize=7.5, framealpha=0.85)
    for a in axes[:3]:
        a.grid(True, lw=0.3, alpha=0.5)


def fig6_figure(runs: Sequence[RecordedRun], *, periods: float = 3.0) -> 'Figure':
    """Build the Fig. 6 figure (one row per run) without writing it.

    Parameters
    ----------
    runs : sequence of RecordedRun
        One row each, in order.
    periods : float
        Reference periods shown in the time plots (the end of the steady-state window).

    Returns
    -------
    matplotlib.figure.Figure
        With an Agg canvas attached; ``fig.axes`` holds 4 axes per row.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError('fig6 needs at least one run')
    from matplotlib.layout_engine import ConstrainedLayoutEngine

    fig = Figure(
        figsize=(WIDTH_IN, ROW_HEIGHT_IN * len(runs)),
        dpi=DPI,
        layout=ConstrainedLayoutEngine(h_pad=0.08, w_pad=0.06),
    )
    FigureCanvasAgg(fig)
    grid = fig.subplots(len(runs), 4, squeeze=False)
    for run, row in zip(runs, grid):
        _row(row, run, periods)
    return fig


def fig6(
    runs: Sequence[RecordedRun], path: str | Path, *, periods: float = 3.0, dpi: int = DPI
) -> list[Path]:
    """Write the Fig. 6 figure of ``runs`` as one PNG.

    Parameters
    ----------
    runs : sequence of RecordedRun
        One row each.
    path : str or Path
        A ``.png`` file, or a directory (created if needed) to write ``fig6.png`` into.

    Returns
    -------
    list of Path
        The file(s) written.
    """
    target = Path(path)
    if target.suffix.lower() != '.png':
        target.mkdir(parents=True, exist_ok=True)
        target = target / 'fig6.png'
    else:
        target.parent.mkdir(parents=True, exist_ok=True)
    fig = fig6_figure(runs, periods=periods)
    fig.savefig(target, dpi=dpi)
    return [target]
