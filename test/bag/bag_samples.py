"""Shared helpers for the bag tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ude_piezo_control.bag.cdr import encode_clock_ns, encode_float64
from ude_piezo_control.bag.writer import BagWriter

Y_TOPIC = '/plant/y'
U_TOPIC = '/controller/u'
CLOCK_TOPIC = '/clock'
PERIOD_NS = 100_000  # 10 kHz
START_NS = 1_700_000_000_000_000_000


def y_value(i: int) -> float:
    """A value whose bits a reader cannot get right by accident."""
    return 1e-6 * np.sin(0.001 * i) + i * 1e-12


def write_sample_bag(directory: Path, n: int = 1000, **kwargs: object) -> Path:
    """Float64 on two topics plus /clock; publish time 7 us before log time."""
    with BagWriter(directory, **kwargs) as bag:  # type: ignore[arg-type]
        bag.add_topic(Y_TOPIC, 'std_msgs/msg/Float64')
        bag.add_topic(U_TOPIC, 'std_msgs/msg/Float64')
        bag.add_topic(CLOCK_TOPIC, 'rosgraph_msgs/msg/Clock')
        bag.write_run_info({'plant': {'gain_m_per_v': 1.5e-6}, 'sample_period_s': 1e-4}, '0.1.0')
        for i in range(n):
            t = START_NS + i * PERIOD_NS
            bag.write(CLOCK_TOPIC, encode_clock_ns(t), t, t)
            bag.write(Y_TOPIC, encode_float64(y_value(i)), t, t - 7_000)
            bag.write(U_TOPIC, encode_float64(-float(i)), t + 1, t - 3_000)
    return directory
