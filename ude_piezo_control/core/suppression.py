"""Harmonic suppression for the UDE: a UDE-aware inverse feedforward and learning from the period.

After the trajectory path (``reference_path = trajectory``) the UDE's residual error is the odd
harmonics of the hysteresis (3f, 5f, ...): beyond the internal model (the tuner's margins keep
its resonators at f, and at 3f, 5f only well below the resonance), and at 1100 Hz past the
feedback's bandwidth. Two optional parts, both from the controller's *design model*
(:mod:`~ude_piezo_control.core.design_model`), never from the plant, added to the UDE command
as the contract's feedforward f_k (:mod:`~ude_piezo_control.core.controller`):

**Feedforward** (``harmonic_suppression.feedforward``). The inverse of the design model's
stage applied to the reference a little ahead:

    f_k = H^-1[h_d](k) / G - (y_m' + a y_m)_k / b,
    h_d(t) = r(t + d T_s) + (2 zeta / w_n) r'(t + d T_s) + r''(t + d T_s) / w_n^2

- h_d inverts the resonance w_n^2 / (s^2 + 2 zeta w_n s + w_n^2) (dynamic inversion), H^-1 the
  rate-independent Prandtl-Ishlinskii model (:class:`~ude_piezo_control.core.inverse_pi.
  InversePIModel`), G the amplifier gain. The derivatives are central differences of the
  reference m = ``feedforward_difference_samples`` samples apart (exact for a ramp). On a
  triangle the corner then becomes a pulse of 2m samples instead of an impulse of one: with
  m = 1 the command jumps 0.62 V in one sample at 500 Hz, past the controller node's slew
  watchdog (0.1 V), with the default m = 6 by 0.026 V, and the ramps are tracked as well
  (max |e_r| on the central 80 %: 0.12 % of p-p); on sines m = 6 costs nothing measurable
  (1100 Hz: 0.571 nm either way). m = 3 and 4 rang the resonance (2.9 kHz, 34 samples a period)
  and left 0.9-1.3 %.
- d = ``feedforward_lookahead_samples``, 2 by default: the DAC delay, the hold and the
  sampled resonance. Measured with the learning on (default plant, 0.5 s): on sines d = 2 is as
  good as the 1.5 a half-sample hold suggests (1100 Hz: 0.57 against 0.59 nm RMS e_r) and
  starts better (3.7 against 11.7 nm); on triangles a fractional d splits each corner's impulse
  over two samples, rings the resonance where the learning is weakest and stalls at 57 nm RMS
  at 500 Hz (d = 1 or 2: 2 nm).
- The second term is "UDE-aware": the feedforward takes the place of the UDE's own model
  feedforward (y_m' + a y_m)/b = ((a - a_m) y_m + b_m rt)/b, which the UDE's command
  already contains; added naively, the two would both drive the stage and the UDE's
  estimator would have to cancel the surplus (the start-up error doubles). It enters the
  compiled step as the coefficients (c_ym, c_rt) = ((a_m - a) / b, -b_m / b) of the contract.
  Its estimator never sees f_k as a known input: what the model gets wrong is a disturbance
  the UDE absorbs.
- It needs r ahead of time: offline the run's reference; over ROS the controller node's
  ``reference_ahead.*`` definition (lockstep). Without one (wall-clock mode, a node started
  without the definition, a re-arm, a reference that left the definition) the feedforward is
  off *and so is the subtraction* (the UDE keeps its own model feedforward) and only the
  learning acts.

**Learning** (``harmonic_suppression.learning``): iterative learning on the periodic
reference, in blocks of B samples covering whole periods of f0 = ``internal_model_frequency_hz``
(B = round(P / (f0 T_s)) for the fewest periods P, at least one, lasting ``learning_block_s``
and 1.5 time constants of the slowest mode of the design model's loop near a learned harmonic,
:func:`slowest_learned_mode_s`: the update assumes each block's error is the settled response
to its command; with the tuned designs that is one period, the fastest to converge):

- after each block, the tracking error e_r = r - y is fitted by least squares with the harmonics
  n f0 (n = 1, 2, ...) below Nyquist and a constant, E_n its phasor at the absolute time
  t_k = k T_s;
- for each learned harmonic the learned command U_n <- Q_n (U_n + L E_n / PS_n), with PS_n the
  design model's closed-loop response from an added command to the position at n f0
  (:func:`command_response`), L = ``learning_gain``, and Q_n = 1 / (1 + (n f0 / f_c)^8), the
  gain of a zero-phase 4th-order Butterworth low-pass at f_c = ``learning_cutoff_hz``;
- the next block's learned command is sum_n Re(U_n exp(j n w0 t_k)).

Learned harmonics: n f0 <= ``learning_cutoff_hz`` x 1.5, except the internal-model harmonics
(the UDE's resonators already hold e = 0 there and PS_n = 0). Convergence condition, per
learned harmonic, on the true plant's response PS*_n (:func:`learning_contraction`):

    |Q_n (1 - L_n PS*_n / PS_n)| < 1.

The learning is designed robust (:func:`learning_design`): per harmonic, a gain L_n (L down to
L/16, turned by up to 80 degrees) and Q_n that contract on all nine plants of the tuner's
robustness set around the design model (damping x 1/3, 1, 4/3; resonance x 0.8, 1, 1.2), Q_n
lowered where even the best gain does not reach ``CONTRACTION_MAX`` (near the resonance, where
the set's phases spread over almost 180 degrees: a partial correction instead of divergence),
the candidate leaving the least error at the design model's fixed point chosen.
``ude-piezo design`` reports the worst contraction.
On the nominal plant the error at a harmonic shrinks by about (1 - L) per block.

Reset and re-learn: the learned command starts at zero, and is set back to zero (and learns
again) by the controller's reset (a trip, a re-arm), by any change of the controller's
parameters, and by the guard: a block whose relative error (RMS e_r over the RMS of r about
its mean, at least ``learning_reset_floor_m``) exceeds ``learning_reset_ratio`` times the
smallest since the last reset, with an
RMS e_r above ``learning_reset_floor_m``, means the reference has changed (frequency,
waveform) or the learning is wrong: it starts again from zero. An amplitude change alone
scales error and reference together and is learned on from where the learning stands. A
block with a sample missing (the node held the command) is not learned from.

Offline and over ROS the same object computes the same floats: the block's feedforward in
one vectorised call, the update from the block's errors (:class:`HarmonicSuppression`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .design_model import check_design_model, static_gain_range_m_per_v
from .errors import ParameterError
from .params import param

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

SECTION = 'harmonic_suppression'
#: Learned harmonics reach up to this many times the learning cutoff (Q = 0.04 there).
LEARN_UP_TO = 1.5
#: Most harmonics fitted per block (the fit's columns: 2 per harmonic and a constant); below
#: 50 Hz (at 10 kHz cut-off) the learning stops short of 1.5 f_c.
MAX_FIT_HARMONICS = 200


def _field(default: Any, text: str, **kwargs: Any) -> Any:
    return param(default, text + ' [harmonic suppression]', section=SECTION, **kwargs)


@dataclass(frozen=True)
class SuppressionFields:
    """The harmonic suppression's parameters (``harmonic_suppression.<field>``; module notes).

    Inherited by the UDE's parameter set; both parts are off by default (the paper's loop).
    """

    feedforward: bool = _field(
        False,
        "UDE-aware inverse feedforward of the design model's stage (hysteresis and resonance) "
        'from the reference feedforward_lookahead_samples ahead',
    )
    feedforward_lookahead_samples: float = _field(
        2.0,
        'd: the feedforward inverts the reference d samples ahead (a whole number keeps a '
        "triangle's corner on one sample)",
        minimum=0.0,
        maximum=100.0,
    )
    feedforward_difference_samples: int = _field(
        6,
        "m: the feedforward's derivatives are central differences of the reference m samples "
        "apart (a triangle's corner spreads over 2m samples, its peak 1/m as high)",
        minimum=1,
        maximum=50,
    )
    learning: bool = _field(
        False,
        'Learn the periodic error: an added command at the harmonics of '
        'internal_model_frequency_hz, updated block by block',
    )
    learning_gain: float = _field(
        0.5,
        'L of the update U <- Q (U + L E / PS) (0 < L <= 1)',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0,
    )
    learning_cutoff_hz: float = _field(
        10000.0,
        'f_c of the zero-phase 4th-order low-pass Q of the learning, Hz',
        minimum=1.0,
        maximum=1.0e6,
    )
    learning_block_s: float = _field(
        0.0,
        'Shortest block of whole reference periods the learning updates after, s (0: one '
        'period, the fastest)',
        minimum=0.0,
        maximum=10.0,
    )
    learning_delay_samples: int = _field(
        1,
        "The DAC delay in samples the learning's model assumes (the plant's input_delay_samples)",
        minimum=0,
        maximum=100,
    )
    learning_reset_ratio: float = _field(
        4.0,
        'Start learning again when a block RMS e_r relative to the RMS of the reference about '
        'its mean exceeds this many times the best since the last reset (and the RMS e_r '
        'exceeds learning_reset_floor_m)',
        minimum=1.0,
        exclusive_minimum=True,
        maximum=1.0e6,
    )
    learning_reset_floor_m: float = _field(
        5.0e-9,
        'A block RMS e_r below this never resets the learning, m',
        minimum=0.0,
        maximum=1.0e-3,
    )


#: A learning block lasts at least this many time constants of the slowest loop mode near a
#: learned harmonic (module notes).
BLOCK_TIME_CONSTANTS = 1.5


def block_samples(params: Any) -> int:
    """B: samples of the learning block, the fewest whole periods lasting learning_block_s and
    ``BLOCK_TIME_CONSTANTS`` times :func:`slowest_learned_mode_s` (module notes)."""
    per_period = 1.0 / (params.internal_model_frequency_hz * params.sample_period_s)
    slowest = slowest_learned_mode_s(params)
    if not math.isfinite(slowest):
        raise ParameterError(
            SECTION + '.learning',
            True,
            "the design model's closed loop (the controller on the design model's stage) is "
            'unstable near a learned harmonic: there is nothing a learning could converge to',
        )
    least_s = max(params.learning_block_s, BLOCK_TIME_CONSTANTS * slowest)
    periods = max(1, math.ceil(least_s / (per_period * params.sample_period_s) - 1e-9))
    block = max(2, int(round(periods * per_period)))
    if block > MAX_BLOCK_SAMPLES:
        raise ParameterError(
            SECTION + '.learning_block_s',
            params.learning_block_s,
            f'a learning block of {block} samples (> {MAX_BLOCK_SAMPLES}) would hold a fit of '
            f'{block} x up to {2 * MAX_FIT_HARMONICS + 1} values; learn over shorter blocks or '
            'a higher reference frequency',
        )
    return block


#: A feedforward whose reference left the definition fades out over this time, s.
FADE_S = 0.005

#: Longest learning block, samples (its fit matrices are block x up to 401 floats: 32 MB).
MAX_BLOCK_SAMPLES = 10000


def slowest_learned_mode_s(params: Any) -> float:
    """The time constant of the slowest mode of the design model's closed loop (mean hysteresis
    slope) whose frequency lies nearer a learned harmonic than any other harmonic or DC, s;
    0 when there is none. An unstable mode gives inf (nothing can be learned).

    A block's error is the settled response to that block's command only if such modes have
    died out within it: the paper's gains leave a mode at 2.99 kHz with a 2.8 ms time constant,
    and one-period blocks at 1100 Hz (0.91 ms) made the learning diverge while 2 ms ones
    converged. Modes at DC or near the internal model's harmonics fall on the fit's columns
    that are not learned.
    """
    from .loop import closed_loop

    if not params.learning:
        return 0.0
    plant = model_plant(params)
    low, high = static_gain_range_m_per_v(plant)
    slope = 0.5 * (low + high) / plant.amplifier_gain
    z = closed_loop(plant.model(), params, slope).poles()
    z = z[np.abs(z) > 1e-12]
    f0, ts = params.internal_model_frequency_hz, params.sample_period_s
    learned = set(learned_harmonics(params))
    worst = 0.0
    for p in z:
        n = int(round(abs(np.angle(p)) / (2.0 * math.pi * ts) / f0))
        if n not in learned:
            continue
        mag = abs(p)
        worst = max(worst, math.inf if mag >= 1.0 else -ts / math.log(mag))
    return worst


def learned_harmonics(params: Any) -> tuple[int, ...]:
    """The harmonics n the learning may act on (module notes): n f0 up to 1.5 f_c and below
    Nyquist, at most the first ``MAX_FIT_HARMONICS``, the internal model's left out."""
    f0 = params.internal_model_frequency_hz
    top = min(LEARN_UP_TO * params.learning_cutoff_hz, 0.5 / params.sample_period_s)
    skip = set(params.internal_model_harmonics)
    last = min(int(top / f0), MAX_FIT_HARMONICS)
    return tuple(n for n in range(1, last + 1) if n not in skip and n * f0 < top)


