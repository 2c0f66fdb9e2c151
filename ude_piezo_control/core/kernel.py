"""The compiled core (numba): the per-sample equations, written once, and the loop over them.

The per-sample functions (play operators, sensor, plant, controller) work on tuples and return
the new states instead of updating them, so the same function serves both loops of the
package:

- the compiled loop :func:`run_loop` inlines them (``inline='always'``), with the states held
  in registers across a chunk;
- the plain-Python steppers the ROS nodes run (:class:`~ude_piezo_control.core.plant.Plant`,
  :class:`~ude_piezo_control.core.hysteresis.PrandtlIshlinskii`,
  :class:`~ude_piezo_control.core.controller.LinearController`, the inverse-PI feedforward)
  call them once per sample from Python (1-3 us a call).

So a sign or an index wrong here is wrong everywhere, and the tests that check it are against
theory and independent libraries (python-control, scipy), not against a second copy. The
functions stand in this one file on purpose: numba's on-disk cache of :func:`run_loop` is
keyed on this file alone and would not notice an edit to a function it inlines from another
file. Tuples must hold floats (``float(x)``): numba types a tuple by its elements. A model
without play operators passes one placeholder threshold and weight (numba cannot index an
empty tuple) with ``nop = 0``.

The equations (and their order of operations, which both loops share by construction) are
those of eq. (31)-(32) (play operators with rate-dependent thresholds), the plant notes of
:mod:`~ude_piezo_control.core.plant` and the controller contract of
:mod:`~ude_piezo_control.core.controller`.

Speed (``bench/sim_speed.py``): the matrices, gains and thresholds arrive as tuples, so the
kernel is compiled once per model size (plant order, controller order, number of play
operators, DAC delay; each cached on disk) with every inner loop unrolled, and inside a chunk
the states are tuples too, held in registers instead of memory. One sample is then a chain of
dependent floating-point operations (the sensor's rounding, the controller, the rate-dependent
play operators, the linear stage) with nothing else in its way, and the loop's speed is the
latency of that chain: from a command through the DAC queue, the amplifier, the play
operators (a division and eleven additions in their order), the stage and the sensor (a
division) back to the next command that depends on it. So the compiled loop keeps off that
chain whatever does not change its floats: the inputs that are absent (:func:`_samples`), the
amplifier's saturation of a command already within its limits, the ring index of the DAC
queue (:func:`dac_shift`), an addition of zero in the sensor (:func:`sense`), and, with
predicted branches (:func:`_rare_path`), the controller's saturation of a command within its
limits and the sensor's division where a multiplication gives the same level. The quantiser
rounds with ``np.floor`` on the float: the same value as ``math.floor`` wherever that is exact
(|y / LSB| < 2**63), and a non-finite position gives a non-finite measurement instead of the
-9.2e18 LSB that the float-to-integer conversion made of it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit, types
from numba.cpython.unsafe.tuple import tuple_setitem as _tuple_setitem
from numba.extending import intrinsic, overload

#: numba's own tuple update (a new tuple with one element replaced; an intrinsic, called as
#: ``tuple_setitem(tup, index, value)`` in compiled code).
tuple_setitem: Any = _tuple_setitem


@intrinsic
def _rare_path(typingctx):  # type: ignore[no-untyped-def]
    """An empty statement the compiler must keep (an empty ``asm volatile``): no instruction.

    It keeps the ``if`` it stands in a branch. The compiler turns a short ``if`` into a select,
    which waits for the values of both sides, so a result that is nearly always the cheap side
    still waits for the expensive one; a branch is predicted and the loop goes on with the
    cheap side at once (the other side is computed only when the condition says so, and the
    result is the same either way).
    """

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        # The IR types come from the builder numba hands over (the package does not import
        # llvmlite itself): void() from the declaration of llvm.assume, void(i1).
        assume = builder.module.declare_intrinsic('llvm.assume').function_type
        builder.asm(type(assume)(assume.return_type, ()), '', '', (), side_effect=True)
        return context.get_dummy_value()

    return types.none(), codegen


rare_path: Any = _rare_path


@njit(cache=True, nogil=True, inline='always')
def play_operators(pw, v, v_prev, started, thr, wgt, nop, a0, beta, ts):  # type: ignore[no-untyped-def]
    """h = a_0 v + sum a_i w_i with the play operators w_i of eq. (31), and the new w.

    Thresholds r_i + beta |dv/dt| (backward difference over ``ts``); the first sample
    (``started`` false) sets every operator from rest, w_i = max(v - r_i, min(v + r_i, 0)).
    ``beta`` = 0 is the rate-independent model (the inverse-PI feedforward runs it so).
    """
    h = a0 * v
    if nop > 0:
        if not started:
            for i in range(len(thr)):
                w = min(v + thr[i], 0.0)
                w = max(v - thr[i], w)
                pw = tuple_setitem(pw, i, w)
                h += wgt[i] * w
        else:
            extra = beta * (abs(v - v_prev) / ts)
            if v > v_prev:
                for i in range(len(thr)):
                    lower = v - (thr[i] + extra)
                    if lower > pw[i]:
                        pw = tuple_setitem(pw, i, lower)
                    h += wgt[i] * pw[i]
            elif v < v_prev:
                for i in range(len(thr)):
                    upper = v + (thr[i] + extra)
                    if upper < pw[i]:
                        pw = tuple_setitem(pw, i, upper)
                    h += wgt[i] * pw[i]
            else:
                for i in range(len(thr)):
                    h += wgt[i] * pw[i]
    return h, pw


@njit(cache=True, nogil=True, inline='always')
def sense(px, p_c, noise, has_noise, res):  # type: ignore[no-untyped-def]
    """(true position c x, the sensor's reading: plus ``noise`` if ``has_noise``, rounded to
    ``res``; 0: no rounding).

    Rounding is ``res * floor(y / res + 0.5)`` on the float (ties upwards): a non-finite
    position reads as non-finite, never as a huge integer.

    The true position is the sum 0 + c_0 x_0 + c_1 x_1 + ...; the rounded reading starts the
    same sum at c_0 x_0, one addition shorter on the loop's critical path. The two sums are
    the same float except that the first is +0 where the second is -0 (0 + (-0) = +0; every
    other addend passes through both alike), and a signed zero reads as +0 after rounding
    (floor(+-0 / res + 0.5) = 0), so the reading is the same bits. Without rounding the
    reading is the true position's sum itself.
    """
    acc = p_c[0] * px[0]
    for i in range(1, len(px)):
        acc += p_c[i] * px[i]
    ytrue = 0.0 + acc
    if res != 0.0:
        y = acc
        if has_noise:
            y = y + noise
        level = np.floor(y / res + 0.5)
        # The same level from a multiplication by 1 / res (4 cycles, the division 14) is
        # taken where it agrees: always but within an ulp or two of a rounding boundary.
        guess = np.floor(y * (1.0 / res) + 0.5)
        if guess == level:  # equal is the same bits: neither is -0 (x + 0.5 is never -0)
            y = res * guess
        else:
            rare_path()
            y = res * level
    else:
        y = ytrue
        if has_noise:
            y = y + noise
    return ytrue, y


@njit(cache=True, nogil=True, inline='always')
def stage_step(px, pw, v_prev, started, ua, dist, has_dist, pp):  # type: ignore[no-untyped-def]
    """Advance the stage one sample from the voltage ``ua`` the DAC applies: the amplifier
    gain, the rate-dependent PI model, the additive input ``dist`` of the linear stage (if
    ``has_dist``), and the linear stage x+ = Phi x + Gamma h (``pp`` of :func:`plant_step`).
    Returns (x+, w+, the piezo voltage v_k).
    """
    p_phi, p_gamma, thr, wgt, nop, a0, beta, gain, vmin, vmax, ts = pp
    vin = gain * ua
    h, pw = play_operators(pw, vin, v_prev, started, thr, wgt, nop, a0, beta, ts)
    if has_dist:
        h = h + dist
    n = len(px)
    new_p = px
    for i in range(n):
        acc = p_gamma[i] * h
        for j in range(n):
            acc += p_phi[i * n + j] * px[j]
        new_p = tuple_setitem(new_p, i, acc)
    return new_p, pw, vin


@njit(cache=True, nogil=True, inline='always')
def plant_step(px, pw, v_prev, started, q, dq, delay, cmd, dist, has_dist, pp):  # type: ignore[no-untyped-def]
    """Take the command u_k and advance the stage one sample.

    ``pp`` = (Phi row-major, Gamma, thresholds, weights, nop, a_0, beta, amplifier gain,
    vmin, vmax, T_s): the plant's parameters in one tuple.

    Amplifier input saturation to ``vmin`` .. ``vmax``, the DAC queue (the tuple ``dq`` of
    ``delay`` commands not yet applied, ``q`` its next slot; ``delay`` 0: none, ``dq`` one
    placeholder), then :func:`stage_step`. Returns (x+, w+, the piezo voltage v_k, q+, dq+,
    the voltage the DAC applied). The queue is a tuple, not an array: an array passed into an
    inlined function costs the loop two reference-count calls per sample (measured: 0.75-0.8
    of the fused loop's speed).
    """
    vmin, vmax = pp[8], pp[9]
    ua = min(max(cmd, vmin), vmax)
    if delay > 0:
        held = dq[q]
        dq = tuple_setitem(dq, q, ua)
        q += 1
        if q == delay:
            q = 0
        ua = held
    new_p, pw, vin = stage_step(px, pw, v_prev, started, ua, dist, has_dist, pp)
    return new_p, pw, vin, q, dq, ua


def dac_shift(dq: tuple[float, ...], ua: float) -> tuple[float, tuple[float, ...]]:
    """The DAC queue as a shift register: (the voltage applied now, the queue after ``ua``
    joined it). ``dq`` holds the queued commands oldest first (empty: no delay).

    The compiled loop's queue: the same first-in first-out order as :func:`plant_step`'s
    ring buffer, but every index is a constant, so the queue stays in registers (the ring's
    index into a tuple held it in memory, a store and a load on the loop's critical path).
    """
    if len(dq) == 0:
        return ua, dq
    return dq[0], dq[1:] + (ua,)


@overload(dac_shift, inline='always')
def _dac_shift(dq, ua):  # type: ignore[no-untyped-def]
    if len(dq) == 0:  # chosen when compiling: the queue's length is part of its type
        return lambda dq, ua: (ua, dq)
    return lambda dq, ua: (dq[0], dq[1:] + (ua,))


@njit(cache=True, nogil=True, inline='always')
def estimate(ym, rk, e, y, u, est):  # type: ignore[no-untyped-def]
    """The controller's disturbance estimate h_m y_m + h_r r + h_e e + h_y y + h_u u*, with
    ``est`` = (h_m, h_r, h_e, h_y, h_u).

    For the UDE (eq. 7 with u_d -> its estimate): -a_m y_m + b_m r + k e + a y - b u*.
    """
    h_m, h_r, h_e, h_y, h_u = est
    return h_m * ym + h_r * rk + h_e * e + h_y * y + h_u * u


@njit(cache=True, nogil=True, inline='always')
def controller_step(cx, ym_prev, r_prev, rt_prev, rk, y, ff, has_ff, cc):  # type: ignore[no-untyped-def]
    """One sample of the controller contract (:mod:`~ude_piezo_control.core.controller`).

    ``r_prev``, ``rt_prev``: the previous raw and pre-filtered references; ``cc`` = (Phi
    row-major, Gamma_y, Gamma_v, C, L, d_y, d_v, the reference model's phi, g0, g1, the
    pre-filter's p0, p1, q1, v_ym, v_r, umin, umax, c_ym, c_rt): the coefficients in one
    tuple. With ``has_ff`` the command gets f_k + c_ym y_m,k + c_rt rt_k (a design whose
    feedforward replaces the controller's own model feedforward sets c_ym, c_rt; else 0). Returns
    (u_k saturated, u*_k, y_m,k, e_k = y_m,k - y_k, the pre-filtered reference rt_k, x+); the
    disturbance estimate of that sample is :func:`estimate`.
    """
    (
        c_phi, c_gy, c_gv, c_c, c_aw, d_y, d_v, ref_phi, ref_g0, ref_g1,
        pf0, pf1, pf_q, v_ym, v_r, umin, umax, ff_ym, ff_rt,
    ) = cc  # fmt: skip
    rt = rk
    if pf0 != 1.0 or pf1 != 0.0 or pf_q != 0.0:
        # (a branch the loop hoists: the arithmetic of the identity path cost 5 % of its speed)
        rt = pf0 * rk + pf1 * r_prev + pf_q * rt_prev
    ym = ref_phi * ym_prev + ref_g0 * rt_prev + ref_g1 * rt
    v = v_ym * ym + v_r * rt
    u = d_y * y + d_v * v
    m = len(cx)
    for i in range(m):
        u += c_c[i] * cx[i]
    if has_ff:
        u += ff + ff_ym * ym + ff_rt * rt
    if umin <= u <= umax:  # min(max(u, umin), umax) is u: without its latency in the loop
        cmd = u
    else:
        rare_path()
        cmd = min(max(u, umin), umax)
    excess = cmd - u
    new_c = cx
    for i in range(m):
        acc = c_gy[i] * y + c_gv[i] * v
        for j in range(m):
            acc += c_phi[i * m + j] * cx[j]
        new_c = tuple_setitem(new_c, i, acc + c_aw[i] * excess)
    e = ym - y
    return cmd, u, ym, e, rt, new_c


@njit(cache=True, nogil=True)
def plant_sample(px, pw, v_prev, started, q, dq, delay, cmd, dist, noise, pp, p_c, res):  # type: ignore[no-untyped-def]
    """:func:`plant_step` then :func:`sense`, in one call from Python (the plant stepper's).

    Returns (x+, w+, v_k, q+, dq+, the applied voltage, the new true position, the new
    reading).
    """
    px, pw, vin, q, dq, ua = plant_step(
        px, pw, v_prev, started, q, dq, delay, cmd, dist, dist != 0.0, pp
    )
    ytrue, y = sense(px, p_c, noise, noise != 0.0, res)
    return px, pw, vin, q, dq, ua, ytrue, y


@njit(cache=True, nogil=True, inline='always')
def _samples(  # type: ignore[no-untyped-def]
    lo, hi, state, started, has_noise, has_dist, has_ff, saturate, full,
    r, noise, disturbance, feedforward, pp, p_c, res, cc, est,
    out_y, out_u, out_ym, out_e, out_ytrue, out_dhat, out_uraw,
):  # fmt: skip
    """Samples ``lo`` .. ``hi`` - 1 of :func:`run_loop` from ``state``; returns the new state.

    ``state`` = (x, w, v_prev, DAC queue oldest first, controller x, max |x_c|, max |y_m|,
    y_m, r, rt of the previous sample). :func:`run_loop` calls it with constants for the
    flags where it can, so the compiled loop has no selects for the inputs that are absent
    (a select waits for both of its values: the noise and the disturbance each put an
    addition on the critical path even when absent). ``saturate`` False: the controller's
    saturated command is within the amplifier's limits (checked by the caller), where the
    amplifier's saturation min(max(u, vmin), vmax) returns u itself, bit for bit.
    """
    px, pw, vprev, dq, cx, smax, smax_ym, ym_prev, r_prev, rt_prev = state
    vmin, vmax = pp[8], pp[9]
    m = len(cx)
    for s in range(lo, hi):
        # --- sensor: y_k
        ytrue, y = sense(px, p_c, noise[s] if has_noise else 0.0, has_noise, res)
        # --- controller: u_k from r_k, y_k
        rk = r[s]
        cmd, u, ym, e, rt, cx = controller_step(
            cx, ym_prev, r_prev, rt_prev, rk, y,
            feedforward[s] if has_ff else 0.0, has_ff, cc,
        )  # fmt: skip
        for i in range(m):
            ax = abs(cx[i])
            if ax > smax[i]:
                smax = tuple_setitem(smax, i, ax)
        ym_prev = ym
        r_prev = rk
        rt_prev = rt
        if abs(ym) > smax_ym:
            smax_ym = abs(ym)
        out_y[s] = y
        out_u[s] = cmd
        out_ym[s] = ym
        out_e[s] = e
        if full:
            out_ytrue[s] = ytrue
            out_uraw[s] = u
            out_dhat[s] = estimate(ym, rt, e, y, u, est)
        # --- plant: amplifier saturation, DAC queue, then plant_step's stage_step
        ua = cmd
        if saturate:
            ua = min(max(cmd, vmin), vmax)
        ua, dq = dac_shift(dq, ua)
        px, pw, vprev = stage_step(
            px, pw, vprev, started, ua,
            disturbance[s] if has_dist else 0.0, has_dist, pp,
        )  # fmt: skip
    return px, pw, vprev, dq, cx, smax, smax_ym, ym_prev, r_prev, rt_prev


@njit(cache=True, nogil=True)
def run_loop(  # type: ignore[no-untyped-def]
    r,
    noise,
    disturbance,
    feedforward,
    pp,
    p_c,
    res,
    dq0,
    cc,
    est,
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

    Parameters (tuples, row-major for the matrices): ``pp`` the plant's of :func:`plant_step`
    (Phi n * n, Gamma n, thresholds and weights of the play operators, of which the first
    ``nop`` are real: a model without operators passes one placeholder each, never read, as
    numba cannot index an empty tuple), ``p_c`` (n) and ``res`` of the sensor; ``cc`` the
    controller's of :func:`controller_step` (Phi m * m, Gamma_y, Gamma_v, C, L of m each, ...),
    ``est`` those of :func:`estimate`. ``noise`` empty: no sensor noise;
    ``disturbance`` empty: none; ``feedforward`` (f_k of
    :mod:`~ude_piezo_control.core.controller`) empty: none. ``out_ytrue``, ``out_dhat`` and
    ``out_uraw`` empty: not written (the other four outputs always are).

    State arrays (updated in place): ``px_io`` plant states, ``pw_io`` play operators,
    ``pv_io[0]`` previous piezo voltage, ``pi_io[0]`` PI started flag, ``pi_io[1]`` DAC queue
    index, ``dbuf`` DAC queue (the ring buffer of :func:`plant_step`), ``cx_io`` controller
    states, ``cym_io`` the previous (y_m, r, rt). ``state_max`` accumulates max |state| of
    (cx..., y_m). ``dq0``: a tuple of ``dbuf.size`` floats (empty without delay) that shapes
    the DAC queue held in registers (:func:`dac_shift`).

    The samples are :func:`_samples`: the first sample of a run (the PI model's start) on its
    own, then the rest in one loop, without the noise, disturbance and feedforward inputs and
    the amplifier's saturation where they are absent or change nothing.
    """
    p_gamma, thr, nop = pp[1], pp[2], pp[4]
    c_c = cc[3]
    n = len(p_gamma)
    m = len(c_c)
    # Chunk state into tuples (the parameter tuples give their lengths).
    px = p_gamma
    for i in range(n):
        px = tuple_setitem(px, i, px_io[i])
    pw = thr
    for i in range(nop):
        pw = tuple_setitem(pw, i, pw_io[i])
    delay = dbuf.size
    q = pi_io[1]
    dq = dq0
    for i in range(delay):  # the ring from its next slot on: oldest first
        j = q + i
        if j >= delay:
            j -= delay
        _, dq = dac_shift(dq, dbuf[j])
    cx = c_c
    smax = c_c
    for i in range(m):
        cx = tuple_setitem(cx, i, cx_io[i])
        smax = tuple_setitem(smax, i, state_max[i])
    state = (px, pw, pv_io[0], dq, cx, smax, state_max[m], cym_io[0], cym_io[1], cym_io[2])
    has_noise = noise.size > 0
    has_dist = disturbance.size > 0
    has_ff = feedforward.size > 0
    full = out_ytrue.size > 0
    lo = 0
    if pi_io[0] == 0 and r.size > 0:
        state = _samples(
            0, 1, state, False, has_noise, has_dist, has_ff, True, full,
            r, noise, disturbance, feedforward, pp, p_c, res, cc, est,
            out_y, out_u, out_ym, out_e, out_ytrue, out_dhat, out_uraw,
        )  # fmt: skip
        lo = 1
    # the controller's command limits within the amplifier's: its saturation changes nothing
    nested = pp[8] <= cc[15] and cc[16] <= pp[9]
    if nested and not (has_noise or has_dist or has_ff):
        state = _samples(
            lo, r.size, state, True, False, False, False, False, full,
            r, noise, disturbance, feedforward, pp, p_c, res, cc, est,
            out_y, out_u, out_ym, out_e, out_ytrue, out_dhat, out_uraw,
        )  # fmt: skip
    else:
        state = _samples(
            lo, r.size, state, True, has_noise, has_dist, has_ff, True, full,
            r, noise, disturbance, feedforward, pp, p_c, res, cc, est,
            out_y, out_u, out_ym, out_e, out_ytrue, out_dhat, out_uraw,
        )  # fmt: skip
    px, pw, vprev, dq, cx, smax, smax_ym, ym_prev, r_prev, rt_prev = state
    if delay > 0:
        q = (q + r.size) % delay
    for i in range(delay):  # back into the ring from its next slot on
        j = q + i
        if j >= delay:
            j -= delay
        dbuf[j], dq = dac_shift(dq, 0.0)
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
    cym_io[2] = rt_prev


@njit(cache=True, nogil=True)
def pi_run(y, thr, wgt, nop, a0, w_io, prev_io, out):  # type: ignore[no-untyped-def]
    """The rate-independent PI model (beta = 0) applied to the sequence ``y``, continuing.

    Each sample is :func:`play_operators` (``thr``, ``wgt`` tuples). State arrays (updated in
    place): ``w_io`` the operators, ``prev_io`` = (previous input, started flag 0/1). The
    inverse-PI feedforward runs its inverse model through it, block by block.
    """
    w = thr
    for i in range(nop):
        w = tuple_setitem(w, i, w_io[i])
    y_prev = prev_io[0]
    started = prev_io[1] != 0.0
    for s in range(y.size):
        yk = y[s]
        v, w = play_operators(w, yk, y_prev, started, thr, wgt, nop, a0, 0.0, 1.0)
        started = True
        y_prev = yk
        out[s] = v
    for i in range(nop):
        w_io[i] = w[i]
    prev_io[0] = y_prev
    prev_io[1] = 1.0 if started else 0.0


@njit(cache=True, nogil=True)
def sine_argument(k0, ts, w, phase, out):  # type: ignore[no-untyped-def]
    """out[i] = w (k0 + i) T_s + phase, the argument of a sine sampled at t = (k0 + i) T_s.

    The operations of :class:`~ude_piezo_control.core.reference.Sine` on
    ``np.arange(k0, k0 + n) * ts`` (t = k T_s rounded, then w t rounded, then + phase): the same
    floats, in one pass without the time array.
    """
    for i in range(out.size):
        out[i] = w * (float(k0 + i) * ts) + phase
