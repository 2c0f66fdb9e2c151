"""The DAC delay and the sample timing over ROS: a plain rclpy controller against plant_node.

Our ``plant_node`` runs in a process of its own, in lockstep, on the domain ``ROS_DOMAIN_ID``
(this test's only domain). The client below is written with rclpy alone: it answers the k-th
``displacement`` with a ``voltage`` of 0 before sample K and V from sample K on, and records
``/clock``. By the stated convention (plant.py: u_k is held over [k + d, k + d + 1)) the
displacement first moves at sample K + d + 1, and /clock ticks k T_s for sample k.

Expected values by hand and scipy: a one-sample jump of V volts raises every rate-dependent
threshold by beta G V / T_s = 1.5 G V (more than the jump G V), so no play operator moves on
the jump; afterwards the input is constant, and a play operator moves only while its input
does (eq. 31), so the hysteresis output stays a_0 G V. The sensor then reads the stage's ZOH
step response (scipy) times a_0 G V, rounded to the 1.2 nm LSB: within half an LSB.
"""

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from oracle_helpers import REPO, stage_response

from ude_piezo_control.core.plant import PlantParameters

K = 10
STEPS = 40
V = 1.0


@pytest.fixture
def ros_context():
    """An rclpy context on the domain ROS_DOMAIN_ID names (the run's own domain)."""
    import rclpy

    domain = int(os.environ['ROS_DOMAIN_ID'])
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        yield ctx, domain
    finally:
        ctx.try_shutdown()


def run_plant_against_client(ctx, domain, delay):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    ts = PlantParameters().sample_period_s
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    cmd = [
        sys.executable,
        '-m',
        'ude_piezo_control.nodes.plant_node',
        '--ros-args',
        '-p',
        f'duration_s:={STEPS * ts!r}',
        '-p',
        f'input_delay_samples:={delay}',
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    node = Node('oracle_controller', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    try:
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=1000,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        ys, clocks = [], []
        pub = node.create_publisher(Float64, 'voltage', qos)

        def on_displacement(msg):
            k = len(ys)
            ys.append(msg.data)
            pub.publish(Float64(data=V if k >= K else 0.0))

        node.create_subscription(Float64, 'displacement', on_displacement, qos)
        node.create_subscription(
            Clock, '/clock', lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), qos
        )
        executor.add_node(node)
        deadline = time.monotonic() + 60.0
        exited_at = None
        while (len(ys) < STEPS or len(set(clocks)) < STEPS) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if proc.poll() is not None:  # what it sent is still being delivered: 2 s more
                exited_at = exited_at or time.monotonic()
                if time.monotonic() - exited_at > 2.0:
                    break
        try:
            _, err = proc.communicate(timeout=20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        assert len(ys) == STEPS, f'got {len(ys)} of {STEPS} samples; plant said: {err[-2000:]}'
        assert proc.returncode == 0, err[-2000:]
        return np.array(ys), clocks, ts
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        executor.shutdown()
        node.destroy_node()


@pytest.mark.parametrize('delay', [1, 3])
def test_voltage_step_reaches_displacement_delay_plus_one_samples_later(ros_context, delay):
    ctx, domain = ros_context
    ys, clocks, ts = run_plant_against_client(ctx, domain, delay)
    onset = np.flatnonzero(ys != 0.0)
    assert onset.size and onset[0] == K + delay + 1, f'first change at {onset[:1]}'
    pp = PlantParameters()
    h = np.zeros(STEPS)
    h[K + delay :] = pp.hysteresis_linear_gain_m_per_v * pp.amplifier_gain * V
    want = stage_response(pp.resonance_frequency_hz, pp.damping_ratio, ts, h)
    lsb = pp.sensor_resolution_m
    assert np.max(np.abs(ys - want)) <= 0.5 * lsb + 1e-15, np.abs(ys - want).max() / lsb
    assert abs(want[K + delay + 1]) > 10 * lsb  # the onset is far above the quantiser
    # /clock: one tick per sample at t_k = k T_s (a re-tick after a stall repeats a value).
    period_ns = round(ts * 1e9)
    assert sorted(set(clocks)) == [k * period_ns for k in range(STEPS)]
    assert math.isclose(period_ns * 1e-9, ts, rel_tol=1e-12)
