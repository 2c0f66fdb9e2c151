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

The design rule (Ziegler-Nichols on the linear model) is :func:`ziegler_nichols_pid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..core.controller import LinearController, LinearRealisation, reference_model_hold
from ..core.errors import ParameterError
from ..core.params import ParameterSet, param
from ..core.plant import PlantParameters
from ..core.ude import ControllerParameters

FloatArray = NDArray[np.float64]

#: Derivative filter N of the rule (the usual textbook value, Astrom & Hagglund).
DERIVATIVE_FILTER_N = 10.0


# --- linear model and the Ziegler-Nichols rule ----------------------------------------------


def linear_plant_response(
    plant: PlantParameters, frequency_hz: FloatArray, hysteresis_gain_m_per_v: float | None = None
) -> NDArray[np.complex128]:
    """P(e^{jwT}) from the amplifier input (V) to y (m): gain x slope x ZOH resonance x z^-d.

    The hysteresis is replaced by its largest small-signal slope a_0 + sum a_i (a monotone
    branch far from a reversal) unless a slope is given.
    """
    m = plant.model()
    h = m.hysteresis
    g = (
        h.linear_gain_m_per_v + sum(h.weights_m_per_v)
        if hysteresis_gain_m_per_v is None
        else hysteresis_gain_m_per_v
    )
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    z = np.exp(2j * np.pi * f * m.sample_period_s)
    eye = np.eye(m.order)
    out = np.array([m.c @ np.linalg.solve(zi * eye - m.phi, m.gamma) for zi in z])
    return np.asarray(out * z ** (-m.delay_samples) * m.amplifier_gain * g)


@dataclass(frozen=True)
class UltimatePoint:
    """The phase crossover of the linear model: the Ziegler-Nichols ultimate gain and period."""

    gain_v_per_m: float
    period_s: float
    frequency_hz: float
    plant_magnitude_m_per_v: float


def ultimate_point(plant: PlantParameters) -> UltimatePoint:
    """K_u = 1 / |P(jw_180)| and T_u = 2 pi / w_180 at the first -180 deg crossing of P.

    This is the "ultimate-sensitivity experiment" of Ziegler and Nichols done on the model
    (a proportional loop at K_u oscillates at T_u), on the linear model of
    :func:`linear_plant_response`, found on a grid and refined with Brent's method.
    """
    from scipy.optimize import brentq

    ts = plant.sample_period_s
    f = np.logspace(0.0, math.log10(0.4999 / ts), 20000)
    ph = np.unwrap(np.angle(linear_plant_response(plant, f)))
    idx = np.nonzero(ph < -math.pi)[0]
    if idx.size == 0:
        raise ParameterError(
            'plant',
            'linear model',
            'phase never reaches -180 deg below Nyquist: no ultimate point',
        )
    i = int(idx[0])

    def excess(fx: float) -> float:
        # angle(-P) is continuous (near 0) at the crossing.
        return float(np.angle(-linear_plant_response(plant, np.array([fx]))[0]))

    f180 = float(brentq(excess, f[i - 1], f[i], xtol=1e-9))
    mag = float(abs(linear_plant_response(plant, np.array([f180]))[0]))
    return UltimatePoint(1.0 / mag, 1.0 / f180, f180, mag)


@dataclass(frozen=True)
class PIDParameters(ParameterSet):
    """Parallel PID with derivative filter and back-calculation anti-windup (module notes)."""

    sample_period_s: float = param(
        1.0e-5, 'Sample period in seconds', minimum=0.0, exclusive_minimum=True, maximum=1.0e-2
    )
    proportional_gain_v_per_m: float = param(
        1.0e5, 'K_p, volts per metre of error', minimum=0.0, exclusive_minimum=True
    )
    integral_time_s: float = param(1.0e-4, 'T_i in seconds', minimum=0.0, exclusive_minimum=True)
    derivative_time_s: float = param(0.0, 'T_d in seconds (0: PI)', minimum=0.0)
    derivative_filter_n: float = param(
        DERIVATIVE_FILTER_N,
        'N of the derivative filter K_p T_d s / (1 + T_d s / N)',
        minimum=0.0,
        exclusive_minimum=True,
    )
    tracking_time_s: float = param(
        1.0e-4, 'T_t of the back-calculation anti-windup, s', minimum=0.0, exclusive_minimum=True
    )
    voltage_min_v: float = param(-2.0, 'Lower limit of the command in volts')
    voltage_max_v: float = param(12.0, 'Upper limit of the command in volts')

    def __post_init__(self) -> None:
        self._validate_specs()
        if self.voltage_min_v >= self.voltage_max_v:
            raise ParameterError(
                'voltage_min_v',
                self.voltage_min_v,
                f'must be < voltage_max_v = {self.voltage_max_v}',
            )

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


def ziegler_nichols_pid(plant: PlantParameters) -> tuple[PIDParameters, UltimatePoint]:
    """The classic Ziegler-Nichols PID from the ultimate point of the linear model.

    Rule: K_p = 0.6 K_u, T_i = T_u / 2, T_d = T_u / 8, derivative filter N = 10, tracking
    time T_t = sqrt(T_i T_d) (Astrom and Hagglund's choice for back-calculation).

    Notes
    -----
    On the ``default`` plant (fn = 2900 Hz, zeta = 0.15, slope a_0 + sum a_i = 3.43 um/V at
    the amplifier input, one sample of DAC delay at T_s = 10 us) the phase of P crosses
    -180 deg at f_180 = 4143.4 Hz where |P| = 3.040 um/V, so K_u = 3.290e5 V/m and
    T_u = 241.3 us, giving K_p = 1.974e5 V/m (0.197 V/um), T_i = 120.7 us, T_d = 30.17 us,
    T_t = 60.3 us. The loop is stable on all four presets (largest closed-loop pole
    modulus 0.975 .. 0.993 over the hysteresis slope range): the derivative term acts as
    velocity feedback that damps the resonance.
    """
    up = ultimate_point(plant)
    ti, td = up.period_s / 2.0, up.period_s / 8.0
    return PIDParameters(
        sample_period_s=plant.sample_period_s,
        proportional_gain_v_per_m=0.6 * up.gain_v_per_m,
        integral_time_s=ti,
        derivative_time_s=td,
        tracking_time_s=math.sqrt(ti * td),
        voltage_min_v=plant.input_voltage_min_v,
        voltage_max_v=plant.input_voltage_max_v,
    ), up


def ziegler_nichols_pi(plant: PlantParameters) -> tuple[PIDParameters, UltimatePoint]:
    """The Ziegler-Nichols PI: K_p = 0.45 K_u, T_i = T_u / 1.2, T_t = T_i (feedback of FF+PI).

    On the ``default`` plant: K_p = 1.480e5 V/m, T_i = 201.1 us (K_u, T_u as in
    :func:`ziegler_nichols_pid`).
    """
    up = ultimate_point(plant)
    ti = up.period_s / 1.2
    return PIDParameters(
        sample_period_s=plant.sample_period_s,
        proportional_gain_v_per_m=0.45 * up.gain_v_per_m,
        integral_time_s=ti,
        derivative_time_s=0.0,
        tracking_time_s=ti,
        voltage_min_v=plant.input_voltage_min_v,
        voltage_max_v=plant.input_voltage_max_v,
    ), up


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


__all__ = [
    'DERIVATIVE_FILTER_N',
    'PIDController',
    'PIDParameters',
    'UltimatePoint',
    'linear_plant_response',
    'ultimate_point',
    'ziegler_nichols_pi',
    'ziegler_nichols_pid',
]
