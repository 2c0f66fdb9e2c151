"""The design model: what a controller assumes about the stage, configured apart from the plant.

Every model-based part of a controller reads its model from here, never from the plant's
parameters: the UDE's first-order model b / (s + a) (eq. 1, Remark 5), the inverse-PI
feedforward's Prandtl-Ishlinskii model, and the resonance the tuner builds its robustness set
around. The plant may differ from it (a real stage always does; in simulation a deliberately
wrong model is one ``--set design_model.<key>=...`` away).

Outside Python the fields are named ``design_model.<field>``: node parameters of the controller
(``ros2 param set /ude_controller design_model.first_order_gain_m_per_v_s 0.9``), keys of a
``design_model:`` mapping under ``ude_controller: ros__parameters:`` in a YAML file, and
``--set design_model.<field>=VALUE`` in the CLI. The names of the hysteresis and resonance
fields are the plant's (``config/plant_*.yaml``), so an identified stage can be written as
both, plant and design model, with the same keys.

Defaults: the nominal P-753, i.e. the ``default`` plant preset (whatever plant a run
simulates), and the paper's first-order model a = 60000 pi rad/s, b = 260000 pi um/(V s)
(Section IV.B). :func:`first_order_model` derives a, b from a resonance and hysteresis model
by Remark 5 instead (the tuner does, for a model it is given).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .errors import ParameterError
from .hysteresis import HysteresisParameters
from .params import ParameterSet, param
from .plant import DEFAULT_THRESHOLDS_V, DEFAULT_WEIGHTS_M_PER_V

SECTION = 'design_model'
PI = math.pi
#: Range of the first-order pole a, rad/s (the controller's rate bounds).
POLE_MIN_RAD_S, POLE_MAX_RAD_S = 1.0, 1.0e9
#: Range of |b|, m/(V s) (the paper's 0.82 within three decades).
GAIN_MIN_M_PER_V_S, GAIN_MAX_M_PER_V_S = 1.0e-3, 1.0e3

#: (damping factor, resonance factor) of the robustness set: multiples of the design model's
#: damping ratio and resonance frequency (on the nominal model: zeta 0.05, 0.15, 0.2 x fn 2320,
#: 2900, 3480 Hz, which contains the four presets). The tuner keeps its margins on all of them
#: and the harmonic suppression learns only where it converges on all of them.
ROBUST_SET: tuple[tuple[float, float], ...] = tuple(
    (z, f) for z in (1.0 / 3.0, 1.0, 4.0 / 3.0) for f in (0.8, 1.0, 1.2)
)

_FIRST_ORDER = 'the UDE'
_HYSTERESIS = 'the inverse-PI feedforward, and the tuner (its hysteresis slopes, a and b)'
_RESONANCE = 'the tuner (ude-piezo design --tune)'


def _field(default: Any, text: str, used_by: str, **kwargs: Any) -> Any:
    return param(default, f'{text} [design model; used by {used_by}]', section=SECTION, **kwargs)


@dataclass(frozen=True)
class DesignModelFields:
    """The design model's fields, the one declaration every parameter set that carries them
    inherits (:class:`DesignModel`, the UDE's and the inverse-PI type's parameters).

    Only a and b may change while a node runs: the hysteresis model and the amplifier gain are
    read-only (a new model would restart an inverse's operators from rest in mid-run), and so
    are the resonance's (no running controller reads them).
    """

    first_order_pole_rad_s: float = _field(
        60000.0 * PI,
        'a of the first-order model b/(s+a), rad/s',
        _FIRST_ORDER,
        minimum=POLE_MIN_RAD_S,
        maximum=POLE_MAX_RAD_S,
    )
    first_order_gain_m_per_v_s: float = _field(
        0.26 * PI,
        'b of the first-order model b/(s+a), m/(V s); sign of the plant gain, '
        f'{GAIN_MIN_M_PER_V_S:g} <= |b| <= {GAIN_MAX_M_PER_V_S:g}',
        _FIRST_ORDER,
        minimum=-GAIN_MAX_M_PER_V_S,
        maximum=GAIN_MAX_M_PER_V_S,
    )
    hysteresis_thresholds_v: tuple[float, ...] = _field(
        DEFAULT_THRESHOLDS_V,
        'Play-operator thresholds on the piezo voltage, V',
        _HYSTERESIS,
        minimum=0.0,
        maximum=1000.0,
        read_only=True,
    )
    hysteresis_weights_m_per_v: tuple[float, ...] = _field(
        DEFAULT_WEIGHTS_M_PER_V,
        'Play-operator weights, m per piezo volt',
        _HYSTERESIS,
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e-5,
        read_only=True,
    )
    hysteresis_linear_gain_m_per_v: float = _field(
        0.1311e-6,
        'Linear term a_0 of the PI model, m per piezo volt (at least 1 pm/V: an inverse '
        'divides by it)',
        _HYSTERESIS,
        minimum=1.0e-12,
        maximum=1.0e-5,
        read_only=True,
    )
    amplifier_gain: float = _field(
        10.0,
        'Amplifier gain G, V/V (a feedforward divides by it)',
        _HYSTERESIS,
        minimum=0.1,
        maximum=1000.0,
        read_only=True,
    )
    resonance_frequency_hz: float = _field(
        2900.0,
        'First resonance fn of the stage, Hz',
        _RESONANCE,
        minimum=10.0,
        maximum=1.0e6,
        read_only=True,
    )
    damping_ratio: float = _field(
        0.15,
        'Damping ratio zeta of the first resonance',
        _RESONANCE,
        minimum=0.0,
        exclusive_minimum=True,
        maximum=10.0,
        read_only=True,
    )


def check_design_model(params: Any) -> HysteresisParameters:
    """Check what the specs cannot (|b| nonzero: 1/b is used; one weight per threshold,
    thresholds non-decreasing) of a set carrying the design model, naming the field; returns
    the (rate-independent) PI model."""
    b = params.first_order_gain_m_per_v_s
    if not abs(b) >= GAIN_MIN_M_PER_V_S:
        raise ParameterError(
            f'{SECTION}.first_order_gain_m_per_v_s',
            b,
            f'must be nonzero with |b| >= {GAIN_MIN_M_PER_V_S:g}',
        )
    try:
        return HysteresisParameters(
            params.hysteresis_thresholds_v,
            params.hysteresis_weights_m_per_v,
            params.hysteresis_linear_gain_m_per_v,
        )
    except ParameterError as exc:
        raise ParameterError(f'{SECTION}.hysteresis_{exc.field}', exc.value, exc.bound) from None


@dataclass(frozen=True)
class DesignModel(DesignModelFields, ParameterSet):
    """The design model on its own (module notes)."""

    def __post_init__(self) -> None:
        self._validate_specs()
        check_design_model(self)

    @staticmethod
    def of(params: Any) -> 'DesignModel':
        """The design model a controller parameter set carries (defaults for what it lacks)."""
        if not isinstance(params, DesignModelFields):
            return DesignModel()
        return DesignModel(**{f: getattr(params, f) for f in DesignModel.__dataclass_fields__})


#: Remark 5 asks for b/a *greater than* the stage's static gain; the paper's own choice for the
#: P-753 is 26 % above the nominal stage's largest incremental gain (b/a = 4.33 um/V against
#: 3.43 um/V); :func:`first_order_model` keeps b/a this much above it by default.
GAIN_MARGIN = 1.25


def static_gain_range_m_per_v(model: Any) -> tuple[float, float]:
    """(smallest, largest) incremental static gain of a stage model (a :class:`DesignModel` or
    the plant's parameters) from command volts to metres.

    Smallest: right after a reversal, only the linear term acts (a_0 G); largest: with every
    play operator moving, (a_0 + sum a_i) G. The resonance has unit DC gain.
    """
    g = model.amplifier_gain
    a0 = model.hysteresis_linear_gain_m_per_v
    return a0 * g, (a0 + sum(model.hysteresis_weights_m_per_v)) * g


def first_order_model(
    model: Any, pole_rad_s: float = 60000.0 * PI, margin: float = GAIN_MARGIN
) -> tuple[float, float]:
    """(a, b) of the first-order model by the paper's Remark 5, from a stage model.

    "The bandwidth a is chosen to cover the frequency of y_r(t), the parameter b is then chosen
    to make the ratio b/a greater than the static gain of the original nonlinear system": a
    keeps the paper's 60000 pi rad/s (30 kHz, above every reference and the resonance) unless
    given, and b/a is ``margin`` times the model's largest incremental static gain
    (:func:`static_gain_range_m_per_v`). On the nominal stage: b = 0.809 m/(V s), the
    paper's 0.817 within 1 %.
    """
    if not margin > 1.0:
        raise ParameterError('margin', margin, 'must be > 1 (Remark 5: b/a above the gain)')
    _, high = static_gain_range_m_per_v(model)
    return pole_rad_s, pole_rad_s * margin * high


__all__ = [
    'GAIN_MARGIN',
    'ROBUST_SET',
    'SECTION',
    'DesignModel',
    'check_design_model',
    'DesignModelFields',
    'first_order_model',
    'static_gain_range_m_per_v',
]
