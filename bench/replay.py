"""Replay throughput: ``ude-piezo replay BAG --rate 0`` into an outside reliable subscriber.

A 20000-sample Float64 bag written by rosbags' Writer is replayed by the installed command (or
``UDE_PIEZO``) into a plain rclpy node (RELIABLE, VOLATILE, KEEP_LAST 10000) on an
EventsExecutor and on a SingleThreadedExecutor, ``--reps`` times each. Prints per run how many
arrived, the arrival rate (messages / first-to-last arrival) and the replay's own report.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

N = 20000
TOPIC = '/replay_bench/reference'


def write_bag(path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(TOPIC, 'std_msgs/msg/Float64', typestore=store)
        for k in range(N):
            writer.write(
                conn, 10**9 + k * 10_000, store.serialize_cdr(float64(data=float(k)), conn.msgtype)
            )


def once(command, bag, kind, domain):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('replay_bench_subscriber', context=ctx)
    stamps = []
    node.create_subscription(
        Float64,
        TOPIC,
        lambda _msg: stamps.append(time.perf_counter()),
        QoSProfile(
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
            history=HistoryPolicy.KEEP_LAST,
            depth=10000,
        ),
    )
    executor = (
        EventsExecutor(context=ctx) if kind == 'events' else SingleThreadedExecutor(context=ctx)
    )
    executor.add_node(node)
    child = subprocess.Popen(
        command + ['replay', str(bag), '--rate', '0', '--domain-id', str(domain)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    while child.poll() is None:
        executor.spin_once(timeout_sec=0.01)
    deadline = time.perf_counter() + 3.0  # what the reader already holds
    while len(stamps) < N and time.perf_counter() < deadline:
        executor.spin_once(timeout_sec=0.05)
    report = child.stdout.read().strip().splitlines()
    node.destroy_node()
    ctx.try_shutdown()
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else float('nan')
    print(
        f'{kind:6s} exit {child.returncode}  received {len(stamps):5d}/{N}  '
        f'{len(stamps) / span:7.0f} msg/s over {span:.3f} s  | '
        + ' | '.join(line for line in report if not line.startswith(('replaying', '[')))[:200],
        flush=True,
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--reps', type=int, default=3)
    args = parser.parse_args()
    command = os.environ.get('UDE_PIEZO', str(Path(sys.executable).with_name('ude-piezo')))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    domain = int(os.environ.get('ROS_DOMAIN_ID', '42'))
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bag'
        write_bag(bag)
        for kind in ('events', 'single'):
            for _ in range(args.reps):
                once(command.split(), bag, kind, domain)


if __name__ == '__main__':
    main()
