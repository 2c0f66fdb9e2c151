"""Parameter validation, presets, YAML files and overrides."""

import math
from pathlib import Path

import pytest

from ude_piezo_control.config import ConfigError, build_config, load_yaml, parse_value
from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.filters import UDEFilter
from ude_piezo_control.core.plant import PlantParameters, preset
from ude_piezo_control.core.reference import ReferenceParameters, Sampled
from ude_piezo_control.core.ude import ControllerParameters

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.mark.parametrize(
    'cls, kwargs, field',
    [
        (PlantParameters, dict(damping_ratio=0.0), 'damping_ratio'),
        (PlantParameters, dict(sample_period_s=0.0), 'sample_period_s'),
        (PlantParameters, dict(sample_period_s=-1e-5), 'sample_period_s'),
        (PlantParameters, dict(input_voltage_min_v=12.0), 'input_voltage_min_v'),
        (
            PlantParameters,
            dict(
                hysteresis_thresholds_v=(0.0, 2.0, 1.0),
                hysteresis_weights_m_per_v=(1e-7, 1e-7, 1e-7),
            ),
            'thresholds_v[2]',
        ),
        (PlantParameters, dict(resonance_frequency_hz=math.nan), 'resonance_frequency_hz'),
        (PlantParameters, dict(input_delay_samples=1.5), 'input_delay_samples'),
        (
            ControllerParameters,
            dict(first_order_gain_m_per_v_s=0.0),
            'design_model.first_order_gain_m_per_v_s',
        ),
        (
            ControllerParameters,
            dict(first_order_pole_rad_s=-1.0),
            'design_model.first_order_pole_rad_s',
        ),
        (ControllerParameters, dict(error_gain_per_s=0.0), 'error_gain_per_s'),
        (ControllerParameters, dict(filter_alpha_rad_s=-5.0), 'filter_alpha_rad_s'),
        (
            ControllerParameters,
            dict(internal_model_beta_rad2_s2=(-1.0,)),
            'internal_model_beta_rad2_s2[0]',
        ),
        (
            ControllerParameters,
            dict(internal_model_harmonics=(1, 3)),
            'internal_model_alpha_rad_s',
        ),
        (
            ControllerParameters,
            dict(
                internal_model_harmonics=(1, 1),
                internal_model_alpha_rad_s=(1.0, 1.0),
                internal_model_beta_rad2_s2=(1.0, 1.0),
            ),
            'internal_model_harmonics[1]',
        ),
        (ControllerParameters, dict(voltage_min_v=5.0, voltage_max_v=5.0), 'voltage_min_v'),
        (
            ControllerParameters,
            dict(internal_model_frequency_hz=60000.0),
            'internal_model_frequency_hz',
        ),  # above the Nyquist frequency of 10 us sampling
        (ControllerParameters, dict(error_gain_per_s='fast'), 'error_gain_per_s'),
        (ReferenceParameters, dict(waveform='square'), 'waveform'),
        (ReferenceParameters, dict(waveform='samples'), 'samples_file'),
    ],
)
def test_invalid_parameters_name_field_value_and_bound(cls, kwargs, field):
    with pytest.raises(ParameterError) as err:
        cls(**kwargs)
    assert err.value.field == field
    text = str(err.value)
    assert text.startswith(field + ' = ')
    assert 'must' in text or 'needs' in text


def test_presets():
    assert preset('low-damping').damping_ratio == 0.05
    assert preset('fn-low').resonance_frequency_hz == pytest.approx(2320.0)
    assert preset('fn-high').resonance_frequency_hz == pytest.approx(3480.0)
    with pytest.raises(ParameterError, match='preset'):
        preset('soft')


def test_low_pass_filter_is_eq10_without_harmonics():
    f = UDEFilter.low_pass(1e-3)
    s = 2j * math.pi * 50.0
    assert complex(f.gf(s)) == pytest.approx(1 / (1e-3 * s + 1))
    c = ControllerParameters(
        internal_model_harmonics=(), internal_model_alpha_rad_s=(), internal_model_beta_rad2_s2=()
    )
    assert c.discretise().order == 1


