"""The PID baseline's design rule: Ziegler-Nichols on the linear model of the stage.

The PID itself (parameters, difference equations, the contract's realisation) is
:mod:`ude_piezo_control.core.pid`: the loop and the controller node run it like the UDE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..core.errors import ParameterError
from ..core.pid import DERIVATIVE_FILTER_N, PIDController, PIDParameters
from ..core.plant import PlantParameters

FloatArray = NDArray[np.float64]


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
        input_voltage_min_v=plant.input_voltage_min_v,
        input_voltage_max_v=plant.input_voltage_max_v,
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
        input_voltage_min_v=plant.input_voltage_min_v,
        input_voltage_max_v=plant.input_voltage_max_v,
    ), up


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
