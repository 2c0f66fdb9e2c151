"""Parameter sets at their boundaries: a valid set constructs, an invalid one is refused.

Every field of the plant, controller, reference and safety parameter sets is drawn at random.
The bounds below are written out by hand from the documented assumptions (README, the Bounds notes
of core/plant.py, core/ude.py and core/reference.py: a sample period in (0, 10 ms], a damping
ratio in (0, 10], a dead time of 0..100 samples, rates within 1..1e9 rad/s, ...); they are *not*
read from the code's specs, so a bound changed in the code alone fails here. A valid set must
construct and keep the values given; a set with one invalid field (out of range, not finite,
or of the wrong type) must raise `ParameterError` naming that field (``name`` or ``name[i]``),
never any other exception.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.inverse_pi import InversePIPIParameters
from ude_piezo_control.core.params import parameter_names
from ude_piezo_control.core.pid import PIDParameters
from ude_piezo_control.core.plant import PlantParameters
from ude_piezo_control.core.reference import (
    Chirp,
    Multisine,
    ReferenceParameters,
    Sampled,
    Sine,
    Step,
    Triangle,
)
from ude_piezo_control.core.safety import ControllerSafety, PlantSafety
from ude_piezo_control.core.ude import ControllerParameters, ControllerWatchdog

INF = math.inf


@dataclass(frozen=True)
class Bound:
    """The valid values of one field: a float/int interval, a bool, a string or a tuple.

    ``gap`` is an open interval inside [low, high] that is not valid either (|b| >= 1e-3, a
    sensor resolution of 0 or >= 1e-15).
    """

    kind: str  # 'float', 'int', 'bool', 'str', 'floats', 'ints'
    low: float = -INF
    high: float = INF
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    gap: tuple[float, float] | None = None


def between(low: float, high: float, kind: str = 'float', **kw: Any) -> Bound:
    return Bound(kind, low, high, **kw)


def positive(high: float = INF) -> Bound:
    return Bound('float', 0.0, high, low_open=True)


ANY = Bound('float')
RATE = between(1.0, 1e9)  # every rate gain, rad/s
VOLT = between(-100.0, 100.0)  # amplifier input and command limits, V
HZ = between(1e-3, 1e6)  # reference frequencies
METRE = between(-1e-3, 1e-3)  # amplitudes, offsets, travel

#: Hand-written bounds from the documentation (README "Bad input", the Bounds notes of
#: core/plant.py, core/ude.py, core/reference.py: a piezo stage, gains within decades of the
#: paper's); the cross-field rules are tested apart.
PLANT = {
    'sample_period_s': positive(1e-2),
    'input_delay_samples': Bound('int', 0, 100),
    'amplifier_gain': between(0.1, 1000.0),
    'input_voltage_min_v': VOLT,
    'input_voltage_max_v': VOLT,
    'resonance_frequency_hz': between(10.0, 1e6),
    'damping_ratio': positive(10.0),
    'hysteresis_thresholds_v': between(0.0, 1000.0, 'floats'),
    'hysteresis_weights_m_per_v': Bound('floats', 0.0, 1e-5, low_open=True),
    'hysteresis_linear_gain_m_per_v': between(0.0, 1e-5),
    'hysteresis_rate_coefficient_s': between(0.0, 1e-2),
    'sensor_resolution_m': between(0.0, 1e-6, gap=(0.0, 1e-15)),
    'sensor_noise_std_m': between(0.0, 1e-6),
    'noise_seed': Bound('int', 0),
}
DESIGN_MODEL = {  # core/design_model.py, carried by the UDE and the inverse-PI type
    'first_order_pole_rad_s': RATE,
    'first_order_gain_m_per_v_s': between(-1e3, 1e3, gap=(-1e-3, 1e-3)),  # either sign
    'hysteresis_thresholds_v': between(0.0, 1000.0, 'floats'),
    'hysteresis_weights_m_per_v': Bound('floats', 0.0, 1e-5, low_open=True),
    'hysteresis_linear_gain_m_per_v': between(1e-12, 1e-5),  # an inverse divides by it
    'amplifier_gain': between(0.1, 1000.0),
    'resonance_frequency_hz': between(10.0, 1e6),
    'damping_ratio': positive(10.0),
}
SUPPRESSION = {  # core/suppression.py, the UDE's harmonic_suppression section
    'feedforward': Bound('bool'),
    'feedforward_lookahead_samples': between(0.0, 100.0),
    'feedforward_difference_samples': Bound('int', 1, 50),
    'learning': Bound('bool'),
    'learning_gain': Bound('float', 0.0, 1.0, low_open=True),
    'learning_cutoff_hz': between(1.0, 1e6),
    'learning_block_s': between(0.0, 10.0),
    'learning_delay_samples': Bound('int', 0, 100),
    'learning_reset_ratio': Bound('float', 1.0, 1e6, low_open=True),
    'learning_reset_floor_m': between(0.0, 1e-3),
}
CONTROLLER = {
    **SUPPRESSION,
    'sample_period_s': positive(1e-2),
    **DESIGN_MODEL,
    'reference_model_pole_rad_s': RATE,
    'reference_model_gain_rad_s': RATE,
    'error_gain_per_s': RATE,
    'filter_alpha_rad_s': RATE,
    'internal_model_frequency_hz': between(1.0, 1e6),  # and below Nyquist (tested apart)
    'internal_model_harmonics': Bound('ints', 1, 1000),
    'internal_model_alpha_rad_s': between(1.0, 1e9, 'floats'),
    'internal_model_beta_rad2_s2': between(1.0, 1e18, 'floats'),
    'voltage_min_v': VOLT,
    'voltage_max_v': VOLT,
    'input_voltage_min_v': VOLT,
    'input_voltage_max_v': VOLT,
    'anti_windup': Bound('bool'),
    'reference_path': Bound('str', choices=('model', 'trajectory')),
    'internal_model_correction': Bound('bool'),
}
REFERENCE = {
    'sample_period_s': positive(1e-2),
    'waveform': Bound(
        'str', choices=('sine', 'step', 'triangle', 'multisine', 'chirp', 'samples')
    ),
    'frequency_hz': HZ,
    'amplitude_m': METRE,  # and |A| <= the travel (tested apart)
    'offset_m': METRE,
    'phase_rad': between(-2.0 * math.pi, 2.0 * math.pi),
    'step_time_s': between(0.0, 1e6),
    'chirp_stop_hz': HZ,
    'chirp_duration_s': positive(1e6),
    'multisine_frequencies_hz': between(1e-3, 1e6, 'floats'),
    'multisine_amplitudes_m': between(-1e-3, 1e-3, 'floats'),
    'samples_file': Bound('str'),
    'ramp_in_s': between(0.0, 1e6),
    'travel_min_m': METRE,
    'travel_max_m': METRE,
}
CONTROLLER_SAFETY = {
    'measurement_min_m': ANY,
    'measurement_max_m': ANY,
    'reference_min_m': ANY,
    'reference_max_m': ANY,
    'safe_voltage_v': ANY,
    'measurement_timeout_s': positive(),
}
PLANT_SAFETY = {
    'safe_voltage_v': ANY,
    'command_timeout_s': positive(),
    'safe_ramp_v_per_s': positive(),
}
WATCHDOG = {  # its docstrings: a bound within the 1 mm of any travel, a time up to 10 s
    'divergence_bound_m': positive(1e-3),
    'divergence_time_s': between(0.0, 10.0),
    'divergence_grace_s': between(0.0, 10.0),
    'rearm_ramp_s': between(0.0, 10.0),
    'command_slew_bound_v': between(0.0, 100.0),
    'sample_rate_tolerance': between(0.01, 100.0),
}
PID = {  # core/pid.py: K_p up to 1e8 V/m, times up to 1 s, the command within the amplifier
    'sample_period_s': positive(1e-2),
    'proportional_gain_v_per_m': positive(1e8),
    'integral_time_s': positive(1.0),
    'derivative_time_s': between(0.0, 1.0),
    'derivative_filter_n': positive(1e3),
    'tracking_time_s': positive(1e9),
    'voltage_min_v': VOLT,
    'voltage_max_v': VOLT,
    'input_voltage_min_v': VOLT,
    'input_voltage_max_v': VOLT,
}
INVERSE_PI = {  # core/inverse_pi.py: the PID's, and a design model like the plant's PI model
    **PID,
    **DESIGN_MODEL,
    'lookahead_samples': Bound('int', 0, 100),
}
SETS: dict[str, tuple[type, dict[str, Bound]]] = {
    'plant': (PlantParameters, PLANT),
    'controller': (ControllerParameters, CONTROLLER),
    'reference': (ReferenceParameters, REFERENCE),
    'controller_safety': (ControllerSafety, CONTROLLER_SAFETY),
    'plant_safety': (PlantSafety, PLANT_SAFETY),
    'controller_watchdog': (ControllerWatchdog, WATCHDOG),
    'pid': (PIDParameters, PID),
    'inverse_pi': (InversePIPIParameters, INVERSE_PI),
}


def test_the_table_names_every_field() -> None:
    """A field added to a parameter set without a bound here fails (so every field is drawn)."""
    for name, (cls, table) in SETS.items():
        assert set(_field_names(cls)) <= set(table), name


def outside_name(cls: type, field: str) -> str:
    """The name a field has in errors, ROS and YAML (design_model.<field> for the design
    model's)."""
    return {f: n for n, f in parameter_names(cls).items()}[field]


def _field_names(cls: type) -> list[str]:
    import dataclasses

    return [f.name for f in dataclasses.fields(cls)]


# A table may name a field that a parameter set is about to gain (work in flight elsewhere):
# only the fields the class has are drawn.
for _cls, _table in SETS.values():
    for _extra in set(_table) - set(_field_names(_cls)):
        del _table[_extra]


# -- strategies -----------------------------------------------------------------------------------


def finite(bound: Bound) -> st.SearchStrategy[float]:
    """Finite floats inside ``bound`` (magnitudes up to 1e12; tiny ones included)."""
    low = max(bound.low, -1e12)
    high = min(bound.high, 1e12)
    if bound.gap is not None:
        g0, g1 = bound.gap
        parts = [st.floats(g1, high, exclude_max=bound.high_open, allow_nan=False)]
        parts.append(
            st.floats(low, g0, exclude_min=bound.low_open, allow_nan=False)
            if g0 > low or (g0 == low and not bound.low_open)
            else st.nothing()
        )
        return st.one_of(parts)
    return st.floats(
        low,
        high,
        exclude_min=bound.low_open and low == bound.low,
        exclude_max=bound.high_open and high == bound.high,
        allow_nan=False,
        allow_infinity=False,
    )


def valid_value(bound: Bound) -> st.SearchStrategy[Any]:
    if bound.kind == 'float':
        return finite(bound)
    if bound.kind == 'int':
        top = int(min(bound.high, 2**62))
        return st.one_of(
            st.integers(int(bound.low), top),
            st.just(10**400) if bound.high == INF else st.just(top),
        )
    if bound.kind == 'bool':
        return st.booleans()
    if bound.kind == 'str':
        return st.sampled_from(bound.choices) if bound.choices else st.text(max_size=20)
    element = Bound(
        'float' if bound.kind == 'floats' else 'int',
        bound.low,
        bound.high,
        bound.low_open,
        bound.high_open,
    )
    return st.lists(valid_value(element), min_size=1, max_size=4).map(tuple)


def invalid_scalar(bound: Bound) -> st.SearchStrategy[Any]:
    """Values of a scalar field that break its own bound or type."""
    options: list[st.SearchStrategy[Any]] = [
        st.sampled_from([None, 'text', [1.0], {'a': 1.0}, b'\x00'])
    ]
    if bound.kind == 'bool':
        return st.one_of(st.sampled_from([0, 1, 0.0, 'true', None]))
    if bound.kind == 'str':
        options = [st.sampled_from([None, 1, 1.5, True, ['sine']])]
        if bound.choices:
            options.append(st.text(max_size=10).filter(lambda s: s not in bound.choices))
        return st.one_of(options)
    options.append(st.sampled_from([math.nan, INF, -INF, True, False]))
    if bound.gap is not None:
        g0, g1 = bound.gap
        options.append(st.floats(g0, g1, exclude_min=True, exclude_max=True))
    # Python ints beyond any float: never a valid float; for an int field, outside its bounds
    huge = [
        h
        for h in (10**400, -(10**400))
        if bound.kind == 'float' or (h > 0 and bound.high < INF) or (h < 0 and bound.low > -INF)
    ]
    options.append(st.sampled_from(huge or [math.nan]))
    if bound.kind == 'int':
        options.append(
            st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: not x.is_integer())
        )
    if bound.low > -INF:
        below = st.just(bound.low) if bound.low_open else st.nothing()
        step_below = st.floats(
            min(-1e12, bound.low * 1e3), bound.low, exclude_max=True, allow_nan=False
        )
        if bound.kind == 'int':
            step_below = st.integers(-(2**40), int(bound.low) - 1)  # type: ignore[assignment]
        options += [below, step_below]
    if bound.high < INF:
        above = st.just(bound.high) if bound.high_open else st.nothing()
        step_above = st.floats(
            bound.high, max(1e12, bound.high * 1e3), exclude_min=True, allow_nan=False
        )
        if bound.kind == 'int':
            step_above = st.integers(int(bound.high) + 1, 2**40)  # type: ignore[assignment]
        options += [above, step_above]
    return st.one_of(options)


