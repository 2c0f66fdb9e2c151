"""Hand-written CDR payloads of the two message types this package records.

A ROS 2 CDR payload starts with the 4-byte encapsulation header ``00 01 00 00`` (CDR, little
endian, no options); the fields follow, each aligned to its own size counted from the end of
that header.  For the two types here no padding is ever needed:

- ``std_msgs/msg/Float64``: ``float64 data`` at offset 0, 12 bytes in all;
- ``rosgraph_msgs/msg/Clock``: ``builtin_interfaces/Time clock`` = ``int32 sec``,
  ``uint32 nanosec`` at offsets 0 and 4, 12 bytes in all.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.typing import NDArray

__all__ = [
    'CDR_LE_HEADER',
    'CdrError',
    'FLOAT64_SIZE',
    'CLOCK_SIZE',
    'decode_clock',
    'decode_float64',
    'decode_float64_many',
    'encode_clock',
    'encode_clock_ns',
    'encode_float64',
    'encode_float64_many',
]

CDR_LE_HEADER = b'\x00\x01\x00\x00'
FLOAT64_SIZE = 12
CLOCK_SIZE = 12

_FLOAT64 = struct.Struct('<4sd')
_CLOCK = struct.Struct('<4siI')
_NS_PER_S = 1_000_000_000


class CdrError(ValueError):
    """A payload is not a little-endian CDR encoding of the expected type."""


def _check(payload: bytes | bytearray | memoryview, size: int, type_name: str) -> None:
    if len(payload) < size:
        raise CdrError(f'{type_name} payload has {len(payload)} bytes, expected {size}')
    if bytes(payload[:4]) != CDR_LE_HEADER:
        raise CdrError(
            f'{type_name} payload starts with {bytes(payload[:4]).hex(" ")}, expected '
            f'{CDR_LE_HEADER.hex(" ")} (little-endian CDR)'
        )


def encode_float64(value: float) -> bytes:
    """CDR payload of ``std_msgs/msg/Float64(data=value)``.

    Parameters
    ----------
    value : float
        The ``data`` field.

    Returns
    -------
    bytes
        12 bytes, identical to ``rclpy.serialization.serialize_message``.
    """
    return _FLOAT64.pack(CDR_LE_HEADER, value)


def decode_float64(payload: bytes | bytearray | memoryview) -> float:
    """The ``data`` field of a ``std_msgs/msg/Float64`` CDR payload.

    Parameters
    ----------
    payload : bytes-like
        The serialised message.

    Returns
    -------
    float
        The value.

    Raises
    ------
    CdrError
        If the payload is too short or not little-endian CDR.
    """
    _check(payload, FLOAT64_SIZE, 'std_msgs/msg/Float64')
    return float(_FLOAT64.unpack_from(payload)[1])


def encode_float64_many(values: NDArray[np.float64]) -> list[bytes]:
    """CDR payloads of many ``std_msgs/msg/Float64`` messages at once.

    Parameters
    ----------
    values : ndarray of float64, shape (n,)
        The ``data`` fields.

    Returns
    -------
    list of bytes
        One 12-byte payload per value.
    """
    flat = np.ascontiguousarray(values, dtype='<f8').reshape(-1)
    rows = np.empty((flat.size, FLOAT64_SIZE), dtype=np.uint8)
    rows[:, :4] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
    rows[:, 4:] = flat.view(np.uint8).reshape(-1, 8)
    blob = rows.tobytes()
    return [blob[i : i + FLOAT64_SIZE] for i in range(0, len(blob), FLOAT64_SIZE)]


def decode_float64_many(payloads: bytes, count: int) -> NDArray[np.float64]:
    """Decode ``count`` concatenated 12-byte ``std_msgs/msg/Float64`` payloads.

    Parameters
    ----------
    payloads : bytes
        The payloads back to back.
    count : int
        How many there are.

    Returns
    -------
    ndarray of float64, shape (count,)
        The values.

    Raises
    ------
    CdrError
        If the length does not match or a header is not little-endian CDR.
    """
    if len(payloads) != count * FLOAT64_SIZE:
        raise CdrError(
            f'{len(payloads)} bytes cannot hold {count} Float64 payloads of {FLOAT64_SIZE} bytes'
        )
    rows = np.frombuffer(payloads, dtype=np.uint8).reshape(count, FLOAT64_SIZE)
    header = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
    if count and not bool(np.all(rows[:, :4] == header)):
        raise CdrError('a std_msgs/msg/Float64 payload is not little-endian CDR')
    return rows[:, 4:].copy().view('<f8').reshape(count).astype(np.float64)


def encode_clock(sec: int, nanosec: int) -> bytes:
    """CDR payload of ``rosgraph_msgs/msg/Clock(clock=Time(sec=sec, nanosec=nanosec))``.

    Parameters
    ----------
    sec : int
        Seconds, an int32.
    nanosec : int
        Nanoseconds, a uint32 (a valid time has it in ``[0, 1e9)``).

    Returns
    -------
    bytes
        12 bytes, identical to ``rclpy.serialization.serialize_message``.

    Raises
    ------
    CdrError
        If a field is outside its integer range.
    """
    try:
        return _CLOCK.pack(CDR_LE_HEADER, sec, nanosec)
    except struct.error as exc:
        raise CdrError(f'Clock(sec={sec}, nanosec={nanosec}): {exc}') from None


def encode_clock_ns(time_ns: int) -> bytes:
    """CDR payload of a ``rosgraph_msgs/msg/Clock`` holding a time given in nanoseconds.

    Parameters
    ----------
    time_ns : int
        Time in nanoseconds; split as ROS does (floor seconds, non-negative nanoseconds).

    Returns
    -------
    bytes
        12 bytes.
    """
    sec, nanosec = divmod(int(time_ns), _NS_PER_S)
    return encode_clock(sec, nanosec)


def decode_clock(payload: bytes | bytearray | memoryview) -> tuple[int, int]:
    """The ``(sec, nanosec)`` fields of a ``rosgraph_msgs/msg/Clock`` CDR payload.

    Parameters
    ----------
    payload : bytes-like
        The serialised message.

    Returns
    -------
    tuple of int
        ``(sec, nanosec)``.

    Raises
    ------
    CdrError
        If the payload is too short or not little-endian CDR.
    """
    _check(payload, CLOCK_SIZE, 'rosgraph_msgs/msg/Clock')
    _, sec, nanosec = _CLOCK.unpack_from(payload)
    return int(sec), int(nanosec)
