"""Compiled closed-loop kernel (numba): plant, controller and sensor fused in one loop.

The controller is any :class:`~ude_piezo_control.core.controller.LinearRealisation` (the UDE's
designs and every baseline), so this is the one compiled loop of the package. It performs
exactly the floating-point operations of the plain-Python steppers
(:class:`~ude_piezo_control.core.plant.Plant`,
:class:`~ude_piezo_control.core.controller.LinearController`) in the same order, so both
give the same sequences (the tests check it). The loop state lives in arrays that the caller
owns, so a long run can be computed in chunks that continue exactly.

Speed (``bench/sim_speed.py``): the matrices, gains and thresholds arrive as tuples, so the
kernel is compiled once per model size (plant order, controller order, number of play
operators; each cached on disk) with every inner loop unrolled, and inside a chunk the states
are tuples too, held in registers instead of memory. One sample is then a chain of dependent
floating-point operations (the sensor's rounding, the controller, the rate-dependent play
operators, the linear stage) with nothing else in its way. The DAC queue advances without an
integer division, and the quantiser rounds with ``np.floor`` on the float: the same value as
``math.floor`` wherever that is exact (|y / LSB| < 2**63), and a non-finite position gives a
non-finite measurement instead of the -9.2e18 LSB that the float-to-integer conversion made of
it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit
from numba.cpython.unsafe.tuple import tuple_setitem as _tuple_setitem

#: numba's own tuple update (a new tuple with one element replaced; an intrinsic, called as
#: ``tuple_setitem(tup, index, value)`` in compiled code). With the loops unrolled the indices
#: are constants and the tuples become registers.
tuple_setitem: Any = _tuple_setitem


@njit(cache=True, nogil=True)
def run_loop(  # type: ignore[no-untyped-def]  # noqa: C901
    r,
    noise,
    disturbance,
    feedforward,
    p_phi,
    p_gamma,
    p_c,
    thr,
    wgt,
    nop,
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
    v_ym,
    v_r,
    h_m,
    h_r,
    h_e,
    h_y,
    h_u,
    umin,
    umax,
    px_io,
    pw_io,
    pv_io,
    pi_io,
    dbuf,
    cx_io,
    cym_io,
    state_max,
    out_y,
    out_u,
    out_ym,
    out_e,
    out_ytrue,
    out_dhat,
    out_uraw,
):
    """Run ``r.size`` samples of the loop, writing one output per sample.

    Parameters (tuples, row-major for the matrices): ``p_phi`` (n * n), ``p_gamma``, ``p_c``
    (n) of the linear stage; ``thr``, ``wgt`` the play operators' thresholds and weights, of
    which the first ``nop`` are real (a model without operators passes one placeholder each,
    never read: numba cannot index an empty tuple); ``c_phi`` (m * m), ``c_gy``, ``c_gv``,
    ``c_c``, ``c_aw`` (m) of the controller. ``noise`` empty: no sensor noise;
    ``disturbance`` empty: none; ``feedforward`` (f_k of
    :mod:`~ude_piezo_control.core.controller`) empty: none. ``out_ytrue``, ``out_dhat`` and
    ``out_uraw`` empty: not written (the other four outputs always are).

    State arrays (updated in place): ``px_io`` plant states, ``pw_io`` play operators,
    ``pv_io[0]`` previous piezo voltage, ``pi_io[0]`` PI started flag, ``pi_io[1]`` DAC queue
    index, ``dbuf`` DAC queue, ``cx_io`` controller states, ``cym_io`` the previous (y_m, r).
    ``state_max`` accumulates max |state| of (cx..., y_m).
    """
    n = len(p_gamma)
    m = len(c_c)
    # Chunk state into tuples (the parameter tuples give their lengths).
    px = p_gamma
    for i in range(n):
        px = tuple_setitem(px, i, px_io[i])
    pw = thr
    for i in range(nop):
        pw = tuple_setitem(pw, i, pw_io[i])
    cx = c_c
    smax = c_c
    for i in range(m):
        cx = tuple_setitem(cx, i, cx_io[i])
        smax = tuple_setitem(smax, i, state_max[i])
    smax_ym = state_max[m]
    vprev = pv_io[0]
    started = pi_io[0] != 0
    q = pi_io[1]
    ym_prev = cym_io[0]
    r_prev = cym_io[1]
    delay = dbuf.size
    has_noise = noise.size > 0
    has_dist = disturbance.size > 0
    has_ff = feedforward.size > 0
    full = out_ytrue.size > 0
    for s in range(r.size):
        # --- sensor: y_k
        ytrue = 0.0
        for i in range(n):
            ytrue += p_c[i] * px[i]
        y = ytrue
        if has_noise:
            y = y + noise[s]
        if res != 0.0:
            y = res * np.floor(y / res + 0.5)
        # --- controller: u_k from r_k, y_k
        rk = r[s]
        ym = ref_phi * ym_prev + ref_g0 * r_prev + ref_g1 * rk
        v = v_ym * ym + v_r * rk
        u = d_y * y + d_v * v
        for i in range(m):
            u += c_c[i] * cx[i]
        if has_ff:
            u += feedforward[s]
        cmd = min(max(u, umin), umax)
        excess = cmd - u
        new_c = cx
        for i in range(m):
            acc = c_gy[i] * y + c_gv[i] * v
            for j in range(m):
                acc += c_phi[i * m + j] * cx[j]
            new_c = tuple_setitem(new_c, i, acc + c_aw[i] * excess)
        cx = new_c
        for i in range(m):
            ax = abs(cx[i])
            if ax > smax[i]:
                smax = tuple_setitem(smax, i, ax)
        ym_prev = ym
        r_prev = rk
        if abs(ym) > smax_ym:
            smax_ym = abs(ym)
        e = ym - y
        out_y[s] = y
        out_u[s] = cmd
        out_ym[s] = ym
        out_e[s] = e
        if full:
            out_ytrue[s] = ytrue
            out_uraw[s] = u
            out_dhat[s] = h_m * ym + h_r * rk + h_e * e + h_y * y + h_u * u
        # --- plant: DAC queue, amplifier, hysteresis, linear stage
        ua = min(max(cmd, vmin), vmax)
        if delay > 0:
            held = dbuf[q]
            dbuf[q] = ua
            q += 1
            if q == delay:
                q = 0
            ua = held
        vin = gain * ua
        h = a0 * vin
        if nop > 0:
            if not started:
                for i in range(len(thr)):
                    w = min(vin + thr[i], 0.0)
                    w = max(vin - thr[i], w)
                    pw = tuple_setitem(pw, i, w)
                    h += wgt[i] * w
            else:
                extra = beta * (abs(vin - vprev) / ts)
                if vin > vprev:
                    for i in range(len(thr)):
                        lower = vin - (thr[i] + extra)
                        if lower > pw[i]:
                            pw = tuple_setitem(pw, i, lower)
                        h += wgt[i] * pw[i]
                elif vin < vprev:
                    for i in range(len(thr)):
                        upper = vin + (thr[i] + extra)
                        if upper < pw[i]:
                            pw = tuple_setitem(pw, i, upper)
                        h += wgt[i] * pw[i]
                else:
                    for i in range(len(thr)):
                        h += wgt[i] * pw[i]
        started = True
        vprev = vin
        if has_dist:
            h = h + disturbance[s]
        new_p = px
        for i in range(n):
            acc = p_gamma[i] * h
            for j in range(n):
                acc += p_phi[i * n + j] * px[j]
            new_p = tuple_setitem(new_p, i, acc)
        px = new_p
    for i in range(n):
        px_io[i] = px[i]
    for i in range(nop):
        pw_io[i] = pw[i]
    for i in range(m):
        cx_io[i] = cx[i]
        state_max[i] = smax[i]
    state_max[m] = smax_ym
    pv_io[0] = vprev
    if r.size > 0:
        pi_io[0] = 1
    pi_io[1] = q
    cym_io[0] = ym_prev
    cym_io[1] = r_prev
