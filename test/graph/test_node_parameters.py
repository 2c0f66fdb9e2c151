"""Node parameters: declared from the core's specs, YAML, rejection, runtime changes."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.config import build_config
from ude_piezo_control.core.plant import Plant
from ude_piezo_control.core.ude import ControllerParameters, UDEController
from ude_piezo_control.nodes.graph import GraphError, InProcessGraph, executable, node_parameters

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.fixture
def ros_context(domain_id):
    import rclpy
    from rclpy.context import Context

    contexts = []

    def make(args=()):
        ctx = Context()
        rclpy.init(
            context=ctx, domain_id=domain_id, args=['test', '--ros-args', *args] if args else None
        )
        contexts.append(ctx)
        return ctx

    yield make
    for ctx in contexts:
        ctx.try_shutdown()


def set_param(node, name, value):
    from rclpy.parameter import Parameter

    return node.set_parameters([Parameter(name, value=value)])[0]


def test_yaml_declares_the_paper_100hz_experiment(ros_context):
    from ude_piezo_control.nodes import controller_node, reference_node

    ctx = ros_context(['--params-file', str(CONFIG / 'paper_100hz.yaml')])
    ctrl = controller_node.make_node(context=ctx)
    ref = reference_node.make_node(context=ctx)
    try:
        assert ctrl.params == ControllerParameters(internal_model_frequency_hz=100.0)
        assert ref.params.frequency_hz == 100.0
        d = ctrl.describe_parameter('error_gain_per_s')
        assert '1/s' in d.description and not d.read_only
        # The documented bound of every rate gain: 1 .. 1e9 rad/s (core/ude.py notes).
        assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (
            1.0,
            1e9,
        )
        assert ctrl.describe_parameter('sample_period_s').read_only
        assert list(ctrl.get_parameter('internal_model_harmonics').value) == [1]
    finally:
        ctrl.destroy_node()
        ref.destroy_node()


def test_runtime_changes_are_validated(ros_context):
    from ude_piezo_control.nodes import controller_node, plant_node

    ctx = ros_context()
    ctrl = controller_node.make_node(context=ctx)
    plant = plant_node.make_node(context=ctx, parameter_overrides=[])
    try:
        r = set_param(ctrl, 'error_gain_per_s', 0.0)  # below the bound of 1 rad/s
        assert not r.successful and 'error_gain_per_s' in r.reason
        r = set_param(ctrl, 'error_gain_per_s', 1e308)  # the red team's value
        assert not r.successful and 'error_gain_per_s' in r.reason
        r = set_param(ctrl, 'error_gain_per_s', -5.0)  # ROS's own range check
        assert not r.successful
        r = set_param(ctrl, 'voltage_min_v', 20.0)  # invalid together with voltage_max_v
        assert not r.successful and 'voltage_max_v' in r.reason
        r = set_param(ctrl, 'internal_model_harmonics', [1, 3])
        assert not r.successful and 'one value per harmonic' in r.reason
        r = set_param(ctrl, 'sample_period_s', 2e-5)
        assert not r.successful and 'read-only' in r.reason.lower()
        r = set_param(ctrl, 'error_gain_per_s', 'fast')
        assert not r.successful
        assert ctrl.params == ControllerParameters()  # nothing was changed
        r = set_param(ctrl, 'error_gain_per_s', 1.0e5)
        assert r.successful
        r = set_param(plant, 'input_voltage_max_v', 100.0)  # hardware limit: read-only
        assert not r.successful
        r = set_param(plant, 'damping_ratio', 20.0)
        assert not r.successful
    finally:
        ctrl.destroy_node()
        plant.destroy_node()


def test_runtime_change_is_applied_between_samples(domain_id):
    cfg = build_config(frequency_hz=1100.0)
    steps = 4000
    params = node_parameters(cfg, steps * cfg.sample_period_s, 'lockstep', True, True)
    from rclpy.parameter import Parameter

    with InProcessGraph(params, domain_id=domain_id) as g:
        assert g.spin_until(lambda: g.plant.plant.step_index >= 1500, 30.0)
        ok = g.controller.set_parameters([Parameter('error_gain_per_s', value=1.0e5)])[0]
        assert ok.successful
        g.run_until_finished(60.0)
        g.spin_until(lambda: g.recorder.counts['/voltage'] >= steps, 5.0)
        ((at, changed),) = g.controller.changes_applied
        assert changed == {'error_gain_per_s': 1.0e5}
        from ude_piezo_control.bag.cdr import decode_float64_many

        u_ros = decode_float64_many(b''.join(g.recorder.payloads['/voltage']), steps)
    assert 1500 <= at < 1600
    # Offline: the same steppers, the design swapped exactly before sample `at`.
    plant = Plant(cfg.plant.model())
    ctrl = UDEController(cfg.controller.discretise())
    r = build_reference(cfg)(np.arange(steps) * cfg.sample_period_s)
    u_off = np.empty(steps)
    for k in range(steps):
        if k == at:
            ctrl.retune(cfg.controller.replace(error_gain_per_s=1.0e5).discretise())
        u_off[k] = ctrl.update(float(r[k]), plant.measurement)
        plant.step(u_off[k])
    np.testing.assert_array_equal(u_ros, u_off)
    # And the change mattered: without it the commands differ after `at`.
    plain = UDEController(cfg.controller.discretise())
    plant = Plant(cfg.plant.model())
    u_plain = np.empty(steps)
    for k in range(steps):
        u_plain[k] = plain.update(float(r[k]), plant.measurement)
        plant.step(u_plain[k])
    assert np.array_equal(u_plain[:at], u_ros[:at])
    assert not np.allclose(u_plain[at + 10 :], u_ros[at + 10 :])


def test_mismatched_sample_periods_are_reported(domain_id):
    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'lockstep', True, True)
    params['reference_generator']['sample_period_s'] = 2e-5
    with InProcessGraph(params, domain_id=domain_id) as g:
        with pytest.raises(GraphError, match='sample period'):
            g.run_until_finished(20.0)
    # The controller checks /clock against its own count with use_sim_time (the graph runs it
    # without: the reference generator's check above covers the shipped graph).
    params = node_parameters(cfg, 0.01, 'lockstep', True, True)
    params['ude_controller']['sample_period_s'] = 2e-5
    params['ude_controller']['use_sim_time'] = True
    params['piezo_plant']['min_clock_subscribers'] += 1
    with InProcessGraph(params, domain_id=domain_id) as g:
        with pytest.raises(GraphError, match='another sample period'):
            g.run_until_finished(20.0)


@pytest.mark.parametrize(
    'exe, arg, needle',
    [
        (
            'controller_node',
            'design_model.first_order_gain_m_per_v_s:=0.0',
            'design_model.first_order_gain_m_per_v_s',
        ),
        ('plant_node', 'input_voltage_min_v:=20.0', 'input_voltage_min_v'),
        ('reference_node', 'waveform:=square', 'waveform'),
        ('controller_node', 'error_gain_per_s:=fast', 'error_gain_per_s'),
        ('controller_node', 'internal_model_frequency_hz:=100000.0', 'Nyquist'),
        ('reference_node', 'waveform:=samples', 'samples_file'),
        # an earlier version's name: refused with the new one
        (
            'controller_node',
            'model_gain_m_per_v_s:=0.9',
            "renamed to 'design_model.first_order_gain_m_per_v_s'",
        ),
    ],
)
def test_invalid_start_parameters_exit_with_one_line(exe, arg, needle, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run(
        [executable(exe), '--ros-args', '-p', arg],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and 'Traceback' not in r.stderr


def test_empty_harmonics_from_yaml_give_the_low_pass_filter(ros_context, tmp_path):
    # ROS cannot type an empty list; the arrays are dynamically typed and checked by us.
    from ude_piezo_control.nodes import controller_node

    y = tmp_path / 'lpf.yaml'
    y.write_text(
        'ude_controller:\n  ros__parameters:\n    internal_model_harmonics: []\n'
        '    internal_model_alpha_rad_s: []\n    internal_model_beta_rad2_s2: []\n'
        '    filter_alpha_rad_s: 3000.0\n'
    )
    ctx = ros_context(['--params-file', str(y)])
    ctrl = controller_node.make_node(context=ctx)
    try:
        assert ctrl.params.internal_model_harmonics == ()
        assert ctrl.controller.design.order == 1
        r = set_param(ctrl, 'internal_model_harmonics', [1.5])
        assert not r.successful and 'integer' in r.reason
    finally:
        ctrl.destroy_node()
