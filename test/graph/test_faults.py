"""Bad input and faults, tried against the running nodes with clients of the test's own."""

import math
import os
import select
import signal
import subprocess
import time

import numpy as np
import pytest
from std_msgs.msg import Float64

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.common import loop_qos
from ude_piezo_control.nodes.graph import (
    GraphError,
    InProcessGraph,
    executable,
    node_parameters,
    run_graph,
)

TS = 1.0e-3


def wall_config():
    # 100 Hz: the internal model must lie below the Nyquist frequency of 1 kHz sampling.
    return build_config(
        frequency_hz=100.0,
        overrides=[f'{c}.sample_period_s={TS}' for c in ('plant', 'controller', 'reference')]
        + ['controller.error_gain_per_s=100.0'],
    )


class Probe:
    """A node of the test's own: publishes on some topics, records others."""

    def __init__(self, g, name='probe'):
        from rclpy.node import Node

        self.node = Node(name, context=g.context)
        self.got = {}
        g.executor.add_node(self.node)
        g.nodes.append(self.node)

    def listen(self, topic, msg_type=Float64):
        self.got[topic] = []
        self.node.create_subscription(
            msg_type, topic, lambda m: self.got[topic].append(m.data), loop_qos()
        )

    def publisher(self, topic):
        return self.node.create_publisher(Float64, topic, loop_qos())


def test_non_finite_and_out_of_range_measurements_hold_a_safe_output(domain_id):
    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id, nodes=('controller',)) as g:
        p = Probe(g)
        p.listen('voltage')
        y_pub, r_pub = p.publisher('displacement'), p.publisher('reference')
        ctrl = g.controller
        assert g.spin_until(
            lambda: (
                y_pub.get_subscription_count()
                and r_pub.get_subscription_count()
                and ctrl.pub_u.subscription_count()
            ),
            10.0,
        )
        r_pub.publish(Float64(data=1e-6))
        assert g.spin_until(lambda: ctrl._latest_r is not None, 5.0)
        for y in [0.5e-6, 0.6e-6]:
            y_pub.publish(Float64(data=y))
        assert g.spin_until(lambda: len(p.got['voltage']) >= 2, 5.0)
        held = p.got['voltage'][-1]
        states = ctrl.controller.state
        for bad in [math.nan, math.inf, -math.inf, 1.0, -1e-3]:  # 1 m: no stage goes there
            y_pub.publish(Float64(data=bad))
        assert g.spin_until(lambda: len(p.got['voltage']) >= 7, 5.0)
        assert p.got['voltage'][2:7] == [held] * 5  # finite, the last good command
        assert ctrl.bad_measurements == 5
        assert ctrl.controller.state == states  # the states never saw the bad samples
        y_pub.publish(Float64(data=0.7e-6))  # valid data returns: control resumes
        assert g.spin_until(lambda: len(p.got['voltage']) >= 8, 5.0)
        assert p.got['voltage'][7] != held and math.isfinite(p.got['voltage'][7])
        assert ctrl.controller.state != states


def _controller_answers(domain_id, references, measurements):
    """A lone wall-clock controller fed (r_i, then y_i) pairs by a client of ours.

    Each r_i is seen to arrive (its subscription's callback ran) before y_i is published, so
    y_i is answered with r_i. Returns (voltages, reference-model values, bad-input counts) as
    they arrive on the controller's topics, and the node.
    """
    from std_msgs.msg import UInt64

    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    # The reference jumps by tens of micrometres from one message to the next: the command
    # follows by volts, which the watchdog's slew rule would trip on; this is about clipping.
    params['ude_controller']['command_slew_bound_v'] = 0.0
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id, nodes=('controller',)) as g:
        p = Probe(g)
        p.listen('voltage')
        p.listen('/ude_controller/reference_model')
        p.listen('/ude_controller/bad_inputs', UInt64)
        y_pub, r_pub = p.publisher('displacement'), p.publisher('reference')
        ctrl = g.controller
        arrived = []
        on_r = ctrl.sub_r.callback
        ctrl.sub_r.callback = lambda msg: (arrived.append(msg), on_r(msg))  # raw bytes
        assert g.spin_until(
            lambda: (
                y_pub.get_subscription_count()
                and r_pub.get_subscription_count()
                and ctrl.pub_u.subscription_count()
                and ctrl.pub_ym.publisher.get_subscription_count()
                and ctrl.pub_bad.get_subscription_count()
            ),
            10.0,
        )
        for i, (r, y) in enumerate(zip(references, measurements)):
            r_pub.publish(Float64(data=r))
            assert g.spin_until(lambda i=i: len(arrived) == i + 1, 5.0)
            y_pub.publish(Float64(data=y))
            assert g.spin_until(
                lambda i=i: (
                    len(p.got['voltage']) == i + 1
                    and len(p.got['/ude_controller/reference_model']) == i + 1
                ),
                5.0,
            )
        bad = p.got['/ude_controller/bad_inputs']
        assert g.spin_until(lambda: len(bad) == sum(not math.isfinite(r) for r in references), 5.0)
        return p.got['voltage'], p.got['/ude_controller/reference_model'], bad, ctrl