def invalid_value(bound: Bound) -> st.SearchStrategy[tuple[Any, int | None]]:
    """(value, index of the bad element or None for the whole field)."""
    if bound.kind in ('floats', 'ints'):
        element = Bound(
            'float' if bound.kind == 'floats' else 'int',
            bound.low,
            bound.high,
            bound.low_open,
            bound.high_open,
        )

        @st.composite
        def bad_element(draw: Callable[..., Any]) -> tuple[Any, int | None]:
            good = draw(st.lists(valid_value(element), min_size=1, max_size=3))
            i = draw(st.integers(0, len(good)))
            bad = draw(
                invalid_scalar(element).filter(lambda v: not isinstance(v, (list, dict, bytes)))
            )
            return tuple(good[:i]) + (bad,) + tuple(good[i:]), i

        return st.one_of(
            bad_element(), st.sampled_from([1.0, 'abc', None]).map(lambda v: (v, None))
        )
    return invalid_scalar(bound).map(lambda v: (v, None))


def same(a: Any, b: Any) -> bool:
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b or (isinstance(b, float) and float(a) == b)


# -- valid sets --------------------------------------------------------------------------------


def ordered(draw: Callable[..., Any], bound: Bound) -> tuple[float, float]:
    """Two distinct valid values, lower first."""
    lo, hi = sorted(draw(st.lists(finite(bound), min_size=2, max_size=2, unique=True)))
    return lo, hi


