"""Sums of float64 sequences fed in pieces, equal to numpy's to the bit (used by the streaming
metrics and the stability verdict).

numpy's ``np.add.reduce`` of a float64 array is a pairwise sum; :class:`PairwiseSum` walks the
same tree, so a sum of a run's values computed piece by piece is the one the whole array gives.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Largest subtree of the pairwise sum that numpy sums in one call (values).
LEAF = 65536
#: numpy's pairwise summation sums at most this many values without splitting.
_PW_BLOCKSIZE = 128


class PairwiseSum:
    """``np.add.reduce`` of a float64 sequence of known length, fed in pieces of any size.

    numpy sums n > 128 values as the sum of the first n2 = n // 2 - (n // 2) % 8 and of the rest,
    recursively. This walks the same tree depth first: every subtree of at most ``leaf`` values
    is summed by numpy when its values are in, and two finished halves are added as numpy adds
    them. Memory: one leaf and the path to it.
    """

    def __init__(self, length: int, leaf: int = LEAF) -> None:
        if leaf < _PW_BLOCKSIZE:
            raise ValueError(f'leaf = {leaf}: must be >= {_PW_BLOCKSIZE}')
        self.length = int(length)
        self._leaf_cap = int(leaf)
        self._buf = np.empty(min(self.length, self._leaf_cap))
        # Open nodes on the path from the root: [length of the left half, its sum or None,
        # length of the node].
        self._path: list[list[Any]] = []
        self._fill = 0
        self._leaf_len = 0
        self._total: float | None = 0.0 if self.length == 0 else None
        if self.length:
            self._descend(self.length)

    def _descend(self, length: int) -> None:
        while length > self._leaf_cap:
            half = length // 2
            half -= half % 8
            self._path.append([half, None, length])
            length = half
        self._leaf_len = length
        self._fill = 0

    def _leaf_done(self, value: float) -> None:
        while self._path:
            node = self._path[-1]
            if node[1] is None:
                node[1] = value
                self._descend(node[2] - node[0])
                return
            value = node[1] + value
            self._path.pop()
        self._total = value

    def add(self, values: FloatArray) -> None:
        """Add the next values of the sequence."""
        x = np.asarray(values, dtype=np.float64)
        i = 0
        while i < x.size:
            if self._total is not None:
                raise ValueError(f'more than the {self.length} values announced')
            k = min(self._leaf_len - self._fill, x.size - i)
            if self._fill == 0 and k == self._leaf_len:
                value = float(np.add.reduce(x[i : i + k]))  # a whole leaf in place
            else:
                self._buf[self._fill : self._fill + k] = x[i : i + k]
                self._fill += k
                if self._fill < self._leaf_len:
                    return
                value = float(np.add.reduce(self._buf[: self._leaf_len]))
            i += k
            self._leaf_done(value)

    @property
    def total(self) -> float:
        """The sum, once every value is in."""
        if self._total is None:
            raise ValueError('not every value has been added yet')
        return self._total


def envelope_growth(
    peaks: FloatArray, block_s: float, lsb_m: float, piece: int = LEAF
) -> tuple[float, float]:
    """``stability._envelope_growth`` in slices: the same two floats, O(``piece``) memory.

    The log-linear fit of the per-block peaks takes four means and sums over all blocks (one
    per reference period: 5.5e6 for 10000 s at 1100 Hz); computed whole they hold half a dozen
    temporaries of that size at once (about 260 MB there). Here every sum is a
    :class:`PairwiseSum` fed slice by slice, so each is numpy's to the bit.
    """
    n = int(peaks.size)
    if n < 2:
        return 1.0, 0.0
    tiny = max(0.5 * abs(lsb_m), 1e-15)

    def parts() -> Any:
        for i in range(0, n, piece):
            j = min(n, i + piece)
            t = (np.arange(i, j) + 0.5) * block_s
            yield t, np.log(np.maximum(peaks[i:j], tiny))

    st, sy = PairwiseSum(n), PairwiseSum(n)
    for t, y in parts():
        st.add(t)
        sy.add(y)
    t_mean = np.float64(st.total) / n
    y_mean = np.float64(sy.total) / n
    num, den = PairwiseSum(n), PairwiseSum(n)
    for t, y in parts():
        tc = t - t_mean
        num.add(tc * (y - y_mean))
        den.add(tc * tc)
    beta = float(np.float64(num.total) / np.float64(den.total))
    c = float(y_mean - beta * t_mean)
    span = n * block_s
    start = math.exp(c + beta * 0.0)
    end = math.exp(c + beta * span)
    return math.exp(beta * span), end - start
