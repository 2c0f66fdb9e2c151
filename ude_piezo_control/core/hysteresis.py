"""Rate-dependent Prandtl-Ishlinskii hysteresis, eq. (31)-(32) of Dai, Ren and Zhong.

The model is a weighted superposition of play (backlash) operators,

    y(t) = a_0 v(t) + sum_i a_i F_{r_i(dv/dt)}[v](t),                          (32)

each with a threshold that grows with the rate of its input,

    r_i(dv/dt) = alpha_i + beta |dv/dt|,

and the play operator of eq. (31) in its sampled form (input v_k, previous output w_{k-1}):

    w_k = max(v_k - r_i, w_{k-1})   if v_k > v_{k-1},
    w_k = min(v_k + r_i, w_{k-1})   if v_k < v_{k-1},
    w_k = w_{k-1}                   otherwise,

and the initial value F[v](0) = f(v(0), 0), i.e. w_0 = max(v_0 - alpha_i, min(v_0 + alpha_i, 0))
("operators starting at 0"). The rate is the backward difference (v_k - v_{k-1}) / T_s, zero at
k = 0. The branches follow eq. (31) literally: when the threshold shrinks (the rate drops) while
the input moves, only the bound on the side of the motion acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError


@dataclass(frozen=True)
class HysteresisParameters:
    """Parameters of the rate-dependent Prandtl-Ishlinskii model, in SI units.

    Parameters
    ----------
    thresholds_v
        Static thresholds alpha_i of the play operators in volts: >= 0, non-decreasing.
    weights_m_per_v
        Weights a_i of the play operators in metres per volt: > 0, one per threshold.
    linear_gain_m_per_v
        The linear term a_0 in metres per volt: >= 0.
    rate_coefficient_s
        beta in r_i = alpha_i + beta |dv/dt|, in seconds: >= 0 (0 is rate independent).
    """

    thresholds_v: tuple[float, ...]
    weights_m_per_v: tuple[float, ...]
    linear_gain_m_per_v: float
    rate_coefficient_s: float = 0.0

    def __post_init__(self) -> None:
        thresholds = tuple(float(x) for x in self.thresholds_v)
        weights = tuple(float(x) for x in self.weights_m_per_v)
        object.__setattr__(self, 'thresholds_v', thresholds)
        object.__setattr__(self, 'weights_m_per_v', weights)
        if len(weights) != len(thresholds):
            raise ParameterError(
                'weights_m_per_v',
                list(weights),
                f'needs one weight per threshold ({len(thresholds)})',
            )
        for i, r in enumerate(thresholds):
            if not math.isfinite(r) or r < 0.0:
                raise ParameterError(f'thresholds_v[{i}]', r, 'must be finite and >= 0')
            if i > 0 and r < thresholds[i - 1]:
                raise ParameterError(
                    f'thresholds_v[{i}]',
                    r,
                    f'must be >= thresholds_v[{i - 1}] = {thresholds[i - 1]} (non-decreasing)',
                )
        for i, a in enumerate(weights):
            if not math.isfinite(a) or a <= 0.0:
                raise ParameterError(f'weights_m_per_v[{i}]', a, 'must be finite and > 0')
        a0 = float(self.linear_gain_m_per_v)
        if not math.isfinite(a0) or a0 < 0.0:
            raise ParameterError('linear_gain_m_per_v', a0, 'must be finite and >= 0')
        beta = float(self.rate_coefficient_s)
        if not math.isfinite(beta) or beta < 0.0:
            raise ParameterError('rate_coefficient_s', beta, 'must be finite and >= 0')
        object.__setattr__(self, 'linear_gain_m_per_v', a0)
        object.__setattr__(self, 'rate_coefficient_s', beta)

    @property
    def operators(self) -> int:
        """Number of play operators N."""
        return len(self.thresholds_v)

    @staticmethod
    def identity() -> 'HysteresisParameters':
        """Return the model y = v (no play operators, unit linear gain)."""
        return HysteresisParameters((), (), 1.0, 0.0)


@dataclass
class PrandtlIshlinskii:
    """Stepper of the rate-dependent PI model, sample by sample from Python.

    Each sample is :func:`~ude_piezo_control.core.kernel.play_operators`, the compiled loop's
    own function.

    Parameters
    ----------
    params
        The model parameters.
    sample_period_s
        Sample period used for the backward-difference rate dv/dt.
    """

    params: HysteresisParameters
    sample_period_s: float
    _w: tuple[float, ...] = field(init=False, repr=False)
    _v_prev: float = field(init=False, repr=False, default=0.0)
    _started: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_period_s) and self.sample_period_s > 0.0):
            raise ParameterError('sample_period_s', self.sample_period_s, 'must be > 0')
        p = self.params
        placeholder = [0.0] if p.operators == 0 else []
        self._thr = np.array(list(p.thresholds_v) + placeholder, dtype=np.float64)
        self._wgt = np.array(list(p.weights_m_per_v) + placeholder, dtype=np.float64)
        self._args = (
            p.operators,
            float(p.linear_gain_m_per_v),
            float(p.rate_coefficient_s),
            float(self.sample_period_s),
        )
        from .kernel import play_operators

        self._play = play_operators  # held: no import statement per sample
        self.reset()

    def reset(self) -> None:
        """Return every play operator to w = 0 and forget the previous input."""
        self._w = (0.0,) * len(self._thr)
        self._v_prev = 0.0
        self._started = False

    @property
    def operator_outputs(self) -> tuple[float, ...]:
        """Current outputs w_i of the play operators."""
        return self._w[: self.params.operators]

    def step(self, v: float) -> float:
        """Feed one input sample v_k (volts) and return y_k (metres), eq. (31)-(32)."""
        v = float(v)
        y, self._w = self._play(
            self._w, v, self._v_prev, self._started, self._thr, self._wgt, *self._args
        )
        self._v_prev = v
        self._started = True
        return float(y)

    def run(self, v: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """Apply the model to a whole input sequence from the current state."""
        return np.array([self.step(float(x)) for x in v], dtype=np.float64)