def pi_model_lists(draw: Callable[..., Any], element: Bound) -> tuple[list[float], list[float]]:
    """Sorted thresholds within ``element`` and as many weights in (0, 1e-5]: a PI model."""
    n = draw(st.integers(0, 5))
    thresholds = sorted(
        draw(st.lists(finite(Bound('float', element.low, element.high)), min_size=n, max_size=n))
    )
    weights = draw(
        st.lists(finite(Bound('float', 0.0, 1e-5, low_open=True)), min_size=n, max_size=n)
    )
    return thresholds, weights


@st.composite
def plant_values(draw: Callable[..., Any]) -> dict[str, Any]:
    values = {
        name: draw(valid_value(b))
        for name, b in PLANT.items()
        if not name.startswith('hysteresis_t') and not name.startswith('hysteresis_w')
    }
    thresholds, weights = pi_model_lists(draw, PLANT['hysteresis_thresholds_v'])
    lo, hi = ordered(draw, VOLT)
    values.update(
        hysteresis_thresholds_v=tuple(thresholds),
        hysteresis_weights_m_per_v=tuple(weights),
        input_voltage_min_v=lo,
        input_voltage_max_v=hi,
    )
    return values


@st.composite
def controller_values(draw: Callable[..., Any]) -> dict[str, Any]:
    values = {
        name: draw(valid_value(b))
        for name, b in CONTROLLER.items()
        if not name.startswith('internal_model') and name not in DESIGN_MODEL
    }
    values.update(design_model_values(draw))
    ts = values['sample_period_s'] = draw(st.floats(1e-9, 1e-2, allow_nan=False))
    n = draw(st.integers(0, 3))
    harmonics = draw(st.lists(st.integers(1, 9), min_size=n, max_size=n, unique=True))
    top = max(harmonics, default=1)
    below_nyquist = 0.5 / ts / top  # every harmonic below Nyquist, and 1 Hz .. 1 MHz
    assume(below_nyquist > 1.0)
    values['internal_model_frequency_hz'] = draw(
        st.floats(1.0, min(below_nyquist, 1e6), exclude_max=below_nyquist <= 1e6, allow_nan=False)
    )
    values['internal_model_harmonics'] = tuple(harmonics)
    values['internal_model_alpha_rad_s'] = tuple(
        draw(st.lists(finite(RATE), min_size=n, max_size=n))
    )
    values['internal_model_beta_rad2_s2'] = tuple(
        draw(st.lists(finite(between(1.0, 1e18)), min_size=n, max_size=n))
    )
    amp_lo, amp_hi = ordered(draw, VOLT)  # the amplifier's input limits
    lo, hi = ordered(draw, between(amp_lo, amp_hi))  # the command limits within them
    values.update(
        voltage_min_v=lo, voltage_max_v=hi, input_voltage_min_v=amp_lo, input_voltage_max_v=amp_hi
    )
    # The trajectory path needs an invertible reference model (a cross-field rule tested
    # apart, in test/unit/test_reference_path.py): a slow one keeps the model path.
    x = values['reference_model_pole_rad_s'] * ts
    if values['reference_path'] == 'trajectory' and x < 0.5:
        values['reference_path'] = 'model'
    # Learning needs a harmonic to learn (a cross-field rule, tested in test_suppression_*).
    values['learning'] = False
    return values


