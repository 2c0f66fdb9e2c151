"""Tracking metrics of the paper (RMS, maximum, RMA) over a steady-state window.

Two errors are always reported (DESIGN.md 5):

- e = y_m - y, the paper's error against the reference model (eq. 3), and
- e_r = y_r - y, against the raw reference, which has a floor of |1 - H_m(jw)| A / sqrt(2)
  from the reference model's lag alone.

Window rule: the second half of the run, shortened at its start to a whole number of reference
periods when the reference is periodic. It always ends at the last sample.

Stability rule
--------------
``stable`` is True, False or None (cannot decide), always with ``stable_reason``, one short
sentence. The window is cut into *blocks*: one reference period each (``period_s``), or 1 ms
blocks when the reference has no period (step, chirp, CSV samples; ``period_s`` None); leading
window samples that do not fill a block are not judged. The first rule that applies decides:

1. False if a signal of the run is not finite.
2. False if the linear loop is unstable: ``linear_stable`` false, i.e. a closed-loop pole of the
   design code at |z| >= 1 at one of the hysteresis slopes ``ude-piezo design`` samples
   (:func:`~ude_piezo_control.analysis.linear.linear_stability`; for references other than a
   sine or triangle, the slopes of a branch as long as the run's reference extent, rest
   position 0 m included). Only when the caller knows the controller (``linear``); otherwise
   ``linear_stable`` and ``max_abs_pole`` are None. This holds for a window of any length;
   the reason then adds what rules 3 to 7 find in the run itself.
3. None if the window holds fewer than 10 blocks or lasts less than 10 ms.
4. False if the command is at or beyond the limits of the input the *plant* receives in any
   judged sample: the amplifier's input saturation (``input_voltage_min_v`` ..
   ``input_voltage_max_v``, -2 .. 12 V), narrowed by the controller's own limits where those
   are tighter (:func:`plant_input_limits_v`).
5. False if the error envelope grows: the per-block peak p_j = max |e| is fitted by least
   squares as ln p_j = c + beta t_j (p_j floored at half an LSB); growth over the judged time
   T_w, exp(beta T_w) > 1.25, together with a rise of the fitted envelope of more than the
   floor (below). Every growth rate beta > ln(1.25) / T_w is resolved (0.89 /s in a 0.25 s
   window).
6. Limit cycle, for a periodic reference or one constant over the window (peak-to-peak at
   most half an LSB, e.g. a step's steady state or a held CSV value): each half of the
   judged blocks is folded onto one period (the mean of e per phase of the period; for a
   constant reference, the mean). The fold holds e's periodic part, every harmonic of the
   reference frequency; the rest, e_nh, is e failing to repeat period to period. With e_nh and
   RMS e over the last half: False when e_nh > max(0.2 RMS e, floor); but None ("not settled")
   when e_nh is still decaying (below 0.8 of its value in the first half). For a reference that
   varies without a period this test is not made, and the reason says so.
7. True otherwise.

The floor is 3 sensor LSBs plus 3 standard deviations of the sensor noise (3.6 nm for the
simulated stage): quantisation alone (LSB / sqrt(12) = 0.35 nm RMS when it does not repeat)
never makes a run unstable, nor does the sub-nanometre residue of a good design. Every statistic
is accumulated block by block (``analysis.stability.StabilityAccumulator``): O(one period +
number of blocks) memory, fed in chunks of any size.

Start-up (:class:`StartupTracker`)
----------------------------------
``startup_max_abs_ref_error_m`` is max |e_r| over the first ``STARTUP_S`` = 10 ms of the run
(all of it if shorter), against the reference actually commanded. ``settling_time_s`` is
measured on the same blocks as above but from t = 0 (block i = samples round(i B / T_s) ..
round((i + 1) B / T_s) - 1, B one reference period or 1 ms): the start of the first block
from which every complete block's RMS e_r is at most ``SETTLING_FACTOR`` = 2 times the
steady-state RMS e_r (``rms_ref_error_m``); 0 if every block is; None when the last complete
block is still beyond it (not settled) or no block is complete. The record of the blocks is a
stack of strictly decreasing block RMS values (each block that exceeds every later one), so
the settling time for any steady-state value is read off at the end without keeping every
block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .stability import BLOCK_S, stability_verdict

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Window:
    """The steady-state window: samples [start, stop)."""

    start: int
    stop: int
    sample_period_s: float

    @property
    def duration_s(self) -> float:
        """Window length in seconds."""
        return (self.stop - self.start) * self.sample_period_s


def steady_state_window(
    steps: int, sample_period_s: float, period_s: float | None = None
) -> Window:
    """The second half of the run, trimmed to whole periods when ``period_s`` is given."""
    length = steps - steps // 2
    if period_s is not None and period_s > 0.0:
        per = period_s / sample_period_s
        whole = math.floor(length / per + 1e-9)
        if whole >= 1:
            length = int(round(whole * per))
    length = max(1, min(length, steps))
    return Window(steps - length, steps, sample_period_s)


#: The start-up error is the largest |e_r| in this first part of a run, s.
STARTUP_S = 0.010
#: Settled: every later block's RMS e_r within this factor of the steady-state RMS e_r.
SETTLING_FACTOR = 2.0


class StartupTracker:
    """Start-up max |e_r| and the settling time (module notes), fed e_r in order, streaming."""

    def __init__(
        self, sample_period_s: float, period_s: float | None = None, steps: int | None = None
    ) -> None:
        from .pairwise import PairwiseSum

        self.sample_period_s = float(sample_period_s)
        # the run's length, if known: its RMS e_r is then numpy's to the bit, however fed
        self._pairwise = PairwiseSum(steps) if steps else None
        self.block_s = period_s if period_s is not None and period_s > 0.0 else BLOCK_S
        self._startup_n = max(1, int(round(STARTUP_S / self.sample_period_s)))
        self._pos = 0
        self._sum_sq = 0.0  # of e_r over the whole run
        self._startup_max = 0.0
        self.finite = True
        self._block = 0  # index of the block being filled
        self._acc = 0.0  # its sum of e_r^2 so far
        #: (block index, its RMS e_r), RMS strictly decreasing: each block above all later.
        self._records: list[tuple[int, float]] = []

    def _boundary(self, i: int) -> int:
        return int(round(i * self.block_s / self.sample_period_s))

    def update(self, ref_error_m: FloatArray) -> None:
        """Add the next samples of e_r = y_r - y."""
        er = np.asarray(ref_error_m, dtype=np.float64)
        n = er.size
        if n == 0:
            return
        k0 = self._pos
        if not np.all(np.isfinite(er)):
            self.finite = False
        if k0 < self._startup_n and self.finite:
            head = er[: self._startup_n - k0]
            self._startup_max = max(self._startup_max, float(np.max(np.abs(head))))
        if self._pairwise is not None:
            self._pairwise.add(np.square(er))
        elif self.finite:
            self._sum_sq += float(np.dot(er, er))
        i = 0
        while i < n:
            end = self._boundary(self._block + 1) - k0
            seg = er[i : min(end, n)]
            self._acc += float(np.dot(seg, seg))
            i += seg.size
            if i == end:
                start = self._boundary(self._block)
                self._record(self._block, math.sqrt(self._acc / (end + k0 - start)))
                self._block += 1
                self._acc = 0.0
        self._pos = k0 + n

    def _run_rms(self) -> float | None:
        if not self._pos:
            return None
        total = self._pairwise.total if self._pairwise is not None else self._sum_sq
        return math.sqrt(total / self._pos)

    def _record(self, block: int, rms: float) -> None:
        records = self._records
        while records and records[-1][1] <= rms:
            records.pop()
        records.append((block, rms))

    def result(self, steady_rms_ref_error_m: float) -> dict[str, float | None]:
        """``startup_max_abs_ref_error_m``, ``settling_time_s`` for this steady state, and
        ``run_rms_ref_error_m`` (RMS e_r over the whole run, start-up included)."""
        if not self.finite:
            return {
                'startup_max_abs_ref_error_m': math.inf,
                'settling_time_s': None,
                'run_rms_ref_error_m': math.inf,
            }
        out: dict[str, float | None] = {'startup_max_abs_ref_error_m': self._startup_max}
        complete = self._block  # blocks 0 .. complete - 1 are complete
        bound = SETTLING_FACTOR * steady_rms_ref_error_m
        if complete == 0 or not math.isfinite(bound):
            out['settling_time_s'] = None
            out['run_rms_ref_error_m'] = self._run_rms()
            return out
        beyond = [b for b, v in self._records if v > bound]
        if not beyond:
            out['settling_time_s'] = 0.0
        elif beyond[-1] == complete - 1:
            out['settling_time_s'] = None  # the last complete block is still beyond
        else:
            out['settling_time_s'] = self._boundary(beyond[-1] + 1) * self.sample_period_s
        out['run_rms_ref_error_m'] = self._run_rms()
        return out


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def tracking_metrics(
    reference_m: FloatArray,
    reference_model_m: FloatArray,
    measurement_m: FloatArray,
    command_v: FloatArray | None,
    sample_period_s: float,
    voltage_limits_v: tuple[float, float],
    period_s: float | None = None,
    frequency_hz: float | None = None,
    lsb_m: float = 1.2e-9,
    *,
    noise_std_m: float = 0.0,
    linear: dict[str, Any] | None = None,
    ramp_period_s: float | None = None,
) -> dict[str, Any]:
    """Metrics of one run from its recorded signals (the keys of ``ude-piezo simulate --json``).

    Parameters
    ----------
    reference_m, reference_model_m, measurement_m, command_v
        y_r, y_m, y (as measured) and u, one value per sample. ``command_v`` None: no command
        recorded; saturation is not checked (``saturated_samples`` None, and the reason says
        so).
    voltage_limits_v
        (min, max) of the input the plant receives: the amplifier's input limits
        (``PlantParameters.input_voltage_min_v``/``max_v``), narrowed to the controller's
        limits where those are tighter (:func:`plant_input_limits_v`). A command at or beyond
        them inside the window is saturation (``stable`` false).
    period_s
        Reference period for a whole-period window and the stability blocks; ``None`` if not
        periodic.
    frequency_hz
        Reported as is.
    lsb_m, noise_std_m
        Sensor resolution and noise standard deviation (the absolute floor of the stability
        tests).
    linear
        ``{'linear_stable', 'max_abs_pole'}`` of the design
        (:func:`~ude_piezo_control.analysis.linear.linear_stability`) when the controller is
        known; ``stable`` is false when the linear loop is unstable. None: both keys None.
    ramp_period_s
        The period of a triangle reference (starting at its bottom at t = 0): adds the keys of
        :func:`ramp_metrics` (None: not a triangle, no such keys).

    Returns
    -------
    dict
        ``rms_error_m``, ``max_abs_error_m``, ``rma``, ``rms_ref_error_m``,
        ``max_abs_ref_error_m``, ``stable`` (True, False or None), ``stable_reason``,
        ``linear_stable``, ``max_abs_pole``, ``saturated_samples``, ``window_blocks``,
        ``block_s``, ``envelope_growth`` (fitted factor over the window),
        ``non_periodic_rms_m`` (last half), ``non_periodic_first_half_rms_m``,
        ``non_periodic_bound_m``, ``frequency_hz``, ``sample_period_s``, ``steps``,
        ``window_s``, ``window_start_s``. Evidence not computed (window too short, signals not
        finite, reference without a period) is None.
    """
    steps = int(measurement_m.size)
    w = steady_state_window(steps, sample_period_s, period_s)
    sl = slice(w.start, w.stop)
    yr, ym, y = reference_m[sl], reference_model_m[sl], measurement_m[sl]
    no_command = command_v is None
    if command_v is None:
        u = np.zeros(yr.size)
        voltage_limits_v = (-math.inf, math.inf)
    else:
        u = command_v[sl]
    e = ym - y
    er = yr - y
    finite = bool(
        np.all(np.isfinite(reference_m))
        and np.all(np.isfinite(measurement_m))
        and (command_v is None or np.all(np.isfinite(command_v)))
        and np.all(np.isfinite(reference_model_m))
    )
    verdict = stability_verdict(
        e,
        u,
        yr,
        sample_period_s,
        voltage_limits_v,
        period_s,
        finite=finite,
        linear=linear,
        lsb_m=lsb_m,
        noise_std_m=noise_std_m,
    )
    if not finite:
        verdict['saturated_samples'] = steps
    if no_command:
        verdict['saturated_samples'] = None
        verdict['stable_reason'] += '; saturation not checked (no command recorded)'
    ptp = float(np.ptp(yr)) if yr.size else math.nan
    max_e = float(np.max(np.abs(e))) if finite else math.inf
    out = {
        'rms_error_m': _rms(e) if finite else math.inf,
        'max_abs_error_m': max_e,
        'rma': max_e / ptp if ptp > 0.0 else math.nan,
        'rms_ref_error_m': _rms(er) if finite else math.inf,
        'max_abs_ref_error_m': float(np.max(np.abs(er))) if finite else math.inf,
        'stable': verdict.pop('stable'),
        'stable_reason': verdict.pop('stable_reason'),
        'frequency_hz': frequency_hz,
        'sample_period_s': sample_period_s,
        'steps': steps,
        'window_s': w.duration_s,
        'window_start_s': w.start * sample_period_s,
    }
    out.update(verdict)
    startup = StartupTracker(sample_period_s, period_s, steps)
    startup.update(reference_m - measurement_m)
    out.update(startup.result(out['rms_ref_error_m']))
    if ramp_period_s is not None:
        mask = ramp_mask(w.start, er.size, sample_period_s, ramp_period_s)
        peak = float(np.max(np.abs(er[mask]))) if finite and np.any(mask) else math.inf
        out.update(ramp_metrics(peak if np.any(mask) else math.nan, ptp))
    return out


#: The part of each ramp of a triangle the ramp metrics look at: its central 80 %.
RAMP_CENTRE = 0.8


def ramp_mask(
    start: int, n: int, sample_period_s: float, ramp_period_s: float
) -> NDArray[np.bool_]:
    """Which of the samples start .. start + n - 1 lie in the central ``RAMP_CENTRE`` of a ramp
    of a triangle of period ``ramp_period_s`` (bottom at t = 0, each half period one ramp)."""
    k = np.arange(start, start + n, dtype=np.float64)
    half = np.mod(k * sample_period_s / ramp_period_s, 0.5) * 2.0  # 0..1 along the ramp
    edge = 0.5 * (1.0 - RAMP_CENTRE)
    return np.asarray((half >= edge) & (half <= 1.0 - edge))


def ramp_metrics(peak_m: float, peak_to_peak_m: float) -> dict[str, float]:
    """``ramp_max_abs_ref_error_m``: max |e_r| over the central 80 % of every ramp of a
    triangle in the window (raster scanning uses the ramps; the corners are turned around),
    and ``ramp_max_ref_error_fraction``: that over the reference's peak-to-peak."""
    return {
        'ramp_max_abs_ref_error_m': peak_m,
        'ramp_max_ref_error_fraction': (
            peak_m / peak_to_peak_m if peak_to_peak_m > 0.0 else math.nan
        ),
    }


