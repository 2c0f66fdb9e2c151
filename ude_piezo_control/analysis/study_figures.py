"""Figures of the controller studies: error against frequency, and the robustness heat map.

They draw the result dicts of :func:`~ude_piezo_control.study.frequency_sweep` and
:func:`~ude_piezo_control.study.robustness_map` (the ``--json`` output of ``ude-piezo
sweep``), so a saved result can be drawn again without running anything. matplotlib is
imported inside the plotting functions and only through its object API (``Figure`` with an Agg
canvas): importing this module loads no matplotlib and touches no global pyplot state.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = ['plot_map', 'plot_sweep', 'sweep_series']

DPI = 110
#: Measured on the real stage (the paper's experiment): RMS e at 100 and 1100 Hz, nm.
PAPER_EXPERIMENT_NM = ((100.0, 3.3), (1100.0, 22.2))


def sweep_series(result: Mapping[str, Any], key: str) -> dict[str, list[float]]:
    """{controller: [value at each frequency]} of one metric of a sweep (inf when not finite).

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


def _figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    return out


def plot_sweep(
    result: Mapping[str, Any], path: str | Path, labels: Mapping[str, str] | None = None
) -> Path:
    """PNG: RMS e_m, RMS e_r and RMA against frequency (log axes), one line per controller.

    Unstable and undecided runs are not drawn. ``labels``: legend text per controller name.
    """
    labels = labels or {}
    f = np.array(result['frequencies_hz'])
    fig = _figure(15, 4.6)
    axes = fig.subplots(1, 3)
    stable = sweep_series(result, 'stable')
    for ax, (key, title, scale) in zip(
        axes,
        (
            ('rms_error_m', 'RMS e_m = y_m - y (nm)', 1e9),
            ('rms_ref_error_m', 'RMS e_r = y_r - y (nm)', 1e9),
            ('rma', 'RMA = max|e_m| / p-p (%)', 100.0),
        ),
    ):
        series = sweep_series(result, key)
        for c in result['controllers']:
            v = np.array(series[c]) * scale
            ok = np.array([s == 1.0 and math.isfinite(x) for s, x in zip(stable[c], v)])
            ax.plot(f[ok], v[ok], 'o-', ms=3, label=labels.get(c, c))
        if key == 'rms_error_m':
            fx, rms = zip(*PAPER_EXPERIMENT_NM)
            ax.plot(fx, rms, 'k*', ms=10, label='paper, experiment')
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
    return _save(fig, path)


def plot_map(
    result: Mapping[str, Any], path: str | Path, labels: Mapping[str, str] | None = None
) -> Path:
    """PNG heat map per design: log10 RMS e_m, unstable cells marked.

    The target region (zeta 0.05 .. 0.2, fn +-20 %) is outlined. ``labels``: title text per
    design name.
    """
    from matplotlib.patches import Rectangle

    labels = labels or {}
    names = list(result['maps'])
    fig = _figure(6.2 * len(names), 4.8)
    axes = fig.subplots(1, len(names), squeeze=False)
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
                Rectangle(
                    (fj[0] - 0.5, zi[0] - 0.5), len(fj), len(zi), fill=False, ec='orange', lw=2
                )
            )
        ax.set_title(f'{labels.get(name, name)} at {result["frequency_hz"]:g} Hz', fontsize=10)
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), label='log10 RMS e_m (nm)')
    return _save(fig, path)
