"""The statistics behind ``stable`` (the rule: :mod:`ude_piezo_control.analysis.metrics`).

Blocks
    The window's samples are cut into blocks: one reference period each, P = period / T_s
    samples, taken as an exact fraction p / q (denominator up to 1e6): window sample j (after
    the ``skip`` leading samples that do not fill a block) is in block floor(j q / p), in
    integers, so a period of 90.909... samples (1100 Hz at 10 us) is cut without drift.
    References without a period (or shorter than :data:`MIN_SAMPLES_PER_PERIOD` samples) get
    blocks of :data:`BLOCK_S`.
Fold
    Phase bin of sample j: floor(B ((j q) mod p) / p). When each of the p distinct phases
    gets at least :data:`MIN_BIN_SAMPLES` samples in a half window, B = p: every phase has its
    own bin and the periodic part is removed exactly, harmonics of any order included.
    Otherwise B = floor(P) (at most :data:`MAX_BINS`): bins one sample wide, in which high
    harmonics leak a little into the non-periodic part. Constant references: B = 1. Per half:
    sum and count per bin and the sum of squares; non-periodic energy = sum e^2 - sum_b S_b^2 /
    n_b, the energy left after subtracting each bin's mean. A component that does not repeat
    keeps (1 - 1/n_b) of its energy (n_b >= 5 periods per half at the shortest window).
Memory
    2 x 2 x B bins, one peak per block, a few scalars; the window is fed in chunks of any size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .pairwise import envelope_growth

FloatArray = NDArray[np.float64]

#: Fewer blocks (reference periods) in the window than this: no verdict.
MIN_BLOCKS = 10
#: A window shorter than this (seconds): no verdict.
MIN_WINDOW_S = 0.010
#: Block length for references without a period, seconds.
BLOCK_S = 1.0e-3
#: Envelope growth over the window above this factor is instability.
GROWTH_FACTOR = 1.25
#: Non-periodic RMS above this fraction of the RMS error (and the floor) is a limit cycle.
NON_PERIODIC_FRACTION = 0.2
#: A non-periodic part that fell below this ratio from the first to the last half is decaying
#: (a limit cycle keeps its level: 0.99 .. 1.12 in the simulated cases).
DECAY_RATIO = 0.8
#: The absolute floor: this many sensor LSBs ...
FLOOR_LSB = 3.0
#: ... plus this many standard deviations of the sensor noise.
FLOOR_NOISE_STD = 3.0
#: Most phase bins of one period (slow references share bins between neighbouring samples).
MAX_BINS = 65536
#: Exact phase bins need at least this many samples each in a half window.
MIN_BIN_SAMPLES = 4
#: Periods shorter than this many samples are judged in fixed blocks, without the fold.
MIN_SAMPLES_PER_PERIOD = 4.0
_SLICE = 16384


def floor_m(lsb_m: float, noise_std_m: float = 0.0) -> float:
    """The absolute floor of the growth and limit-cycle tests, metres."""
    return max(FLOOR_LSB * abs(lsb_m) + FLOOR_NOISE_STD * abs(noise_std_m), 1e-12)


@dataclass(frozen=True)
class Blocks:
    """How the window is cut: block j is window samples [ceil(j p / q), ceil((j+1) p / q)).

    ``p / q`` is the block length in samples (an exact fraction), ``skip`` leading samples of
    the window are not judged, ``count`` whole blocks follow, ``bins`` phase bins per block.
    """

    p: int
    q: int
    skip: int
    count: int
    bins: int
    periodic: bool

    @property
    def samples_per_block(self) -> float:
        """Block length in samples (may be fractional)."""
        return self.p / self.q


def cut_window(window_samples: int, sample_period_s: float, period_s: float | None) -> Blocks:
    """Blocks of ``window_samples`` samples: reference periods, or :data:`BLOCK_S` blocks."""
    per = period_s / sample_period_s if period_s is not None and period_s > 0.0 else 0.0
    periodic = per >= MIN_SAMPLES_PER_PERIOD and math.isfinite(per)
    if periodic:
        frac = Fraction(per).limit_denominator(1_000_000)
        p, q = frac.numerator, frac.denominator
    else:
        p, q = max(1, int(round(BLOCK_S / sample_period_s))), 1
    count = (window_samples * q) // p
    if not periodic:
        bins = 1
    elif p <= MAX_BINS and (count // 2) // q >= MIN_BIN_SAMPLES:
        bins = p  # every distinct phase its own bin: the periodic part is removed exactly
    else:
        bins = int(min(MAX_BINS, max(1, math.floor(per + 1e-9))))
    used = -((-count * p) // q)  # ceil(count p / q): samples in whole blocks
    return Blocks(p, q, window_samples - used, count, bins, periodic)


class StabilityAccumulator:
    """Accumulates the statistics of :func:`stability_verdict` over the window, chunk by chunk.

    Feed the window's samples in order with :meth:`update` (any chunk sizes), then call
    :meth:`verdict`. Memory: O(bins + blocks).

    Parameters
    ----------
    window_samples
        Number of samples of the window (known in advance).
    sample_period_s
        T_s.
    period_s
        Reference period, or None when the reference is not periodic.
    voltage_limits_v
        (min, max) of the input the plant receives; a command at or beyond them saturates.
    """

    def __init__(
        self,
        window_samples: int,
        sample_period_s: float,
        period_s: float | None,
        voltage_limits_v: tuple[float, float],
    ) -> None:
        self.sample_period_s = float(sample_period_s)
        self.blocks = cut_window(int(window_samples), self.sample_period_s, period_s)
        self.window_samples = int(window_samples)
        self.limits = (float(voltage_limits_v[0]), float(voltage_limits_v[1]))
        b = self.blocks
        self._half_block = b.count // 2
        self._sum = np.zeros((2, b.bins))
        self._count = np.zeros((2, b.bins))
        self._sq = np.zeros(2)
        self._n = np.zeros(2)
        self._peak = np.zeros(b.count)
        self._offset = 0
        self.saturated = 0
        self.finite = True
        self.ref_min = math.inf
        self.ref_max = -math.inf

    def update(self, error_m: FloatArray, command_v: FloatArray, reference_m: FloatArray) -> None:
        """Add the next samples of e = y_m - y, u and y_r (equal lengths)."""
        n = int(np.size(error_m))
        # Slices that fit the cache: temporaries of a whole long window cost more than the work.
        for k in range(0, n, _SLICE):
            self._update(
                error_m[k : k + _SLICE], command_v[k : k + _SLICE], reference_m[k : k + _SLICE]
            )

    def _update(self, error_m: FloatArray, command_v: FloatArray, reference_m: FloatArray) -> None:
        b = self.blocks
        n = int(np.size(error_m))
        first = self._offset
        self._offset += n
        k0 = max(0, b.skip - first)  # the chunk's first judged sample
        if k0 >= n:
            return
        e = np.asarray(error_m, dtype=np.float64)[k0:]
        u = np.asarray(command_v, dtype=np.float64)[k0:]
        r = np.asarray(reference_m, dtype=np.float64)[k0:]
        if self.finite and not (
            np.all(np.isfinite(e)) and np.all(np.isfinite(u)) and np.all(np.isfinite(r))
        ):
            self.finite = False
        lo, hi = self.limits
        self.saturated += int(np.count_nonzero((u <= lo) | (u >= hi)))
        self.ref_min = min(self.ref_min, float(np.min(r)))
        self.ref_max = max(self.ref_max, float(np.max(r)))
        # Window sample j (after the skipped ones) is in block floor(j q / p), and in phase bin
        # floor(B ((j q) mod p) / p): its position within the period, exact in integers.
        scaled = np.arange(first + k0 - b.skip, first + n - b.skip, dtype=np.int64) * b.q
        block = scaled // b.p
        phase_bin = ((scaled - block * b.p) * b.bins) // b.p
        # Blocks are contiguous runs of samples: one maximum per run.
        starts = np.concatenate(([0], np.flatnonzero(np.diff(block)) + 1))
        ids = block[starts]
        self._peak[ids] = np.maximum(self._peak[ids], np.maximum.reduceat(np.abs(e), starts))
        split = int(np.searchsorted(block, self._half_block))
        for h, part in ((0, slice(0, split)), (1, slice(split, None))):
            eh = e[part]
            if eh.size == 0:
                continue
            bins = phase_bin[part]
            self._sum[h] += np.bincount(bins, weights=eh, minlength=b.bins)
            self._count[h] += np.bincount(bins, minlength=b.bins)
            # Not np.dot: a threaded BLAS call costs milliseconds on a loaded machine.
            self._sq[h] += float(np.sum(np.square(eh)))
            self._n[h] += eh.size

    def _non_periodic_rms(self, h: int) -> tuple[float, float]:
        """(RMS of e, RMS of e minus its fold onto one period) over half ``h``."""
        n = self._n[h]
        if n == 0:
            return math.nan, math.nan
        c = self._count[h]
        s = self._sum[h]
        used = c > 0
        periodic_energy = float(np.sum(s[used] ** 2 / c[used]))
        rest = max(0.0, float(self._sq[h]) - periodic_energy)
        return math.sqrt(self._sq[h] / n), math.sqrt(rest / n)

    def verdict(
        self,
        *,
        finite: bool = True,
        linear: dict[str, Any] | None = None,
        lsb_m: float = 1.2e-9,
        noise_std_m: float = 0.0,
    ) -> dict[str, Any]:
        """The verdict and its evidence (see the module notes for the rule)."""
        return _decide(self, finite, linear, lsb_m, noise_std_m)


def _envelope_growth(peaks: FloatArray, block_s: float, lsb_m: float) -> tuple[float, float]:
    """(growth factor over the blocks, absolute growth in metres) of the log-linear fit.

    Computed in slices (`pairwise.envelope_growth`, the same floats as the whole-array fit
    to the bit): a 1e9-sample run has 5.5e6 blocks, and whole-array temporaries of that size
    were most of its memory.
    """
    return envelope_growth(peaks, block_s, lsb_m)


def _decide(
    acc: StabilityAccumulator,
    finite: bool,
    linear: dict[str, Any] | None,
    lsb_m: float,
    noise_std_m: float,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        'linear_stable': None if linear is None else bool(linear['linear_stable']),
        'max_abs_pole': None if linear is None else float(linear['max_abs_pole']),
        'saturated_samples': int(acc.saturated),
        'window_blocks': int(acc.blocks.count),
        'block_s': float(acc.blocks.samples_per_block * acc.sample_period_s),
        'envelope_growth': None,
        'non_periodic_rms_m': None,
        'non_periodic_first_half_rms_m': None,
        'non_periodic_bound_m': None,
    }
    stable: bool | None
    if not (finite and acc.finite):
        out['saturated_samples'] = acc.window_samples
        stable, reason = False, 'a signal of the run is not finite'
    else:
        stable, reason = _judge_run(acc, out, lsb_m, noise_std_m)
        if linear is not None and not linear['linear_stable']:
            # The design code's verdict wins; the run's own evidence is kept in the reason.
            reason = (
                f'linear loop unstable: closed-loop pole at |z| = '
                f'{linear["max_abs_pole"]:.6f} for a hysteresis slope of the operating '
                f'range; the run itself: {reason}'
            )
            stable = False
    out['stable'] = stable
    out['stable_reason'] = reason
    return out


def _judge_run(
    acc: StabilityAccumulator, out: dict[str, Any], lsb_m: float, noise_std_m: float
) -> tuple[bool | None, str]:
    """Rules 3 to 7 of the module notes on the run's own signals; evidence goes to ``out``."""
    b = acc.blocks
    ts = acc.sample_period_s
    block_s = b.samples_per_block * ts
    floor = floor_m(lsb_m, noise_std_m)
    unit = 'reference periods' if b.periodic else f'blocks of {block_s * 1e3:g} ms'
    if b.count < MIN_BLOCKS or acc.window_samples * ts < MIN_WINDOW_S * (1 - 1e-9):
        return None, (
            f'window too short to decide: {acc.window_samples * ts * 1e3:.3g} ms with '
            f'{b.count} {unit} (need >= {MIN_WINDOW_S * 1e3:g} ms and '
            f'>= {MIN_BLOCKS})'
        )
    growth, rise = _envelope_growth(acc._peak, block_s, lsb_m)
    out['envelope_growth'] = growth
    constant = (acc.ref_max - acc.ref_min) <= 0.5 * abs(lsb_m)
    folded = b.periodic or constant
    if folded:
        rms1, nh1 = acc._non_periodic_rms(0)
        rms2, nh2 = acc._non_periodic_rms(1)
        bound = max(NON_PERIODIC_FRACTION * rms2, floor)
        out.update(
            non_periodic_rms_m=nh2, non_periodic_first_half_rms_m=nh1, non_periodic_bound_m=bound
        )
    lo, hi = acc.limits
    if acc.saturated:
        return False, (
            f'command at the plant input limits ({lo:g} .. {hi:g} V) in '
            f'{acc.saturated} window samples'
        )
    if growth > GROWTH_FACTOR and rise > floor:
        return False, (
            f'error envelope grows x{growth:.3g} over the {b.count * block_s:.3g} s '
            f'window ({rise * 1e9:.3g} nm; limit x{GROWTH_FACTOR:g})'
        )
    if not folded:
        return True, (
            f'finite, no saturation, envelope x{growth:.3g} over {b.count} {unit}; '
            'limit cycle not tested (reference not periodic)'
        )
    if nh2 > bound:
        if nh2 < DECAY_RATIO * nh1:
            return None, (
                f'not settled: non-periodic error decaying ({nh1 * 1e9:.3g} -> '
                f'{nh2 * 1e9:.3g} nm RMS over the window); run longer'
            )
        return False, (
            f'limit cycle: e does not repeat period to period, non-periodic part '
            f'{nh2 * 1e9:.3g} nm RMS ({nh2 / rms2:.0%} of RMS e) > bound '
            f'{bound * 1e9:.3g} nm'
        )
    return True, (
        f'finite, no saturation, envelope x{growth:.3g} over {b.count} {unit}, '
        f'non-periodic part {nh2 * 1e9:.3g} nm RMS <= bound {bound * 1e9:.3g} nm'
    )