def check_learning(params: Any) -> None:
    """ParameterError when the learning has no harmonic to act on (all of them in the
    internal model or above its reach)."""
    if not learned_harmonics(params):
        raise ParameterError(
            SECTION + '.learning',
            True,
            f'no harmonic of {params.internal_model_frequency_hz:g} Hz to learn below '
            f'{LEARN_UP_TO:g} x learning_cutoff_hz = '
            f'{LEARN_UP_TO * params.learning_cutoff_hz:g} Hz outside the internal model',
        )


def q_filter(params: Any, harmonics: Sequence[int]) -> FloatArray:
    """Q_n: the zero-phase 4th-order Butterworth gain |H(j n w0)|^2 at f_c."""
    f = np.asarray(harmonics, dtype=float) * params.internal_model_frequency_hz
    return np.asarray(1.0 / (1.0 + (f / params.learning_cutoff_hz) ** 8))


def model_plant(params: Any, **overrides: Any) -> Any:
    """The stage as the design model describes it, as plant parameters (the learning's model;
    ``overrides``: fields to change, e.g. the true plant's resonance for a robustness check)."""
    from .plant import PlantParameters

    fields = {
        'sample_period_s': params.sample_period_s,
        'input_delay_samples': params.learning_delay_samples,
        'amplifier_gain': params.amplifier_gain,
        'resonance_frequency_hz': params.resonance_frequency_hz,
        'damping_ratio': params.damping_ratio,
        'hysteresis_thresholds_v': params.hysteresis_thresholds_v,
        'hysteresis_weights_m_per_v': params.hysteresis_weights_m_per_v,
        'hysteresis_linear_gain_m_per_v': params.hysteresis_linear_gain_m_per_v,
        'input_voltage_min_v': params.input_voltage_min_v,
        'input_voltage_max_v': params.input_voltage_max_v,
    }
    fields.update(overrides)
    return PlantParameters(**fields)