@st.composite
def reference_values(draw: Callable[..., Any]) -> dict[str, Any]:
    values = {name: draw(valid_value(b)) for name, b in REFERENCE.items()}
    if values['waveform'] == 'samples' and not values['samples_file']:
        values['samples_file'] = 'samples.csv'
    lo, hi = ordered(draw, METRE)
    travel = hi - lo
    values.update(travel_min_m=lo, travel_max_m=hi)
    # |A| at most the travel, and the multisine's |A_i| together at most the travel
    reach = min(travel, 1e-3)  # |A| at most the travel and at most 1 mm
    values['amplitude_m'] = draw(finite(between(-reach, reach)))
    shares = draw(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=4))
    scale = min(travel, 1e-3) / max(1.0, sum(abs(x) for x in shares))  # each |A_i| <= 1 mm
    values['multisine_amplitudes_m'] = tuple(x * scale for x in shares)
    assume(sum(abs(a) for a in values['multisine_amplitudes_m']) <= travel)
    return values


@st.composite
def ordered_pairs(
    draw: Callable[..., Any], table: dict[str, Bound], pairs: list[tuple[str, str]]
) -> dict[str, Any]:
    values = {name: draw(valid_value(b)) for name, b in table.items()}
    for lo_name, hi_name in pairs:
        lo, hi = sorted(draw(st.lists(finite(ANY), min_size=2, max_size=2, unique=True)))
        values.update({lo_name: lo, hi_name: hi})
    return values