def stability_verdict(
    error_m: FloatArray,
    command_v: FloatArray,
    reference_m: FloatArray,
    sample_period_s: float,
    voltage_limits_v: tuple[float, float],
    period_s: float | None = None,
    *,
    finite: bool = True,
    linear: dict[str, Any] | None = None,
    lsb_m: float = 1.2e-9,
    noise_std_m: float = 0.0,
) -> dict[str, Any]:
    """The stability verdict over a window given whole (one :meth:`update` of the accumulator).

    Parameters
    ----------
    error_m, command_v, reference_m
        e = y_m - y, u and y_r over the window.
    voltage_limits_v
        (min, max) of the input the plant receives.
    period_s
        Reference period; None if the reference is not periodic.
    finite
        False when a signal of the run is not finite (the verdict is then false).
    linear
        ``{'linear_stable': bool, 'max_abs_pole': float}`` when the controller is known
        (:func:`~ude_piezo_control.analysis.linear.linear_stability`), else None.
    lsb_m, noise_std_m
        Sensor resolution and noise standard deviation, for the absolute floor.

    Returns
    -------
    dict
        ``stable`` (True, False or None), ``stable_reason``, ``linear_stable``,
        ``max_abs_pole``, ``saturated_samples``, ``window_blocks``, ``block_s``,
        ``envelope_growth``, ``non_periodic_rms_m``, ``non_periodic_bound_m``.
    """
    acc = StabilityAccumulator(int(np.size(error_m)), sample_period_s, period_s, voltage_limits_v)
    if finite:
        acc.update(error_m, command_v, reference_m)
    return acc.verdict(finite=finite, linear=linear, lsb_m=lsb_m, noise_std_m=noise_std_m)


__all__ = [
    'BLOCK_S',
    'Blocks',
    'DECAY_RATIO',
    'GROWTH_FACTOR',
    'MIN_BLOCKS',
    'MIN_WINDOW_S',
    'NON_PERIODIC_FRACTION',
    'StabilityAccumulator',
    'cut_window',
    'floor_m',
    'stability_verdict',
]
