"""Compiled (numba) inverse-PI feedforward of the inverse-PI + PI baseline.

It performs the floating-point operations of
:class:`~ude_piezo_control.baselines.inverse_pi.InversePrandtlIshlinskii` in the same order,
so both give the same sequences (test/unit/test_baselines.py checks it). The loop itself is
the package's one compiled loop, :func:`ude_piezo_control.core.kernel.run_loop`.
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
