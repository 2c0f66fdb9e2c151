"""Shared helpers for the bag tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ude_piezo_control.bag.cdr import CLOCK, FLOAT64, typestore
from ude_piezo_control.bag.writer import BagWriter

Y_TOPIC = '/plant/y'
U_TOPIC = '/controller/u'
CLOCK_TOPIC = '/clock'
PERIOD_NS = 100_000  # 10 kHz
START_NS = 1_700_000_000_000_000_000


def qos(depth: int = 10, reliability: str = 'RELIABLE', history: str = 'KEEP_LAST') -> Any:
    """A rosbags ``Qos`` as an rclpy publisher offers it (volatile, no deadline, lifespan or
    lease: rmw's infinite, 2**63 - 1 ns)."""
    from rosbags import interfaces as i

    infinite = i.QosTime(9223372036, 854775807)
    return i.Qos(
        i.QosHistory[history],
        depth,
        i.QosReliability[reliability],
        i.QosDurability.VOLATILE,
        infinite,
        infinite,
        i.QosLiveliness.AUTOMATIC,
        infinite,
        False,
    )


def float64_cdr(value: float) -> bytes:
    """A ``std_msgs/msg/Float64`` CDR payload, by rosbags' serializer."""
    store = typestore()
    return bytes(store.serialize_cdr(store.types[FLOAT64](data=value), FLOAT64))


def clock_cdr(time_ns: int) -> bytes:
    """A ``rosgraph_msgs/msg/Clock`` CDR payload (floor seconds, as ROS splits a time)."""
    store = typestore()
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    stamp = store.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)
    return bytes(store.serialize_cdr(store.types[CLOCK](clock=stamp), CLOCK))


def write_values(
    bag: BagWriter,
    topic: str,
    values: object,
    log_time_ns: object,
    publish_time_ns: object = None,
) -> None:
    """``bag.write`` of ``std_msgs/msg/Float64`` messages given as numbers and integer ns times
    (publish times default to the log times)."""
    flat = np.asarray(values, dtype=float).reshape(-1)
    log = np.asarray(log_time_ns).reshape(-1)
    pub = log if publish_time_ns is None else np.asarray(publish_time_ns).reshape(-1)
    assert log.dtype.kind in 'iu' and pub.dtype.kind in 'iu' and log.size == pub.size == flat.size
    for v, t, p in zip(flat.tolist(), log.tolist(), pub.tolist()):
        bag.write(topic, float64_cdr(v), t, p)


def y_value(i: int) -> float:
    """A value whose bits a reader cannot get right by accident."""
    return 1e-6 * np.sin(0.001 * i) + i * 1e-12


def write_sample_bag(directory: Path, n: int = 1000, **kwargs: object) -> Path:
    """Float64 on two topics plus /clock; publish time 7 us before log time."""
    with BagWriter(directory, **kwargs) as bag:  # type: ignore[arg-type]
        bag.add_topic(Y_TOPIC, 'std_msgs/msg/Float64', qos())
        bag.add_topic(U_TOPIC, 'std_msgs/msg/Float64', qos())
        bag.add_topic(CLOCK_TOPIC, 'rosgraph_msgs/msg/Clock', qos())
        bag.write_run_info({'plant': {'gain_m_per_v': 1.5e-6}, 'sample_period_s': 1e-4}, '0.1.0')
        for i in range(n):
            t = START_NS + i * PERIOD_NS
            bag.write(CLOCK_TOPIC, clock_cdr(t), t, t)
            bag.write(Y_TOPIC, float64_cdr(y_value(i)), t, t - 7_000)
            bag.write(U_TOPIC, float64_cdr(-float(i)), t + 1, t - 3_000)
    return directory
