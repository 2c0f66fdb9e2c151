"""CDR payloads of the two message types this package records: decoded here, encoded by rosbags.

A ROS 2 CDR payload starts with the 4-byte encapsulation header ``00 01 00 00`` (CDR, little
endian, no options); the fields follow without padding for these two types:

- ``std_msgs/msg/Float64``: ``float64 data`` at offset 0, 12 bytes in all;
- ``rosgraph_msgs/msg/Clock``: ``int32 sec``, ``uint32 nanosec`` at offsets 0 and 4, 12 bytes.

Decoding is on the read path (numpy over many payloads at once); the few payloads this package
builds itself (replay's /clock, tests) come from rosbags' ``serialize_cdr``.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    'CDR_LE_HEADER',
    'CLOCK',
    'CLOCK_SIZE',
    'CdrError',
    'FLOAT64_SIZE',
    'decode_clock',
    'FLOAT64',
    'decode_float64',
    'decode_float64_many',
    'decode_rows',
    'encode_clock',
    'encode_clock_ns',
    'encode_float64',
    'encode_float64_many',
    'typestore',
]

FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'
CDR_LE_HEADER = b'\x00\x01\x00\x00'
_HEADER_U32 = int.from_bytes(CDR_LE_HEADER, 'little')
FLOAT64_SIZE = 12
CLOCK_SIZE = 12
_FLOAT64 = struct.Struct('<4sd')
_CLOCK = struct.Struct('<4siI')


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


def decode_float64(payload: bytes | bytearray | memoryview) -> float:
    """The ``data`` field of a ``std_msgs/msg/Float64`` CDR payload (CdrError if it is not one)."""
    _check(payload, FLOAT64_SIZE, FLOAT64)
    return float(_FLOAT64.unpack_from(payload)[1])


def _row_dtype(size: int, float64: bool) -> np.dtype[Any]:
    """One payload of ``size`` bytes: the CDR header as one uint32, then the fields (packed)."""
    names = ['header', 'data'] if float64 else ['header', 'sec', 'nanosec']
    formats = ['<u4', '<f8'] if float64 else ['<u4', '<i4', '<u4']
    offsets = [0, 4] if float64 else [0, 4, 8]
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': size})


def decode_rows(rows: NDArray[np.uint8], type_name: str) -> NDArray[Any] | None:
    """Values of payloads of one size given as the rows of a C-contiguous uint8 array.

    Float64 ``data`` (float64) or the Clock time in ns (int64, ``sec * 1e9 + nanosec``); None
    unless every row is a little-endian CDR payload of ``type_name`` (then decode one by one
    for the error, or for payloads of unequal sizes).
    """
    count, size = rows.shape
    float64 = type_name == FLOAT64
    if count == 0:
        return np.empty(0, dtype=np.float64 if float64 else np.int64)
    if size < (FLOAT64_SIZE if float64 else CLOCK_SIZE):
        return None
    fields = rows.view(_row_dtype(size, float64)).reshape(count)
    if not bool(np.all(fields['header'] == _HEADER_U32)):
        return None
    if float64:
        return fields['data'].astype(np.float64)
    return fields['sec'].astype(np.int64) * 1_000_000_000 + fields['nanosec']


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
    if count < 0 or len(payloads) != count * FLOAT64_SIZE:
        raise CdrError(
            f'{len(payloads)} bytes cannot hold {count} Float64 payloads of {FLOAT64_SIZE} bytes'
        )
    rows = np.frombuffer(payloads, dtype=np.uint8).reshape(count, FLOAT64_SIZE)
    values = decode_rows(rows, FLOAT64)
    if values is None:
        raise CdrError('a std_msgs/msg/Float64 payload is not little-endian CDR')
    return values


def decode_clock(payload: bytes | bytearray | memoryview) -> tuple[int, int]:
    """``(sec, nanosec)`` of a ``rosgraph_msgs/msg/Clock`` CDR payload (CdrError if not one)."""
    _check(payload, CLOCK_SIZE, CLOCK)
    _, sec, nanosec = _CLOCK.unpack_from(payload)
    return int(sec), int(nanosec)


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store (message classes, definitions, hashes, serializer)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _serialize(type_name: str, **fields: Any) -> bytes:
    store = typestore()
    try:
        return bytes(store.serialize_cdr(store.types[type_name](**fields), type_name))
    except struct.error as exc:
        raise CdrError(f'{type_name} {fields}: {exc}') from None


def encode_float64(value: float) -> bytes:
    """CDR payload of ``std_msgs/msg/Float64(data=value)`` (rosbags' serializer)."""
    return _serialize(FLOAT64, data=value)


def encode_float64_many(values: NDArray[np.float64]) -> list[bytes]:
    """`encode_float64` of every value."""
    return [encode_float64(v) for v in np.asarray(values, dtype=np.float64).reshape(-1).tolist()]


def encode_clock(sec: int, nanosec: int) -> bytes:
    """CDR payload of ``rosgraph_msgs/msg/Clock`` (rosbags' serializer; CdrError out of range)."""
    stamp = typestore().types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)
    return _serialize(CLOCK, clock=stamp)


def encode_clock_ns(time_ns: int) -> bytes:
    """`encode_clock` of a time in ns, split as ROS does (floor seconds, nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    return encode_clock(sec, nanosec)
