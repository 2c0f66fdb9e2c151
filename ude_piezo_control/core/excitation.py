"""Open-loop excitation signals for system identification (voltage commands, SI units).

Each signal is a function of time, u(t) = offset + excitation(t), evaluated at the sample times
like a reference (`Reference`), so a run is reproducible sample for sample:

- ``multisine``: ``tones`` sines at frequencies spread logarithmically over
  [``f_min_hz``, ``f_max_hz``], each on the frequency grid of the record (a whole number of
  periods in ``period_s``) so a whole-period analysis has no leakage, with Schroeder phases
  phi_k = -pi k (k - 1) / N for a low crest factor (peak / RMS; `crest_factor` says what it is);
  the sum is scaled so that its peak is ``amplitude_v``;
- ``random_phase``: the same tones with uniformly random phases (``seed``), a different
  realisation per seed (for averaging);
- ``chirp``: a logarithmic sweep from ``f_min_hz`` to ``f_max_hz`` over ``period_s``,
  repeated, of amplitude ``amplitude_v``;
- ``prbs``: a pseudo-random binary sequence (a maximum-length 15-bit LFSR), +-``amplitude_v``,
  held for ``hold_s`` per bit;
- ``sine``: one slow sine of ``frequency_hz`` (the hysteresis loop and its rate dependence).

Ramp-in: over the first ``ramp_in_s`` the whole command is multiplied by a raised cosine
(1 - cos(pi t / ramp_in_s)) / 2, from the stage at rest at 0 V to the signal, which is bit for
bit the same after it. A stage with hysteresis must reach its operating point gradually: a jump
to the offset leaves the play operators wherever the jump froze them (with rate-dependent
thresholds a one-sample jump of 5 V raises every threshold by beta 5 V / T_s, 75 V of piezo
voltage on the default plant), and the "small-signal" response around it is not the one of an
operating point reached by a slow motion. Identification drops the ramp (and one more period).

Bounds (documented assumptions, as for the controller): the command stays within the
amplifier's input limits (offset +- amplitude inside [input_voltage_min_v, input_voltage_max_v])
and inside the stage's nominal travel [travel_min_v, travel_max_v] (the amplifier inputs of
its 0 .. 100 % travel: 0 .. 10 V for the P-753 on an E-505), spanning at most
``max_travel_fraction`` of it (2 amplitude_v <= fraction (travel_max_v - travel_min_v));
frequencies below the Nyquist frequency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ParameterError
from .params import ParameterSet, param

FloatArray = NDArray[np.float64]

SIGNALS = ('multisine', 'random_phase', 'chirp', 'prbs', 'sine')
#: Bits of the PRBS shift register (period 2^15 - 1 bits).
PRBS_BITS = 15


@dataclass(frozen=True)
class ExcitationParameters(ParameterSet):
    """An excitation voltage u(t) = offset_v + excitation(t) (module notes)."""

    signal: str = param('multisine', 'One of: ' + ', '.join(SIGNALS))
    offset_v: float = param(3.0, 'Operating voltage the excitation is added to, V')
    amplitude_v: float = param(
        0.5, 'Peak excitation around the offset, V', minimum=0.0, exclusive_minimum=True
    )
    f_min_hz: float = param(
        50.0, 'Lowest frequency (multisine, chirp), Hz', minimum=0.0, exclusive_minimum=True
    )
    f_max_hz: float = param(
        10000.0, 'Highest frequency (multisine, chirp), Hz', minimum=0.0, exclusive_minimum=True
    )
    tones: int = param(60, 'Number of sines of a multisine', minimum=1, maximum=10000)
    period_s: float = param(
        0.02,
        'Period of a multisine (its frequency grid is 1 / period_s) and of a chirp sweep, s',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=100.0,
    )
    frequency_hz: float = param(
        10.0, 'Frequency of the slow sine, Hz', minimum=0.0, exclusive_minimum=True
    )
    hold_s: float = param(
        2.0e-5, 'Duration of one PRBS bit, s', minimum=0.0, exclusive_minimum=True
    )
    seed: int = param(0, 'Seed of the random phases', minimum=0)
    sample_period_s: float = param(
        1.0e-5, 'Sample period, s', minimum=0.0, exclusive_minimum=True, maximum=1.0e-2
    )
    input_voltage_min_v: float = param(-2.0, "The amplifier's lowest input, V")
    input_voltage_max_v: float = param(12.0, "The amplifier's highest input, V")
    ramp_in_s: float = param(
        0.01,
        'Raised-cosine ramp of the whole command from 0 V at the start, s (0: none)',
        minimum=0.0,
        maximum=100.0,
    )
    travel_min_v: float = param(
        0.0, "Amplifier input at 0 % of the stage's nominal travel, V (P-753/E-505: 0)"
    )
    travel_max_v: float = param(
        10.0, "Amplifier input at 100 % of the stage's nominal travel, V (P-753/E-505: 10)"
    )
    max_travel_fraction: float = param(
        0.9,
        'Largest share of the nominal travel the excitation spans (2 amplitude_v)',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0,
    )

    def __post_init__(self) -> None:
        self._validate_specs()
        if self.signal not in SIGNALS:
            raise ParameterError('signal', self.signal, 'must be one of ' + ', '.join(SIGNALS))
        lo, hi = self.offset_v - self.amplitude_v, self.offset_v + self.amplitude_v
        if lo < self.input_voltage_min_v or hi > self.input_voltage_max_v:
            raise ParameterError(
                'amplitude_v',
                self.amplitude_v,
                f'offset_v +- amplitude_v = {lo:g}..{hi:g} V must lie within the amplifier '
                f'input {self.input_voltage_min_v:g}..{self.input_voltage_max_v:g} V',
            )
        if not self.travel_min_v < self.travel_max_v:
            raise ParameterError(
                'travel_min_v', self.travel_min_v, f'must be < travel_max_v = {self.travel_max_v}'
            )
        if lo < self.travel_min_v or hi > self.travel_max_v:
            raise ParameterError(
                'offset_v',
                self.offset_v,
                f'offset_v +- amplitude_v = {lo:g}..{hi:g} V must lie within the nominal travel '
                f'{self.travel_min_v:g}..{self.travel_max_v:g} V',
            )
        span = self.max_travel_fraction * (self.travel_max_v - self.travel_min_v)
        if 2.0 * self.amplitude_v > span * (1.0 + 1e-12):
            raise ParameterError(
                'amplitude_v',
                self.amplitude_v,
                f'2 amplitude_v = {2.0 * self.amplitude_v:g} V exceeds max_travel_fraction '
                f'{self.max_travel_fraction:g} of the nominal travel ({span:g} V)',
            )
        nyquist = 0.5 / self.sample_period_s
        for name in ('f_max_hz', 'frequency_hz'):
            if getattr(self, name) >= nyquist:
                raise ParameterError(
                    name, getattr(self, name), f'must be below Nyquist ({nyquist:g} Hz)'
                )
        if self.signal in ('multisine', 'random_phase', 'chirp') and not (
            self.f_min_hz < self.f_max_hz
        ):
            raise ParameterError(
                'f_min_hz', self.f_min_hz, f'must be < f_max_hz = {self.f_max_hz}'
            )

    def build(self) -> 'Excitation':
        """The signal as a function of time."""
        return Excitation(self)


def tone_frequencies_hz(p: ExcitationParameters) -> FloatArray:
    """The multisine's tones: log-spaced over [f_min, f_max], on the 1 / period_s grid, unique."""
    df = 1.0 / p.period_s
    raw = np.geomspace(p.f_min_hz, p.f_max_hz, p.tones)
    lines = np.unique(np.maximum(1, np.round(raw / df)).astype(np.int64))
    return lines.astype(np.float64) * df


