"""Bounds that reflect the stage: the red-team values are refused, offline as in the nodes.

The numbers asserted here are the assumptions written in the core's module notes (Bounds) and
the README: gains between 1 and 1e9 rad/s (the paper's within three decades), |b| between 1e-3
and 1e3 m/(V s), sensor noise at most 1 um, amplitudes at most the travel, command limits
within the amplifier's input limits. They are written out here, not read from the specs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ude_piezo_control.config import ConfigError, build_config
from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.params import parameter_names, specs
from ude_piezo_control.core.plant import Plant, PlantParameters, preset
from ude_piezo_control.core.reference import ReferenceParameters
from ude_piezo_control.core.ude import (
    ControllerParameters,
    ControllerWatchdog,
    DivergenceMonitor,
    UDEController,
)


@pytest.mark.parametrize(
    'cls, values, field',
    [
        (PlantParameters, dict(sensor_noise_std_m=1e308), 'sensor_noise_std_m'),
        (PlantParameters, dict(sensor_resolution_m=1e-300), 'sensor_resolution_m'),
        (PlantParameters, dict(amplifier_gain=1e308), 'amplifier_gain'),
        (PlantParameters, dict(input_voltage_max_v=1e6), 'input_voltage_max_v'),
        (ControllerParameters, dict(error_gain_per_s=1e308), 'error_gain_per_s'),
        (ControllerParameters, dict(voltage_min_v=-1e6), 'voltage_min_v'),
        (ControllerParameters, dict(voltage_max_v=1e6), 'voltage_max_v'),
        (ControllerParameters, dict(voltage_max_v=13.0), 'voltage_max_v'),  # amplifier: 12 V
        (
            ControllerParameters,
            dict(internal_model_frequency_hz=1e-9),
            'internal_model_frequency_hz',
        ),
        (
            ControllerParameters,
            dict(first_order_gain_m_per_v_s=1e-300),
            'design_model.first_order_gain_m_per_v_s',
        ),
        (ReferenceParameters, dict(amplitude_m=1e308), 'amplitude_m'),
        (ReferenceParameters, dict(amplitude_m=38.1e-6), 'amplitude_m'),
        (
            ReferenceParameters,
            dict(multisine_amplitudes_m=(20e-6, 20e-6)),
            'multisine_amplitudes_m',
        ),
        (ReferenceParameters, dict(frequency_hz=1e308), 'frequency_hz'),
    ],
)
def test_red_team_values_are_refused_with_the_field(cls, values, field):
    with pytest.raises(ParameterError) as err:
        cls(**values)
    assert err.value.field == field and '\n' not in str(err.value)


@pytest.mark.parametrize(
    'cls, field, inside, outside',
    [
        (ControllerParameters, 'error_gain_per_s', 1.0e9, 1.01e9),
        (ControllerParameters, 'error_gain_per_s', 1.0, 0.99),
        (ControllerParameters, 'reference_model_pole_rad_s', 1.0e9, 1.01e9),
        (ControllerParameters, 'filter_alpha_rad_s', 1.0, 0.5),
        (ControllerParameters, 'first_order_gain_m_per_v_s', -1.0e-3, -0.99e-3),  # either sign
        (ControllerParameters, 'first_order_gain_m_per_v_s', 1.0e3, 1.01e3),
        (PlantParameters, 'sensor_noise_std_m', 1.0e-6, 1.01e-6),
        (PlantParameters, 'sensor_resolution_m', 1.0e-15, 0.9e-15),
        (PlantParameters, 'resonance_frequency_hz', 1.0e6, 1.01e6),
        (ReferenceParameters, 'amplitude_m', 38.0e-6, 38.01e-6),  # the travel 0 .. 38 um
        (ReferenceParameters, 'amplitude_m', -38.0e-6, -38.01e-6),
    ],
)
def test_bounds_are_the_documented_ones(cls, field, inside, outside):
    cls(**{field: inside})
    with pytest.raises(ParameterError) as err:
        cls(**{field: outside})
    # named as outside Python: design-model fields as design_model.<field>
    assert err.value.field == {f: n for n, f in parameter_names(cls).items()}[field]


def test_every_physical_field_is_bounded_on_both_sides():
    # Bools, strings, the noise seed and the DAC delay in samples (0 .. 100) aside, every
    # number of the parameter sets has a lower and an upper bound.
    unbounded = []
    for cls in (PlantParameters, ControllerParameters, ReferenceParameters, ControllerWatchdog):
        for f, spec in specs(cls):
            if isinstance(f.default, (bool, str)) or f.name == 'noise_seed':
                continue
            if spec.minimum is None or spec.maximum is None:
                unbounded.append(f'{cls.__name__}.{f.name}')
    assert unbounded == []


def test_the_paper_design_and_the_shipped_configs_are_inside_the_bounds():
    import glob

    files = sorted(glob.glob('config/*.yaml'))
    assert len(files) >= 8
    for plant in [f for f in files if 'plant_' in f]:
        for other in [f for f in files if 'plant_' not in f]:
            build_config(files=[plant, other])
    c = ControllerParameters()
    # Three decades either side of the paper's gains are accepted.
    for name in (
        'first_order_pole_rad_s',
        'reference_model_pole_rad_s',
        'error_gain_per_s',
        'filter_alpha_rad_s',
    ):
        for factor in (1e-3, 1e3):
            c.replace(**{name: factor * getattr(c, name)})


@pytest.mark.parametrize(
    'overrides, field',
    [
        (['controller.error_gain_per_s=1e308'], 'error_gain_per_s'),
        (['plant.sensor_noise_std_m=1e308'], 'sensor_noise_std_m'),
        (['controller.voltage_min_v=-1e6', 'controller.voltage_max_v=1e6'], 'voltage_min_v'),
        (['controller.voltage_max_v=13'], 'voltage_max_v'),
        (['reference.amplitude_m=1e308'], 'amplitude_m'),
        (['plant.input_voltage_max_v=10'], 'input_voltage_max_v'),  # plant and controller differ
    ],
)
def test_the_offline_config_path_refuses_the_same_sets(overrides, field):
    with pytest.raises(ParameterError) as err:
        build_config(overrides=overrides)
    assert err.value.field == field and '\n' not in str(err.value)


def test_amplifier_limits_from_the_shared_section_apply_to_plant_and_controller(tmp_path):
    shared = tmp_path / 'amp.yaml'
    shared.write_text(
        '/**:\n  ros__parameters:\n    input_voltage_min_v: -1.0\n'
        '    input_voltage_max_v: 10.0\n'
        'ude_controller:\n  ros__parameters:\n    voltage_min_v: -1.0\n'
        '    voltage_max_v: 10.0\n'
    )
    cfg = build_config(files=[shared])
    assert (cfg.plant.input_voltage_min_v, cfg.plant.input_voltage_max_v) == (-1.0, 10.0)
    assert (cfg.controller.input_voltage_min_v, cfg.controller.input_voltage_max_v) == (-1.0, 10.0)
    plant_only = tmp_path / 'plant.yaml'
    plant_only.write_text('piezo_plant:\n  ros__parameters:\n    input_voltage_max_v: 10.0\n')
    with pytest.raises(ParameterError, match='input_voltage_max_v.*/\\*\\*'):
        build_config(files=[plant_only])
    wide = tmp_path / 'wide.yaml'  # the amplifier at 10 V, the command still up to 12 V
    wide.write_text('/**:\n  ros__parameters:\n    input_voltage_max_v: 10.0\n')
    with pytest.raises(ParameterError, match='voltage_max_v = 12.0.*input_voltage_max_v'):
        build_config(files=[wide])
    with pytest.raises((ParameterError, ConfigError)):
        build_config(overrides=['reference.input_voltage_max_v=10'])  # not a reference field


def test_divergence_monitor_trips_at_the_hand_counted_sample():
    # T_s = 10 us, 30 us beyond 1 um: the third consecutive sample beyond trips.
    m = DivergenceMonitor(
        ControllerWatchdog(divergence_bound_m=1e-6, divergence_time_s=3e-5), 1e-5
    )
    assert m.samples_needed == 3
    e = [0.5, 1.5, 1.5, 0.5, -1.5, 1.5, -1.5, 0.2]  # e_r in um (r = e, y = 0)
    trips = [m.update(v * 1e-6, 0.0) for v in e]
    assert trips == [False, False, False, False, False, False, True, False]
    # 0 s: the first sample beyond; 25 us: three samples (ceil 2.5).
    for time_s, n in ((0.0, 1), (2.5e-5, 3), (1e-5, 1), (2e-5, 2)):
        assert (
            DivergenceMonitor(ControllerWatchdog(divergence_time_s=time_s), 1e-5).samples_needed
            == n
        )


def test_divergence_monitor_arms_when_the_error_first_comes_within_the_bound():
    # Started (or re-armed) with the error beyond the bound, it waits: it arms at the first
    # sample within the bound, or after divergence_grace_s (here 5 samples) at the latest.
    w = ControllerWatchdog(
        divergence_bound_m=1e-6, divergence_time_s=2e-5, divergence_grace_s=5e-5
    )
    m = DivergenceMonitor(w, 1e-5)
    assert [m.update(3e-6, 0.0) for _ in range(3)] == [False] * 3 and not m.armed
    assert not m.update(0.0, 0.0) and m.armed  # within: armed
    assert [m.update(3e-6, 0.0) for _ in range(2)] == [False, True]
    m.reset()
    got = [m.update(3e-6, 0.0) for _ in range(7)]  # never within: armed after 5 samples
    assert got == [False] * 6 + [True]


def test_fault_names_a_non_finite_or_exploding_sample():
    ctrl = UDEController(ControllerParameters().discretise())
    ctrl.update(1e-6, 0.5e-6)
    assert ctrl.fault() is None
    ctrl.update(math.nan, 0.5e-6)  # what the node never lets through: the core still says it
    assert 'not finite' in ctrl.fault()
    # Valid but explosive: b = 1e-3 m/(V s) with a = 1e9 rad/s on the default stage.
    bad = UDEController(
        ControllerParameters(
            first_order_gain_m_per_v_s=1e-3, first_order_pole_rad_s=1e9
        ).discretise()
    )
    plant = Plant(preset('default').model())
    for k in range(50):  # noqa: B007 - k is the step it tripped at, read after the loop
        u = bad.update(1e-6, plant.measurement)
        if bad.fault() is not None:
            break
        plant.step(u)
    assert k < 20 and 'exploding' in bad.fault()
    assert all(math.isfinite(v) for v in bad.state)  # caught before anything overflowed


def test_paper_design_never_reports_a_fault():
    from ude_piezo_control.core.reference import Sine

    ctrl = UDEController(ControllerParameters().discretise())
    plant = Plant(preset('default').model())
    r = Sine(1100.0)(np.arange(3000) * 1e-5)
    for k in range(3000):
        plant.step(ctrl.update(float(r[k]), plant.measurement))
        assert ctrl.fault() is None


def test_restart_at_the_measurement_starts_the_reference_model_at_rest():
    # After reset(y0), the reference model (2) holds y0 for r = y0: b_m = a_m, unit DC gain.
    ctrl = UDEController(ControllerParameters().discretise())
    y0 = 2.66e-6
    ctrl.reset(y0)
    for _ in range(5):
        ctrl.update(y0, y0)
        assert ctrl.reference_model == pytest.approx(y0, rel=1e-12)
    ctrl.reset()
    ctrl.update(y0, y0)
    assert ctrl.reference_model < 0.9 * y0  # from rest at 0 it lags
