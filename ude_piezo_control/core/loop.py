"""The discrete closed loop as one linear system (controller + linear plant + DAC delay).

The loop is the one :func:`~ude_piezo_control.core.simulate.simulate` runs, with the hysteresis
replaced by a gain (its small-signal slope; 1 for the nominal plant b/(s + a)), and no
saturation or quantisation. Closed-loop state, in this order: plant x (n), DAC queue (d),
controller x_c (m), reference path (y_m,k-1, r_k-1, rt_k-1) (3). Inputs: the reference r and
an additive disturbance at the input of the linear stage; output: the position y.

A feedforward's model term (``LinearRealisation.feedforward_model``) is not part of it: the
poles and the disturbance column are those of any design, the r -> y column is that of the
design without its feedforward.

Here in the core because the harmonic suppression's learning reads the loop's modes
(:mod:`~ude_piezo_control.core.suppression`); :mod:`ude_piezo_control.analysis.linear`, which
builds the stability analyses on it, re-exports both names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .plant import PlantModel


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
        return np.asarray(np.log(z[np.abs(z) > 0.0]) / self.sample_period_s)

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
    from .simulate import realise  # (simulate imports the UDE, which imports this)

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