def _responses(
    phi: NDArray[np.float64], gamma: NDArray[np.float64], c: NDArray[np.float64], z: ComplexArray
) -> ComplexArray:
    """c (zI - phi)^-1 gamma at every z (one batched solve)."""
    n = phi.shape[0]
    if n == 0:
        return np.zeros(z.size, dtype=complex)
    m = z[:, None, None] * np.eye(n) - phi
    return np.asarray(
        np.linalg.solve(m, np.broadcast_to(gamma, (z.size, n))[..., None])[..., 0] @ c
    )


def command_response(
    controller: Any, plant: Any, frequencies_hz: Sequence[float] | FloatArray, _cy: Any = None
) -> ComplexArray:
    """PS(f): the closed loop's response from a command added to the controller's output to
    the position, y = P (f + C_y y), at each frequency.

    ``controller``: the UDE's parameters (its realisation gives C_y(z) = d_y + C (zI -
    Phi)^-1 Gamma_y, the command's response to y); ``plant``: plant parameters, whose linear
    stage, DAC delay and amplifier gain make P(z), with the hysteresis as the mean of its
    smallest and largest incremental slopes (:func:`~ude_piezo_control.design_model.
    static_gain_range_m_per_v`). The frequencies must not be the controller's poles (DC, the
    internal model's harmonics, where PS = 0): numpy's solve refuses them (LinAlgError).
    """
    pm = plant.model()
    z = np.exp(2j * math.pi * np.asarray(frequencies_hz, dtype=float) * pm.sample_period_s)
    if _cy is None:
        _cy = controller_response(controller, z)
    low, high = static_gain_range_m_per_v(plant)
    p = 0.5 * (low + high) * z ** (-pm.delay_samples) * _responses(pm.phi, pm.gamma, pm.c, z)
    return np.asarray(p / (1.0 - p * _cy))