@st.composite
def pid_values(draw: Callable[..., Any]) -> dict[str, Any]:
    values = {name: draw(valid_value(b)) for name, b in PID.items()}
    amp_lo, amp_hi = ordered(draw, VOLT)  # the amplifier's input limits
    lo, hi = ordered(draw, between(amp_lo, amp_hi))  # the command limits within them
    values.update(
        voltage_min_v=lo, voltage_max_v=hi, input_voltage_min_v=amp_lo, input_voltage_max_v=amp_hi
    )
    return values


def design_model_values(draw: Callable[..., Any]) -> dict[str, Any]:
    """A valid design model: a PI model (sorted thresholds, one weight each) and the rest."""
    values = {
        name: draw(valid_value(b))
        for name, b in DESIGN_MODEL.items()
        if not name.startswith(('hysteresis_t', 'hysteresis_w'))
    }
    thresholds, weights = pi_model_lists(draw, DESIGN_MODEL['hysteresis_thresholds_v'])
    values.update(
        hysteresis_thresholds_v=tuple(thresholds), hysteresis_weights_m_per_v=tuple(weights)
    )
    return values


@st.composite
def inverse_pi_values(draw: Callable[..., Any]) -> dict[str, Any]:
    values = draw(pid_values())
    values.update(design_model_values(draw))
    values['lookahead_samples'] = draw(valid_value(INVERSE_PI['lookahead_samples']))
    return values


VALID = {
    'plant': plant_values(),
    'controller': controller_values(),
    'reference': reference_values(),
    'controller_safety': ordered_pairs(
        CONTROLLER_SAFETY,
        [('measurement_min_m', 'measurement_max_m'), ('reference_min_m', 'reference_max_m')],
    ),
    'plant_safety': ordered_pairs(PLANT_SAFETY, []),
    'controller_watchdog': ordered_pairs(WATCHDOG, []),
    'pid': pid_values(),
    'inverse_pi': inverse_pi_values(),
}


@pytest.mark.parametrize('name', sorted(SETS))
def test_a_valid_set_constructs_and_keeps_its_values(name: str) -> None:
    cls, _ = SETS[name]

    @given(VALID[name])
    def check(values: dict[str, Any]) -> None:
        obj = cls(**values)
        for key, value in values.items():
            assert same(value, getattr(obj, key)), (key, value, getattr(obj, key))

    check()


# -- invalid fields ----------------------------------------------------------------------------


def _defaults(name: str) -> dict[str, Any]:
    return {}


@pytest.mark.parametrize('name', sorted(SETS))
def test_one_invalid_field_is_refused_naming_it(name: str) -> None:
    cls, table = SETS[name]
    fields = sorted(table)

    @given(
        st.sampled_from(fields).flatmap(
            lambda f: invalid_value(table[f]).map(lambda v: (f, v[0], v[1]))
        )
    )
    def check(case: tuple[str, Any, int | None]) -> None:
        field, value, index = case
        with pytest.raises(ParameterError) as info:
            cls(**{field: value})
        name = outside_name(cls, field)
        expected = name if index is None else f'{name}[{index}]'
        assert info.value.field in (name, expected), (info.value.field, field, value)
        assert str(info.value).startswith(info.value.field)

    check()


@pytest.mark.parametrize(
    'cls,low,high',
    [
        (PlantParameters, 'input_voltage_min_v', 'input_voltage_max_v'),
        (ControllerParameters, 'voltage_min_v', 'voltage_max_v'),
        (ReferenceParameters, 'travel_min_m', 'travel_max_m'),
        (ControllerSafety, 'measurement_min_m', 'measurement_max_m'),
        (ControllerSafety, 'reference_min_m', 'reference_max_m'),
    ],
)
@given(data=st.data())
def test_a_lower_limit_at_or_above_the_upper_is_refused(
    cls: type, low: str, high: str, data: st.DataObject
) -> None:
    hi = data.draw(finite(ANY))
    lo = data.draw(st.floats(hi, 1e12, allow_nan=False))  # lo >= hi
    with pytest.raises(ParameterError) as info:
        cls(**{low: lo, high: hi})
    assert info.value.field in (low, high)


