"""Tracking metrics of the paper (RMS, maximum, RMA) over a steady-state window.

Two errors are always reported (DESIGN.md 5):

- e = y_m - y, the paper's error against the reference model (eq. 3), and
- e_r = y_r - y, against the raw reference, which has a floor of |1 - H_m(jw)| A / sqrt(2)
  from the reference model's lag alone.

Window rule: the second half of the run, shortened at its start to a whole number of reference
periods when the reference is periodic. It always ends at the last sample.

Stability rule (``stable``): every signal finite; the command never reaches a voltage limit
inside the window; and the error does not grow: the RMS of e over the last quarter of the run is
at most 2x the RMS over the third quarter plus one sensor LSB (1.2 nm by default). A diverging
loop either saturates or grows; a quantisation-limited one passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Window:
    """The steady-state window: samples [start, stop)."""

    start: int
    stop: int
    sample_period_s: float

    @property
    def duration_s(self) -> float:
        """Window length in seconds."""
        return (self.stop - self.start) * self.sample_period_s


def steady_state_window(steps: int, sample_period_s: float,
                        period_s: float | None = None) -> Window:
    """The second half of the run, trimmed to whole periods when ``period_s`` is given."""
    length = steps - steps // 2
    if period_s is not None and period_s > 0.0:
        per = period_s / sample_period_s
        whole = math.floor(length / per + 1e-9)
        if whole >= 1:
            length = int(round(whole * per))
    length = max(1, min(length, steps))
    return Window(steps - length, steps, sample_period_s)


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def tracking_metrics(reference_m: FloatArray, reference_model_m: FloatArray,
                     measurement_m: FloatArray, command_v: FloatArray, sample_period_s: float,
                     voltage_limits_v: tuple[float, float], period_s: float | None = None,
                     frequency_hz: float | None = None, lsb_m: float = 1.2e-9) -> dict[str, Any]:
    """Metrics of one run from its recorded signals (the keys of ``ude-piezo simulate --json``).

    Parameters
    ----------
    reference_m, reference_model_m, measurement_m, command_v
        y_r, y_m, y (as measured) and u, one value per sample.
    voltage_limits_v
        (min, max) of the command; touching them inside the window counts as unstable.
    period_s
        Reference period for a whole-period window; ``None`` if not periodic.
    """
    steps = int(measurement_m.size)
    w = steady_state_window(steps, sample_period_s, period_s)
    sl = slice(w.start, w.stop)
    yr, ym, y, u = reference_m[sl], reference_model_m[sl], measurement_m[sl], command_v[sl]
    e = ym - y
    er = yr - y
    finite = bool(np.all(np.isfinite(reference_m)) and np.all(np.isfinite(measurement_m))
                  and np.all(np.isfinite(command_v)) and np.all(np.isfinite(reference_model_m)))
    lo, hi = voltage_limits_v
    saturated = int(np.count_nonzero((u <= lo) | (u >= hi))) if finite else steps
    q3 = slice(steps // 2, (3 * steps) // 4)
    q4 = slice((3 * steps) // 4, steps)
    full_e = reference_model_m - measurement_m
    growing = finite and _rms(full_e[q4]) > 2.0 * _rms(full_e[q3]) + lsb_m
    stable = finite and saturated == 0 and not growing
    ptp = float(np.ptp(yr)) if yr.size else math.nan
    max_e = float(np.max(np.abs(e))) if finite else math.inf
    return {
        'rms_error_m': _rms(e) if finite else math.inf,
        'max_abs_error_m': max_e,
        'rma': max_e / ptp if ptp > 0.0 else math.nan,
        'rms_ref_error_m': _rms(er) if finite else math.inf,
        'max_abs_ref_error_m': float(np.max(np.abs(er))) if finite else math.inf,
        'stable': bool(stable),
        'saturated_samples': saturated,
        'frequency_hz': frequency_hz,
        'sample_period_s': sample_period_s,
        'steps': steps,
        'window_s': w.duration_s,
        'window_start_s': w.start * sample_period_s,
    }
