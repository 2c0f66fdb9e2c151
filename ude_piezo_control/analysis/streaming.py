"""Metrics of a run computed while it runs: memory independent of the run's length.

:class:`TrackingAccumulator` is fed a run's signals in consecutive pieces of any size and gives
the dict of :func:`~ude_piezo_control.analysis.metrics.tracking_metrics` on the whole traces,
the same numbers to the last bit:

- maxima, minima, counts and the finiteness of every signal are exact whatever the order;
- the RMS values are numpy's: ``np.mean`` of a float64 array is its pairwise sum (blocks of
  eight partial sums up to 128 values, halves at multiples of eight above) divided by n, so the
  window's squares are summed by :class:`PairwiseSum` over the same tree, its leaves (subtrees of
  at most :data:`LEAF` values) by numpy itself;
- the stability statistics (:class:`~ude_piezo_control.analysis.stability.StabilityAccumulator`)
  get the window in the slices they would cut from it whole.

:func:`run_streaming` runs a :class:`~ude_piezo_control.core.simulate.ClosedLoop` into an
accumulator block by block (and into a :class:`TraceWriter`, the full traces as a ``.npy`` file
written as the run goes, when asked). Memory: a few blocks of :data:`BLOCK` samples plus the
stability statistics (one peak per reference period).
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from ..core.errors import ParameterError
from ..core.simulate import (
    CHUNK,
    ClosedLoop,
    SimulationResult,
    available_memory_bytes,
    signal_buffers,
)
from . import stability
from .metrics import StartupTracker, ramp_mask, ramp_metrics, steady_state_window
from .pairwise import PairwiseSum

FloatArray = NDArray[np.float64]

#: Samples per block of :func:`run_streaming` (the kernel runs them in chunks of ``CHUNK``;
#: 65536 as ever: the accumulated metrics' sums, and so their last bits, depend on it).
BLOCK = 65536
#: Arrays of one float64 per block the stability verdict holds at its end (the peaks; its
#: envelope fit works in slices).
STABILITY_ARRAYS_PER_BLOCK = 1
#: The slice length of the stability statistics (its ``update`` cuts its input in these).
_STABILITY_SLICE = stability._SLICE


class TrackingAccumulator:
    """The metrics of :func:`~ude_piezo_control.analysis.metrics.tracking_metrics`, streaming.

    Parameters
    ----------
    steps
        Samples of the whole run (known in advance: the window is its second half).
    sample_period_s, voltage_limits_v, period_s, frequency_hz, ramp_period_s
        As for ``tracking_metrics``.
    """

    def __init__(
        self,
        steps: int,
        sample_period_s: float,
        voltage_limits_v: tuple[float, float],
        period_s: float | None = None,
        frequency_hz: float | None = None,
        ramp_period_s: float | None = None,
    ) -> None:
        if steps < 1:
            raise ParameterError('steps', steps, 'must be >= 1')
        self.steps = int(steps)
        self.sample_period_s = float(sample_period_s)
        self.frequency_hz = frequency_hz
        self.window = steady_state_window(self.steps, self.sample_period_s, period_s)
        n_w = self.window.stop - self.window.start
        blocks = stability.cut_window(n_w, self.sample_period_s, period_s)
        need = (blocks.count * STABILITY_ARRAYS_PER_BLOCK + 4 * blocks.bins) * 8
        avail = available_memory_bytes()
        if avail is not None and need > avail:
            raise ParameterError(
                'steps',
                self.steps,
                f'the stability statistics of {blocks.count} blocks (one per reference period) '
                f'need about {need / 1e9:.3g} GB of memory, {avail / 1e9:.3g} GB available; '
                'run a shorter time',
            )
        self._stab = stability.StabilityAccumulator(
            n_w, self.sample_period_s, period_s, voltage_limits_v
        )
        self._e2 = PairwiseSum(n_w)
        self._er2 = PairwiseSum(n_w)
        self._pending = np.empty((3, _STABILITY_SLICE))
        self._pending_n = 0
        self._pos = 0
        self.finite = True
        self._max_e = 0.0
        self._max_er = 0.0
        self._ref_lo = np.float64(np.inf)  # window extent of y_r (NaN-propagating, as np.ptp)
        self._ref_hi = np.float64(-np.inf)
        self._run_lo = math.inf  # extent of the run's finite reference values
        self._run_hi = -math.inf
        self._startup = StartupTracker(self.sample_period_s, period_s, self.steps)
        self.ramp_period_s = ramp_period_s
        self._ramp_max = 0.0
        self._ramp_any = False

    @property
    def samples(self) -> int:
        """Samples fed so far."""
        return self._pos

    @property
    def reference_extent_m(self) -> FloatArray:
        """(min, max) of the run's finite reference values so far (empty if there are none)."""
        if self._run_lo > self._run_hi:
            return np.zeros(0)
        return np.array([self._run_lo, self._run_hi])

    def update(
        self,
        reference_m: FloatArray,
        reference_model_m: FloatArray,
        measurement_m: FloatArray,
        command_v: FloatArray,
    ) -> None:
        """Add the next samples of y_r, y_m, y (as measured) and u (equal lengths)."""
        r, ym, y, u = (
            np.asarray(x, dtype=np.float64)
            for x in (reference_m, reference_model_m, measurement_m, command_v)
        )
        n = r.size
        if not (ym.size == y.size == u.size == n):
            raise ValueError('update needs equal lengths')
        if self._pos + n > self.steps:
            raise ValueError(f'more than the {self.steps} samples announced')
        fin = np.isfinite(r)
        if self.finite and not (
            fin.all() and np.isfinite(y).all() and np.isfinite(u).all() and np.isfinite(ym).all()
        ):
            self.finite = False
        rf = r if fin.all() else r[fin]
        if rf.size:
            self._run_lo = min(self._run_lo, float(np.min(rf)))
            self._run_hi = max(self._run_hi, float(np.max(rf)))
        self._startup.update(r - y)
        lo = max(self.window.start - self._pos, 0)
        self._pos += n
        if lo >= n:
            return
        rw, yw, uw = r[lo:], y[lo:], u[lo:]
        e = ym[lo:] - yw
        er = rw - yw
        self._e2.add(np.square(e))
        self._er2.add(np.square(er))
        with np.errstate(invalid='ignore'):
            self._max_e = max(self._max_e, float(np.max(np.abs(e))))
            self._max_er = max(self._max_er, float(np.max(np.abs(er))))
            if self.ramp_period_s is not None:
                mask = ramp_mask(
                    self._pos - n + lo, er.size, self.sample_period_s, self.ramp_period_s
                )
                if np.any(mask):
                    self._ramp_any = True
                    self._ramp_max = max(self._ramp_max, float(np.max(np.abs(er[mask]))))
        self._ref_lo = np.minimum(self._ref_lo, np.min(rw))
        self._ref_hi = np.maximum(self._ref_hi, np.max(rw))
        self._feed_stability(e, uw, rw)

    def _feed_stability(self, e: FloatArray, u: FloatArray, r: FloatArray) -> None:
        """Hand the window on in whole slices of the stability statistics, as it cuts them."""
        i, n, size = 0, e.size, _STABILITY_SLICE
        while i < n:
            if self._pending_n == 0 and n - i >= size:
                k = (n - i) // size * size
                self._stab.update(e[i : i + k], u[i : i + k], r[i : i + k])
                i += k
                continue
            k = min(size - self._pending_n, n - i)
            for row, x in zip(self._pending, (e, u, r)):
                row[self._pending_n : self._pending_n + k] = x[i : i + k]
            self._pending_n += k
            i += k
            if self._pending_n == size:
                self._flush()

    def _flush(self) -> None:
        if self._pending_n:
            k = self._pending_n
            self._stab.update(self._pending[0, :k], self._pending[1, :k], self._pending[2, :k])
            self._pending_n = 0

    def metrics(
        self,
        *,
        linear: dict[str, Any] | None = None,
        lsb_m: float = 1.2e-9,
        noise_std_m: float = 0.0,
    ) -> dict[str, Any]:
        """The dict of ``tracking_metrics`` (same keys, order and values) once the run is in."""
        if self._pos != self.steps:
            raise ValueError(f'{self._pos} of {self.steps} samples fed')
        self._flush()
        finite = self.finite
        verdict = self._stab.verdict(
            finite=finite, linear=linear, lsb_m=lsb_m, noise_std_m=noise_std_m
        )
        if not finite:
            verdict['saturated_samples'] = self.steps
        n_w = self.window.stop - self.window.start
        ptp = float(self._ref_hi - self._ref_lo)
        max_e = self._max_e if finite else math.inf
        w = self.window
        out = {
            'rms_error_m': math.sqrt(self._e2.total / n_w) if finite else math.inf,
            'max_abs_error_m': max_e,
            'rma': max_e / ptp if ptp > 0.0 else math.nan,
            'rms_ref_error_m': math.sqrt(self._er2.total / n_w) if finite else math.inf,
            'max_abs_ref_error_m': self._max_er if finite else math.inf,
            'stable': verdict.pop('stable'),
            'stable_reason': verdict.pop('stable_reason'),
            'frequency_hz': self.frequency_hz,
            'sample_period_s': self.sample_period_s,
            'steps': self.steps,
            'window_s': w.duration_s,
            'window_start_s': w.start * self.sample_period_s,
        }
        out.update(verdict)
        out.update(self._startup.result(out['rms_ref_error_m']))
        if self.ramp_period_s is not None:
            peak = (self._ramp_max if finite else math.inf) if self._ramp_any else math.nan
            out.update(ramp_metrics(peak, ptp))
        return out


