"""The PID baseline: parallel PID with derivative filter and back-calculation anti-windup.

A controller of the contract (:mod:`ude_piezo_control.core.controller`): the difference
equations below are a :class:`~ude_piezo_control.core.controller.LinearRealisation`, run by
the package's one compiled loop and by the node's stepper. PID (per sample; e_k = r_k - y_k,
error feedback only: no feedforward of r or y_m; the derivative acts on e as in the textbook
parallel form)::

    D_k   = a_d D_{k-1} + b_d (e_k - e_{k-1}),    a_d = T_d / (T_d + N T_s),
                                                 b_d = K_p T_d N / (T_d + N T_s)
    u*_k  = f_k + K_p e_k + I_k + D_k,            u_k = sat(u*_k)
    I_k+1 = I_k + (K_p T_s / T_i) e_k + (T_s / T_t) (u_k - u*_k)

(backward Euler of K_p T_d s / (1 + T_d s / N); forward Euler of the integral;
back-calculation with tracking time T_t; f_k a feedforward, zero here). As a realisation,
with states x = (I_k, D_{k-1}, e_{k-1}) and v = r::

    u*_k = (K_p + b_d) (r_k - y_k) + I_k + a_d D_{k-1} - b_d e_{k-1}
    x_k+1 = (I_k + K_i e_k + L (u_k - u*_k),  a_d D_{k-1} + b_d e_k - b_d e_{k-1},  e_k)

The design rule (Ziegler-Nichols on the linear model) is
:func:`ude_piezo_control.baselines.pid.ziegler_nichols_pid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .controller import (
    LinearController,
    LinearRealisation,
    amplifier_limit,
    check_command_limits,
    command_limit,
    reference_model_hold,
    sample_period,
)
from .errors import ParameterError
from .params import ParameterSet, param
from .ude import ControllerParameters

#: Derivative filter N of the rule (the usual textbook value, Astrom & Hagglund).
DERIVATIVE_FILTER_N = 10.0
#: Largest K_p accepted, V/m: 2.7 decades above the Ziegler-Nichols K_p of the default stage
#: (1.97e5 V/m); a larger gain saturates on a nanometre of error.
GAIN_MAX_V_PER_M = 1.0e8
#: Longest T_i, T_d, s (a tenth of a second is 10^4 samples at 100 kHz).
TIME_MAX_S = 1.0


@dataclass(frozen=True)
class PIDParameters(ParameterSet):
    """Parallel PID with derivative filter and back-calculation anti-windup (module notes).

    Bounds (assumptions, enforced at start and at run time): 0 < K_p <= ``GAIN_MAX_V_PER_M``,
    T_i and T_d at most ``TIME_MAX_S``, the command limits within the amplifier's input
    limits (the plant's hardware values, as for the UDE).
    """

    sample_period_s: float = sample_period('Sample period in seconds')
    proportional_gain_v_per_m: float = param(
        1.0e5,
        'K_p, volts per metre of error',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=GAIN_MAX_V_PER_M,
    )
    integral_time_s: float = param(
        1.0e-4, 'T_i in seconds', minimum=0.0, exclusive_minimum=True, maximum=TIME_MAX_S
    )
    derivative_time_s: float = param(
        0.0, 'T_d in seconds (0: PI)', minimum=0.0, maximum=TIME_MAX_S
    )
    derivative_filter_n: float = param(
        DERIVATIVE_FILTER_N,
        'N of the derivative filter K_p T_d s / (1 + T_d s / N)',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e3,
    )
    tracking_time_s: float = param(
        1.0e-4,
        'T_t of the back-calculation anti-windup, s (1e9: none)',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e9,
    )
    voltage_min_v: float = command_limit('min', -2.0)
    voltage_max_v: float = command_limit('max', 12.0)
    input_voltage_min_v: float = amplifier_limit('min', -2.0)
    input_voltage_max_v: float = amplifier_limit('max', 12.0)

    def __post_init__(self) -> None:
        self._validate_specs()
        check_command_limits(self)

    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(K_p, K_p T_s / T_i, a_d, b_d, T_s / T_t) of the difference equations."""
        ts, kp, td, n = (
            self.sample_period_s,
            self.proportional_gain_v_per_m,
            self.derivative_time_s,
            self.derivative_filter_n,
        )
        ad = td / (td + n * ts)
        bd = kp * td * n / (td + n * ts)
        return kp, kp * ts / self.integral_time_s, ad, bd, ts / self.tracking_time_s

    def realisation(self, reference: ControllerParameters | None = None) -> LinearRealisation:
        """The difference equations as the contract's coefficients (module notes).

        ``reference``: whose reference model y_m the diagnostics report e_m against (default:
        the paper's a_m = b_m = 50000 pi at this sample period); it does not act on u.
        """
        kp, ki, ad, bd, kt = self.coefficients()
        ts = self.sample_period_s
        rp = reference or ControllerParameters(sample_period_s=ts)
        if not math.isclose(rp.sample_period_s, ts, rel_tol=1e-12):
            raise ParameterError('sample_period_s', rp.sample_period_s, f'the PID runs at {ts} s')
        return LinearRealisation(
            ts,
            np.array([[1.0, 0.0, 0.0], [0.0, ad, -bd], [0.0, 0.0, 0.0]]),
            np.array([-ki, -bd, -1.0]),
            np.array([ki, bd, 1.0]),
            np.array([1.0, ad, -bd]),
            np.array([kt, 0.0, 0.0]),
            -(kp + bd),
            kp + bd,
            0.0,
            1.0,
            *reference_model_hold(
                rp.reference_model_pole_rad_s, rp.reference_model_gain_rad_s, ts
            ),
            self.voltage_min_v,
            self.voltage_max_v,
        )


class PIDController(LinearController):
    """Sample-by-sample stepper of :class:`PIDParameters` (its realisation; no estimate)."""

    def __init__(self, params: PIDParameters, reference: ControllerParameters | None = None):
        self.params = params
        super().__init__(params.realisation(reference))

    @property
    def integral_v(self) -> float:
        """I_k, volts."""
        return self._x[0]

    @property
    def derivative_v(self) -> float:
        """D_{k-1}, volts."""
        return self._x[1]


__all__ = ['DERIVATIVE_FILTER_N', 'PIDController', 'PIDParameters']