@given(st.integers(1, 9), st.floats(1e-7, 1e-2, allow_nan=False))
def test_an_internal_model_harmonic_at_or_above_nyquist_is_refused(
    harmonic: int, ts: float
) -> None:
    nyquist = 0.5 / ts
    f = nyquist / harmonic  # at Nyquist (up to rounding), then above
    while harmonic * f < nyquist:
        f = math.nextafter(f, INF)
    for freq in (f, f * 1.5):
        with pytest.raises(ParameterError) as info:
            ControllerParameters(
                sample_period_s=ts,
                internal_model_frequency_hz=freq,
                internal_model_harmonics=(harmonic,),
            )
        assert info.value.field == 'internal_model_frequency_hz'


@given(data=st.data())
def test_command_limits_outside_the_amplifier_input_limits_are_refused(
    data: st.DataObject,
) -> None:
    amp_lo, amp_hi = ordered(data.draw, VOLT)
    assume(-100.0 < amp_lo and amp_hi < 100.0)  # room beyond them within the +-100 V bound
    lo = data.draw(st.floats(-100.0, amp_lo, exclude_max=True))  # below the amplifier's
    with pytest.raises(ParameterError) as info:
        ControllerParameters(
            input_voltage_min_v=amp_lo,
            input_voltage_max_v=amp_hi,
            voltage_min_v=lo,
            voltage_max_v=amp_hi,
        )
    assert info.value.field == 'voltage_min_v'
    hi = data.draw(st.floats(amp_hi, 100.0, exclude_min=True))  # above the amplifier's
    with pytest.raises(ParameterError) as info:
        ControllerParameters(
            input_voltage_min_v=amp_lo,
            input_voltage_max_v=amp_hi,
            voltage_min_v=amp_lo,
            voltage_max_v=hi,
        )
    assert info.value.field == 'voltage_max_v'


@given(data=st.data())
def test_amplitudes_beyond_the_travel_are_refused(data: st.DataObject) -> None:
    lo, hi = ordered(data.draw, METRE)
    travel = hi - lo
    assume(travel < 1e-3)
    amplitude = data.draw(st.floats(travel, 1e-3, exclude_min=True))
    sign = data.draw(st.sampled_from([1.0, -1.0]))
    with pytest.raises(ParameterError) as info:
        ReferenceParameters(travel_min_m=lo, travel_max_m=hi, amplitude_m=sign * amplitude)
    assert info.value.field == 'amplitude_m'
    with pytest.raises(ParameterError) as info:
        ReferenceParameters(
            travel_min_m=lo,
            travel_max_m=hi,
            amplitude_m=0.0,
            multisine_amplitudes_m=(0.5 * amplitude, -0.5 * amplitude, 0.5 * amplitude),
        )
    assert info.value.field == 'multisine_amplitudes_m'


def test_a_zero_model_gain_is_refused() -> None:
    for zero in (0.0, -0.0, 0):
        with pytest.raises(ParameterError) as info:
            ControllerParameters(first_order_gain_m_per_v_s=zero)
        assert info.value.field == 'design_model.first_order_gain_m_per_v_s'


@given(st.integers(1, 4), st.integers(0, 4))
def test_one_alpha_and_beta_per_harmonic(n: int, m: int) -> None:
    assume(n != m)
    harmonics = tuple(range(1, n + 1))
    with pytest.raises(ParameterError) as info:
        ControllerParameters(
            internal_model_frequency_hz=100.0,
            internal_model_harmonics=harmonics,
            internal_model_alpha_rad_s=(1000.0,) * m,
            internal_model_beta_rad2_s2=(1e6,) * n,
        )
    assert info.value.field == 'internal_model_alpha_rad_s'


@given(st.lists(st.integers(1, 5), min_size=2, max_size=4).filter(lambda h: len(set(h)) < len(h)))
def test_a_repeated_harmonic_is_refused(harmonics: list[int]) -> None:
    n = len(harmonics)
    with pytest.raises(ParameterError) as info:
        ControllerParameters(
            internal_model_frequency_hz=100.0,
            internal_model_harmonics=tuple(harmonics),
            internal_model_alpha_rad_s=(1000.0,) * n,
            internal_model_beta_rad2_s2=(1e6,) * n,
        )
    assert info.value.field.startswith('internal_model_harmonics[')


def test_samples_waveform_needs_a_file() -> None:
    with pytest.raises(ParameterError) as info:
        ReferenceParameters(waveform='samples', samples_file='')
    assert info.value.field == 'samples_file'


