"""Compiled closed-loop kernel (numba): plant, UDE controller and sensor fused in one loop.

It performs exactly the floating-point operations of the plain-Python steppers
(:class:`~ude_piezo_control.core.plant.Plant`, :class:`~ude_piezo_control.core.ude.UDEController`)
in the same order, so both give the same sequences (the tests check it). The loop state lives
in arrays that the caller owns, so a long run can be computed in chunks that continue exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _quantise(x: float, step: float) -> float:
    if step == 0.0:
        return x
    return step * math.floor(x / step + 0.5)


@njit(cache=True, nogil=True)
def run_loop(  # type: ignore[no-untyped-def]
    r,
    noise,
    disturbance,
    p_phi,
    p_gamma,
    p_c,
    thr,
    wgt,
    a0,
    beta,
    gain,
    vmin,
    vmax,
    res,
    ts,
    c_phi,
    c_gy,
    c_gv,
    c_c,
    c_aw,
    d_y,
    d_v,
    ref_phi,
    ref_g0,
    ref_g1,
    a,
    b,
    am,
    bm,
    k,
    umin,
    umax,
    px,
    pw,
    pv,
    pi,
    dbuf,
    cx,
    cym,
    out_y,
    out_ytrue,
    out_u,
    out_ym,
    out_e,
    out_dhat,
    out_uraw,
    state_max,
):
    """Run ``r.size`` samples of the loop, writing one output per sample.

    State arrays (updated in place): ``px`` plant states, ``pw`` play operators,
    ``pv[0]`` previous piezo voltage, ``pi[0]`` PI started flag, ``pi[1]`` DAC queue index,
    ``dbuf`` DAC queue, ``cx`` controller states, ``cym`` the previous (y_m, r).
    ``state_max`` accumulates max |state| of (cx..., y_m).
    """
    n = px.size
    m = cx.size
    nop = pw.size
    delay = dbuf.size
    new_p = np.empty(n)
    new_c = np.empty(m)
    has_dist = disturbance.size > 0
    for s in range(r.size):
        # --- sensor: y_k
        ytrue = 0.0
        for i in range(n):
            ytrue += p_c[i] * px[i]
        y = _quantise(ytrue + noise[s], res)
        # --- controller: u_k from r_k, y_k
        rk = r[s]
        ym = ref_phi * cym[0] + ref_g0 * cym[1] + ref_g1 * rk
        v = (k - am) * ym + bm * rk
        u = d_y * y + d_v * v
        for i in range(m):
            u += c_c[i] * cx[i]
        cmd = min(max(u, umin), umax)
        excess = cmd - u
        for i in range(m):
            acc = c_gy[i] * y + c_gv[i] * v
            for j in range(m):
                acc += c_phi[i, j] * cx[j]
            new_c[i] = acc + c_aw[i] * excess
        for i in range(m):
            cx[i] = new_c[i]
            ax = abs(new_c[i])
            if ax > state_max[i]:
                state_max[i] = ax
        cym[0] = ym
        cym[1] = rk
        if abs(ym) > state_max[m]:
            state_max[m] = abs(ym)
        e = ym - y
        dhat = -am * ym + bm * rk + k * e + a * y - b * u
        out_y[s] = y
        out_ytrue[s] = ytrue
        out_u[s] = cmd
        out_uraw[s] = u
        out_ym[s] = ym
        out_e[s] = e
        out_dhat[s] = dhat
        # --- plant: DAC queue, amplifier, hysteresis, linear stage
        ua = min(max(cmd, vmin), vmax)
        if delay > 0:
            q = pi[1]
            held = dbuf[q]
            dbuf[q] = ua
            pi[1] = (q + 1) % delay
            ua = held
        vin = gain * ua
        h = a0 * vin
        if pi[0] == 0:
            for i in range(nop):
                w = min(vin + thr[i], 0.0)
                w = max(vin - thr[i], w)
                pw[i] = w
                h += wgt[i] * w
            pi[0] = 1
        else:
            vprev = pv[0]
            extra = beta * (abs(vin - vprev) / ts)
            if vin > vprev:
                for i in range(nop):
                    lower = vin - (thr[i] + extra)
                    if lower > pw[i]:
                        pw[i] = lower
                    h += wgt[i] * pw[i]
            elif vin < vprev:
                for i in range(nop):
                    upper = vin + (thr[i] + extra)
                    if upper < pw[i]:
                        pw[i] = upper
                    h += wgt[i] * pw[i]
            else:
                for i in range(nop):
                    h += wgt[i] * pw[i]
        pv[0] = vin
        if has_dist:
            h = h + disturbance[s]
        for i in range(n):
            acc = p_gamma[i] * h
            for j in range(n):
                acc += p_phi[i, j] * px[j]
            new_p[i] = acc
        for i in range(n):
            px[i] = new_p[i]
