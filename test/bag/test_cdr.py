"""Our CDR decoders on payloads serialised by rclpy (the rosidl C typesupport), bit for bit."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from ude_piezo_control.bag import cdr

FLOATS = [0.0, -0.0, 1.5, -2.25e-7, 1e300, math.pi, float('inf'), 5e-324]
TIMES = [(0, 0), (1, 700_000_000), (-2, 300_000_000), (2**31 - 1, 999_999_999), (-(2**31), 0)]


def rclpy_float64(value: float) -> bytes:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    return bytes(serialize_message(Float64(data=value)))


@pytest.mark.parametrize('value', FLOATS)
def test_float64_from_rclpy(value: float) -> None:
    payload = rclpy_float64(value)
    assert payload[:4] == cdr.CDR_LE_HEADER and len(payload) == 12
    assert struct.pack('<d', cdr.decode(payload, cdr.FLOAT64)) == struct.pack('<d', value)


def test_float64_known_bytes() -> None:
    # 1.5 = 0x3FF8000000000000, little endian after the encapsulation header
    assert cdr.decode(bytes.fromhex('00010000' + '000000000000f83f'), cdr.FLOAT64) == 1.5


@pytest.mark.parametrize('sec,nanosec', TIMES)
def test_clock_from_rclpy(sec: int, nanosec: int) -> None:
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    payload = bytes(serialize_message(Clock(clock=Time(sec=sec, nanosec=nanosec))))
    assert cdr.decode(payload, cdr.CLOCK) == sec * 1_000_000_000 + nanosec
    rows = np.frombuffer(payload, np.uint8).reshape(1, 12)
    assert cdr.decode_rows(rows, cdr.CLOCK).tolist() == [sec * 1_000_000_000 + nanosec]


def test_many_equals_one_by_one() -> None:
    payloads = [rclpy_float64(v) for v in FLOATS]
    decoded = cdr.decode_float64_many(b''.join(payloads), len(FLOATS))
    assert decoded.tobytes() == np.array(FLOATS).tobytes()
    assert [cdr.decode(p, cdr.FLOAT64) for p in payloads] == decoded.tolist()


def test_bad_payloads_raise() -> None:
    with pytest.raises(cdr.CdrError, match='12'):
        cdr.decode(b'\x00\x01\x00\x00\x00', cdr.FLOAT64)
    with pytest.raises(cdr.CdrError, match='little-endian'):
        cdr.decode(b'\x00\x00\x00\x00' + bytes(8), cdr.CLOCK)
    with pytest.raises(cdr.CdrError):
        cdr.decode_float64_many(bytes(13), 1)
    with pytest.raises(cdr.CdrError, match='little-endian'):
        cdr.decode_float64_many(bytes(12), 1)