class Excitation:
    """u(t) of an `ExcitationParameters` (module notes); call with times in seconds."""

    def __init__(self, params: ExcitationParameters) -> None:
        self.params = p = params
        self.frequencies_hz = np.zeros(0)
        self._phases = np.zeros(0)
        self._scale = 1.0
        if p.signal in ('multisine', 'random_phase'):
            f = tone_frequencies_hz(p)
            n = f.size
            if p.signal == 'multisine':
                k = np.arange(1, n + 1, dtype=np.float64)
                ph = -math.pi * k * (k - 1.0) / n
            else:
                ph = np.random.default_rng(p.seed).uniform(0.0, 2.0 * math.pi, n)
            self.frequencies_hz, self._phases = f, ph
            # Scale on one whole period sampled finely: its peak becomes amplitude_v.
            t = np.arange(0.0, p.period_s, min(p.sample_period_s, 0.1 / f[-1]))
            self._scale = p.amplitude_v / float(np.max(np.abs(self._sum(t))))
        elif p.signal == 'prbs':
            self._bits = _max_length_sequence(PRBS_BITS)

    def _sum(self, t: FloatArray) -> FloatArray:
        w = 2.0 * math.pi * self.frequencies_hz
        out: FloatArray = np.sin(np.multiply.outer(t, w) + self._phases).sum(axis=-1)
        return out

    def __call__(self, t: ArrayLike) -> FloatArray:
        p = self.params
        tt = np.asarray(t, dtype=np.float64)
        if p.signal in ('multisine', 'random_phase'):
            x = self._scale * self._sum(tt)
        elif p.signal == 'chirp':
            x = p.amplitude_v * _log_chirp(tt % p.period_s, p.f_min_hz, p.f_max_hz, p.period_s)
        elif p.signal == 'prbs':
            i = np.floor(tt / p.hold_s + 1e-9).astype(np.int64) % self._bits.size
            x = p.amplitude_v * (2.0 * self._bits[i].astype(np.float64) - 1.0)
        else:
            x = p.amplitude_v * np.sin(2.0 * math.pi * p.frequency_hz * tt)
        u = np.asarray(p.offset_v + x, dtype=np.float64)
        if p.ramp_in_s > 0.0:
            early = tt < p.ramp_in_s
            if np.any(early):
                s = 0.5 * (1.0 - np.cos(math.pi * np.clip(tt, 0.0, p.ramp_in_s) / p.ramp_in_s))
                u = np.where(early, s * u, u)
        return u

    def crest_factor(self) -> float:
        """Peak / RMS of the excitation (without the offset) over one period of the signal."""
        p = self.params
        span = {'prbs': p.hold_s * self._bits.size if p.signal == 'prbs' else 0.0}.get(
            p.signal, p.period_s if p.signal != 'sine' else 1.0 / p.frequency_hz
        )
        t = np.arange(0.0, span, p.sample_period_s) + p.ramp_in_s
        x = self(t) - p.offset_v
        return float(np.max(np.abs(x)) / math.sqrt(float(np.mean(x * x))))


