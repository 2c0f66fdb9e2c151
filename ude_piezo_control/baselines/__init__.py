"""Baselines on the UDE's plant and loop: PID, conventional UDE, inverse-PI feedforward + PI.

Each is a controller of the contract (:mod:`ude_piezo_control.core.controller`), in its own
module, run by the package's one loop (:class:`~ude_piezo_control.core.simulate.ClosedLoop`,
compiled or plain Python) and, for the PID, by the controller node over ROS:

- :mod:`.pid`: parallel PID/PI with derivative filter and back-calculation anti-windup, the
  Ziegler-Nichols rule on the linear model;
- :mod:`.conventional_ude`: the UDE with a first-order G_f (a UDE design, no new code);
- :mod:`.inverse_pi`: the inverse Prandtl-Ishlinskii feedforward of the inverse-PI + PI.

The loop is the one of :func:`~ude_piezo_control.core.simulate.simulate` (DESIGN.md 5): at
sample k the sensor gives y_k (quantised), the controller computes u_k from r_k and y_k, the
plant's DAC applies sat(u_k) one sample later (``input_delay_samples``), the amplifier input
saturates to -2 .. 12 V. The controller saturates its own command to the same limits and
its integrator is protected by back-calculation anti-windup.

Baselines have no reference model; their e_m = y_m - y is measured against the *same*
reference model y_m as the UDE's (FOH of eq. 2 with the paper's a_m = b_m = 50000 pi), so all
controllers are compared against one target; e_r = y_r - y is reported too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from numpy.typing import NDArray

from ..core.errors import ParameterError
from ..core.plant import PlantModel, PlantParameters
from ..core.simulate import SimulationResult, run_steps, simulate
from ..core.ude import ControllerParameters
from .conventional_ude import conventional_ude
from .inverse_pi import (
    InversePIModel,
    InversePIPIParameters,
    InversePrandtlIshlinskii,
    inverse_pi_feedforward,
)
from .pid import (
    DERIVATIVE_FILTER_N,
    PIDController,
    PIDParameters,
    UltimatePoint,
    linear_plant_response,
    ultimate_point,
    ziegler_nichols_pi,
    ziegler_nichols_pid,
)

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']


@dataclass(frozen=True)
class BaselineDesign:
    """A PID (or PI) feedback, optionally with inverse-PI feedforward.

    ``feedforward`` is the inverse PI model (None: none); the feedforward command is
    u_ff,k = H^-1[r](k + d) / G, the inverse applied to the reference ``lookahead_samples``
    (= the DAC delay d) ahead, divided by the amplifier gain G. The reference is a known
    function of time, so looking d samples ahead is causal and cancels the DAC delay.
    """

    name: str
    pid: PIDParameters
    feedforward: InversePIModel | None = None
    amplifier_gain: float = 10.0
    lookahead_samples: int = 1
    rule: str = ''


def pid_baseline(plant: PlantParameters) -> BaselineDesign:
    """The PID baseline: :func:`ziegler_nichols_pid` on ``plant``, error feedback only."""
    pid, up = ziegler_nichols_pid(plant)
    return BaselineDesign(
        'pid',
        pid,
        None,
        plant.amplifier_gain,
        plant.input_delay_samples,
        f'Ziegler-Nichols PID on the linear model: K_u = {up.gain_v_per_m:.4g}'
        f' V/m, T_u = {up.period_s * 1e6:.4g} us',
    )


def inverse_pi_parameters(plant: PlantParameters) -> InversePIPIParameters:
    """The ``inverse-pi+pi`` design on ``plant``: Ziegler-Nichols PI, and the feedforward's
    design model = the stage's rate-independent hysteresis model, d = its DAC delay."""
    pi, _ = ziegler_nichols_pi(plant)
    h = plant.hysteresis()
    return InversePIPIParameters(
        **pi.as_dict(),
        hysteresis_thresholds_v=tuple(h.thresholds_v),
        hysteresis_weights_m_per_v=tuple(h.weights_m_per_v),
        hysteresis_linear_gain_m_per_v=h.linear_gain_m_per_v,
        amplifier_gain=plant.amplifier_gain,
        lookahead_samples=plant.input_delay_samples,
    )


def inverse_pi_baseline(plant: PlantParameters) -> BaselineDesign:
    """Inverse-PI feedforward (rate-independent inverse of the stage's model) + ZN PI."""
    params = inverse_pi_parameters(plant)
    _, up = ziegler_nichols_pi(plant)
    return BaselineDesign(
        'inverse-pi+pi',
        params,
        params.inverse_model(),
        plant.amplifier_gain,
        plant.input_delay_samples,
        'closed-form inverse of the rate-independent PI model (beta = 0), '
        f'd = {plant.input_delay_samples} sample(s) ahead, + Ziegler-Nichols '
        f'PI: K_u = {up.gain_v_per_m:.4g} V/m, T_u = {up.period_s * 1e6:.4g} us',
    )


def feedforward_command(
    design: BaselineDesign, r_ahead: FloatArray, engine: Engine = 'compiled'
) -> FloatArray:
    """u_ff,k = H^-1[r](k + d) / G for every sample (zeros without feedforward)."""
    if design.feedforward is None:
        return np.zeros(r_ahead.size)
    return inverse_pi_feedforward(design.feedforward, design.amplifier_gain, r_ahead, engine)


def simulate_baseline(
    plant: PlantParameters | PlantModel,
    design: BaselineDesign,
    reference: Callable[[FloatArray], FloatArray],
    duration_s: float | None = None,
    *,
    steps: int | None = None,
    engine: Engine = 'compiled',
    reference_params: ControllerParameters | None = None,
) -> SimulationResult:
    """Run a baseline in the closed loop from rest (the UDE's loop, timing and saturation).

    ``reference_params`` gives the reference model for e_m (default: the paper's a_m, b_m at
    the plant's sample period). ``disturbance_estimate`` is zero (no estimator);
    ``controller_state_max`` holds max |I|, max |D|, max |e| and max |y_m|.
    """
    pm = plant.model() if isinstance(plant, PlantParameters) else plant
    ts = pm.sample_period_s
    if not math.isclose(design.pid.sample_period_s, ts, rel_tol=1e-12):
        raise ParameterError(
            'sample_period_s',
            design.pid.sample_period_s,
            f'controller and plant must share one sample period (plant: {ts})',
        )
    steps = run_steps(duration_s, steps, ts)
    ff = None
    if design.feedforward is not None:
        t_ahead = (np.arange(steps, dtype=np.float64) + design.lookahead_samples) * ts
        ff = feedforward_command(design, np.ascontiguousarray(reference(t_ahead), float), engine)
    return simulate(
        pm,
        design.pid.realisation(reference_params),
        reference,
        steps=steps,
        engine=engine,
        feedforward=ff,
    )


__all__ = [
    'DERIVATIVE_FILTER_N',
    'BaselineDesign',
    'InversePIModel',
    'InversePIPIParameters',
    'InversePrandtlIshlinskii',
    'PIDController',
    'PIDParameters',
    'UltimatePoint',
    'conventional_ude',
    'feedforward_command',
    'inverse_pi_baseline',
    'inverse_pi_parameters',
    'linear_plant_response',
    'pid_baseline',
    'simulate_baseline',
    'ultimate_point',
    'ziegler_nichols_pi',
    'ziegler_nichols_pid',
]