def controller_response(controller: Any, z: ComplexArray) -> ComplexArray:
    """C_y(z) = d_y + C (zI - Phi)^-1 Gamma_y of the controller's realisation."""
    r = controller.discretise().realisation()
    return np.asarray(r.d_y + _responses(r.phi, r.gamma_y, r.c, z))


#: Largest contraction |Q_n (1 - L_n PS*_n / PS_n)| over the robustness set a learned harmonic
#: may have (the others are not learned).
CONTRACTION_MAX = 0.97
#: A harmonic whose Q_n would fall below this to contract is not learned.
Q_MIN = 0.05
#: Phase corrections tried per harmonic, degrees, and the gain factors (times L).
_PHASES_DEG = np.linspace(-80.0, 80.0, 33)
_GAIN_FACTORS = (1.0, 0.5, 0.25, 0.125, 0.0625)


@dataclass(frozen=True)
class LearningDesign:
    """What the learning acts on and how (module notes: the robust per-harmonic design)."""

    #: Learned harmonics n, and the candidates left out (no gain converging on the whole set).
    harmonics: tuple[int, ...]
    dropped: tuple[int, ...]
    #: L_n / PS_n per learned harmonic (complex), Q_n, and the worst contraction per harmonic.
    steps: ComplexArray
    q: FloatArray
    contraction: FloatArray

    @property
    def worst(self) -> float:
        """The largest contraction over the learned harmonics (< 1: converges on the set)."""
        return float(np.max(self.contraction)) if self.contraction.size else 0.0


