"""Recording: bags readable by other tools, nothing lost, a killed recorder recovered."""

import os
import signal
import subprocess

import numpy as np

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.bag.recover import recover
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.nodes.experiment import experiment_run
from ude_piezo_control.nodes.graph import InProcessGraph, executable, node_parameters


def test_long_run_records_every_message(tmp_path, domain_id):
    # 20000 lockstep samples at the graph's full rate: recorded == published, per topic
    # (experiment_run raises if any topic is short).
    cfg = build_config(frequency_hz=1100.0)
    m = experiment_run(cfg, 0.2, bag_dir=str(tmp_path / 'run'), domain_id=domain_id)
    loop = ('/clock', '/reference', '/displacement', '/voltage')
    # The diagnostics go out in blocks of 1000 samples: 20 messages, or a few more when the
    # loop paused for 50 ms on a loaded machine and the controller sent a partial block early
    # (seen in a clean-clone CI run: 21); every sample is in exactly one block either way.
    blocks = m['recorded']['/ude_controller/diagnostics']
    assert m['recorded'] == {**{t: 20000 for t in loop}, '/ude_controller/diagnostics': blocks}
    assert 20 <= blocks <= 40
    bag = read_bag(str(tmp_path / 'run'))
    assert {t: d.count for t, d in bag.topics.items()} == m['recorded']
    info = bag.bag_info
    assert info['message_count'] == 4 * 20000 + blocks
    from ude_piezo_control.analysis.bagrun import load_run

    run = load_run(str(tmp_path / 'run'))
    assert run.signals['reference_model_m'].size == 20000
    assert np.all(np.isfinite(run.signals['tracking_error_m']))


def test_experiment_bag_opens_in_rosbags_and_mcap_ros2(tmp_path, domain_id):
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    cfg = build_config(frequency_hz=100.0)
    bag_dir = tmp_path / 'run'
    experiment_run(cfg, 0.01, bag_dir=str(bag_dir), domain_id=domain_id)
    core = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=1000)
    for path in (bag_dir, bag_dir / 'run_0.mcap'):
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic == '/displacement']
            values = [
                reader.deserialize(raw, c.msgtype).data
                for c, _, raw in reader.messages(connections=conns)
            ]
            times = [t for _, t, _ in reader.messages(connections=conns)]
        np.testing.assert_array_equal(values, core.measurement_m)
        assert times[:3] == [0, 10000, 20000]  # log time = simulated time in lockstep
    got = {}
    for m in read_ros2_messages(str(bag_dir / 'run_0.mcap'), topics=['/voltage']):
        got.setdefault(m.channel.topic, []).append(m.ros_msg.data)
    np.testing.assert_array_equal(got['/voltage'], core.command_v)
    bag = read_bag(str(bag_dir))
    assert bag.package_version == '0.1.0'
    assert 'nodes' in bag.parameters and 'ude_controller' in bag.parameters['nodes']


def test_sigkilled_recorder_is_recovered(tmp_path, domain_id):
    bag_dir = tmp_path / 'killed'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    rec = subprocess.Popen(
        [executable('recorder_node'), '--ros-args', '-p', f'bag_directory:={bag_dir}'],
        env=env,
        stderr=subprocess.PIPE,
    )
    cfg = build_config(frequency_hz=1100.0)
    steps = 40000
    params = node_parameters(cfg, steps * cfg.sample_period_s, 'lockstep', True, True)
    try:
        with InProcessGraph(
            params, domain_id=domain_id, nodes=('reference', 'controller', 'plant')
        ) as g:
            # The plant's gates wait for the external recorder, so it sees sample 0.
            ok = g.spin_until(lambda: g.plant.plant.step_index >= 30000, 120.0)
            assert ok, (
                f'loop stuck at sample {g.plant.plant.step_index}; gates: displacement '
                f'{g.plant.pub_y.open}, clock {g.plant.pub_clock.open}, voltage '
                f'{g.controller.pub_u.open}, reference {g.reference.pub.open}; '
                f'recorder alive: {rec.poll() is None}'
            )
            rec.send_signal(signal.SIGKILL)
            rec.wait(timeout=10)
            g.run_until_finished(120.0)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    assert rec.returncode == -signal.SIGKILL
    report = recover(str(bag_dir))
    assert report.chunks_recovered >= 1 and not report.had_footer
    core = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=steps)
    bag = read_bag(str(bag_dir))  # the rewritten, finished bag
    for topic, expected in (
        ('/displacement', core.measurement_m),
        ('/voltage', core.command_v),
        ('/reference', core.reference_m),
    ):
        got = bag.topics[topic].values
        n = got.size
        assert n >= 20000, topic
        # An exact prefix: every recovered message is the right one, in order.
        np.testing.assert_array_equal(got, expected[:n])
        # Lost at most what one 768 KiB chunk (about 13000 messages of all topics) held,
        # plus what was in flight.
        if report.expected is not None:
            assert report.expected[topic] - n <= 13000
    assert (bag_dir / 'killed_0.mcap').exists()
    assert any(p.name.endswith('.damaged') for p in bag_dir.iterdir())