def test_reference_outside_the_travel_is_clipped(domain_id, fresh_domain_id):
    # Outside the travel 0..38 um the controller must act exactly as if the bound had been
    # sent, and a non-finite reference as if the last valid one had: compare what arrives on
    # its topics for the raw references with what arrives for the clipped ones (two fresh
    # controllers). The reference model y_m is driven by the reference alone.
    ys = [0.5e-6, 0.6e-6, 0.7e-6, 0.8e-6, 0.9e-6]
    raw = [100e-6, 39e-6, -5e-6, math.nan, 20e-6]
    clipped = [38e-6, 38e-6, 0.0, 0.0, 20e-6]
    u_raw, ym_raw, bad_raw, ctrl = _controller_answers(domain_id, raw, ys)
    u_ref, ym_ref, bad_ref, _ = _controller_answers(fresh_domain_id(), clipped, ys)
    assert u_raw == u_ref and ym_raw == ym_ref  # bit for bit
    assert all(math.isfinite(v) for v in u_raw + ym_raw)
    assert len(set(ym_ref)) == len(ym_ref)  # y_m moved with the reference: not vacuous
    assert ctrl.clipped_references == 3 and ctrl.bad_references == 1
    assert bad_raw == [1] and bad_ref == []  # ~/bad_inputs counts the non-finite reference


def test_reference_node_clips_what_it_publishes_to_the_travel(domain_id):
    # The reference generator in lockstep, ticked by /clock from a client of ours: what arrives
    # on `reference` is y_r(k T_s) = offset + A sin(2 pi f k T_s + phase) clipped to 0..38 um,
    # computed here with numpy from the parameters.
    from rosgraph_msgs.msg import Clock

    f, ts, amp, offset, phase = 1000.0, 1e-5, 21e-6, 19e-6, -math.pi / 2
    cfg = build_config(
        frequency_hz=f, overrides=[f'reference.amplitude_m={amp}', f'reference.offset_m={offset}']
    )
    assert (cfg.reference.sample_period_s, cfg.reference.phase_rad) == (ts, phase)
    params = node_parameters(cfg, 0.01, 'lockstep', False, True)
    params['reference_generator']['use_sim_time'] = False
    n = 200  # two periods
    with InProcessGraph(params, domain_id=domain_id, nodes=('reference',)) as g:
        p = Probe(g)
        p.listen('reference')
        clock = p.node.create_publisher(Clock, '/clock', loop_qos())
        assert g.spin_until(
            lambda: (
                clock.get_subscription_count()
                and g.reference.pub.publisher.get_subscription_count()
            ),
            10.0,
        )
        for k in range(n):
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(k * 10_000, 1_000_000_000)
            clock.publish(msg)
        assert g.spin_until(lambda: len(p.got['reference']) == n, 10.0)
    got = np.array(p.got['reference'])
    t = np.arange(n) * ts
    want = np.clip(offset + amp * np.sin(2 * np.pi * f * t + phase), 0.0, 38e-6)
    assert np.max(np.abs(got - want)) <= 1e-18
    top, bottom = want == 38e-6, want == 0.0
    assert top.sum() > 10 and bottom.sum() > 10  # both bounds were reached and held
    assert np.all(got[top] == 38e-6) and np.all(got[bottom] == 0.0)
    assert got.max() == 38e-6 and got.min() == 0.0


