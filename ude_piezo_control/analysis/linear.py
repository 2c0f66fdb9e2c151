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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.plant import PlantModel, PlantParameters
from ..core.reference import ReferenceParameters
from ..core.simulate import realise

if TYPE_CHECKING:
    from ..config import RunConfig


@dataclass(frozen=True)
class ClosedLoop:
    """x+ = A x + B [r, d]^T,  y = C x; sample period ``sample_period_s``."""

    a: NDArray[np.float64]
    b: NDArray[np.float64]
    c: NDArray[np.float64]
    sample_period_s: float

    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of A (z-plane)."""
        return np.asarray(np.linalg.eigvals(self.a), dtype=np.complex128)

    def s_poles(self) -> NDArray[np.complex128]:
        """The poles mapped to the s-plane, log(z) / T_s (pure delays, z = 0, omitted)."""
        z = self.poles().astype(complex)
        return np.log(z[np.abs(z) > 0.0]) / self.sample_period_s

    def is_stable(self) -> bool:
        """All poles strictly inside the unit circle."""
        return bool(np.max(np.abs(self.poles())) < 1.0)

    def frequency_response(self, frequency_hz: ArrayLike) -> NDArray[np.complex128]:
        """Responses (y/r, y/d) at the given frequencies, shape (len(f), 2)."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        out = np.empty((f.size, 2), dtype=complex)
        eye = np.eye(self.a.shape[0])
        for i, fi in enumerate(f):
            z = np.exp(2j * np.pi * fi * self.sample_period_s)
            out[i] = self.c @ np.linalg.solve(z * eye - self.a, self.b)
        return out


def closed_loop(
    plant: PlantModel, controller: Any, hysteresis_gain_m_per_v: float | None = None
) -> ClosedLoop:
    """Build the linear discrete closed loop of ``plant`` and ``controller``.

    Parameters
    ----------
    controller
        Any controller of the contract (a UDE design or parameter set, a PID's parameters, a
        :class:`~ude_piezo_control.core.controller.LinearRealisation`); the loop is that of
        its realisation without saturation.
    hysteresis_gain_m_per_v
        Slope replacing the PI model (per piezo volt); default: a_0 + sum a_i, the slope
        of a monotone branch far from its reversal.
    """
    if hysteresis_gain_m_per_v is None:
        h = plant.hysteresis
        hysteresis_gain_m_per_v = h.linear_gain_m_per_v + sum(h.weights_m_per_v)
    g = plant.amplifier_gain * hysteresis_gain_m_per_v
    z, _ = realise(controller)
    n, d, m = plant.order, plant.delay_samples, z.order
    size = n + d + m + 3
    ix, iq, ic, iy = 0, n, n + d, n + d + m
    a = np.zeros((size, size))
    b = np.zeros((size, 2))
    # Pre-filter: rt_k = p0 r_k + p1 s2 + q1 s3; reference model (FOH): ym_k = phi s1 + g0 s3
    # + g1 rt_k, with s1 = ym_k-1, s2 = r_k-1, s3 = rt_k-1.
    p0, p1, q1 = z.prefilter
    rt_row = np.zeros(size)
    rt_row[iy + 1] = p1
    rt_row[iy + 2] = q1
    rt_r = p0
    ym_row = z.ref_gamma1 * rt_row
    ym_row[iy] += z.ref_phi
    ym_row[iy + 2] += z.ref_gamma0
    ym_r = z.ref_gamma1 * rt_r
    # Controller: u = cc xc + d_y y + d_v v, v = v_ym ym + v_r rt, y = cp x.
    v_row = z.v_ym * ym_row + z.v_r * rt_row
    v_r = z.v_ym * ym_r + z.v_r * rt_r
    u_row = z.d_v * v_row
    u_row[ix : ix + n] += z.d_y * plant.c
    u_row[ic : ic + m] += z.c
    u_r = z.d_v * v_r
    # Plant input: the command after d samples (queue), times the gain.
    if d == 0:
        applied_row, applied_r = u_row, u_r
    else:
        applied_row = np.zeros(size)
        applied_row[iq] = 1.0
        applied_r = 0.0
        for j in range(d - 1):
            a[iq + j, iq + j + 1] = 1.0
        a[iq + d - 1] = u_row
        b[iq + d - 1, 0] = u_r
    a[ix : ix + n] += plant.phi @ np.eye(n, size)
    a[ix : ix + n] += np.outer(plant.gamma * g, applied_row)
    b[ix : ix + n, 0] = plant.gamma * g * applied_r
    b[ix : ix + n, 1] = plant.gamma
    # Controller state.
    a[ic : ic + m, ic : ic + m] = z.phi
    a[ic : ic + m, ix : ix + n] += np.outer(z.gamma_y, plant.c)
    a[ic : ic + m] += np.outer(z.gamma_v, v_row)
    b[ic : ic + m, 0] = z.gamma_v * v_r
    # Reference model, previous reference, pre-filter.
    a[iy] = ym_row
    b[iy, 0] = ym_r
    b[iy + 1, 0] = 1.0
    a[iy + 2] = rt_row
    b[iy + 2, 0] = rt_r
    c = np.zeros(size)
    c[ix : ix + n] = plant.c
    return ClosedLoop(a, b, c, plant.sample_period_s)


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
