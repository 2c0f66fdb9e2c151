"""Inverse-PI feedforward + PI feedback: the controller type ``inverse-pi+pi``.

The feedback is the PID of :mod:`~ude_piezo_control.core.pid` (a Ziegler-Nichols PI in the
baseline); the contract's feedforward is

    f_k = H^-1[x](k) / G,    x_k = r_(k+d)  (the reference d samples ahead, d = the DAC delay)

the inverse of a rate-independent Prandtl-Ishlinskii model of the stage (the hysteresis of the
controller's *design model*, ``design_model.*``, defaulting to the nominal P-753) applied to
the reference ``lookahead_samples`` ahead, divided by the amplifier gain G. The reference is
a known function of time, so looking d samples ahead is causal and cancels the DAC delay.

Where the reference ahead comes from:

- offline (:class:`~ude_piezo_control.core.simulate.ClosedLoop`): the run's reference
  evaluated at t_(k+d) = (k + d) T_s;
- over ROS (the controller node, lockstep): the node evaluates the same reference definition
  from its ``reference_ahead.*`` parameters (the graph passes the reference generator's), and
  checks every sample that the definition's r_k is the r_k it received;
- the **causal path** (x_k = r_k, the feedforward d samples late): in wall-clock mode, with a
  reference source the node has no definition of (``reference_ahead_source = causal``), and
  from the first sample whose received r_k differs from the definition's (a foreign or a
  clipped reference: reported once as a fault).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .design_model import DesignModelFields, check_design_model
from .errors import ParameterError
from .hysteresis import HysteresisParameters
from .params import param
from .pid import PIDParameters

FloatArray = NDArray[np.float64]

#: Longest look-ahead, samples.
LOOKAHEAD_MAX = 100


@dataclass(frozen=True)
class InversePIModel:
    """The inverse of a rate-independent PI model: again a PI model, from metres to volts.

    v = a'_0 y + sum_i a'_i F_{r'_i}[y], with thresholds in metres and weights in volts per
    metre (a'_i < 0 for i >= 1).
    """

    thresholds_m: tuple[float, ...]
    weights_v_per_m: tuple[float, ...]
    linear_gain_v_per_m: float

    @staticmethod
    def of(h: HysteresisParameters) -> 'InversePIModel':
        """Closed-form inverse of a_0 v + sum a_i F_{r_i}[v] (a_0 > 0, thresholds sorted).

        Notes
        -----
        With the cumulative slopes s_0 = a_0, s_i = a_0 + a_1 + ... + a_i (slope of the
        initial loading curve phi(v) = a_0 v + sum a_j max(0, v - r_j) between r_i and
        r_{i+1}), the inverse (Krejci and Kuhnen) is the PI model with

            r'_i = phi(r_i) = a_0 r_i + sum_{j < i} a_j (r_i - r_j),
            a'_0 = 1 / a_0,     a'_i = -a_i / (s_i s_{i-1}),

        and both models start with their operators at 0, so H^-1 inverts H from rest
        exactly. The thresholds' rate dependence (beta) is ignored: the inverse is that of
        the rate-independent model (beta = 0), and what the rate dependence adds
        (about beta |dv/dt| of extra play) is left to the feedback.
        """
        a0 = h.linear_gain_m_per_v
        if not a0 > 0.0:
            raise ParameterError(
                'linear_gain_m_per_v', a0, 'must be > 0 for the PI model to have an inverse'
            )
        r, a = h.thresholds_v, h.weights_m_per_v
        thresholds, weights = [], []
        s_prev = a0
        for i in range(len(r)):
            thresholds.append(a0 * r[i] + sum(a[j] * (r[i] - r[j]) for j in range(i)))
            s_i = s_prev + a[i]
            product = s_i * s_prev
            if not product > 0.0:  # the slopes underflow: no finite inverse
                raise ParameterError(
                    'linear_gain_m_per_v',
                    a0,
                    f'the slopes a_0 + a_1 + ... are too small to invert (product {product!r})',
                )
            weights.append(-a[i] / product)
            s_prev = s_i
        inverse = InversePIModel(tuple(thresholds), tuple(weights), 1.0 / a0)
        if not all(
            math.isfinite(x) for x in (*inverse.weights_v_per_m, inverse.linear_gain_v_per_m)
        ):
            raise ParameterError(
                'linear_gain_m_per_v', a0, 'the inverse PI model is not finite (gains too small)'
            )
        return inverse


@dataclass
class InversePrandtlIshlinskii:
    """Stepper of :class:`InversePIModel`: the play operators of eq. (31) with beta = 0.

    Each sample is :func:`~ude_piezo_control.core.kernel.play_operators` (the plant's own play
    operators) without the rate term; :meth:`run` continues from the same state through the
    compiled :func:`~ude_piezo_control.core.kernel.pi_run`.
    """

    model: InversePIModel
    _w: tuple[float, ...] = field(init=False, repr=False)
    _y_prev: float = field(init=False, repr=False, default=0.0)
    _started: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        from .kernel import pi_run, play_operators

        nop = len(self.model.thresholds_m)
        placeholder = (0.0,) if nop == 0 else ()
        self._thr = tuple(float(x) for x in self.model.thresholds_m) + placeholder
        self._wgt = tuple(float(x) for x in self.model.weights_v_per_m) + placeholder
        self._nop = nop
        self._a0 = float(self.model.linear_gain_v_per_m)
        self._play = play_operators  # held: no import statement per sample
        self._block = pi_run
        self.reset()

    def reset(self) -> None:
        """Every operator at 0, no previous input."""
        self._w = (0.0,) * len(self._thr)
        self._y_prev = 0.0
        self._started = False

    def step(self, y: float) -> float:
        """Feed the desired displacement y_k (m), return the voltage v_k that produces it."""
        y = float(y)
        v, self._w = self._play(
            self._w, y, self._y_prev, self._started, self._thr, self._wgt, self._nop,
            self._a0, 0.0, 1.0,
        )  # fmt: skip
        self._started = True
        self._y_prev = y
        return float(v)

    def run(self, y: Sequence[float] | FloatArray) -> FloatArray:
        """Apply the inverse to a whole sequence, continuing from the current state."""
        x = np.ascontiguousarray(y, dtype=np.float64)
        out = np.empty(x.size)
        w = np.array(self._w[: self._nop], dtype=np.float64)
        prev = np.array([self._y_prev, 1.0 if self._started else 0.0])
        self._block(x, self._thr, self._wgt, self._nop, self._a0, w, prev, out)
        self._w = tuple(float(v) for v in w) + self._w[self._nop :]
        self._y_prev, self._started = float(prev[0]), bool(prev[1])
        return out


class InversePIFeedforward:
    """f_k = H^-1[x](k) / G sample by sample (:meth:`step`) or block by block (:meth:`run`)."""

    def __init__(self, model: InversePIModel, amplifier_gain: float, lookahead_samples: int):
        self.model = model
        self.amplifier_gain = float(amplifier_gain)
        #: d: how many samples ahead of r_k the input x_k should be.
        self.lookahead_samples = int(lookahead_samples)
        self._inverse = InversePrandtlIshlinskii(model)

    def reset(self) -> None:
        """From rest (every operator at 0)."""
        self._inverse.reset()

    def step(self, x: float) -> float:
        """f_k in volts for the input x_k (m)."""
        return self._inverse.step(x) / self.amplifier_gain

    def run(self, x: FloatArray) -> FloatArray:
        """f for a block of inputs, continuing (the same values as :meth:`step` one by one)."""
        return self._inverse.run(x) / self.amplifier_gain


@dataclass(frozen=True)
class InversePIPIParameters(DesignModelFields, PIDParameters):
    """PID/PI feedback (:class:`~ude_piezo_control.core.pid.PIDParameters`) plus the inverse-PI
    feedforward of its own design model (module notes).

    The feedforward's model is the design model's hysteresis and amplifier gain
    (``design_model.*``, :mod:`~ude_piezo_control.core.design_model`), read-only over ROS: a
    new model would restart the inverse's operators from rest in mid-run (the feedback gains
    stay tunable).
    """

    RENAMED: ClassVar[Mapping[str, str]] = {
        'feedforward_thresholds_v': 'design_model.hysteresis_thresholds_v',
        'feedforward_weights_m_per_v': 'design_model.hysteresis_weights_m_per_v',
        'feedforward_linear_gain_m_per_v': 'design_model.hysteresis_linear_gain_m_per_v',
        'feedforward_amplifier_gain': 'design_model.amplifier_gain',
    }

    lookahead_samples: int = param(
        1,
        'd: the feedforward reads the reference this many samples ahead (the DAC delay)',
        minimum=0,
        maximum=LOOKAHEAD_MAX,
        read_only=True,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        self.inverse_model()  # the design model is a valid, invertible PI model

    def inverse_model(self) -> InversePIModel:
        """The inverse of the feedforward's design model (rate-independent)."""
        return InversePIModel.of(check_design_model(self))

    def feedforward_source(self) -> InversePIFeedforward:
        """A fresh feedforward stepper (from rest)."""
        return InversePIFeedforward(
            self.inverse_model(), self.amplifier_gain, self.lookahead_samples
        )


__all__ = [
    'InversePIFeedforward',
    'InversePIModel',
    'InversePIPIParameters',
    'InversePrandtlIshlinskii',
]
