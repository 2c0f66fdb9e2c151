"""One case of a study: a design simulated on a plant, and the metrics a study reports.

e_m = y_m - y uses the UDE's reference model y_m for every controller (the baselines have
none), e_r = y_r - y is the raw tracking error; the metrics are those of
:func:`~ude_piezo_control.analysis.metrics.tracking_metrics` over the steady-state window.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from ..analysis.metrics import decidable_duration_s, plant_input_limits_v, tracking_metrics
from ..baselines import simulate_baseline
from ..config import RunConfig
from ..core.errors import ParameterError
from ..core.plant import PlantParameters
from ..core.reference import ReferenceParameters
from ..core.simulate import simulate
from .designs import Design, controller_type_and_design

__all__ = [
    'METRICS',
    'MIN_PERIODS',
    'NOTES',
    'SETTLE_TIME_CONSTANTS',
    'check_frequencies',
    'design_linear_stability',
    'result_row',
    'run_design',
    'run_duration_s',
]

METRICS = (
    'rms_ref_error_m',
    'rms_error_m',
    'max_abs_error_m',
    'rma',
    'startup_max_abs_ref_error_m',
    'settling_time_s',
)
#: Every sweep and map run is long enough for a stability verdict: its window holds at least
#: this many reference periods (and 10 ms; :func:`run_duration_s`).
MIN_PERIODS = 10
#: ... and starts after this many time constants of the slowest closed-loop pole.
SETTLE_TIME_CONSTANTS = 8.0

NOTES = [
    'e_m = y_m - y against the UDE reference model y_m (FOH of eq. 2, a_m = b_m = 50000 pi) '
    'for every controller; the baselines have no reference model of their own.',
    'e_r = y_r - y against the raw reference (floor |1 - H_m(jw)| A / sqrt(2) for a loop '
    'that tracks y_m exactly).',
    'metrics over the steady-state window: the second half of the run, whole periods.',
    'start-up: max |e_r| over the first 10 ms; settling: the start of the first reference '
    "period from which every period's RMS e_r is within 2x the steady-state RMS e_r.",
]

#: The keys of one row of ``compare`` and of the frequency sweep, in order.
ROW_KEYS = (
    ('controller', 'controller_type', 'design', 'frequency_hz')
    + METRICS
    + (
        'stable',
        'stable_reason',
        'linear_stable',
        'max_abs_pole',
        'max_abs_ref_error_m',
        'duration_s',
        'window_s',
        'source',
    )
)


def run_duration_s(
    duration_s: float,
    frequency_hz: float,
    sample_period_s: float = 1.0e-5,
    max_abs_pole: float | None = None,
) -> float:
    """``duration_s``, lengthened until the window can give a stability verdict.

    The window (second half, whole periods) holds at least :data:`MIN_PERIODS` reference
    periods and 10 ms (:func:`~ude_piezo_control.analysis.metrics.decidable_duration_s`), and,
    when the slowest closed-loop pole ``max_abs_pole`` (< 1) is given, it starts only after
    :data:`SETTLE_TIME_CONSTANTS` of its time constants -T_s / ln|z|: the start-up transient
    has died out (the verdict would otherwise be "not settled", None).
    """
    d = float(duration_s)
    if max_abs_pole is not None and 0.0 < max_abs_pole < 1.0:
        tau = -sample_period_s / math.log(max_abs_pole)
        d = max(d, 2.0 * SETTLE_TIME_CONSTANTS * tau)
    return decidable_duration_s(d, sample_period_s, 1.0 / float(frequency_hz))


def design_linear_stability(
    plant: PlantParameters, reference: ReferenceParameters, design: Design
) -> dict[str, Any] | None:
    """``linear_stable`` and ``max_abs_pole`` of a UDE design on ``plant`` (None: baseline)."""
    from ..analysis.linear import linear_stability

    if design.ude is None:
        return None
    ref = reference.replace(waveform='sine', frequency_hz=design.frequency_hz)
    return linear_stability(RunConfig(plant, design.ude, ref))


def run_design(
    plant: PlantParameters,
    reference: ReferenceParameters,
    design: Design,
    duration_s: float,
    *,
    lengthen: bool = False,
    with_linear: bool = True,
) -> dict[str, Any]:
    """Simulate one design on ``plant`` (compiled core) and return its metrics.

    For a UDE design, ``linear_stable`` and ``max_abs_pole`` come from the design code
    (:func:`design_linear_stability`) and an unstable linear loop makes ``stable`` false;
    with ``with_linear=False`` both keys are still reported but ``stable`` is the
    simulation's verdict alone. ``lengthen``: the run lasts :func:`run_duration_s` (a window
    that can decide). Saturation is judged at the plant's input limits (narrowed by the UDE's
    own command limits where tighter).
    """
    ref = reference.replace(waveform='sine', frequency_hz=design.frequency_hz).build()
    linear = design_linear_stability(plant, reference, design)
    if lengthen:
        duration_s = run_duration_s(
            duration_s,
            design.frequency_hz,
            plant.sample_period_s,
            linear['max_abs_pole'] if linear else None,
        )
    limits = (plant.input_voltage_min_v, plant.input_voltage_max_v)
    if design.ude is not None:
        res = simulate(plant, design.ude, ref, duration_s)
        limits = plant_input_limits_v(limits, (design.ude.voltage_min_v, design.ude.voltage_max_v))
    elif design.baseline is not None:
        res = simulate_baseline(plant, design.baseline, ref, duration_s)
    else:
        raise ParameterError('design', design.controller, 'has neither a UDE nor a baseline')
    m = tracking_metrics(
        res.reference_m,
        res.reference_model_m,
        res.measurement_m,
        res.command_v,
        res.sample_period_s,
        limits,
        ref.period_s,
        design.frequency_hz,
        lsb_m=plant.sensor_resolution_m or 1.2e-9,
        noise_std_m=plant.sensor_noise_std_m,
        linear=linear if with_linear else None,
    )
    if linear is not None:
        m.update(linear_stable=linear['linear_stable'], max_abs_pole=linear['max_abs_pole'])
    kind, name = controller_type_and_design(design.controller)
    m.update(
        controller=design.controller,
        controller_type=kind,
        design=name,
        source=design.source,
        duration_s=res.steps * res.sample_period_s,
    )
    return m


def result_row(m: dict[str, Any]) -> dict[str, Any]:
    """The :data:`ROW_KEYS` of :func:`run_design`'s metrics: one row of a table."""
    return {k: m[k] for k in ROW_KEYS}


def check_frequencies(freqs: Sequence[float]) -> list[float]:
    """The reference frequencies as floats; each must be finite and > 0, at least one."""
    out = []
    for f in freqs:
        f = float(f)
        if not (math.isfinite(f) and f > 0.0):
            raise ParameterError('frequency_hz', f, 'must be > 0')
        out.append(f)
    if not out:
        raise ParameterError('frequencies', [], 'give at least one frequency')
    return out