def test_silent_plant_gets_the_safe_voltage_and_resumes(domain_id):
    cfg = wall_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    params['ude_controller']['measurement_timeout_s'] = 0.1
    params['ude_controller']['safe_voltage_v'] = 0.25
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id, nodes=('controller',)) as g:
        p = Probe(g)
        p.listen('voltage')
        y_pub, r_pub = p.publisher('displacement'), p.publisher('reference')
        ctrl = g.controller
        assert g.spin_until(
            lambda: y_pub.get_subscription_count() and ctrl.pub_u.subscription_count(),
            10.0,
        )
        r_pub.publish(Float64(data=1e-6))
        assert g.spin_until(lambda: ctrl._latest_r is not None, 5.0)
        y_pub.publish(Float64(data=0.5e-6))
        assert g.spin_until(lambda: len(p.got['voltage']) == 1, 5.0)
        # The plant stops: within the timeout (+ the 50 ms watchdog period) the controller
        # publishes its safe voltage and reports the fault.
        assert g.spin_until(lambda: len(p.got['voltage']) == 2, 2.0)
        assert p.got['voltage'][1] == 0.25 and ctrl.faults and 'silent' in ctrl.faults[0]
        y_pub.publish(Float64(data=0.5e-6))
        assert g.spin_until(lambda: len(p.got['voltage']) == 3, 5.0)
        assert g.spin_until(lambda: not ctrl._silent, 1.0)  # resumed (next watchdog turn)


def test_silent_controller_makes_the_plant_ramp_to_safe(domain_id):
    # A client of ours commands 8 V once and falls silent. The plant samples at 1 kHz; with
    # command_timeout_s = 0.05 and safe_ramp_v_per_s = 50 it must hold 8 V for 50 ms after the
    # command arrived, then step its input by 50 V/s * 1 ms = 0.05 V per sample down to the
    # safe 1 V: 140 samples, 0.14 s. The input it hands the stage is logged at every sample.
    timeout_s, ramp_v_per_s, safe_v, start_v = 0.05, 50.0, 1.0, 8.0
    cfg = wall_config()
    params = node_parameters(cfg, 10.0, 'wallclock', False, True)  # ends before that
    params['piezo_plant'].update(
        min_subscribers=0,
        command_timeout_s=timeout_s,
        safe_ramp_v_per_s=ramp_v_per_s,
        safe_voltage_v=safe_v,
    )
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id, nodes=('plant',)) as g:
        p = Probe(g)
        u_pub = p.publisher('voltage')
        plant = g.plant
        applied = []  # (monotonic ns, input) of every sample the plant takes
        stage_step = plant.plant.step
        plant.plant.step = lambda u, *a: (
            applied.append((time.monotonic_ns(), u)),
            stage_step(u, *a),
        )[1]
        assert g.spin_until(lambda: u_pub.get_subscription_count() > 0, 10.0)
        sent_ns = time.monotonic_ns()
        u_pub.publish(Float64(data=start_v))
        assert g.spin_until(lambda: plant._last_cmd == start_v, 5.0)
        seen_ns = time.monotonic_ns()  # the command arrived between sent_ns and seen_ns
        assert g.spin_until(lambda: applied and applied[-1][1] == safe_v, 3.0)
        assert g.spin_until(lambda: sum(u == safe_v for _, u in applied) >= 20, 3.0)
        assert plant.faults and 'no command' in plant.faults[0]
        u_pub.publish(Float64(data=3.0))
        assert g.spin_until(lambda: applied[-1][1] == 3.0, 5.0)
        assert not plant.command_watchdog.timed_out
    t_ns = np.array([t for t, _ in applied])
    u = np.array([v for _, v in applied])
    held = np.flatnonzero(u == start_v)
    first, last = held[0], held[-1] + 1  # the first ramped sample
    assert np.all(u[first:last] == start_v)
    safe = np.flatnonzero(u == safe_v)
    safe = safe[safe > last]
    ramp = u[last : safe[0] + 1]
    steps_v = np.diff(np.concatenate([[start_v], ramp]))
    # V/s in wall time: the step per sample over the typical time between samples.
    spacing_s = float(np.median(np.diff(t_ns[last - 1 : safe[0] + 1]))) * 1e-9
    wall_rate = -float(np.median(steps_v)) / spacing_s
    print(
        f'\nramp: held {start_v} V for {(t_ns[last] - seen_ns) * 1e-9:.4f} s after the '
        f'command, {ramp.size} samples of {steps_v[0]:+.4f} V to {safe_v} V in '
        f'{(t_ns[safe[0]] - t_ns[last - 1]) * 1e-9:.4f} s ({wall_rate:.1f} V/s)'
    )
    # The timeout: no ramp before 50 ms had passed since the command was sent; the last sample
    # at 8 V was taken no later than 50 ms after it arrived (+5 ms: the plant reads its clock a
    # moment before the logged call, and a loaded machine may preempt it in between).
    assert (t_ns[last] - sent_ns) * 1e-9 > timeout_s
    assert (t_ns[last - 1] - seen_ns) * 1e-9 <= timeout_s + 5e-3
    # The rate: 0.05 V per sample, 7 V / 0.05 V = 140 samples (one more if rounding on the way
    # leaves the 140th a hair above 1 V), then the safe voltage held until commands return.
    per_sample_v = ramp_v_per_s * TS
    k = np.arange(1, ramp.size + 1)
    assert np.allclose(ramp, np.maximum(start_v - per_sample_v * k, safe_v), rtol=0, atol=1e-9)
    assert ramp.size - round((start_v - safe_v) / per_sample_v) in (0, 1)
    end = np.flatnonzero(u == 3.0)[0]
    assert np.all(u[safe[0] : end] == safe_v)
    # In wall time (a loaded machine delays some samples, not most).
    assert wall_rate == pytest.approx(ramp_v_per_s, rel=0.1)


