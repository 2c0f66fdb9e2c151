"""The controller node runs the UDE's harmonic suppression as the offline loop does.

A plain rclpy client (no node class of ours) closes the loop over ROS: it steps the stage
(the core's plant stepper, the plant node's physics without its node) and sends reference
and displacement in lockstep. The node's commands must equal, sample for sample, those of the
offline loop (``ClosedLoop``, the compiled kernel) on the same plant, controller and
reference; the learning must have updated in both; a reference that leaves the definition
turns the feedforward off with one fault; a parameter change starts the learning again.
"""

from __future__ import annotations

import numpy as np
from ros_client import PlainClient, cli

F_HZ = 1100.0
STEPS = 2400  # 26.4 learning blocks of one period (91 samples)
FOREIGN_FROM = 18 * 91  # the end of the 18th learning block


def _config():
    from ude_piezo_control.config import build_config

    return build_config(
        files=['config/tuned_default_1100hz.yaml'],
        overrides=['harmonic_suppression.feedforward=true', 'harmonic_suppression.learning=true'],
    )


def _offline(cfg, steps):
    from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers

    loop = ClosedLoop(cfg.plant, cfg.controller, cfg.reference.build())
    out = signal_buffers(steps, cfg.plant.sample_period_s)
    for a in range(0, steps, 1000):  # chunks that do not fall on the learning blocks
        loop.advance(out, a, min(steps, a + 1000))
    return out, loop


def test_node_commands_equal_the_offline_loop_with_suppression(context):
    from rclpy.parameter import Parameter

    from ude_piezo_control.core.plant import Plant
    from ude_piezo_control.nodes import controller_node

    cfg = _config()
    out, loop = _offline(cfg, FOREIGN_FROM)
    assert loop.suppression is not None and loop.suppression.block == 91
    values = {k: v for k, v in cfg.controller.as_dict().items() if k != 'sample_period_s'}
    values['reference_ahead_source'] = 'definition'
    for k, v in cfg.reference.as_dict().items():
        if k != 'sample_period_s':
            values['reference_ahead.' + k] = v
    values['command_slew_bound_v'] = 0.0
    ctrl = controller_node.make_node(
        context=context, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()]
    )
    client = PlainClient(context, ctrl, 'suppression_client', timeout_s=60.0)
    try:
        client.match()
        plant = Plant(cfg.plant.model())
        ref = cfg.reference.build()
        r_all = np.asarray(ref(np.arange(STEPS, dtype=np.float64) * cfg.plant.sample_period_s))
        learned = None
        for k in range(STEPS):
            if k == FOREIGN_FROM:
                learned = (ctrl.suppression.updates, ctrl.suppression._u.copy())
            r = float(r_all[k]) + (1e-9 if k >= FOREIGN_FROM else 0.0)
            plant.step(client.command(r, plant.measurement))
        got = client.got
        # Sample for sample the offline loop's commands, while the reference is the definition.
        np.testing.assert_array_equal(np.array(got[:FOREIGN_FROM]), out.command_v)
        assert learned is not None and learned[0] == loop.suppression.updates == 18
        np.testing.assert_array_equal(learned[1], loop.suppression._u)
        assert np.all(learned[1] != 0)  # the learning acts on every harmonic it learns
        reports = [f for f in ctrl.faults if 'harmonic suppression' in f]
        assert len(reports) == 1 and f'sample {FOREIGN_FROM}' in reports[0]
        assert ctrl.suppression.reference is None  # the feedforward is off from there
        assert np.all(np.isfinite(got))
        # A parameter change: the learning starts again from nothing.
        ctrl.set_parameters([Parameter('harmonic_suppression.learning_gain', value=0.4)])
        client.command(r_all[-1], plant.measurement)
        assert ctrl.suppression.updates == 0 and not np.any(ctrl.suppression._u)
        assert ctrl.supervisor.suppression is ctrl.suppression
    finally:
        client.close()


def test_experiment_with_suppression_equals_simulate(tmp_path, domain_id):
    """The shipped suppression config through the graph (one process), sample-exact."""
    args = ['--config', 'config/suppressed_default_1100hz.yaml', '--duration', '0.03', '--json']
    live, err = cli(
        'experiment', *args, '--bag', str(tmp_path / 'bag'), domain_id=domain_id, timeout_s=300
    )
    offline, _ = cli('simulate', *args, domain_id=domain_id, timeout_s=300)
    keys = ('rms_error_m', 'max_abs_error_m', 'rms_ref_error_m', 'startup_max_abs_ref_error_m')
    assert {k: live[k] for k in keys} == {k: offline[k] for k in keys}
    assert 'harmonic suppression' not in err  # the graph's reference is the definition