def record_y(context, rec, pub, n):
    """Spin the recorder ``rec`` until it hears ``pub`` on /y, publish ``n`` Float64 values and
    spin until it has them all (20 s at most); the executor is shut down after."""
    import time

    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    executor = SingleThreadedExecutor(context=context)
    executor.add_node(rec)
    try:
        deadline = time.monotonic() + 20
        while rec.matched()['/y'] < 1 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for k in range(n):
            pub.publish(Float64(data=float(k)))
        while rec.counts['/y'] < n and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()


def test_the_bag_records_the_qos_its_publishers_offer(tmp_path, context):
    """A publisher not of ours (plain rclpy: best effort, transient local, a 1 s deadline) and a
    topic that gets no message: the bag's channel carries the publisher's offered QoS as the
    graph shows it (history and depth are not discovered: unknown, 0), not the recorder's own
    subscription's (volatile, no deadline), and the silent topic is in the bag all the same.
    Read back by rosbags, which parses the QoS itself."""

    import rclpy
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import Float64

    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.nodes import recorder_node

    outside = rclpy.create_node('outside_qos', context=context)
    offered = QoSProfile(
        depth=3,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        deadline=Duration(seconds=1),
    )
    pub = outside.create_publisher(Float64, '/y', offered)
    topics = (('/y', 'std_msgs/msg/Float64'), ('/silent', 'std_msgs/msg/Float64'))
    with BagWriter(tmp_path / 'q') as writer:
        rec = recorder_node.make_node(
            context=context,
            topics=topics,
            writer=writer,
            parameter_overrides=[
                Parameter('mode', value='wallclock'),
                Parameter('qos_reliability', value='best_effort'),
            ],
        )
        record_y(context, rec, pub, 5)
        assert rec.counts == {'/y': 5, '/silent': 0}
        rec.destroy_node()
    outside.destroy_node()
    with Reader(tmp_path / 'q') as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == {'/y', '/silent'} and conns['/silent'].msgcount == 0
        (qos,) = conns['/y'].ext.offered_qos_profiles
        assert qos.durability.name == 'TRANSIENT_LOCAL'
        assert (qos.deadline.sec, qos.deadline.nsec) == (1, 0)
        assert (qos.history.name, qos.depth) == ('UNKNOWN', 0)
        assert qos.reliability.name == 'BEST_EFFORT'
        assert conns['/silent'].ext.offered_qos_profiles == []


def test_a_disk_full_at_a_topics_first_message_is_kept_for_the_run_not_raised(tmp_path, context):
    """The channel is written at the topic's first message, inside the subscription callback;
    a full disk there must not escape the callback (it would end the executor's spin with a
    traceback): the writer keeps the error, as for a failed message write, and the run's
    owner reports it (``writer.error``)."""
    import errno

    import rclpy
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64

    from ude_piezo_control.bag.errors import BagError
    from ude_piezo_control.bag.writer import BagWriter
    from ude_piezo_control.nodes import recorder_node

    outside = rclpy.create_node('outside_full', context=context)
    pub = outside.create_publisher(Float64, '/y', 10)
    writer = BagWriter(tmp_path / 'full', progress_interval_s=None)
    writer.defer_errors = True  # as the graph runners set it

    def disk_full(*args: object) -> int:
        raise OSError(errno.ENOSPC, 'No space left on device')

    # the schema record is the first write a topic's channel makes
    writer._mcap.register_schema = disk_full  # type: ignore[method-assign]
    rec = recorder_node.make_node(
        context=context,
        topics=(('/y', 'std_msgs/msg/Float64'),),
        writer=writer,
        parameter_overrides=[Parameter('mode', value='wallclock')],
    )
    record_y(context, rec, pub, 3)  # raises if the callback let the error out
    assert rec.counts['/y'] == 3
    assert isinstance(writer.error, BagError) and 'disk full' in str(writer.error)
    rec.destroy_node()  # the same: no second error at teardown
    outside.destroy_node()
    writer.close()