# Plant hysteresis: the play operators' own checks (core/hysteresis.py) name the fields of
# HysteresisParameters ('thresholds_v[1]', 'weights_m_per_v'), not those of PlantParameters
# ('hysteresis_thresholds_v', 'hysteresis_weights_m_per_v'): a user who wrote the latter is
# told about a name that appears in no parameter file. Reported to the lead (plant.py is not
# ours); strict xfail, so the fix shows up as an XPASS to remove the mark.
@pytest.mark.xfail(strict=True, reason='hysteresis errors name HysteresisParameters fields')
@pytest.mark.parametrize(
    'values,field',
    [
        (
            {'hysteresis_thresholds_v': (1.0, 0.0), 'hysteresis_weights_m_per_v': (1e-8, 1e-8)},
            'hysteresis_thresholds_v[1]',
        ),
        (
            {'hysteresis_thresholds_v': (1.0,), 'hysteresis_weights_m_per_v': (1e-8, 1e-8)},
            'hysteresis_weights_m_per_v',
        ),
    ],
)
def test_plant_hysteresis_errors_name_the_plant_field(values: dict[str, Any], field: str) -> None:
    with pytest.raises(ParameterError) as info:
        PlantParameters(**values)
    assert info.value.field == field


# -- the reference shapes (dataclasses of core/reference.py) -------------------------------

NUMBERS = st.one_of(finite(ANY), st.sampled_from([math.nan, INF, -INF]))
SHAPES: dict[type, dict[str, Bound]] = {
    Sine: {'frequency_hz': positive(), 'amplitude_m': ANY, 'offset_m': ANY, 'phase_rad': ANY},
    Step: {'amplitude_m': ANY, 'offset_m': ANY, 'time_s': ANY},
    Triangle: {'frequency_hz': positive(), 'amplitude_m': ANY, 'offset_m': ANY},
    Chirp: {
        'start_hz': positive(),
        'stop_hz': positive(),
        'duration_s': positive(),
        'amplitude_m': ANY,
        'offset_m': ANY,
    },
}


def _inside(bound: Bound, x: float) -> bool:
    if not math.isfinite(x):
        return False
    low_ok = x > bound.low if bound.low_open else x >= bound.low
    high_ok = x < bound.high if bound.high_open else x <= bound.high
    return low_ok and high_ok


@pytest.mark.parametrize('cls', list(SHAPES), ids=lambda c: c.__name__)
def test_reference_shapes_accept_exactly_their_valid_numbers(cls: type) -> None:
    table = SHAPES[cls]

    @given(st.fixed_dictionaries({k: NUMBERS for k in table}))
    def check(values: dict[str, float]) -> None:
        bad = [k for k in table if not _inside(table[k], values[k])]
        if not bad:
            ref = cls(**values)
            assert all(getattr(ref, k) == v for k, v in values.items())
            return
        with pytest.raises(ParameterError) as info:
            cls(**values)
        assert info.value.field in bad

    check()


@given(st.lists(NUMBERS, max_size=4), st.lists(NUMBERS, max_size=4), finite(ANY))
def test_multisine_needs_positive_frequencies_and_one_amplitude_each(
    freqs: list[float], amps: list[float], offset: float
) -> None:
    valid = (
        len(freqs) >= 1 and len(amps) == len(freqs) and all(_inside(positive(), f) for f in freqs)
    )
    if valid:
        ref = Multisine(tuple(freqs), tuple(amps), (), offset)
        assert ref.frequencies_hz == tuple(freqs)
        return
    with pytest.raises(ParameterError) as info:
        Multisine(tuple(freqs), tuple(amps), (), offset)
    assert info.value.field.split('[')[0] in ('frequencies_hz', 'amplitudes_m')


@given(st.lists(NUMBERS, max_size=5), st.lists(finite(ANY), max_size=5))
def test_sampled_needs_finite_increasing_times_one_value_each(
    times: list[float], values: list[float]
) -> None:
    valid = (
        len(times) >= 1
        and len(times) == len(values)
        and all(math.isfinite(t) for t in times)
        and all(b > a for a, b in itertools.pairwise(times))
    )
    if valid:
        ref = Sampled(tuple(times), tuple(values))
        assert float(ref(times[0])) == values[0]
        return
    with pytest.raises(ParameterError) as info:
        Sampled(tuple(times), tuple(values))
    assert info.value.field.split('[')[0] in ('times_s', 'values_m')


# -- every documented bound, exactly at the bound and one step beyond ------------------------