def robust_plants(params: Any, cases: Sequence[tuple[float, float]] | None = None) -> list[Any]:
    """The design model's stage with its damping and resonance times each factor pair of the
    robustness set (:data:`~ude_piezo_control.core.design_model.ROBUST_SET`)."""
    from .design_model import ROBUST_SET

    out = []
    for z, f in ROBUST_SET if cases is None else cases:
        out.append(
            model_plant(
                params,
                damping_ratio=z * params.damping_ratio,
                resonance_frequency_hz=f * params.resonance_frequency_hz,
            )
        )
    return out


def learning_design(params: Any) -> LearningDesign:
    """Per candidate harmonic n (:func:`learned_harmonics`), the learning gain L_n = g e^(j theta)
    (g = L x 1, 1/2 ... 1/16, |theta| <= 80 degrees) and Q_n that converge on every plant of the
    robustness set (:func:`robust_plants`): each candidate's worst |1 - L_n PS*_n / PS_n| over
    the set, Q_n lowered where needed so that |Q_n (1 - L_n PS*_n / PS_n)| <=
    ``CONTRACTION_MAX``; of those, the one leaving the least error at the fixed point on the
    design model (a lower Q_n leaves (1 - Q_n) / (1 - Q_n (1 - L_n)) of the error). Harmonics
    whose Q_n would fall below ``Q_MIN`` are not learned. Away from the resonance that is
    L_n = L, Q_n unchanged."""
    ns = learned_harmonics(params)
    if not ns:
        empty = np.zeros(0)
        return LearningDesign((), (), empty.astype(complex), empty, empty)
    f = np.asarray(ns, dtype=float) * params.internal_model_frequency_hz
    q = q_filter(params, ns)
    cy = controller_response(params, np.exp(2j * math.pi * f * params.sample_period_s))
    model = command_response(params, model_plant(params), f, cy)
    rho = np.array([command_response(params, p, f, cy) / model for p in robust_plants(params)])
    gains = np.array(
        [
            g * params.learning_gain * np.exp(1j * math.radians(t))
            for g in _GAIN_FACTORS
            for t in _PHASES_DEG
        ]
    )
    # spread[c, n]: worst |1 - L_c rho| over the plants of candidate gain c at harmonic n;
    # where it exceeds CONTRACTION_MAX / Q_n, that candidate needs a lower Q_n to contract.
    spread = np.max(np.abs(1.0 - gains[:, None, None] * rho[None, :, :]), axis=1)
    q_c = np.minimum(q[None, :], CONTRACTION_MAX / spread)
    # Each candidate's error left at the fixed point on the design model itself (rho = 1),
    # |(1 - Q) / (1 - Q (1 - L))|, and its nominal contraction |Q (1 - L)|: the least residue
    # wins, the faster of near ties (0.1 of the contraction).
    residue = np.abs((1.0 - q_c) / (1.0 - q_c * (1.0 - gains[:, None])))
    score = residue + 0.1 * np.abs(q_c * (1.0 - gains[:, None]))
    best = np.argmin(score, axis=0)
    cols = np.arange(len(ns))
    q = q_c[best, cols]
    keep = q >= Q_MIN
    return LearningDesign(
        tuple(n for n, k in zip(ns, keep) if k),
        tuple(n for n, k in zip(ns, keep) if not k),
        (gains[best] / model)[keep],
        q[keep],
        (q * spread[best, cols])[keep],
    )


