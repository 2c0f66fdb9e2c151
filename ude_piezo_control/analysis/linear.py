"""Linear analysis of the discrete closed loop (controller + linear plant + DAC delay).

The loop is the one :func:`~ude_piezo_control.core.simulate.simulate` runs, with the hysteresis
replaced by a gain (its small-signal slope; 1 for the nominal plant b/(s + a)), and no
saturation or quantisation. Closed-loop state, in this order: plant x (n), DAC queue (d),
controller x_c (m), reference path (y_m,k-1, r_k-1, rt_k-1) (3). Inputs: the reference r and
an additive disturbance at the input of the linear stage; output: the position y.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.loop import ClosedLoop, closed_loop
from ..core.plant import PlantParameters
from ..core.reference import ReferenceParameters
from ..core.simulate import realise

if TYPE_CHECKING:
    from ..config import RunConfig

__all__ = [
    'ClosedLoop',
    'GAIN_POINTS',
    'branch_travel_v',
    'closed_loop',
    'hysteresis_gain_range',
    'linear_stability',
]


#: Hysteresis slopes sampled over the operating range (as ``design_report``'s default).
GAIN_POINTS = 5


def linear_stability(
    cfg: 'RunConfig', gain_points: int = GAIN_POINTS, *, peak_to_peak_m: float | None = None
) -> dict[str, Any]:
    """Largest closed-loop pole magnitude of ``cfg``'s linear loop over the hysteresis slopes.

    The loop of :func:`closed_loop` (plant, DAC delay, discrete controller) is evaluated at
    ``gain_points`` slopes spaced geometrically over the operating range of the reference
    (:func:`~ude_piezo_control.analysis.linear.hysteresis_gain_range`: from the slope after a
    reversal up to the slope at the end of a branch as long as the reference makes it), the
    points ``ude-piezo design`` samples, so both agree for a sine or triangle. For other
    references the design code takes the whole range (any amplitude); give
    ``peak_to_peak_m``, the extent of the motion (e.g. of the reference samples and the rest
    position), to use the range of a branch that long instead. Results are cached per
    (plant, controller, reference, extent): sweeps and tests ask again and again.

    Returns
    -------
    dict
        ``linear_stable`` (every pole strictly inside the unit circle at every slope),
        ``max_abs_pole`` (the largest |z|), ``slopes_m_per_v`` (the slopes evaluated).
    """
    ref = cfg.reference
    if peak_to_peak_m is not None and ref.waveform not in ('sine', 'triangle'):
        if not (peak_to_peak_m >= 0.0 and np.isfinite(peak_to_peak_m)):
            raise ValueError(f'peak_to_peak_m: need a finite value >= 0, got {peak_to_peak_m}')
        # A sine of that peak-to-peak: the design code's rule for the branch length.
        ref = ref.replace(waveform='sine', amplitude_m=0.5 * float(peak_to_peak_m))
    rho, slopes = _linear_stability(cfg.plant, cfg.controller, ref, int(gain_points))
    return {'linear_stable': bool(rho < 1.0), 'max_abs_pole': rho, 'slopes_m_per_v': list(slopes)}


@functools.lru_cache(maxsize=512)
def _linear_stability(
    plant: Any, controller: Any, reference: Any, gain_points: int
) -> tuple[float, tuple[float, ...]]:
    pm = plant.model()
    cd = realise(controller)[0]
    lo, hi = hysteresis_gain_range(plant, reference)['operating_m_per_v']
    slopes: tuple[float, ...]
    if hi <= lo * (1.0 + 1e-12) or gain_points <= 1:
        slopes = (float(hi),)
    else:
        slopes = tuple(float(g) for g in np.geomspace(lo, hi, gain_points))
    rho = max(float(np.max(np.abs(closed_loop(pm, cd, g).poles()))) for g in slopes)
    return rho, slopes


# --- hysteresis gain -------------------------------------------------------------------------


def _branch_slope(plant: PlantParameters, travel_v: float) -> float:
    h = plant.hysteresis()
    return h.linear_gain_m_per_v + sum(
        a for r, a in zip(h.thresholds_v, h.weights_m_per_v) if 2.0 * r <= travel_v
    )


def branch_travel_v(plant: PlantParameters, displacement_m: float) -> float:
    """Piezo-voltage travel Dv of a branch from a reversal that moves by ``displacement_m``.

    Solves a_0 Dv + sum a_i max(0, Dv - 2 r_i) = displacement (rate-independent thresholds).
    """
    h = plant.hysteresis()
    target = abs(displacement_m)
    knots = sorted({0.0} | {2.0 * r for r in h.thresholds_v})
    pos = 0.0
    for lo, hi in zip(knots, knots[1:] + [math.inf]):
        slope = _branch_slope(plant, lo)
        span = slope * (hi - lo) if math.isfinite(hi) else math.inf
        if pos + span >= target:
            return lo + (target - pos) / slope if slope > 0.0 else math.inf
        pos += span
    return math.inf


def hysteresis_gain_range(
    plant: PlantParameters, reference: ReferenceParameters | None = None
) -> dict[str, Any]:
    """Small-signal slopes of the PI model, metres per piezo volt (see the module notes).

    Returns
    -------
    dict
        ``after_reversal_m_per_v`` (a_0 + sum of zero-threshold weights),
        ``monotone_branch_m_per_v`` (a_0 + sum a_i), ``operating_m_per_v`` ([low, high] for
        the reference's peak-to-peak displacement, or the full range when the reference is not
        a sine/triangle), ``branch_travel_v`` and ``peak_to_peak_m``.
    """
    h = plant.hysteresis()
    lo = _branch_slope(plant, 0.0)
    full = h.linear_gain_m_per_v + sum(h.weights_m_per_v)
    ptp = None
    travel = None
    hi = full
    if reference is not None and reference.waveform in ('sine', 'triangle'):
        ptp = 2.0 * abs(reference.amplitude_m)
        travel = branch_travel_v(plant, ptp)
        hi = _branch_slope(plant, travel)
    return {
        'after_reversal_m_per_v': lo,
        'monotone_branch_m_per_v': full,
        'operating_m_per_v': [lo, hi],
        'peak_to_peak_m': ptp,
        'branch_travel_v': travel,
    }
