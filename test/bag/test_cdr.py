"""Hand-written CDR against rclpy's serializer, byte for byte."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from ude_piezo_control.bag import cdr

FLOATS = [0.0, -0.0, 1.5, -2.25e-7, 1e300, math.pi, float('inf'), 5e-324]
TIMES = [(0, 0), (1, 700_000_000), (-2, 300_000_000), (2**31 - 1, 999_999_999), (-(2**31), 0)]


@pytest.mark.parametrize('value', FLOATS)
def test_float64_equals_rclpy(value: float) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    expected = serialize_message(Float64(data=value))
    assert cdr.encode_float64(value) == expected
    assert len(expected) == 12
    assert expected[:4] == b'\x00\x01\x00\x00'


def test_float64_known_bytes() -> None:
    # 1.5 = 0x3FF8000000000000, little endian after the encapsulation header
    assert cdr.encode_float64(1.5).hex() == '00010000' + '000000000000f83f'


@pytest.mark.parametrize('sec,nanosec', TIMES)
def test_clock_equals_rclpy(sec: int, nanosec: int) -> None:
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    expected = serialize_message(Clock(clock=Time(sec=sec, nanosec=nanosec)))
    assert cdr.encode_clock(sec, nanosec) == expected
    assert cdr.decode_clock(expected) == (sec, nanosec)
    back = deserialize_message(cdr.encode_clock(sec, nanosec), Clock)
    assert (back.clock.sec, back.clock.nanosec) == (sec, nanosec)


def test_clock_from_ns_splits_like_ros() -> None:
    assert cdr.encode_clock_ns(-1_700_000_000) == cdr.encode_clock(-2, 300_000_000)
    assert cdr.encode_clock_ns(1_700_000_000) == cdr.encode_clock(1, 700_000_000)


@pytest.mark.parametrize('value', FLOATS)
def test_float64_round_trip(value: float) -> None:
    back = cdr.decode_float64(cdr.encode_float64(value))
    assert struct.pack('<d', back) == struct.pack('<d', value)


def test_many_equals_one_by_one() -> None:
    values = np.array(FLOATS)
    many = cdr.encode_float64_many(values)
    assert many == [cdr.encode_float64(v) for v in FLOATS]
    decoded = cdr.decode_float64_many(b''.join(many), len(FLOATS))
    assert decoded.tobytes() == values.tobytes()


def test_bad_payloads_raise() -> None:
    with pytest.raises(cdr.CdrError, match='12'):
        cdr.decode_float64(b'\x00\x01\x00\x00\x00')
    with pytest.raises(cdr.CdrError, match='little-endian'):
        cdr.decode_float64(b'\x00\x00\x00\x00' + bytes(8))
    with pytest.raises(cdr.CdrError):
        cdr.decode_float64_many(bytes(13), 1)
    with pytest.raises(cdr.CdrError):
        cdr.encode_clock(2**31, 0)
