"""Compiled (numba) loops of the baselines: plant + PID, and the inverse-PI feedforward.

They perform the floating-point operations of the plain-Python steppers
(:class:`~ude_piezo_control.core.plant.Plant`, :class:`~ude_piezo_control.baselines.PIDController`,
:class:`~ude_piezo_control.baselines.InversePrandtlIshlinskii`) in the same order, so both give
the same sequences (test/unit/test_baselines.py checks it). The plant part is the one of
:mod:`ude_piezo_control.core.kernel`.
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
def inverse_pi_run(y, thr, wgt, a0, out):
    """Rate-independent PI model (here: the inverse model) applied to ``y`` from rest."""
    nop = thr.size
    w = np.zeros(nop)
    y_prev = 0.0
    for s in range(y.size):
        yk = y[s]
        v = a0 * yk
        if s == 0:
            for i in range(nop):
                x = min(yk + thr[i], 0.0)
                x = max(yk - thr[i], x)
                w[i] = x
                v += wgt[i] * x
        elif yk > y_prev:
            for i in range(nop):
                lower = yk - thr[i]
                if lower > w[i]:
                    w[i] = lower
                v += wgt[i] * w[i]
        elif yk < y_prev:
            for i in range(nop):
                upper = yk + thr[i]
                if upper < w[i]:
                    w[i] = upper
                v += wgt[i] * w[i]
        else:
            for i in range(nop):
                v += wgt[i] * w[i]
        y_prev = yk
        out[s] = v


@njit(cache=True, nogil=True)
def pid_loop(
    r,
    ff,
    noise,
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
    kp,
    ki,
    ad,
    bd,
    kt,
    umin,
    umax,
    dbuf,
    out_y,
    out_ytrue,
    out_u,
    out_uraw,
    state_max,
):
    """Run ``r.size`` samples of plant + PID (+ feedforward ``ff``) from rest."""
    n = p_c.size
    nop = thr.size
    delay = dbuf.size
    px = np.zeros(n)
    pw = np.zeros(nop)
    new_p = np.empty(n)
    started = False
    vprev = 0.0
    q = 0
    integ = 0.0
    deriv = 0.0
    e_prev = 0.0
    for s in range(r.size):
        # --- sensor: y_k
        ytrue = 0.0
        for i in range(n):
            ytrue += p_c[i] * px[i]
        y = _quantise(ytrue + noise[s], res)
        # --- controller
        e = r[s] - y
        d = ad * deriv + bd * (e - e_prev)
        u = ff[s] + kp * e + integ + d
        cmd = min(max(u, umin), umax)
        integ = integ + ki * e + kt * (cmd - u)
        deriv = d
        e_prev = e
        if abs(integ) > state_max[0]:
            state_max[0] = abs(integ)
        if abs(d) > state_max[1]:
            state_max[1] = abs(d)
        out_y[s] = y
        out_ytrue[s] = ytrue
        out_u[s] = cmd
        out_uraw[s] = u
        # --- plant: DAC queue, amplifier, hysteresis, linear stage
        ua = min(max(cmd, vmin), vmax)
        if delay > 0:
            held = dbuf[q]
            dbuf[q] = ua
            q = (q + 1) % delay
            ua = held
        vin = gain * ua
        h = a0 * vin
        if not started:
            for i in range(nop):
                w = min(vin + thr[i], 0.0)
                w = max(vin - thr[i], w)
                pw[i] = w
                h += wgt[i] * w
            started = True
        else:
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
        vprev = vin
        for i in range(n):
            acc = p_gamma[i] * h
            for j in range(n):
                acc += p_phi[i, j] * px[j]
            new_p[i] = acc
        for i in range(n):
            px[i] = new_p[i]