def plant_input_limits_v(
    plant_limits_v: tuple[float, float], controller_limits_v: tuple[float, float] | None = None
) -> tuple[float, float]:
    """Limits of the input the plant receives: the amplifier's, narrowed by the controller's.

    The command is clipped by the controller (if its limits are given) and then by the
    amplifier's input saturation; whichever limit is tighter is where the loop saturates.
    """
    lo, hi = float(plant_limits_v[0]), float(plant_limits_v[1])
    if controller_limits_v is not None:
        lo = max(lo, float(controller_limits_v[0]))
        hi = min(hi, float(controller_limits_v[1]))
    return lo, hi


def decidable_duration_s(
    duration_s: float, sample_period_s: float, period_s: float | None = None
) -> float:
    """The shortest run of at least ``duration_s`` whose window gives a stability verdict.

    The window (:func:`steady_state_window`) must hold at least
    :data:`~ude_piezo_control.analysis.stability.MIN_BLOCKS` whole blocks (reference periods,
    or 1 ms blocks without a period) and last at least
    :data:`~ude_piezo_control.analysis.stability.MIN_WINDOW_S`; the run is lengthened one
    block at a time until the window rule and the block cut say so.
    """
    from .stability import BLOCK_S, MIN_BLOCKS, MIN_WINDOW_S, cut_window

    ts = float(sample_period_s)
    block_s = period_s if period_s is not None and period_s > 0.0 else BLOCK_S
    need = max(MIN_BLOCKS * block_s, MIN_WINDOW_S)
    steps = max(int(round(float(duration_s) / ts)), int(math.ceil(2.0 * need / ts)))
    step = max(1, int(math.ceil(block_s / ts)))
    for _ in range(1000):
        w = steady_state_window(steps, ts, period_s)
        n = w.stop - w.start
        if cut_window(n, ts, period_s).count >= MIN_BLOCKS and n * ts >= MIN_WINDOW_S * (
            1.0 - 1e-9
        ):
            return steps * ts
        steps += step
    raise ValueError(f'no decidable window found from {steps} steps')  # pragma: no cover
