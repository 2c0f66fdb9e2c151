"""The design model (core/design_model.py): its own section, configured apart from the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ude_piezo_control.analysis.bagrun import _config_from_run_info
from ude_piezo_control.config import ConfigError, build_config
from ude_piezo_control.core.design_model import DesignModel, first_order_model
from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.inverse_pi import InversePIPIParameters
from ude_piezo_control.core.plant import Plant, PlantParameters
from ude_piezo_control.core.ude import ControllerParameters


def test_nested_and_dotted_yaml_and_set_give_the_same_design_model(tmp_path):
    nested = tmp_path / 'nested.yaml'
    nested.write_text(
        'ude_controller:\n  ros__parameters:\n    design_model:\n'
        '      first_order_gain_m_per_v_s: 0.9\n      damping_ratio: 0.1\n'
    )
    dotted = tmp_path / 'dotted.yaml'
    dotted.write_text(
        'ude_controller:\n  ros__parameters:\n'
        '    design_model.first_order_gain_m_per_v_s: 0.9\n    design_model.damping_ratio: 0.1\n'
    )
    a = build_config(files=[nested]).controller
    b = build_config(files=[dotted]).controller
    c = build_config(
        overrides=['design_model.first_order_gain_m_per_v_s=0.9', 'design_model.damping_ratio=0.1']
    ).controller
    d = build_config(
        overrides=[
            'controller.design_model.first_order_gain_m_per_v_s=0.9',
            'ude_controller.design_model.damping_ratio=0.1',
        ]
    ).controller
    assert a == b == c == d
    assert (a.first_order_gain_m_per_v_s, a.damping_ratio) == (0.9, 0.1)


def test_the_design_model_does_not_follow_the_plant():
    cfg = build_config('fn-low', overrides=['plant.damping_ratio=0.05'])
    assert cfg.plant.resonance_frequency_hz == pytest.approx(0.8 * 2900.0)
    dm = DesignModel.of(cfg.controller)
    assert (dm.resonance_frequency_hz, dm.damping_ratio) == (2900.0, 0.15)
    assert dm == DesignModel()  # the nominal stage, the paper's a and b
    assert dm.first_order_gain_m_per_v_s == 260000 * math.pi * 1e-6


def test_earlier_names_are_refused_in_configs_with_the_new_name_and_load_from_bags(tmp_path):
    with pytest.raises(ConfigError, match=r"renamed to 'design_model.first_order_gain_m_per_v_s'"):
        build_config(overrides=['controller.model_gain_m_per_v_s=0.9'])
    old = tmp_path / 'old.yaml'
    old.write_text('ude_controller:\n  ros__parameters:\n    feedforward_amplifier_gain: 9.0\n')
    with pytest.raises(ConfigError, match=r"renamed to 'design_model.amplifier_gain'"):
        build_config(files=[old], controller_type='inverse-pi+pi')
    # A bag's run info from an earlier version (parameters as the nodes declared them then).
    cfg = build_config()
    params = cfg.as_ros_parameters()
    ctrl = params['ude_controller']['ros__parameters']
    ctrl['model_gain_m_per_v_s'] = ctrl.pop('design_model.first_order_gain_m_per_v_s')
    ctrl['model_pole_rad_s'] = ctrl.pop('design_model.first_order_pole_rad_s')
    ctrl['model_gain_m_per_v_s'] = 0.5
    del ctrl['internal_model_correction']  # added since: that run had no correction
    info = {'nodes': {node: body['ros__parameters'] for node, body in params.items()}}
    loaded = _config_from_run_info(tmp_path / 'bag', info)
    assert loaded.controller.first_order_gain_m_per_v_s == 0.5
    assert loaded.controller.internal_model_correction is False
    assert (
        InversePIPIParameters.from_mapping({'feedforward_amplifier_gain': 9.0}).amplifier_gain
        == 9.0
    )


def test_errors_name_the_design_model_field():
    with pytest.raises(ParameterError) as info:
        ControllerParameters(
            hysteresis_thresholds_v=(0.0, 1.0), hysteresis_weights_m_per_v=(1e-8,)
        )
    assert info.value.field == 'design_model.hysteresis_weights_m_per_v'
    with pytest.raises(ParameterError) as info:
        build_config(overrides=['design_model.first_order_gain_m_per_v_s=0'])
    assert info.value.field == 'design_model.first_order_gain_m_per_v_s'


def test_first_order_model_by_remark_5_is_above_the_stages_largest_static_slope():
    plant = PlantParameters()
    a, b = first_order_model(plant)
    # By hand: G (a_0 + sum a_i) = 10 x (0.1311 + 0.21217) um/V = 3.4327 um/V, times 1.25.
    assert a == 60000.0 * math.pi
    assert b / a == pytest.approx(1.25 * 3.43266e-6, rel=1e-5)
    # Remark 5 against the simulated stage itself: the largest slope dy/du of a slow loading
    # ramp 0 -> 12 V (every operator engaged at the top) stays below b/a.
    p = PlantParameters(
        hysteresis_rate_coefficient_s=0.0, sensor_resolution_m=0.0, input_delay_samples=0
    )
    stage = Plant(p.model())
    u = np.linspace(0.0, 12.0, 50001)  # 0.5 s at 100 kHz: quasi-static for a 2.9 kHz mode
    y = np.array([stage.step(v) for v in u])
    slope = np.max(np.diff(y[::500]) / np.diff(u[::500]))
    assert 0.95 * 3.43266e-6 < slope < b / a, (slope, b / a)
    with pytest.raises(ParameterError):
        first_order_model(plant, margin=1.0)


def test_a_wrong_design_model_is_one_set_away_and_changes_the_run_not_the_plant():
    from ude_piezo_control.analysis.runs import simulate_run

    base = build_config(frequency_hz=100.0)
    wrong = build_config(
        frequency_hz=100.0, overrides=['design_model.first_order_gain_m_per_v_s=1.2']
    )
    assert wrong.plant == base.plant
    e0 = simulate_run(base, 0.05)['rms_ref_error_m']
    e1 = simulate_run(wrong, 0.05)['rms_ref_error_m']
    assert e0 != e1


def test_design_model_keys_a_type_does_not_use_are_reported_not_silently_taken(tmp_path):
    c = build_config(
        controller_type='inverse-pi+pi', overrides=['design_model.first_order_gain_m_per_v_s=0.3']
    )
    assert c.warnings() == [
        'the inverse-pi+pi controller does not use design_model.first_order_gain_m_per_v_s '
        '(set, no effect)'
    ]
    assert build_config(controller_type='inverse-pi+pi').warnings() == []
    # A file with a design_model section (as identify --write-config writes it) and a pid:
    # the plant section is used, the design model set aside with a note; --set is refused.
    f = tmp_path / 'stage.yaml'
    f.write_text(
        'piezo_plant:\n  ros__parameters:\n    resonance_frequency_hz: 2500.0\n'
        'ude_controller:\n  ros__parameters:\n    design_model:\n      damping_ratio: 0.1\n'
    )
    pid = build_config(files=[f], controller_type='pid')
    assert pid.plant.resonance_frequency_hz == 2500.0
    assert pid.warnings() == [
        "the pid controller has no design model: the files' design_model section (1 keys) "
        'is not used'
    ]
    with pytest.raises(ConfigError, match='design_model.damping_ratio'):
        build_config(controller_type='pid', overrides=['design_model.damping_ratio=0.1'])