#: Values other fields need so that a bound of ``field`` is reachable (the cross-field rules:
#: command limits within the amplifier's, harmonics below Nyquist, amplitudes within the travel).
CONTEXT: dict[str, dict[str, Any]] = {
    'controller': {
        'input_voltage_min_v': -100.0,
        'input_voltage_max_v': 100.0,
        'sample_period_s': 1e-7,
        'internal_model_frequency_hz': 1.0,
    },
    'reference': {'travel_min_m': -1e-3, 'travel_max_m': 1e-3},
    'pid': {'input_voltage_min_v': -100.0, 'input_voltage_max_v': 100.0, 'sample_period_s': 1e-7},
    'inverse_pi': {
        'input_voltage_min_v': -100.0,
        'input_voltage_max_v': 100.0,
        'sample_period_s': 1e-7,
    },
}
#: (set, field) whose own bound on that side is cut by a cross-field rule (tested apart).
UNREACHABLE = {
    ('plant', 'input_voltage_min_v', 'high'),
    ('plant', 'input_voltage_max_v', 'low'),
    ('controller', 'voltage_min_v', 'high'),
    ('controller', 'voltage_max_v', 'low'),
    ('controller', 'input_voltage_min_v', 'high'),
    ('controller', 'input_voltage_max_v', 'low'),
    ('controller', 'voltage_min_v', 'low-context'),
    ('pid', 'voltage_min_v', 'high'),
    ('pid', 'voltage_max_v', 'low'),
    ('pid', 'input_voltage_min_v', 'high'),
    ('pid', 'input_voltage_max_v', 'low'),
    ('inverse_pi', 'voltage_min_v', 'high'),
    ('inverse_pi', 'voltage_max_v', 'low'),
    ('inverse_pi', 'input_voltage_min_v', 'high'),
    ('inverse_pi', 'input_voltage_max_v', 'low'),
    ('reference', 'travel_min_m', 'high'),
    ('reference', 'travel_max_m', 'low'),
    ('controller_safety', 'measurement_min_m', 'high'),
    ('controller_safety', 'reference_min_m', 'high'),
}


def boundary_cases() -> list[tuple[str, str, Any, bool]]:
    """(set, field, value, accepted) at every finite bound of the tables, and beyond it."""
    cases: list[tuple[str, str, Any, bool]] = []
    for name, (_, table) in SETS.items():
        for field, bound in table.items():
            if bound.kind not in ('float', 'int', 'floats', 'ints'):
                continue
            integer = bound.kind in ('int', 'ints')
            for side, edge, is_open, outward in (
                ('low', bound.low, bound.low_open, -INF),
                ('high', bound.high, bound.high_open, INF),
            ):
                if not math.isfinite(edge) or (name, field, side) in UNREACHABLE:
                    continue
                beyond = (
                    (int(edge) - 1 if outward < 0 else int(edge) + 1)
                    if integer
                    else math.nextafter(edge, outward)
                )
                at = int(edge) if integer else edge
                if bound.kind in ('floats', 'ints'):
                    at, beyond = (at,), (beyond,)
                cases.append((name, field, at, not is_open))
                cases.append((name, field, beyond, False))
            if bound.gap is not None:
                g0, g1 = bound.gap
                for edge in (g0, g1):
                    if edge != 0.0 or bound.low < 0.0:
                        cases.append((name, field, edge, True))
                cases.append((name, field, math.nextafter(g1, -INF), False))
                cases.append((name, field, math.nextafter(g0, INF), False))
    return cases


def _context(name: str, field: str, value: Any) -> dict[str, Any]:
    values = {k: v for k, v in CONTEXT.get(name, {}).items() if k != field}
    if name == 'controller' and field.startswith('internal_model_'):
        values.update(
            internal_model_frequency_hz=1.0,
            internal_model_harmonics=(1,),
            internal_model_alpha_rad_s=(1800.0,),
            internal_model_beta_rad2_s2=(1e6,),
        )
        if field == 'internal_model_frequency_hz':
            del values['internal_model_frequency_hz']
        elif field == 'internal_model_harmonics':
            del values['internal_model_harmonics']
    if name in ('controller', 'pid', 'inverse_pi') and field.startswith('input_voltage'):
        values.update(
            voltage_min_v=max(-2.0, value) if 'min' in field else -2.0,
            voltage_max_v=min(12.0, value) if 'max' in field else 12.0,
        )
    if field == 'hysteresis_thresholds_v':  # the plant's and every design model's
        values['hysteresis_weights_m_per_v'] = (1e-8,)
    if field == 'hysteresis_weights_m_per_v':
        values['hysteresis_thresholds_v'] = (0.0,)
    return {**values, field: value}


@pytest.mark.parametrize('name,field,value,accepted', boundary_cases(), ids=lambda x: repr(x)[:40])
def test_each_documented_bound_is_exactly_where_it_is(
    name: str, field: str, value: Any, accepted: bool
) -> None:
    cls, _ = SETS[name]
    values = _context(name, field, value)
    if accepted:
        obj = cls(**values)
        assert same(value, getattr(obj, field))
    else:
        with pytest.raises(ParameterError) as info:
            cls(**values)
        assert info.value.field.split('[')[0] == outside_name(cls, field)
