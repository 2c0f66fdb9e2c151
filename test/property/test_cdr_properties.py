"""Our CDR decoders (bag/cdr.py) on what rclpy's serializer (the rosidl C typesupport) writes,
and on arbitrary bytes.

Every float64 and every int32/uint32 clock field serialised by rclpy decodes bit for bit
(rosbags' serializer, which the recorder's payloads and the tests use, writes the same bytes),
and arbitrary bytes give a value or a `CdrError`, never another exception.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ude_piezo_control.bag import cdr
from ude_piezo_control.bag.cdr import CdrError


@pytest.fixture(scope='module')
def store():  # type: ignore[no-untyped-def]
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)
INT32 = st.integers(-(2**31), 2**31 - 1)
UINT32 = st.integers(0, 2**32 - 1)


def bits(x: float) -> bytes:
    return struct.pack('<d', x)


@given(ANY_FLOAT)
def test_float64_from_rclpy_and_rosbags_decodes_bit_for_bit(store, value: float) -> None:  # type: ignore
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    theirs = bytes(serialize_message(Float64(data=value)))
    assert bytes(store.serialize_cdr(store.types[cdr.FLOAT64](data=value), cdr.FLOAT64)) == theirs
    assert bits(cdr.decode(theirs, cdr.FLOAT64)) == bits(value)


@given(st.lists(ANY_FLOAT, max_size=20))
def test_float64_many_equals_one_by_one(store, values: list[float]) -> None:  # type: ignore
    payloads = [store.serialize_cdr(store.types[cdr.FLOAT64](data=v), cdr.FLOAT64) for v in values]
    decoded = cdr.decode_float64_many(b''.join(bytes(p) for p in payloads), len(values))
    assert decoded.tobytes() == np.array(values, dtype=np.float64).tobytes()


@given(INT32, UINT32)
def test_clock_from_rclpy_decodes(sec: int, nanosec: int) -> None:
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    theirs = bytes(serialize_message(Clock(clock=Time(sec=sec, nanosec=nanosec))))
    assert cdr.decode(theirs, cdr.CLOCK) == sec * 1_000_000_000 + nanosec
    rows = np.frombuffer(theirs, np.uint8).reshape(1, 12)
    assert cdr.decode_rows(rows, cdr.CLOCK).tolist() == [sec * 1_000_000_000 + nanosec]


@given(st.binary(max_size=24), st.sampled_from([bytes, bytearray, memoryview]))
def test_arbitrary_bytes_decode_or_give_a_cdr_error(raw: bytes, kind: type) -> None:
    payload = kind(raw)
    header_ok = raw[:4] == b'\x00\x01\x00\x00'
    for type_name in (cdr.FLOAT64, cdr.CLOCK):
        if len(raw) >= 12 and header_ok:
            if type_name == cdr.FLOAT64:
                assert bits(cdr.decode(payload, type_name)) == raw[4:12]
            else:
                sec, nanosec = struct.unpack_from('<iI', raw, 4)
                assert cdr.decode(payload, type_name) == sec * 10**9 + nanosec
        else:
            with pytest.raises(CdrError):
                cdr.decode(payload, type_name)


@given(st.binary(max_size=60), st.integers(-3, 6))
def test_many_on_arbitrary_bytes_decodes_or_gives_a_cdr_error(raw: bytes, count: int) -> None:
    rows_ok = (
        count >= 0
        and len(raw) == 12 * count
        and all(raw[12 * i : 12 * i + 4] == b'\x00\x01\x00\x00' for i in range(max(count, 0)))
    )
    if rows_ok:
        values = cdr.decode_float64_many(raw, count)
        assert values.tobytes() == b''.join(raw[12 * i + 4 : 12 * i + 12] for i in range(count))
    else:
        with pytest.raises(CdrError):
            cdr.decode_float64_many(raw, count)
