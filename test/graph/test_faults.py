"""Bad input and faults, tried against the running nodes with clients of the test's own."""

import math
import os
import signal
import subprocess

import pytest
from std_msgs.msg import Float64

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.common import loop_qos
from ude_piezo_control.nodes.graph import (GraphError, InProcessGraph, executable,
                                           node_parameters, run_graph)

TS = 1.0e-3


def wall_config():
    # 100 Hz: the internal model must lie below the Nyquist frequency of 1 kHz sampling.
    return build_config(frequency_hz=100.0, overrides=[f'{c}.sample_period_s={TS}'
                                   for c in ('plant', 'controller', 'reference')]
                        + ['controller.error_gain_per_s=100.0'])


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
        self.node.create_subscription(msg_type, topic,
                                      lambda m: self.got[topic].append(m.data), loop_qos())

    def publisher(self, topic):
        return self.node.create_publisher(Float64, topic, loop_qos())


def test_non_finite_and_out_of_range_measurements_hold_a_safe_output(domain_id):
    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('controller',)) as g:
        p = Probe(g)
        p.listen('voltage')
        y_pub, r_pub = p.publisher('displacement'), p.publisher('reference')
        ctrl = g.controller
        assert g.spin_until(lambda: y_pub.get_subscription_count() and
                            r_pub.get_subscription_count() and
                            ctrl.pub_u.publisher.get_subscription_count(), 10.0)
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


def test_reference_outside_the_travel_is_clipped(domain_id):
    cfg = build_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('controller',)) as g:
        p = Probe(g)
        r_pub = p.publisher('reference')
        ctrl = g.controller
        assert g.spin_until(lambda: r_pub.get_subscription_count() > 0, 10.0)
        for r in [100e-6, -5e-6, math.nan]:
            r_pub.publish(Float64(data=r))
        assert g.spin_until(lambda: ctrl._latest_r is not None, 5.0)
        g.spin_until(lambda: False, 0.2)
        assert ctrl._clean_r(100e-6) == 38e-6 and ctrl._clean_r(-5e-6) == 0.0
        assert ctrl._clean_r(math.nan) == 0.0  # the last valid one
        assert ctrl.clipped_references >= 2 and ctrl.bad_references >= 1


def test_silent_plant_gets_the_safe_voltage_and_resumes(domain_id):
    cfg = wall_config()
    params = node_parameters(cfg, 0.01, 'wallclock', False, True)
    params['ude_controller']['measurement_timeout_s'] = 0.1
    params['ude_controller']['safe_voltage_v'] = 0.25
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('controller',)) as g:
        p = Probe(g)
        p.listen('voltage')
        y_pub, r_pub = p.publisher('displacement'), p.publisher('reference')
        ctrl = g.controller
        assert g.spin_until(lambda: y_pub.get_subscription_count() and
                            ctrl.pub_u.publisher.get_subscription_count(), 10.0)
        r_pub.publish(Float64(data=1e-6))
        g.spin_until(lambda: ctrl._latest_r is not None, 5.0)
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
    cfg = wall_config()
    params = node_parameters(cfg, 0.4, 'wallclock', False, True)
    params['piezo_plant']['min_subscribers'] = 0
    params['piezo_plant']['command_timeout_s'] = 0.05
    params['piezo_plant']['safe_ramp_v_per_s'] = 50.0
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('plant',)) as g:
        p = Probe(g)
        u_pub = p.publisher('voltage')
        plant = g.plant
        assert g.spin_until(lambda: u_pub.get_subscription_count() > 0, 10.0)
        u_pub.publish(Float64(data=8.0))
        assert g.spin_until(lambda: plant._last_cmd == 8.0, 5.0)
        # No more commands: after 50 ms the plant ramps 8 V -> 0 V at 50 V/s (160 ms).
        assert g.spin_until(lambda: plant._last_cmd == 0.0, 2.0)
        assert plant.faults and 'no command' in plant.faults[0]
        u_pub.publish(Float64(data=3.0))
        assert g.spin_until(lambda: plant._last_cmd == 3.0, 5.0)
        assert not plant._timed_out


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
            run_graph(cfg, 5.0, processes=True, domain_id=domain_id, writer=writer,
                      timeout_s=120.0, monitor=kill_controller)
    finally:
        writer.close()
    assert 'controller_node exited with status -9' in str(err.value)
    data = read_bag(str(bag))
    assert data.topics['/voltage'].count >= killed[0]


def test_unknown_parameter_or_node_name_is_reported(tmp_path, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    r = subprocess.run([executable('controller_node'), '--ros-args', '-p',
                        'error_gain:=1.0e5'], capture_output=True, text=True, timeout=60,
                       env=env)
    assert r.returncode == 2 and "unknown parameter" in r.stderr and 'error_gain_per_s' in r.stderr
    y = tmp_path / 'p.yaml'
    y.write_text('ude_controler:\n  ros__parameters:\n    error_gain_per_s: 1.0e5\n')
    proc = subprocess.Popen([executable('controller_node'), '--ros-args', '--params-file',
                             str(y)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert "'ude_controler' matches none of our nodes" in line and 'ude_controller' in line