def learning_contraction(
    params: Any, plants: Sequence[Any], design: LearningDesign | None = None
) -> tuple[float, float, int]:
    """(worst |Q_n (1 - L_n PS*_n / PS_n)| over ``plants`` and the learned harmonics, the
    frequency in Hz and the index of the plant where it occurs); < 1: the learning converges
    on every one of them (module notes). ``design``: :func:`learning_design` of ``params``,
    when the caller has it already."""
    design = learning_design(params) if design is None else design
    if not design.harmonics:
        return 0.0, 0.0, 0
    f = np.asarray(design.harmonics, dtype=float) * params.internal_model_frequency_hz
    cy = controller_response(params, np.exp(2j * math.pi * f * params.sample_period_s))
    model = command_response(params, model_plant(params), f, cy)
    worst = (-1.0, 0.0, 0)
    for j, plant in enumerate(plants):
        rho = command_response(params, plant, f, cy) / model
        c = np.abs(design.q * (1.0 - design.steps * model * rho))
        i = int(np.argmax(c))
        if c[i] > worst[0]:
            worst = (float(c[i]), float(f[i]), j)
    return worst


class HarmonicSuppression:
    """The feedforward f_k of the suppression, block by block (module notes).

    ``reference``: the run's reference, a function of time arrays (None: no definition; the
    feedforward part is then off). Offline (:class:`~ude_piezo_control.core.simulate.
    ClosedLoop`) and the controller node use it the same way: :meth:`values` for the block
    containing sample k, :meth:`observe` with that block's (r, y) as they come.
    """

    def __init__(self, params: Any, reference: Callable[[FloatArray], Any] | None) -> None:
        self.params = params
        from .inverse_pi import InversePIModel, InversePrandtlIshlinskii  # (it imports the UDE)

        self.sample_period_s = float(params.sample_period_s)
        self.block = block_samples(params)
        self.reference = reference if params.feedforward else None
        self.lookahead_samples = float(params.feedforward_lookahead_samples)
        self._spacing = int(params.feedforward_difference_samples)
        self._inverse = InversePrandtlIshlinskii(InversePIModel.of(check_design_model(params)))
        self._gain = float(params.amplifier_gain)
        wn = 2.0 * math.pi * params.resonance_frequency_hz
        self._d1 = 2.0 * params.damping_ratio / wn
        self._d2 = 1.0 / (wn * wn)
        self.learning = bool(params.learning)
        self.design = learning_design(params) if self.learning else None
        self.harmonics = self.design.harmonics if self.design is not None else ()
        w0 = 2.0 * math.pi * params.internal_model_frequency_hz
        self._w0_ts = w0 * self.sample_period_s
        if self.learning:
            self._setup_learning(params)
        self._fade_from: int | None = None
        self._fade_samples = max(1, int(round(FADE_S / self.sample_period_s)))
        #: Blocks learned from, resets by the guard (with the sample index), blocks skipped.
        self.updates = 0
        self.resets: list[int] = []
        self.skipped = 0
        self.reset()

    def _setup_learning(self, params: Any) -> None:
        nyq = int((0.5 / self.sample_period_s) / params.internal_model_frequency_hz - 1e-9)
        # every harmonic below Nyquist (they would leak into the learned ones), as many as
        # the block's samples determine
        fit = list(range(1, min(nyq, MAX_FIT_HARMONICS, (self.block - 2) // 2) + 1))
        for n in self.harmonics:
            if n not in fit:
                raise ParameterError(
                    SECTION + '.learning_cutoff_hz',
                    params.learning_cutoff_hz,
                    'learns above the harmonics the block can fit',
                )
        tau = np.arange(self.block, dtype=float) * self._w0_ts
        cols = [np.ones(self.block)]
        for n in fit:
            cols += [np.cos(n * tau), np.sin(n * tau)]
        basis = np.column_stack(cols)
        periods = self.block * params.internal_model_frequency_hz * self.sample_period_s
        if abs(periods - round(periods)) < 1e-9:
            # whole periods: the columns are orthogonal, the fit is the DFT's
            scale = np.full(basis.shape[1], 2.0 / self.block)
            scale[0] = 1.0 / self.block
            self._fit = scale[:, None] * basis.T
        else:
            u, sv, vt = np.linalg.svd(basis, full_matrices=False)
            if sv[-1] <= sv[0] * max(basis.shape) * np.finfo(float).eps:
                raise ParameterError(
                    SECTION + '.learning_block_s',
                    params.learning_block_s,
                    f'a block of {self.block} samples cannot fit {len(fit)} harmonics',
                )
            self._fit = (vt.T / sv) @ u.T  # (1 + 2 n_fit) x B, the pseudo-inverse
        idx = np.array([fit.index(n) for n in self.harmonics], dtype=int)
        self._rows_c, self._rows_s = 1 + 2 * idx, 2 + 2 * idx
        self._synth = basis[:, 1:][:, np.ravel(np.column_stack((2 * idx, 2 * idx + 1)))]
        assert self.design is not None
        self._n = np.asarray(self.harmonics, dtype=float)
        self._step = self.design.steps
        self._q = self.design.q

    def reset(self) -> None:
        """From rest: the inverse's operators at 0, nothing learned, no block under way."""
        self._inverse.reset()
        self._u = np.zeros(len(self.harmonics), dtype=complex)
        self._best = math.inf
        self._k0 = -1
        self._values: list[float] = []
        self._values_arr = np.zeros(0)
        self._errors: list[float] = []
        self._refs: list[float] = []
        self._complete = True
        self._position = 0
        self._ff_next = -1

    @property
    def feedforward_on(self) -> bool:
        """The feedforward acts and is not fading out."""
        return self.reference is not None and self._fade_from is None

    def drop_reference(self, k: int | None = None) -> None:
        """The reference is no longer the definition's: the feedforward goes, and with it the
        subtraction of the UDE's model feedforward (:meth:`model_scale`). ``k``: faded out
        linearly over ``FADE_S`` from sample k (a step of the two would trip a slew watchdog:
        0.5 V at 1100 Hz); None: at once (a re-arm, whose controller restarts from zero)."""
        if self.reference is None:
            return
        if k is not None:
            if self._fade_from is None:
                self._fade_from = int(k)
            return
        self._end_feedforward()

    def _end_feedforward(self) -> None:
        self.reference = None
        self._fade_from = None
        if self._k0 >= 0:
            self._start(self._k0, keep=self._position)

    def model_scale(self, k: int) -> float:
        """How much of the realisation's model-feedforward term acts at sample k: 1 while the
        feedforward replaces it, 0 without it, in between while it fades out."""
        if self.reference is None:
            return 0.0
        if self._fade_from is None:
            return 1.0
        return max(0.0, 1.0 - (k - self._fade_from) / self._fade_samples)

    # --- the block's command ---------------------------------------------------------------

    def values(self, k0: int) -> FloatArray:
        """f for the block of samples [k0, k0 + B) (the array; :meth:`value` indexes it)."""
        if k0 != self._k0:
            self._start(k0)
        return self._values_arr

    def value(self, k: int) -> float:
        """f_k (the block is computed when k enters it)."""
        k0 = k - (k % self.block)
        if k0 != self._k0:
            self._start(k0)
        if self._fade_from is None:
            return self._values[k - k0]
        alpha = self.model_scale(k)
        if alpha <= 0.0:
            self._position = k - k0
            self._end_feedforward()
            return self._values[k - k0]
        return self._values[k - k0] - (1.0 - alpha) * self._ff_values[k - k0]

    def _start(self, k0: int, keep: int = 0) -> None:
        b = self.block
        f = np.zeros(b)
        ff = f
        if self.reference is not None:
            if self._ff_next != k0:
                self._inverse.reset()  # not the block after the last: restart from rest
            m = self._spacing
            t = np.arange(k0 - m, k0 + b + m, dtype=np.float64) + self.lookahead_samples
            x = np.asarray(self.reference(t * self.sample_period_s), dtype=np.float64)
            h = m * self.sample_period_s
            r0, up, down = x[m:-m], x[2 * m :], x[: -2 * m]
            h_d = r0 + self._d1 * ((up - down) / (2.0 * h))
            h_d = h_d + self._d2 * ((up - 2.0 * r0 + down) / (h * h))
            f = ff = self._inverse.run(h_d) / self._gain
            self._ff_next = k0 + b
        if self.learning and self.harmonics:
            rot = self._u * np.exp(1j * self._n * (self._w0_ts * k0))
            coeff = np.ravel(np.column_stack((rot.real, -rot.imag)))
            f = f + self._synth @ coeff
        if keep:
            f[:keep] = self._values_arr[:keep]
        self._k0 = k0
        self._values_arr = f
        self._values = f.tolist()
        self._ff_values = ff.tolist()  # the feedforward's part, for a fade
        self._position = 0

    # --- learning --------------------------------------------------------------------------

    def observe(self, k: int, reference_m: float, measurement_m: float) -> None:
        """Sample k's r_k and y_k (in order; a gap marks the block as incomplete)."""
        k0 = k - (k % self.block)
        if k0 != self._k0 or k - k0 != len(self._errors):
            self._complete = False
            if k == k0:
                self._errors, self._refs, self._complete = [], [], True
        self._errors.append(reference_m - measurement_m)
        self._refs.append(reference_m)
        self._position = k - k0 + 1
        if k - k0 == self.block - 1:
            self._finish(k0)

    def observe_block(self, k: int, reference_m: FloatArray, measurement_m: FloatArray) -> None:
        """:meth:`observe` for samples k, k + 1, ... at once (the same values)."""
        r = np.asarray(reference_m, dtype=np.float64).tolist()
        y = np.asarray(measurement_m, dtype=np.float64).tolist()
        for j in range(len(r)):
            self.observe(k + j, r[j], y[j])

    def _finish(self, k0: int) -> None:
        errors, refs = self._errors, self._refs
        complete = self._complete and len(errors) == self.block
        self._errors, self._refs, self._complete = [], [], True
        if not self.learning or not self.harmonics:
            return
        if not complete:
            self.skipped += 1
            return
        e = np.asarray(errors, dtype=np.float64)
        rms = float(np.sqrt(np.mean(e * e)))
        p = self.params
        # (the floor keeps a constant reference, spread 0, comparable: a setpoint run's guard
        # then compares RMS e_r itself)
        spread = max(float(np.std(np.asarray(refs, dtype=np.float64))), p.learning_reset_floor_m)
        relative = rms / spread if spread > 0.0 else rms
        if relative > p.learning_reset_ratio * self._best and rms > p.learning_reset_floor_m:
            self._u = np.zeros_like(self._u)
            self._best = math.inf
            self.resets.append(k0 + self.block)
            return
        self._best = min(self._best, relative)
        c = self._fit @ e
        phasor = (c[self._rows_c] - 1j * c[self._rows_s]) * np.exp(
            -1j * self._n * (self._w0_ts * k0)
        )
        self._u = self._q * (self._u + self._step * phasor)
        self.updates += 1


__all__ = [
    'SECTION',
    'HarmonicSuppression',
    'LearningDesign',
    'SuppressionFields',
    'block_samples',
    'slowest_learned_mode_s',
    'check_learning',
    'command_response',
    'learned_harmonics',
    'learning_contraction',
    'learning_design',
    'robust_plants',
    'model_plant',
    'q_filter',
]