def test_amplifier_limits_hold_whatever_the_controller_sends(domain_id):
    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'lockstep', False, True)
    params['piezo_plant']['min_subscribers'] = 0
    params['piezo_plant']['min_clock_subscribers'] = 0
    with InProcessGraph(params, domain_id=domain_id, nodes=('plant',)) as g:
        p = Probe(g)
        u_pub = p.publisher('voltage')
        plant = g.plant
        assert g.spin_until(lambda: u_pub.get_subscription_count() > 0, 10.0)
        for u in [500.0, -300.0, math.nan, 11.0]:
            u_pub.publish(Float64(data=u))
        assert g.spin_until(lambda: plant.plant.step_index == 4, 5.0)
        # DAC delay of one sample: after 4 commands the applied one is the third.
        assert plant.plant.applied_voltage_v == -2.0  # -300 V clipped to the lower limit
        assert plant.nonfinite_commands == 1
        from rclpy.parameter import Parameter

        r = plant.set_parameters([Parameter('input_voltage_max_v', value=200.0)])[0]
        assert not r.successful  # cannot be widened at run time


def test_killed_node_ends_the_run_with_a_clear_report(tmp_path, domain_id):
    # --processes: SIGKILL the controller mid-run; the run ends with the reason, the bag up to
    # that moment is readable.
    from ude_piezo_control.bag.reader import read_bag
    from ude_piezo_control.bag.writer import BagWriter

    cfg = build_config()
    bag = tmp_path / 'run'
    writer = BagWriter(bag)
    killed = []

    def kill_controller(rec, procs):
        if not killed and rec.counts['/voltage'] >= 2000:
            procs['controller'].send_signal(signal.SIGKILL)  # by its pid: ours
            killed.append(rec.counts['/voltage'])

    try:
        with pytest.raises(GraphError) as err:
            run_graph(
                cfg,
                5.0,
                processes=True,
                domain_id=domain_id,
                writer=writer,
                timeout_s=120.0,
                monitor=kill_controller,
            )
    finally:
        writer.close()
    assert 'controller_node exited with status -9' in str(err.value)
    data = read_bag(str(bag))
    assert data.topics['/voltage'].count >= killed[0]


def test_unknown_parameter_or_node_name_is_reported(tmp_path, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    r = subprocess.run(
        [executable('controller_node'), '--ros-args', '-p', 'error_gain:=1.0e5'],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert r.returncode == 2 and 'unknown parameter' in r.stderr and 'error_gain_per_s' in r.stderr
    y = tmp_path / 'p.yaml'
    y.write_text('ude_controler:\n  ros__parameters:\n    error_gain_per_s: 1.0e5\n')
    proc = subprocess.Popen(
        [executable('controller_node'), '--ros-args', '--params-file', str(y)],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # The warning comes first, at start-up: wait for a line, 30 s at most.
        ready, _, _ = select.select([proc.stderr], [], [], 30.0)
        assert ready, 'controller_node wrote nothing to stderr within 30 s'
        line = proc.stderr.readline()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert "'ude_controler' matches none of our nodes" in line and 'ude_controller' in line
