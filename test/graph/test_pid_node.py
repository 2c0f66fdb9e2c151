"""The controller node hosts the PID baseline (controller_type:=pid), driven by plain rclpy.

The client (rclpy alone, no class of ours) plays plant and reference in lockstep: it sends the
k-th ``reference`` and ``displacement`` and waits for the k-th ``voltage``. The expected
commands are the textbook parallel PID written out below from its difference equations
(backward-Euler filtered derivative, forward-Euler integral, back-calculation), not from the
package's realisation; parameters of the wrong type are refused, the type is read-only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ros_client import PlainClient, cli

KP, TI, TD, N, TT = 2.0e5, 1.2e-4, 3.0e-5, 10.0, 6.0e-5
TS = 1.0e-5
VMIN, VMAX = -0.5, 0.5  # command limits within the amplifier's -2 .. 12 V


def textbook_pid(r: np.ndarray, y: np.ndarray) -> np.ndarray:
    """u_k of the parallel PID, sample by sample, by the equations of the baselines' notes."""
    ad = TD / (TD + N * TS)
    bd = KP * TD * N / (TD + N * TS)
    i = d = e_prev = 0.0
    out = []
    for rk, yk in zip(r, y):
        e = rk - yk
        d = ad * d + bd * (e - e_prev)
        u = KP * e + i + d
        cmd = min(max(u, VMIN), VMAX)
        i = i + KP * TS / TI * e + TS / TT * (cmd - u)
        e_prev = e
        out.append(cmd)
    return np.array(out)


def _pid_overrides(**extra):
    from rclpy.parameter import Parameter

    values = {
        'controller_type': 'pid',
        'proportional_gain_v_per_m': KP,
        'integral_time_s': TI,
        'derivative_time_s': TD,
        'derivative_filter_n': N,
        'tracking_time_s': TT,
        'voltage_min_v': VMIN,
        'voltage_max_v': VMAX,
        **extra,
    }
    return [Parameter(k, value=v) for k, v in values.items()]


def test_pid_node_answers_a_plain_client_with_the_textbook_pid(context):
    from ude_piezo_control.nodes import controller_node

    # The arithmetic under test, not the watchdog: the synthetic measurement (noise, a burst)
    # moves the command by more than the slew rule's 0.1 V a sample.
    ctrl = controller_node.make_node(
        context=context, parameter_overrides=_pid_overrides(command_slew_bound_v=0.0)
    )
    client = PlainClient(context, ctrl, 'pid_client')
    try:
        assert type(ctrl.params).__name__ == 'PIDParameters'
        assert ctrl.describe_parameter('controller_type').read_only
        client.match()
        rng = np.random.default_rng(11)
        steps = 300
        t = np.arange(steps) * TS
        r = 1e-6 + 1e-6 * np.sin(2 * math.pi * 1100.0 * t)
        y = 1e-6 * np.sin(2 * math.pi * 1100.0 * t - 0.4) + 5e-9 * rng.normal(size=steps)
        # A burst 1.5 um off (inside the divergence watchdog's 2 um): the command saturates,
        # the anti-windup acts.
        y[150:160] = r[150:160] + 1.5e-6
        got = [client.command(r[k], y[k]) for k in range(steps)]
        want = textbook_pid(r, y)
        assert np.min(got) == VMIN and np.max(got) == VMAX  # the commands did saturate
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    finally:
        client.close()


def test_pid_node_refuses_the_ude_parameters_and_keeps_its_type(context):
    from rclpy.parameter import Parameter

    from ude_piezo_control.core.errors import ParameterError
    from ude_piezo_control.nodes import controller_node

    with pytest.raises(ParameterError, match='error_gain_per_s.*unknown parameter'):
        controller_node.make_node(
            context=context, parameter_overrides=_pid_overrides(error_gain_per_s=2e5)
        )
    with pytest.raises(ParameterError, match='controller_type'):
        controller_node.make_node(
            context=context, parameter_overrides=[Parameter('controller_type', value='lqr')]
        )
    ctrl = controller_node.make_node(context=context, parameter_overrides=_pid_overrides())
    try:
        r = ctrl.set_parameters([Parameter('controller_type', value='ude')])[0]
        assert not r.successful
        r = ctrl.set_parameters([Parameter('proportional_gain_v_per_m', value=1e12)])[0]
        assert not r.successful and 'proportional_gain_v_per_m' in r.reason
        r = ctrl.set_parameters([Parameter('voltage_max_v', value=50.0)])[0]  # > amplifier
        assert not r.successful and 'input_voltage_max_v' in r.reason
        r = ctrl.set_parameters([Parameter('proportional_gain_v_per_m', value=1.5e5)])[0]
        assert r.successful
    finally:
        ctrl.destroy_node()


def _cli(*args, domain_id):
    return cli(*args, domain_id=domain_id)[0]


@pytest.mark.parametrize('processes', [False, True])
def test_experiment_with_the_pid_equals_simulate_with_the_pid(tmp_path, domain_id, processes):
    """The issue's check: the PID through the graph is sample-exact with the offline loop."""
    extra = ['--processes'] if processes else []
    bag = [] if processes else ['--bag', str(tmp_path / 'bag')]
    live = _cli(
        'experiment', '--controller', 'pid', '--duration', '0.1', '--json', *bag, *extra,
        domain_id=domain_id,
    )  # fmt: skip
    offline = _cli(
        'simulate', '--controller', 'pid', '--duration', '0.1', '--json', domain_id=domain_id
    )
    keys = ('rms_error_m', 'max_abs_error_m', 'rms_ref_error_m', 'rma', 'stable', 'steps')
    assert {k: live[k] for k in keys} == {k: offline[k] for k in keys}
    assert live['controller_type'] == offline['controller_type'] == 'pid'
    if processes:
        return  # the same run in other processes: the UDE and the bag are checked once below
    # Not the UDE by another name: the Ziegler-Nichols PID tracks 1100 Hz far worse.
    ude = _cli('simulate', '--duration', '0.1', '--json', domain_id=domain_id)
    assert ude['controller_type'] == 'ude'
    assert live['rms_error_m'] > 5 * ude['rms_error_m']
    analysed = _cli('analyze', str(tmp_path / 'bag'), '--json', domain_id=domain_id)
    assert {k: analysed[k] for k in keys} == {k: offline[k] for k in keys}
    assert analysed['controller_type'] == 'pid'


def test_the_trajectory_reference_path_is_sample_exact_over_ros(tmp_path, domain_id):
    """controller.reference_path=trajectory through the graph equals the offline loop."""
    args = ['--set', 'controller.reference_path=trajectory', '--duration', '0.05', '--json']
    live = _cli('experiment', *args, '--bag', str(tmp_path / 'bag'), domain_id=domain_id)
    offline = _cli('simulate', *args, domain_id=domain_id)
    keys = ('rms_error_m', 'max_abs_error_m', 'rms_ref_error_m', 'rma', 'stable', 'steps')
    assert {k: live[k] for k in keys} == {k: offline[k] for k in keys}
    # y_m = r on this path: e_m and e_r are the same error.
    assert live['rms_error_m'] == pytest.approx(live['rms_ref_error_m'], rel=1e-6)
