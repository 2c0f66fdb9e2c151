"""Decoding the CDR payloads of the two message types this package records (encoding is
rosbags' ``serialize_cdr``, or rclpy's).

A payload starts with the encapsulation header ``00 01 00 00`` (little-endian CDR); the fields
follow unpadded: ``std_msgs/msg/Float64`` is ``float64 data``, ``rosgraph_msgs/msg/Clock`` is
``int32 sec, uint32 nanosec``, 12 bytes each.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ['CdrError', 'decode', 'decode_float64_many', 'decode_rows', 'typestore']

FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'
CDR_LE_HEADER = b'\x00\x01\x00\x00'
_HEADER_U32 = int.from_bytes(CDR_LE_HEADER, 'little')
_SIZE = 12  # of both types
_FIELDS = {FLOAT64: struct.Struct('<4sd'), CLOCK: struct.Struct('<4siI')}


class CdrError(ValueError):
    """A payload is not a little-endian CDR encoding of the expected type."""


def decode(payload: bytes | bytearray | memoryview, type_name: str) -> Any:
    """The value of one CDR payload of ``type_name``: a Float64's ``data`` (float) or a Clock's
    time in ns (int); CdrError if it is not a little-endian CDR payload of that type."""
    if len(payload) < _SIZE:
        raise CdrError(f'{type_name} payload has {len(payload)} bytes, expected {_SIZE}')
    header, first, *rest = _FIELDS[type_name].unpack_from(payload)
    if header != CDR_LE_HEADER:
        raise CdrError(
            f'{type_name} payload starts with {header.hex(" ")}, expected '
            f'{CDR_LE_HEADER.hex(" ")} (little-endian CDR)'
        )
    return float(first) if type_name == FLOAT64 else first * 1_000_000_000 + rest[0]


def decode_rows(rows: NDArray[np.uint8], type_name: str) -> NDArray[Any] | None:
    """Values of payloads of one size, the rows of a C-contiguous uint8 array: Float64 ``data``
    or the Clock time in ns (int64); None unless every row is a little-endian CDR payload."""
    count, size = rows.shape
    float64 = type_name == FLOAT64
    if count == 0:
        return np.empty(0, dtype=np.float64 if float64 else np.int64)
    if size < _SIZE:
        return None
    names = ['header', 'data'] if float64 else ['header', 'sec', 'nanosec']
    formats = ['<u4', '<f8'] if float64 else ['<u4', '<i4', '<u4']
    offsets = [0, 4, 8][: len(names)]
    layout = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': size})
    fields = rows.view(layout).reshape(count)
    if not bool(np.all(fields['header'] == _HEADER_U32)):
        return None
    if float64:
        return fields['data'].astype(np.float64)
    return fields['sec'].astype(np.int64) * 1_000_000_000 + fields['nanosec']


def decode_float64_many(payloads: bytes, count: int) -> NDArray[np.float64]:
    """The values of ``count`` concatenated 12-byte ``std_msgs/msg/Float64`` payloads
    (CdrError if the length does not match or a header is not little-endian CDR)."""
    if count < 0 or len(payloads) != count * _SIZE:
        raise CdrError(
            f'{len(payloads)} bytes cannot hold {count} Float64 payloads of {_SIZE} bytes'
        )
    values = decode_rows(np.frombuffer(payloads, dtype=np.uint8).reshape(count, _SIZE), FLOAT64)
    if values is None:
        raise CdrError('a std_msgs/msg/Float64 payload is not little-endian CDR')
    return values


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store (message classes, definitions, hashes, serializer)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)