#: The signals of a trace file, in its column order (all float64, SI units).
TRACE_FIELDS = (
    'time_s',
    'reference_m',
    'measurement_m',
    'position_m',
    'command_v',
    'unsaturated_command_v',
    'reference_model_m',
    'tracking_error_m',
    'disturbance_estimate',
)
TRACE_DTYPE = np.dtype([(f, '<f8') for f in TRACE_FIELDS])


class TraceWriter:
    """Every signal of a run, one record per sample, into a ``.npy`` file as the run goes.

    The file (a structured array of :data:`TRACE_FIELDS`, ``np.load(path, mmap_mode='r')``
    reads it) is written as ``path + '.part'`` and renamed when complete. A trace that would
    not fit on the disk is refused before anything is written, with the estimate.
    """

    def __init__(self, path: str, steps: int, sample_period_s: float) -> None:
        self.path = os.fspath(path)
        self.steps = int(steps)
        self.sample_period_s = float(sample_period_s)
        need = self.steps * TRACE_DTYPE.itemsize + 128
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise ParameterError('trace', self.path, f'folder {folder} does not exist')
        free = shutil.disk_usage(folder).free
        if need > free:
            raise ParameterError(
                'trace',
                self.path,
                f'{self.steps} samples x {TRACE_DTYPE.itemsize} bytes need '
                f'{need / 1e9:.3g} GB, {free / 1e9:.3g} GB free on its disk',
            )
        self._part = self.path + '.part'
        self._f: BinaryIO | None = open(self._part, 'wb')  # noqa: SIM115 (closed by close())
        header: dict[str, Any] = {
            'descr': np.lib.format.dtype_to_descr(TRACE_DTYPE),
            'fortran_order': False,
            'shape': (self.steps,),
        }
        np.lib.format.write_array_header_1_0(self._f, header)
        self._rec = np.empty(0, dtype=TRACE_DTYPE)
        self.written = 0

    def write(self, signals: SimulationResult, n: int) -> None:
        """Append the first ``n`` samples of ``signals`` (full buffers, the next samples)."""
        if self._f is None:
            raise ValueError('trace closed')
        if self.written + n > self.steps:
            raise ValueError(f'more than the {self.steps} samples announced')
        if self._rec.size < n:
            self._rec = np.empty(n, dtype=TRACE_DTYPE)
        rec = self._rec[:n]
        rec['time_s'] = np.arange(self.written, self.written + n) * self.sample_period_s
        for f in TRACE_FIELDS[1:]:
            rec[f] = getattr(signals, f)[:n]
        self._f.write(rec.tobytes())
        self.written += n

    def close(self) -> None:
        """Close the file; rename it to ``path`` if every sample was written, else remove it."""
        if self._f is None:
            return
        self._f.close()
        self._f = None
        if self.written == self.steps:
            os.replace(self._part, self.path)
        else:
            os.remove(self._part)


@dataclass(frozen=True)
class StreamedRun:
    """A run computed into an accumulator: what ``runs.metrics_of`` needs of it."""

    accumulator: TrackingAccumulator
    controller_state_max: FloatArray
    sample_period_s: float

    @property
    def steps(self) -> int:
        """Number of samples."""
        return self.accumulator.steps


def run_streaming(
    loop: ClosedLoop,
    steps: int,
    accumulator: TrackingAccumulator,
    trace: TraceWriter | None = None,
    block: int = BLOCK,
) -> StreamedRun:
    """Run ``loop`` for ``steps`` samples into ``accumulator`` (and ``trace``), block by block."""
    out = signal_buffers(block, loop.sample_period_s, full=trace is not None)
    done = 0
    while done < steps:
        n = min(block, steps - done)
        for start in range(0, n, CHUNK):
            loop.advance(out, start, min(n, start + CHUNK))
        accumulator.update(
            out.reference_m[:n],
            out.reference_model_m[:n],
            out.measurement_m[:n],
            out.command_v[:n],
        )
        if trace is not None:
            trace.write(out, n)
        done += n
    return StreamedRun(accumulator, loop.controller_state_max, loop.sample_period_s)
