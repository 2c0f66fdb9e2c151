"""Reference trajectories y_r(t) as pure functions of time (metres, seconds).

Every reference is a frozen object called with a time or an array of times; the same call serves
the offline simulator (whole arrays) and the reference node (one sample at a time).

Bounds of :class:`ReferenceParameters` (assumptions, enforced at start and at run time):
frequencies 1 mHz .. 1 MHz; amplitudes, offsets and the travel within +-1 mm (no piezo
nanopositioner travels more); every amplitude at most the travel travel_max_m - travel_min_m,
and a multisine's amplitudes at most the travel together (beyond it the reference would be
clipped most of the time, which is not a trajectory); phase within one turn either way;
times (step, chirp) at most 1e6 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ParameterError
from .params import ParameterSet, param

FloatArray = NDArray[np.float64]


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ParameterError(name, value, 'must be > 0')


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ParameterError(name, value, 'must be finite')


@dataclass(frozen=True)
class Sine:
    """The paper's reference y_r = offset + A sin(w t + phase), w = 2 pi f (Section IV.B).

    With the defaults (offset 1 um, A 1 um, phase -pi/2) it is 1 + sin(w t - pi/2) um.
    """

    frequency_hz: float
    amplitude_m: float = 1.0e-6
    offset_m: float = 1.0e-6
    phase_rad: float = -math.pi / 2.0

    def __post_init__(self) -> None:
        _positive('frequency_hz', self.frequency_hz)
        for name in ('amplitude_m', 'offset_m', 'phase_rad'):
            _finite(name, getattr(self, name))

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        w = 2.0 * math.pi * self.frequency_hz
        if t.ndim == 0:
            return self.offset_m + self.amplitude_m * np.sin(w * t + self.phase_rad)
        # offset + A sin(w t + phase), in place on one buffer: the same operations in the same
        # order, so the same bits, without four temporaries per block of the offline loop.
        x: FloatArray = np.multiply(w, t)
        x += self.phase_rad
        np.sin(x, out=x)
        x *= self.amplitude_m
        x += self.offset_m
        return x

    def sample_into(self, k0: int, sample_period_s: float, out: FloatArray) -> None:
        """out[i] = y_r((k0 + i) T_s) in place: the floats of ``self(np.arange(k0, k0 + n) *
        sample_period_s)`` (the same operations), without the time array and the
        temporaries."""
        from .kernel import sine_argument

        w = 2.0 * math.pi * self.frequency_hz
        sine_argument(int(k0), float(sample_period_s), w, float(self.phase_rad), out)
        np.sin(out, out=out)
        out *= self.amplitude_m
        out += self.offset_m

    @property
    def period_s(self) -> float | None:
        """The period, for choosing whole-period analysis windows."""
        return 1.0 / self.frequency_hz


@dataclass(frozen=True)
class Step:
    """A step from ``offset_m`` to ``offset_m + amplitude_m`` at ``time_s``."""

    amplitude_m: float = 1.0e-6
    offset_m: float = 0.0
    time_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ('amplitude_m', 'offset_m', 'time_s'):
            _finite(name, getattr(self, name))

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        return np.where(t >= self.time_s, self.offset_m + self.amplitude_m, self.offset_m).astype(
            np.float64
        )

    @property
    def period_s(self) -> float | None:
        """Not periodic."""
        return None


@dataclass(frozen=True)
class Triangle:
    """A symmetric triangle wave between ``offset_m`` and ``offset_m + 2 amplitude_m``.

    It starts at the bottom at t = 0 (like the paper's sine).
    """

    frequency_hz: float
    amplitude_m: float = 1.0e-6
    offset_m: float = 0.0

    def __post_init__(self) -> None:
        _positive('frequency_hz', self.frequency_hz)
        _finite('amplitude_m', self.amplitude_m)
        _finite('offset_m', self.offset_m)

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        phase = np.mod(t * self.frequency_hz, 1.0)
        tri = 1.0 - np.abs(1.0 - 2.0 * phase)  # 0 -> 1 -> 0 over one period
        return self.offset_m + 2.0 * self.amplitude_m * tri

    @property
    def period_s(self) -> float | None:
        """The period."""
        return 1.0 / self.frequency_hz


@dataclass(frozen=True)
class Multisine:
    """offset + sum_i A_i sin(2 pi f_i t + phi_i)."""

    frequencies_hz: tuple[float, ...]
    amplitudes_m: tuple[float, ...]
    phases_rad: tuple[float, ...] = ()
    offset_m: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'frequencies_hz', tuple(float(x) for x in self.frequencies_hz))
        object.__setattr__(self, 'amplitudes_m', tuple(float(x) for x in self.amplitudes_m))
        phases = tuple(float(x) for x in self.phases_rad) or (0.0,) * len(self.frequencies_hz)
        object.__setattr__(self, 'phases_rad', phases)
        if not self.frequencies_hz:
            raise ParameterError('frequencies_hz', [], 'needs at least one frequency')
        for i, f in enumerate(self.frequencies_hz):
            _positive(f'frequencies_hz[{i}]', f)
        for name in ('amplitudes_m', 'phases_rad'):
            if len(getattr(self, name)) != len(self.frequencies_hz):
                raise ParameterError(
                    name,
                    list(getattr(self, name)),
                    f'needs one value per frequency ({len(self.frequencies_hz)})',
                )
        _finite('offset_m', self.offset_m)

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        out = np.full(t.shape, self.offset_m, dtype=np.float64)
        for f, a, ph in zip(self.frequencies_hz, self.amplitudes_m, self.phases_rad):
            out = out + a * np.sin(2.0 * math.pi * f * t + ph)
        return out

    @property
    def period_s(self) -> float | None:
        """Period of the lowest frequency (whole periods of every tone only if harmonic)."""
        return 1.0 / min(self.frequencies_hz)


@dataclass(frozen=True)
class Chirp:
    """A linear chirp offset + A sin(phi(t)), f(t) = f0 + (f1 - f0) t / T for 0 <= t <= T.

    After T the frequency stays at f1 (the phase continues).
    """

    start_hz: float
    stop_hz: float
    duration_s: float
    amplitude_m: float = 1.0e-6
    offset_m: float = 1.0e-6

    def __post_init__(self) -> None:
        _positive('start_hz', self.start_hz)
        _positive('stop_hz', self.stop_hz)
        _positive('duration_s', self.duration_s)
        _finite('amplitude_m', self.amplitude_m)
        _finite('offset_m', self.offset_m)

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        big_t = self.duration_s
        rate = (self.stop_hz - self.start_hz) / big_t
        tc = np.minimum(t, big_t)
        phase = (
            2.0 * math.pi * (self.start_hz * tc + 0.5 * rate * tc * tc + self.stop_hz * (t - tc))
        )
        return np.asarray(self.offset_m + self.amplitude_m * np.sin(phase), dtype=np.float64)

    @property
    def period_s(self) -> float | None:
        """Not periodic."""
        return None


@dataclass(frozen=True)
class Sampled:
    """Samples (t_i, y_i) linearly interpolated; held constant outside [t_0, t_end]."""

    times_s: tuple[float, ...]
    values_m: tuple[float, ...]

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=np.float64)
        y = np.asarray(self.values_m, dtype=np.float64)
        if t.ndim != 1 or t.size < 1 or t.shape != y.shape:
            raise ParameterError(
                'values_m',
                f'{y.size} values',
                f'needs one value per time ({t.size}), at least one',
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            raise ParameterError('times_s', 'non-finite sample', 'samples must be finite')
        bad = np.nonzero(np.diff(t) <= 0.0)[0]
        if bad.size:
            i = int(bad[0]) + 1
            raise ParameterError(
                f'times_s[{i}]',
                float(t[i]),
                f'must be > times_s[{i - 1}] = {float(t[i - 1])} (increasing)',
            )
        object.__setattr__(self, '_t', t)
        object.__setattr__(self, '_y', y)

    def __call__(self, t: ArrayLike) -> FloatArray:
        return np.interp(
            np.asarray(t, dtype=np.float64),
            self._t,  # type: ignore[attr-defined]
            self._y,  # type: ignore[attr-defined]
        ).astype(np.float64)

    @property
    def period_s(self) -> float | None:
        """Not periodic."""
        return None


@dataclass(frozen=True)
class Clipped:
    """Another reference limited to the stage's travel [low_m, high_m]."""

    inner: 'Reference'
    low_m: float
    high_m: float

    def __call__(self, t: ArrayLike) -> FloatArray:
        x = np.asarray(self.inner(t), dtype=np.float64)
        return np.clip(x, self.low_m, self.high_m, out=x if x.ndim else None)

    def sample_into(self, k0: int, sample_period_s: float, out: FloatArray) -> None:
        """out[i] = y_r((k0 + i) T_s) in place (:func:`sample_into` of the inner reference,
        then clipped)."""
        sample_into(self.inner, k0, sample_period_s, out)
        np.clip(out, self.low_m, self.high_m, out=out)

    def exceeds(self, t: ArrayLike) -> bool:
        """Whether the unclipped reference leaves the travel at any of the times ``t``."""
        raw = self.inner(t)
        return bool(np.any(raw < self.low_m) or np.any(raw > self.high_m))

    @property
    def period_s(self) -> float | None:
        """The inner reference's period."""
        return self.inner.period_s


@dataclass(frozen=True)
class RampIn:
    """A soft start of another reference: y_r(t) w(t), w = (1 - cos(pi t / T)) / 2 for
    0 <= t < T and 1 from T on (the reference itself, bit for bit).

    The stage starts at rest at 0 m while the paper's sine starts at 0 m with zero slope but
    full curvature; ramping the whole reference in over a few periods (``ramp_in_s`` = T)
    keeps the controller's start-up transient small. Start-up errors are measured against
    this ramped reference, and the ramp's length counts in the settling time.
    """

    inner: 'Reference'
    duration_s: float

    def __call__(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        x = np.asarray(self.inner(t), dtype=np.float64)
        if t.ndim == 0:
            if t < self.duration_s:
                return x * (0.5 - 0.5 * np.cos(math.pi * t / self.duration_s))
            return x
        ramp = t < self.duration_s
        if np.any(ramp):
            x = np.array(x, dtype=np.float64)  # not the inner reference's own buffer
            x[ramp] *= 0.5 - 0.5 * np.cos(math.pi * t[ramp] / self.duration_s)
        return x

    @property
    def period_s(self) -> float | None:
        """The inner reference's period."""
        return self.inner.period_s


Reference = Sine | Step | Triangle | Multisine | Chirp | Sampled | Clipped | RampIn


def sample_into(
    reference: Callable[[FloatArray], Any], k0: int, sample_period_s: float, out: FloatArray
) -> None:
    """out[i] = y_r((k0 + i) T_s) for i = 0 .. out.size - 1: the floats of
    ``reference(np.arange(k0, k0 + out.size, dtype=np.float64) * sample_period_s)``.

    A reference with a ``sample_into`` method (:class:`Sine`, :class:`Clipped`) computes them
    in place with the same operations; any other is called on the times.
    """
    fill = getattr(reference, 'sample_into', None)
    if fill is not None:
        fill(k0, sample_period_s, out)
        return
    t = np.arange(k0, k0 + out.size, dtype=np.float64) * sample_period_s
    out[:] = reference(t)


WAVEFORMS = ('sine', 'step', 'triangle', 'multisine', 'chirp', 'samples')
#: Bounds of ReferenceParameters (module notes).
FREQUENCY_MIN_HZ, FREQUENCY_MAX_HZ = 1.0e-3, 1.0e6
LENGTH_BOUND_M = 1.0e-3
TIME_MAX_S = 1.0e6


@dataclass(frozen=True)
class ReferenceParameters(ParameterSet):
    """Parameters of the reference generator (node ``reference_generator``)."""

    sample_period_s: float = param(
        1.0e-5,
        'Sample period of the reference in seconds',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e-2,
        read_only=True,
    )
    waveform: str = param('sine', 'Reference shape', choices=WAVEFORMS)
    frequency_hz: float = param(
        1100.0,
        'Frequency of sine/triangle; chirp start, Hz',
        minimum=FREQUENCY_MIN_HZ,
        maximum=FREQUENCY_MAX_HZ,
    )
    amplitude_m: float = param(
        1.0e-6,
        'Amplitude in metres (|A| at most the travel)',
        minimum=-LENGTH_BOUND_M,
        maximum=LENGTH_BOUND_M,
    )
    offset_m: float = param(
        1.0e-6, 'Offset in metres', minimum=-LENGTH_BOUND_M, maximum=LENGTH_BOUND_M
    )
    phase_rad: float = param(
        -math.pi / 2.0,
        'Phase of the sine in radians',
        minimum=-2.0 * math.pi,
        maximum=2.0 * math.pi,
    )
    step_time_s: float = param(0.0, 'Time of the step, s', minimum=0.0, maximum=TIME_MAX_S)
    chirp_stop_hz: float = param(
        2000.0,
        'Final frequency of the chirp, Hz',
        minimum=FREQUENCY_MIN_HZ,
        maximum=FREQUENCY_MAX_HZ,
    )
    chirp_duration_s: float = param(
        0.5, 'Sweep time of the chirp, s', minimum=0.0, exclusive_minimum=True, maximum=TIME_MAX_S
    )
    multisine_frequencies_hz: tuple[float, ...] = param(
        (100.0, 300.0),
        'Frequencies of the multisine, Hz',
        minimum=FREQUENCY_MIN_HZ,
        maximum=FREQUENCY_MAX_HZ,
    )
    multisine_amplitudes_m: tuple[float, ...] = param(
        (1.0e-6, 0.2e-6),
        'Amplitudes of the multisine, m (sum of |A_i| at most the travel)',
        minimum=-LENGTH_BOUND_M,
        maximum=LENGTH_BOUND_M,
    )
    samples_file: str = param('', 'CSV file of (time_s, reference_m) rows for waveform samples')
    ramp_in_s: float = param(
        0.0,
        'Soft start: the reference is ramped in by (1 - cos(pi t / T)) / 2 over this time T, '
        's (0: none)',
        minimum=0.0,
        maximum=TIME_MAX_S,
    )
    travel_min_m: float = param(
        0.0,
        'Lower end of the stage travel: the reference is clipped to it, m',
        minimum=-LENGTH_BOUND_M,
        maximum=LENGTH_BOUND_M,
    )
    travel_max_m: float = param(
        38.0e-6,
        'Upper end of the stage travel (P-753: 38 um): the reference is clipped to it, m',
        minimum=-LENGTH_BOUND_M,
        maximum=LENGTH_BOUND_M,
    )

    def __post_init__(self) -> None:
        self._validate_specs()
        if self.waveform == 'samples' and not self.samples_file:
            raise ParameterError('samples_file', '', 'must be given when waveform is samples')
        if self.travel_min_m >= self.travel_max_m:
            raise ParameterError(
                'travel_min_m', self.travel_min_m, f'must be < travel_max_m = {self.travel_max_m}'
            )
        travel = self.travel_max_m - self.travel_min_m
        if abs(self.amplitude_m) > travel:
            raise ParameterError(
                'amplitude_m',
                self.amplitude_m,
                f'|amplitude_m| must be <= the travel {travel!r} m (travel_max_m - travel_min_m)',
            )
        if sum(abs(a) for a in self.multisine_amplitudes_m) > travel:
            raise ParameterError(
                'multisine_amplitudes_m',
                list(self.multisine_amplitudes_m),
                f'the sum of |amplitudes| must be <= the travel {travel!r} m',
            )

    def build(self, load_samples: Callable[[str], Sampled] | None = None) -> Reference:
        """The reference these parameters describe, clipped to the travel."""
        return Clipped(self.build_unclipped(load_samples), self.travel_min_m, self.travel_max_m)

    def build_unclipped(self, load_samples: Callable[[str], Sampled] | None = None) -> Reference:
        """The reference these parameters describe (``load_samples`` reads a CSV file)."""
        shape = self._shape(load_samples)
        return RampIn(shape, self.ramp_in_s) if self.ramp_in_s > 0.0 else shape

    def _shape(self, load_samples: Callable[[str], Sampled] | None) -> Reference:
        w = self.waveform
        if w == 'sine':
            return Sine(self.frequency_hz, self.amplitude_m, self.offset_m, self.phase_rad)
        if w == 'step':
            return Step(self.amplitude_m, self.offset_m, self.step_time_s)
        if w == 'triangle':
            return Triangle(self.frequency_hz, self.amplitude_m, self.offset_m)
        if w == 'multisine':
            return Multisine(
                self.multisine_frequencies_hz, self.multisine_amplitudes_m, (), self.offset_m
            )
        if w == 'chirp':
            return Chirp(
                self.frequency_hz,
                self.chirp_stop_hz,
                self.chirp_duration_s,
                self.amplitude_m,
                self.offset_m,
            )
        if load_samples is None:
            raise ParameterError(
                'samples_file', self.samples_file, 'cannot be read here (no loader given)'
            )
        return load_samples(self.samples_file)


def sampled_from_rows(rows: Sequence[Sequence[float]]) -> Sampled:
    """Build a :class:`Sampled` reference from (time, value) rows."""
    return Sampled(tuple(float(r[0]) for r in rows), tuple(float(r[1]) for r in rows))


def describe(ref: Reference) -> Mapping[str, Any]:
    """A small dict describing a reference (for reports)."""
    return {
        'type': type(ref).__name__.lower(),
        **{k: v for k, v in vars(ref).items() if not k.startswith('_')},
    }


class SignalSamples:
    """A signal of time by sample index, s_k = s(k T_s) (a reference r_k = y_r(k T_s), an
    excitation voltage u_k), evaluated in blocks of ``block`` samples exactly as
    :class:`~ude_piezo_control.core.simulate.ClosedLoop` evaluates its chunks (the same
    expression on t = k T_s), so a node that asks for r_k gets the offline run's value.

    ``on_block(t)`` (optional) sees the times of every block it computes (the reference node
    checks them against the travel).
    """

    def __init__(
        self,
        reference: Callable[[FloatArray], Any],
        sample_period_s: float,
        block: int = 1024,
        on_block: Callable[[FloatArray], None] | None = None,
    ) -> None:
        self.reference = reference
        self.sample_period_s = float(sample_period_s)
        self.block = int(block)
        self.on_block = on_block
        self._start: int | None = None
        self._values: list[float] = []

    def value_at(self, k: int) -> float:
        """s_k (computing the block that starts at k if k is outside the current one)."""
        start = self._start
        if start is not None and 0 <= k - start < self.block:
            return self._values[k - start]
        t = np.arange(k, k + self.block, dtype=np.float64) * self.sample_period_s
        values = np.asarray(self.reference(t), dtype=np.float64)
        if self.on_block is not None:
            self.on_block(t)
        self._start = k
        self._values = values.tolist()  # Python floats: fast to index
        return self._values[0]