def identification_runs(sample_period_s: float) -> list[tuple[str, ExcitationParameters, float]]:
    """The standard identification runs: (name, excitation, duration in s), in the order
    ``ude-piezo identify`` takes them (README "Your own stage"; issue 16's proof on the
    presets uses them).

    - ``multisine``: +-0.1 V around 5 V, 50 .. 8000 Hz, 60 tones on a 50 Hz grid, 0.1 s (after
      the 10 ms ramp and one transient period, 3 whole periods are averaged). +-0.1 V keeps
      the command's reversals below twice the default stage's lowest nonzero threshold
      (0.3 V at the amplifier input), so the hysteresis acts as a local gain; 8 kHz is 2.3 x
      the highest preset resonance (3480 Hz), enough for the damping, and a 15 kHz band
      measured larger gain errors (1.2 .. 1.7 % instead of 0.6 .. 0.9 %) from the
      rate-dependent hysteresis at the fastest tones;
    - ``sine_20hz``, ``sine_100hz``: 0.5 .. 9.5 V (90 % of the travel) at 20 and 100 Hz, for
      the PI weights and, from the two rates, the rate coefficient;
    - ``sine_50hz_held_out``: 1 .. 7 V at 50 Hz, a loop of another amplitude and rate, held out.
    """
    ts = float(sample_period_s)
    return [
        (
            'multisine',
            ExcitationParameters(
                offset_v=5.0,
                amplitude_v=0.1,
                f_min_hz=50.0,
                f_max_hz=8000.0,
                tones=60,
                period_s=0.02,
                sample_period_s=ts,
            ),
            0.1,
        ),
        (
            'sine_20hz',
            ExcitationParameters(
                signal='sine', offset_v=5.0, amplitude_v=4.5, frequency_hz=20.0, sample_period_s=ts
            ),
            0.085,
        ),
        (
            'sine_100hz',
            ExcitationParameters(
                signal='sine',
                offset_v=5.0,
                amplitude_v=4.5,
                frequency_hz=100.0,
                sample_period_s=ts,
            ),
            0.03,
        ),
        (
            'sine_50hz_held_out',
            ExcitationParameters(
                signal='sine', offset_v=4.0, amplitude_v=3.0, frequency_hz=50.0, sample_period_s=ts
            ),
            0.05,
        ),
    ]


def open_loop_run(
    plant: Any, excitation: ExcitationParameters, duration_s: float
) -> tuple[FloatArray, FloatArray]:
    """(u, y) of the excitation driving a plant open loop, offline: what ``ude-piezo excite``
    records in lockstep (u_k = u(k T_s), y_k the measurement read before u_k), sample for
    sample (test/graph/test_excite.py checks the two are equal).

    ``plant``: `~ude_piezo_control.core.plant.PlantParameters` at the excitation's sample
    period.
    """
    from .plant import Plant
    from .simulate import step_count

    if abs(plant.sample_period_s - excitation.sample_period_s) > 1e-15:
        raise ParameterError(
            'sample_period_s',
            excitation.sample_period_s,
            f"must equal the plant's {plant.sample_period_s!r}",
        )
    n = step_count(duration_s, excitation.sample_period_s)
    u = excitation.build()(np.arange(n) * excitation.sample_period_s)
    stage = Plant(plant.model())
    y = np.empty(n)
    for k, uk in enumerate(u.tolist()):
        y[k] = stage.measurement
        stage.step(uk)
    return u, y


def _log_chirp(t: FloatArray, f0: float, f1: float, span: float) -> FloatArray:
    k = math.log(f1 / f0) / span
    return np.sin(2.0 * math.pi * f0 * (np.expm1(k * t)) / k)


def _max_length_sequence(bits: int) -> NDArray[np.int64]:
    """One period (2^bits - 1) of a maximum-length sequence of a Fibonacci LFSR (0/1)."""
    taps = {15: (15, 14)}[bits]  # x^15 + x^14 + 1 is primitive
    state = (1 << bits) - 1
    n = (1 << bits) - 1
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = state & 1
        fb = ((state >> (bits - taps[0])) ^ (state >> (bits - taps[1]))) & 1
        state = (state >> 1) | (fb << (bits - 1))
    return out