def test_paper_yaml_files_are_the_paper_gains():
    for f in (100.0, 1100.0):
        cfg = build_config(files=[CONFIG / f'paper_{int(f)}hz.yaml'])
        assert cfg.controller == ControllerParameters(internal_model_frequency_hz=f)
        assert cfg.reference.frequency_hz == f
        assert cfg.controller.first_order_gain_m_per_v_s == pytest.approx(260000 * math.pi * 1e-6)
        assert cfg.controller.internal_model_beta_rad2_s2[0] == pytest.approx(810000 * math.pi**2)


@pytest.mark.parametrize('name', ['default', 'low-damping', 'fn-low', 'fn-high'])
def test_plant_yaml_files_match_presets(name):
    cfg = build_config(files=[CONFIG / f'plant_{name}.yaml'])
    assert cfg.plant == preset(name)


def test_yaml_unknown_keys_and_nodes_are_reported(tmp_path):
    bad_node = tmp_path / 'a.yaml'
    bad_node.write_text('ude_controler:\n  ros__parameters:\n    error_gain_per_s: 1.0\n')
    with pytest.raises(ConfigError, match="unknown node name 'ude_controler'.*ude_controller"):
        load_yaml(bad_node)
    bad_key = tmp_path / 'b.yaml'
    bad_key.write_text('ude_controller:\n  ros__parameters:\n    error_gain: 1.0\n')
    with pytest.raises(ConfigError, match="unknown parameter 'error_gain'"):
        load_yaml(bad_key)
    string_float = tmp_path / 'c.yaml'
    string_float.write_text('ude_controller:\n  ros__parameters:\n    error_gain_per_s: 1e5\n')
    with pytest.raises(ParameterError, match='write 1.0e-3'):
        build_config(files=[string_float])
    with pytest.raises(ConfigError, match='cannot read'):
        load_yaml(tmp_path / 'missing.yaml')


def test_overrides_and_precedence(tmp_path):
    y = tmp_path / 'p.yaml'
    y.write_text('piezo_plant:\n  ros__parameters:\n    damping_ratio: 0.2\n')
    cfg = build_config('low-damping', [y], ['controller.error_gain_per_s=1e5'], 100.0)
    assert cfg.plant.damping_ratio == 0.2  # file beats preset
    assert cfg.controller.error_gain_per_s == 1e5
    assert cfg.controller.internal_model_frequency_hz == 100.0
    assert cfg.reference.frequency_hz == 100.0
    cfg = build_config(
        overrides=[
            'ude_controller.internal_model_harmonics=[1, 3]',
            'controller.internal_model_alpha_rad_s=[1.0e3, 2.0e3]',
            'controller.internal_model_beta_rad2_s2=[1.0e6, 2.0e6]',
        ]
    )
    assert cfg.controller.internal_model_harmonics == (1, 3)
    with pytest.raises(ConfigError, match='did you mean'):
        build_config(overrides=['plant.damping=0.1'])
    with pytest.raises(ConfigError, match='KEY=VALUE'):
        build_config(overrides=['plant.damping_ratio'])
    with pytest.raises(ParameterError, match='sample_period_s'):
        build_config(overrides=['plant.sample_period_s=2e-5'])
    assert parse_value('1e-3') == 1e-3 and parse_value('true') is True


def test_sampled_reference_validation():
    s = Sampled((0.0, 1.0), (0.0, 2.0))
    assert float(s(0.25)) == pytest.approx(0.5)
    with pytest.raises(ParameterError, match=r'times_s\[1\]'):
        Sampled((0.0, 0.0), (1.0, 2.0))


def test_retuned_plant_applies_new_sensor_noise():
    from ude_piezo_control.core.plant import Plant

    p = PlantParameters(sensor_resolution_m=0.0)
    plant = Plant(p.model())
    plant.step(1.0)
    assert plant.measurement == plant.position_m
    plant.retune(p.replace(sensor_noise_std_m=1e-6).model())
    plant.step(1.0)
    assert plant.measurement != plant.position_m


def test_a_key_given_twice_in_a_file_is_refused(tmp_path):
    """PyYAML would keep the second value silently; the loader names both lines."""
    path = tmp_path / 'twice.yaml'
    path.write_text(
        'ude_controller:\n  ros__parameters:\n    harmonic_suppression:\n      learning: false\n'
        '    harmonic_suppression:\n      learning: true\n'
    )
    with pytest.raises(
        ConfigError, match=r"'harmonic_suppression' is given twice \(line 3 and line 5\)"
    ):
        build_config('default', [path])
