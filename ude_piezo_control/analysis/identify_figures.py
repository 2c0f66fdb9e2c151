"""Figures of an identification: the measured response with its fit, and the hysteresis loops.

matplotlib is imported inside the functions, through its object API (a ``Figure`` with an Agg
canvas): importing this module loads no matplotlib and touches no global pyplot state.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

DPI = 120


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def bode(resp: Any, fit: Any, path: Path) -> Path:
    """Magnitude, phase and coherence of the measured response, with the fitted model."""
    fig = _figure(8.0, 7.0)
    ax_m, ax_p, ax_c = fig.subplots(3, 1, sharex=True)
    f = np.asarray(resp.freq_hz)
    # The measured points where the input excites the output (as the fit takes them).
    ok = np.isfinite(resp.response_m_per_v) & (f > 0) & (np.asarray(resp.coherence) >= 0.9)
    h = resp.response_m_per_v[ok]
    model = fit.response(f[ok])
    ax_m.semilogx(
        f[ok], 20 * np.log10(np.abs(h) / 1e-6), '.', ms=3, label='measured (H1, coherence >= 0.9)'
    )
    ax_m.semilogx(f[ok], 20 * np.log10(np.abs(model) / 1e-6), '-', label='fit')
    ax_m.set_ylabel('|H| (dB re 1 um/V)')
    ax_m.set_title(
        f'resonance {fit.natural_frequency_hz:.1f} Hz, damping {fit.damping_ratio:.4f}, '
        f'delay {fit.delay_s * 1e6:.2f} us; fit {fit.rms_error_db:.2f} dB RMS'
    )
    ax_m.legend(loc='lower left')
    ax_p.semilogx(f[ok], np.degrees(np.unwrap(np.angle(h))), '.', ms=3)
    ax_p.semilogx(f[ok], np.degrees(np.unwrap(np.angle(model))), '-')
    ax_p.set_ylabel('phase (deg)')
    ax_c.semilogx(f, resp.coherence, '-')
    ax_c.set_ylim(0.0, 1.05)
    ax_c.set_ylabel('coherence')
    ax_c.set_xlabel('frequency (Hz)')
    for ax in (ax_m, ax_p, ax_c):
        ax.axvspan(*fit.band_hz, color='0.9', zorder=0)
        ax.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def loops(records: Sequence[dict[str, Any]], fitted: Any, path: Path) -> Path:
    """Measured displacement against the command, and the PI model's prediction, per record.

    ``fitted``: (model, dynamics) as ``identify_bags`` fitted them; the last record is the
    held-out one when there are several.
    """
    model, dynamics = fitted
    fig = _figure(5.0 * len(records), 4.5)
    axes = np.atleast_1d(fig.subplots(1, len(records)))
    for i, (ax, rec) in enumerate(zip(axes, records)):
        u, y = rec['u_v'], rec['y_m']
        ax.plot(u, y * 1e6, '-', lw=1.0, label='measured')
        ax.plot(u, model.predict(u, dynamics) * 1e6, '--', lw=1.0, label='PI model')
        ax.set_xlabel('command (V)')
        ax.set_ylabel('displacement (um)')
        held = len(records) > 1 and i == len(records) - 1
        ax.set_title(Path(rec['path']).name + (' (held out)' if held else ' (fitted)'))
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper left')
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def write_figures(plots: Sequence[tuple[Any, ...]], directory: Path) -> list[Path]:
    """The figures ``identify_bags`` collected, as PNG files in ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for kind, a, b in plots:
        if kind == 'bode':
            out.append(bode(a, b, directory / 'bode.png'))
        else:
            out.append(loops(a, b, directory / 'hysteresis.png'))
    return out
