"""Batched diagnostics and the raw loop decoders, against rclpy's own serialization.

The batches are built by the node-side `DiagnosticsBatcher` into real std_msgs messages,
serialized by rclpy (the rosidl C typesupport) and decoded by `decode_batches` (rosbags'
deserializer): the rows come back exactly, gaps are reported, foreign layouts refused. The
loop's raw-subscription decoders read what rclpy serializes, in both byte orders.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from ude_piezo_control.diagnostics import DiagnosticsBatcher, decode_batches, rows_in
from ude_piezo_control.nodes.common import clock_ns, float64_data


def batches(n: int, batch: int, start: int = 0) -> tuple[list[bytes], np.ndarray]:
    sent: list[bytes] = []
    b = DiagnosticsBatcher(
        lambda m: sent.append(bytes(serialize_message(m))),
        Float64MultiArray,
        MultiArrayDimension,
        batch,
    )
    rng = np.random.default_rng(n)
    rows = rng.normal(size=(n, 3))
    rows[n // 3] = math.nan  # a tripped sample
    for k in range(n):
        b.add(start + k, *rows[k])
    b.flush()
    assert b.pending == 0 and b.published_samples == n
    return sent, rows


@pytest.mark.parametrize('n, batch', [(1, 1000), (999, 1000), (1000, 1000), (2501, 1000), (7, 3)])
def test_rows_come_back_exactly_in_blocks_of_the_batch_size(n: int, batch: int) -> None:
    sent, rows = batches(n, batch)
    assert len(sent) == -(-n // batch)
    assert [rows_in(p) for p in sent] == [min(batch, n - i * batch) for i in range(len(sent))]
    d = decode_batches(sent)
    assert d.warnings == [] and d.samples == n
    np.testing.assert_array_equal(d.sample_index, np.arange(n))
    for i, name in enumerate(('reference_model_m', 'tracking_error_m', 'disturbance_estimate')):
        np.testing.assert_array_equal(getattr(d, name), rows[:, i])  # NaN rows too


def test_a_lost_block_stops_the_rows_with_a_warning() -> None:
    sent, rows = batches(3000, 1000)
    d = decode_batches([sent[0], sent[2]])  # the middle block lost
    assert d.samples == 1000
    assert 'row 1000 holds sample 2000' in d.warnings[0]
    np.testing.assert_array_equal(d.reference_model_m, rows[:1000, 0])


def test_rows_that_do_not_start_at_sample_zero_are_not_taken() -> None:
    sent, _ = batches(10, 5, start=3)
    d = decode_batches(sent)
    assert d.samples == 0 and 'row 0 holds sample 3' in d.warnings[0]


def test_a_foreign_layout_or_type_is_refused() -> None:
    msg = Float64MultiArray(data=[1.0, 2.0, 3.0])  # no layout
    with pytest.raises(ValueError, match='is not \\[sample'):
        decode_batches([bytes(serialize_message(msg))])
    with pytest.raises(ValueError, match='not a Float64MultiArray'):
        decode_batches([b'\x00\x01\x00\x00\xff'])


def test_batch_size_must_be_positive() -> None:
    with pytest.raises(ValueError, match='diagnostics_batch_samples'):
        DiagnosticsBatcher(print, Float64MultiArray, MultiArrayDimension, 0)


@pytest.mark.parametrize('x', [0.0, -0.0, 1.25e-6, -3.5, math.inf, 5e-324])
def test_float64_payloads_read_as_rclpy_wrote_them(x: float) -> None:
    little = bytes(serialize_message(Float64(data=x)))
    assert little[:2] == b'\x00\x01'
    assert struct.pack('<d', float64_data(little)) == struct.pack('<d', x)
    big = b'\x00\x00\x00\x00' + struct.pack('>d', x)  # big-endian CDR: rclpy's path
    assert struct.pack('<d', float64_data(big)) == struct.pack('<d', x)


@pytest.mark.parametrize('t_ns', [0, 10_000, 1_999_999_990_000, 2**31 * 10**9 - 1])
def test_clock_payloads_read_as_rclpy_wrote_them(t_ns: int) -> None:
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(t_ns, 10**9)
    assert clock_ns(bytes(serialize_message(msg))) == t_ns
    sec, nsec = divmod(t_ns, 10**9)
    assert clock_ns(b'\x00\x00\x00\x00' + struct.pack('>iI', sec, nsec)) == t_ns
