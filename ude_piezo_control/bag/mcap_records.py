"""Byte layout of the MCAP records the writer emits (MCAP format version 0).

Every record is ``opcode (uint8) | length (uint64 LE) | body``.  Strings are ``uint32`` length
prefixed UTF-8, maps ``uint32`` byte-length prefixed key/value pairs.  Only what `BagWriter`
needs is here; reading goes through the ``mcap`` package.
"""

from __future__ import annotations

import struct
from typing import Mapping

__all__ = [
    'MAGIC',
    'OP_CHANNEL',
    'OP_CHUNK',
    'OP_CHUNK_INDEX',
    'OP_DATA_END',
    'OP_FOOTER',
    'OP_HEADER',
    'OP_MESSAGE',
    'OP_MESSAGE_INDEX',
    'OP_METADATA',
    'OP_METADATA_INDEX',
    'OP_SCHEMA',
    'OP_STATISTICS',
    'OP_SUMMARY_OFFSET',
    'RECORD_PREFIX',
    'channel',
    'chunk_header',
    'chunk_index',
    'data_end',
    'header',
    'message_index',
    'metadata',
    'metadata_index',
    'record',
    'schema',
    'statistics',
    'summary_offset',
]

MAGIC = b'\x89MCAP0\r\n'

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

RECORD_PREFIX = struct.Struct('<BQ')

_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')


def _string(text: str) -> bytes:
    raw = text.encode('utf-8')
    return _U32.pack(len(raw)) + raw


def _bytes(raw: bytes) -> bytes:
    return _U32.pack(len(raw)) + raw


def _string_map(entries: Mapping[str, str]) -> bytes:
    body = b''.join(_string(k) + _string(v) for k, v in entries.items())
    return _U32.pack(len(body)) + body


def _u16_u64_map(entries: Mapping[int, int]) -> bytes:
    body = b''.join(struct.pack('<HQ', k, v) for k, v in sorted(entries.items()))
    return _U32.pack(len(body)) + body


def record(opcode: int, body: bytes) -> bytes:
    """A whole record: opcode, body length and body."""
    return RECORD_PREFIX.pack(opcode, len(body)) + body


def header(profile: str, library: str) -> bytes:
    """Header record (first record after the leading magic)."""
    return record(OP_HEADER, _string(profile) + _string(library))


def schema(schema_id: int, name: str, encoding: str, data: bytes) -> bytes:
    """Schema record."""
    body = _U16.pack(schema_id) + _string(name) + _string(encoding) + _bytes(data)
    return record(OP_SCHEMA, body)


def channel(
    channel_id: int, schema_id: int, topic: str, message_encoding: str, meta: Mapping[str, str]
) -> bytes:
    """Channel record."""
    body = (
        struct.pack('<HH', channel_id, schema_id)
        + _string(topic)
        + _string(message_encoding)
        + _string_map(meta)
    )
    return record(OP_CHANNEL, body)


def chunk_header(
    start_ns: int,
    end_ns: int,
    uncompressed_size: int,
    uncompressed_crc: int,
    compression: str,
    compressed_size: int,
) -> bytes:
    """Everything of a chunk record that precedes its (possibly compressed) records."""
    fields = (
        struct.pack('<QQQI', start_ns, end_ns, uncompressed_size, uncompressed_crc)
        + _string(compression)
        + _U64.pack(compressed_size)
    )
    return RECORD_PREFIX.pack(OP_CHUNK, len(fields) + compressed_size) + fields


def message_index(channel_id: int, entries: bytes) -> bytes:
    """Message index record; ``entries`` are packed ``(log_time, offset)`` uint64 pairs."""
    return record(OP_MESSAGE_INDEX, _U16.pack(channel_id) + _bytes(entries))


def chunk_index(
    start_ns: int,
    end_ns: int,
    chunk_offset: int,
    chunk_length: int,
    index_offsets: Mapping[int, int],
    index_length: int,
    compression: str,
    compressed_size: int,
    uncompressed_size: int,
) -> bytes:
    """Chunk index record (summary section)."""
    body = (
        struct.pack('<QQQQ', start_ns, end_ns, chunk_offset, chunk_length)
        + _u16_u64_map(index_offsets)
        + _U64.pack(index_length)
        + _string(compression)
        + struct.pack('<QQ', compressed_size, uncompressed_size)
    )
    return record(OP_CHUNK_INDEX, body)


def metadata(name: str, entries: Mapping[str, str]) -> bytes:
    """Metadata record."""
    return record(OP_METADATA, _string(name) + _string_map(entries))


def metadata_index(offset: int, length: int, name: str) -> bytes:
    """Metadata index record (summary section); ``length`` counts the whole record."""
    return record(OP_METADATA_INDEX, struct.pack('<QQ', offset, length) + _string(name))


def statistics(
    message_count: int,
    schema_count: int,
    channel_count: int,
    metadata_count: int,
    chunk_count: int,
    start_ns: int,
    end_ns: int,
    channel_counts: Mapping[int, int],
) -> bytes:
    """Statistics record (summary section); this writer never writes attachments."""
    body = struct.pack(
        '<QHIIIIQQ',
        message_count,
        schema_count,
        channel_count,
        0,
        metadata_count,
        chunk_count,
        start_ns,
        end_ns,
    ) + _u16_u64_map(channel_counts)
    return record(OP_STATISTICS, body)


def summary_offset(group_opcode: int, group_start: int, group_length: int) -> bytes:
    """Summary offset record."""
    return record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', group_opcode, group_start, group_length))


def data_end(data_section_crc: int = 0) -> bytes:
    """Data end record; a CRC of 0 means "not computed"."""
    return record(OP_DATA_END, _U32.pack(data_section_crc))
