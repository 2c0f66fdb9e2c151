"""rosbags (``AnyReader``), mcap-ros2-support (``mcap_ros2.reader``) and our `read_bag` read the
bags we write identically: same topics, types, log and publish times and values, message for
message.  Two bags: one from `BagWriter` directly (out-of-order messages, several chunks, a
zstd variant, a variable-size type) and one from the recorder node fed by plain rclpy
publishers.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.bag.writer import BagWriter

Row = tuple[int, int, Any]  # log time, publish time, value


def _value(msg: Any, type_name: str) -> Any:
    if type_name == 'rosgraph_msgs/msg/Clock':
        return msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
    if type_name == 'std_msgs/msg/String':
        return msg.data
    return float(msg.data)


def rosbags_rows(path: Path) -> dict[str, list[Row]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[Row]] = {}
    with AnyReader([path]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            msg = reader.deserialize(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((_t, -1, _value(msg, conn.msgtype)))
    return out


def mcap_ros2_rows(path: Path) -> dict[str, list[Row]]:
    from mcap_ros2.reader import read_ros2_messages

    out: dict[str, list[Row]] = {}
    for m in read_ros2_messages(str(path)):
        row = (m.log_time_ns, m.publish_time_ns, _value(m.ros_msg, m.schema.name))
        out.setdefault(m.channel.topic, []).append(row)
    return out


def our_rows(path: Path) -> dict[str, list[Row]]:
    bag = read_bag(path, keep_payloads=True)
    out: dict[str, list[Row]] = {}
    for name, topic in bag.topics.items():
        if topic.values is not None:
            values = topic.values.tolist()
        else:  # std_msgs/String: decoded by rosbags from our payloads
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.ROS2_JAZZY)
            assert topic.payloads is not None
            values = [store.deserialize_cdr(p, topic.type_name).data for p in topic.payloads]
        out[name] = list(
            zip(topic.log_time_ns.tolist(), topic.publish_time_ns.tolist(), values, strict=True)
        )
    return out


def assert_three_agree(path: Path, mcap_file: Path, want: dict[str, list[Row]]) -> None:
    """Every reader gives ``want`` (sorted by log time; rosbags has no publish time)."""
    expected = {t: sorted(rows, key=lambda r: r[0]) for t, rows in want.items()}
    theirs = mcap_ros2_rows(mcap_file)
    ours = our_rows(path)
    rb = rosbags_rows(path)
    assert sorted(theirs) == sorted(ours) == sorted(rb) == sorted(expected)
    for topic, rows in expected.items():
        # mcap_ros2 yields file order within a chunk: compare as multisets keyed by time
        assert sorted(theirs[topic]) == sorted(rows), topic
        assert ours[topic] == rows, topic
        assert [(t, v) for t, _, v in rb[topic]] == [(t, v) for t, _, v in rows], topic


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_bag_writer_bag_reads_the_same_in_three_readers(
    tmp_path: Path, compression: str | None
) -> None:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    rng = np.random.default_rng(7)
    n = 6000
    want: dict[str, list[Row]] = {'/clock': [], '/y': [], '/late': [], '/note': []}
    with BagWriter(tmp_path / 'w', chunk_size=16 * 1024, compression=compression) as bag:
        bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        bag.add_topic('/late', 'std_msgs/msg/Float64')
        bag.add_topic('/note', 'std_msgs/msg/String')
        for k in range(n):
            t = 1_000_000_000 * 1_700_000_000 + 10_000 * k
            clock = types['rosgraph_msgs/msg/Clock'](
                clock=types['builtin_interfaces/msg/Time'](sec=t // 10**9, nanosec=t % 10**9)
            )
            bag.write('/clock', store.serialize_cdr(clock, 'rosgraph_msgs/msg/Clock'), t, t)
            y = float(rng.normal(1e-6, 1e-7))
            payload = store.serialize_cdr(
                types['std_msgs/msg/Float64'](data=y), 'std_msgs/msg/Float64'
            )
            bag.write('/y', payload, t + 3, t - 7)
            want['/clock'].append((t, t, t))
            want['/y'].append((t + 3, t - 7, y))
            if k % 4 == 3:  # four at a time, newest first: the writer must sort the chunk
                for j in range(4):
                    tl = t - 10_000 * j + 5
                    v = float(k - j) * 0.25
                    data = store.serialize_cdr(
                        types['std_msgs/msg/Float64'](data=v), 'std_msgs/msg/Float64'
                    )
                    bag.write('/late', data, tl, tl)
                    want['/late'].append((tl, tl, v))
            if k % 500 == 0:
                text = 'x' * (k % 13)
                data = store.serialize_cdr(
                    types['std_msgs/msg/String'](data=text), 'std_msgs/msg/String'
                )
                bag.write('/note', data, t + 1, t)
                want['/note'].append((t + 1, t, text))
    assert_three_agree(tmp_path / 'w', tmp_path / 'w' / 'w_0.mcap', want)


def test_recorder_bag_reads_the_same_in_three_readers(tmp_path: Path, domain_id: int) -> None:
    """Plain rclpy publishers -> our recorder node (raw subscriptions) -> BagWriter."""
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    from ude_piezo_control.nodes import recorder_node

    topics = (('/clock', 'rosgraph_msgs/msg/Clock'), ('/displacement', 'std_msgs/msg/Float64'))
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    writer = BagWriter(tmp_path / 'rec')
    executor = SingleThreadedExecutor(context=context)
    try:
        source = Node('three_readers_source', context=context)
        qos = QoSProfile(depth=10_000, reliability=ReliabilityPolicy.RELIABLE)
        clock_pub = source.create_publisher(Clock, '/clock', qos)
        y_pub = source.create_publisher(Float64, '/displacement', qos)
        rec = recorder_node.make_node(
            topics=topics,
            writer=writer,
            keep=False,
            context=context,
            parameter_overrides=[Parameter('mode', value='lockstep')],
        )
        executor.add_node(source)
        executor.add_node(rec)

        def spin_until(done: Any) -> None:
            deadline = time.monotonic() + 20.0
            while not done():
                assert time.monotonic() < deadline, dict(rec.counts)
                executor.spin_once(timeout_sec=0.05)

        spin_until(lambda: clock_pub.get_subscription_count() and y_pub.get_subscription_count())
        want: dict[str, list[Row]] = {'/clock': [], '/displacement': []}
        n = 300
        for k in range(n):
            t = 10_000 * (k + 1)  # lockstep: the recorder logs at the last /clock tick
            clock_pub.publish(Clock(clock=Time(sec=t // 10**9, nanosec=t % 10**9)))
            spin_until(lambda k=k: rec.counts['/clock'] == k + 1)
            y = 1e-6 * np.sin(0.01 * k)
            y_pub.publish(Float64(data=y))
            spin_until(lambda k=k: rec.counts['/displacement'] == k + 1)
            want['/clock'].append((t, t, t))
            want['/displacement'].append((t, t, y))
        executor.remove_node(rec)
        rec.destroy_node()
        source.destroy_node()
    finally:
        writer.close()
        executor.shutdown()
        context.try_shutdown()
    assert_three_agree(tmp_path / 'rec', tmp_path / 'rec' / 'rec_0.mcap', want)
