"""The inverse Prandtl-Ishlinskii model: the feedforward of the inverse-PI + PI baseline.

The controller is :class:`~ude_piezo_control.baselines.pid.PIDParameters` (a Ziegler-Nichols
PI) with the contract's feedforward f_k = H^-1[r](k + d) / G: the inverse of the stage's
rate-independent hysteresis model applied to the reference d samples ahead (d = the DAC
delay), divided by the amplifier gain G. The reference is a known function of time, so
looking d samples ahead is causal and cancels the DAC delay.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from ..core.errors import ParameterError
from ..core.hysteresis import HysteresisParameters

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']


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
            weights.append(-a[i] / (s_i * s_prev))
            s_prev = s_i
        return InversePIModel(tuple(thresholds), tuple(weights), 1.0 / a0)


@dataclass
class InversePrandtlIshlinskii:
    """Stepper of :class:`InversePIModel`: the play operators of eq. (31) with beta = 0.

    Each sample is :func:`~ude_piezo_control.core.kernel.play_operators` (the plant's own play
    operators) without the rate term.
    """

    model: InversePIModel
    _w: tuple[float, ...] = field(init=False, repr=False)
    _y_prev: float = field(init=False, repr=False, default=0.0)
    _started: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        from ..core.kernel import play_operators

        self._thr, self._wgt, self._nop = _operator_tuples(self.model)
        self._play = play_operators  # held: no import statement per sample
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
            self._w,
            y,
            self._y_prev,
            self._started,
            self._thr,
            self._wgt,
            self._nop,
            float(self.model.linear_gain_v_per_m),
            0.0,
            1.0,
        )
        self._started = True
        self._y_prev = y
        return float(v)

    def run(self, y: Sequence[float] | FloatArray) -> FloatArray:
        """Apply the inverse to a whole sequence from the current state."""
        return np.array([self.step(float(x)) for x in y], dtype=np.float64)


def _operator_tuples(model: InversePIModel) -> tuple[tuple[float, ...], tuple[float, ...], int]:
    """Thresholds and weights as the compiled play operators take them (a placeholder if none)."""
    nop = len(model.thresholds_m)
    placeholder = (0.0,) if nop == 0 else ()
    return (
        tuple(float(x) for x in model.thresholds_m) + placeholder,
        tuple(float(x) for x in model.weights_v_per_m) + placeholder,
        nop,
    )


def inverse_pi_feedforward(
    model: InversePIModel,
    amplifier_gain: float,
    r_ahead: FloatArray,
    engine: Engine = 'compiled',
) -> FloatArray:
    """f_k = H^-1[r](k + d) / G for every sample, from ``r_ahead`` = r(t_k + d T_s)."""
    if engine == 'python':
        return InversePrandtlIshlinskii(model).run(r_ahead) / amplifier_gain
    from ..core.kernel import pi_run

    out = np.empty(r_ahead.size)
    thr, wgt, nop = _operator_tuples(model)
    pi_run(
        np.ascontiguousarray(r_ahead, float), thr, wgt, nop, float(model.linear_gain_v_per_m), out
    )
    return out / amplifier_gain


__all__ = ['InversePIModel', 'InversePrandtlIshlinskii', 'inverse_pi_feedforward']
