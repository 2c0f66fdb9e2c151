"""Offline closed loop: the truth that the ROS graph must reproduce sample for sample.

One sample k (DESIGN.md 5): the sensor reads y_k, the reference gives r_k = y_r(k T_s), the
controller computes u_k, and the plant takes u_k into its DAC queue and advances to k + 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError
from .plant import NoiseSource, Plant, PlantModel, PlantParameters
from .reference import Reference
from .ude import ControllerParameters, DiscreteUDE, UDEController

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']


@dataclass(frozen=True)
class SimulationResult:
    """Every signal of a run, one element per sample k = 0 .. steps - 1 (SI units)."""

    sample_period_s: float
    reference_m: FloatArray
    measurement_m: FloatArray
    position_m: FloatArray
    command_v: FloatArray
    unsaturated_command_v: FloatArray
    reference_model_m: FloatArray
    tracking_error_m: FloatArray
    disturbance_estimate: FloatArray
    controller_state_max: FloatArray

    @property
    def steps(self) -> int:
        """Number of samples."""
        return int(self.reference_m.size)

    @property
    def time_s(self) -> FloatArray:
        """Sample times t_k = k T_s."""
        return np.arange(self.steps, dtype=np.float64) * self.sample_period_s


def _as_models(
    plant: PlantParameters | PlantModel, controller: ControllerParameters | DiscreteUDE
) -> tuple[PlantModel, DiscreteUDE]:
    pm = plant.model() if isinstance(plant, PlantParameters) else plant
    cd = controller.discretise() if isinstance(controller, ControllerParameters) else controller
    ts_p, ts_c = pm.sample_period_s, cd.params.sample_period_s
    if not math.isclose(ts_p, ts_c, rel_tol=1e-12, abs_tol=0.0):
        raise ParameterError(
            'sample_period_s',
            ts_c,
            f'controller and plant must share one sample period (plant: {ts_p})',
        )
    return pm, cd


def step_count(duration_s: float, sample_period_s: float) -> int:
    """Samples in ``duration_s`` (rounded to the nearest whole sample, at least 1)."""
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ParameterError('duration_s', duration_s, 'must be > 0')
    return max(1, int(round(duration_s / sample_period_s)))


def simulate(
    plant: PlantParameters | PlantModel,
    controller: ControllerParameters | DiscreteUDE,
    reference: Reference | Callable[[FloatArray], FloatArray],
    duration_s: float | None = None,
    *,
    steps: int | None = None,
    engine: Engine = 'compiled',
    disturbance: FloatArray | None = None,
) -> SimulationResult:
    """Run the closed loop from rest for ``duration_s`` (or ``steps`` samples).

    Parameters
    ----------
    plant, controller
        Parameter sets or already discretised models (same sample period).
    reference
        y_r(t), evaluated at t_k = k T_s.
    engine
        ``'compiled'`` (numba kernel) or ``'python'`` (the reference steppers the nodes use).
    disturbance
        Optional additive input of the linear stage, one value per sample.
    """
    pm, cd = _as_models(plant, controller)
    ts = pm.sample_period_s
    if steps is None:
        if duration_s is None:
            raise ParameterError('duration_s', None, 'give duration_s or steps')
        steps = step_count(duration_s, ts)
    if steps < 1:
        raise ParameterError('steps', steps, 'must be >= 1')
    r = np.ascontiguousarray(reference(np.arange(steps, dtype=np.float64) * ts), dtype=np.float64)
    dist = np.zeros(0) if disturbance is None else np.ascontiguousarray(disturbance, float)
    if dist.size not in (0, steps):
        raise ParameterError('disturbance', f'{dist.size} samples', f'needs {steps} samples')
    if engine == 'compiled':
        return _run_compiled(pm, cd, r, dist)
    if engine == 'python':
        return _run_python(pm, cd, r, dist)
    raise ParameterError('engine', engine, "must be 'compiled' or 'python'")


def _run_python(
    pm: PlantModel, cd: DiscreteUDE, r: FloatArray, dist: FloatArray
) -> SimulationResult:
    plant = Plant(pm)
    ctrl = UDEController(cd)
    n = r.size
    outs = [np.empty(n) for _ in range(7)]
    y_o, yt_o, u_o, ur_o, ym_o, e_o, d_o = outs
    smax = np.zeros(cd.order + 1)
    for s in range(n):
        y = plant.measurement
        yt_o[s] = plant.position_m
        u = ctrl.update(float(r[s]), y)
        y_o[s] = y
        u_o[s] = u
        ur_o[s] = ctrl.unsaturated_command
        ym_o[s] = ctrl.reference_model
        e_o[s] = ctrl.tracking_error
        d_o[s] = ctrl.disturbance_estimate
        np.maximum(smax, np.abs(ctrl.state), out=smax)
        plant.step(u, float(dist[s]) if dist.size else 0.0)
    return SimulationResult(pm.sample_period_s, r, y_o, yt_o, u_o, ur_o, ym_o, e_o, d_o, smax)


def _run_compiled(
    pm: PlantModel, cd: DiscreteUDE, r: FloatArray, dist: FloatArray
) -> SimulationResult:
    from .kernel import run_loop

    n = r.size
    hp = pm.hysteresis
    p = cd.params
    noise = NoiseSource(pm.noise_std_m, pm.noise_seed).take(n)
    outs = [np.empty(n) for _ in range(7)]
    y_o, yt_o, u_o, ur_o, ym_o, e_o, d_o = outs
    smax = np.zeros(cd.order + 1)
    run_loop(
        r,
        noise,
        dist,
        pm.phi,
        pm.gamma,
        pm.c,
        np.asarray(hp.thresholds_v, float),
        np.asarray(hp.weights_m_per_v, float),
        hp.linear_gain_m_per_v,
        hp.rate_coefficient_s,
        pm.amplifier_gain,
        pm.voltage_min_v,
        pm.voltage_max_v,
        pm.resolution_m,
        pm.sample_period_s,
        cd.phi,
        cd.gamma_y,
        cd.gamma_v,
        cd.c,
        cd.gamma_aw,
        cd.d_y,
        cd.d_v,
        cd.ref_phi,
        cd.ref_gamma0,
        cd.ref_gamma1,
        p.model_pole_rad_s,
        p.model_gain_m_per_v_s,
        p.reference_model_pole_rad_s,
        p.reference_model_gain_rad_s,
        p.error_gain_per_s,
        p.voltage_min_v,
        p.voltage_max_v,
        np.zeros(pm.order),
        np.zeros(hp.operators),
        np.zeros(1),
        np.zeros(2, dtype=np.int64),
        np.zeros(pm.delay_samples),
        np.zeros(cd.order),
        np.zeros(2),
        y_o,
        yt_o,
        u_o,
        ym_o,
        e_o,
        d_o,
        ur_o,
        smax,
    )
    return SimulationResult(pm.sample_period_s, r, y_o, yt_o, u_o, ur_o, ym_o, e_o, d_o, smax)
