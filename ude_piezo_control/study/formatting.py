"""Text tables of the studies' results (what ``ude-piezo compare`` / ``sweep`` print).

Lengths in nm, RMA in %; each takes the JSON-able dict the study returned, so a saved
``--json`` result prints the same table.
"""

from __future__ import annotations

import math
from typing import Any

from ..analysis.study_figures import sweep_series
from .designs import LABELS

__all__ = ['format_compare', 'format_map', 'format_sweep']


def _fmt(x: Any, scale: float, unit: str, width: int = 10) -> str:
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
        return f'{"inf":>{width}s}'
    return f'{x * scale:{width}.2f}{unit}'


def _settle(t: float | None) -> str:
    """A settling time in ms, or 'no' (not settled within the run)."""
    return 'no' if t is None or not math.isfinite(t) else f'{t * 1e3:.1f} ms'


def _verdict(stable: bool | None) -> str:
    return 'yes' if stable else ('NO' if stable is False else '?')


def _yes(x: bool | None) -> str:
    return 'n/a' if x is None else ('yes' if x else 'NO')


def format_compare(result: dict[str, Any]) -> str:
    """The compare table: controller x frequency x (RMS e_r, RMS e_m, max |e_m|, RMA, start-up
    max |e_r|, settling time)."""
    head = (
        f'{"controller":28s}{"f / Hz":>8s}{"RMS e_r":>13s}{"RMS e_m":>13s}{"max |e_m|":>13s}'
        f'{"RMA":>10s}{"start-up":>13s}{"settle":>10s}{"stable":>8s}'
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
            f'{r["frequency_hz"]:8g}{_fmt(r["rms_ref_error_m"], 1e9, " nm")}'
            f'{_fmt(r["rms_error_m"], 1e9, " nm")}'
            f'{_fmt(r["max_abs_error_m"], 1e9, " nm")}{_fmt(r["rma"], 100, " %", 8)}'
            f'{_fmt(r["startup_max_abs_ref_error_m"], 1e9, " nm")}'
            f'{_settle(r["settling_time_s"]):>10s}'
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


def format_sweep(result: dict[str, Any]) -> str:
    """Tables of RMS e_m and RMS e_r (nm) and RMA (%) against frequency."""
    ctrls = result['controllers']
    lines = [
        f'frequency sweep on the {result["preset"]} plant ({result["duration_s"]:g} s per '
        f'run, longer where the window needs it to hold {result["min_periods"]} periods '
        f'and 10 ms); * = unstable, ? = undecided'
    ]
    stable = sweep_series(result, 'stable')
    for key, title, scale, unit in (
        ('rms_ref_error_m', 'RMS e_r = y_r - y', 1e9, 'nm'),
        ('rms_error_m', 'RMS e_m = y_m - y', 1e9, 'nm'),
        ('rma', 'RMA = max|e_m| / p-p y_r', 100.0, '%'),
        ('startup_max_abs_ref_error_m', 'start-up max |e_r| (first 10 ms)', 1e9, 'nm'),
        ('settling_time_s', 'settling time (e_r within 2x its RMS; inf: not settled)', 1e3, 'ms'),
    ):
        series = sweep_series(result, key)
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
