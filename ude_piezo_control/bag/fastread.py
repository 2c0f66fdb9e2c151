"""MCAP records parsed without a Python step per record: the top-level framing that `read_bag`
and `recover` walk (`records`, `footer`), and `Collector.scan`, which cuts the message records
out of a chunk with a compiled walk (:func:`_walk`, numba) and groups them per channel with
numpy.

The walk follows the records by their lengths (schema, channel and unknown records are skipped),
reading each message's channel, times and payload place; the payloads are then gathered per
channel.  Messages are kept per channel in record order, as `Piece` arrays.  What is not
well-formed (a record running past its chunk, a channel the summary does not list, a time
>= 2**63, ...) raises `McapFormatError`.
"""

from __future__ import annotations

import io
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Mapping

import numpy as np
from mcap.opcode import Opcode
from numba import njit
from numpy.typing import NDArray

from .errors import BagError

OP_CHUNK, OP_MESSAGE = int(Opcode.CHUNK), int(Opcode.MESSAGE)
OP_FOOTER, OP_DATA_END = int(Opcode.FOOTER), int(Opcode.DATA_END)
MAGIC = b'\x89MCAP0\r\n'

__all__ = ['Collector', 'McapFormatError', 'chunk_records', 'footer', 'open_mcap', 'records']

# channel id, sequence, log time, publish time: the fixed part of a message record's body
_MESSAGE_FIXED = 22
_HEAD = struct.Struct('<BQ')  # opcode, record length
_FOOTER = struct.Struct('<BQQQI')  # opcode, length, summary start, summary offset start, crc
# Topics interleaved sample by sample with a period of up to this many are split without a sort.
_MAX_PERIOD = 32
_INT64_LIMIT = np.uint64(2**63)
_PROBLEMS = (
    '',
    'record header cut off at the end of a chunk',
    'record runs past the end of its chunk',
    'message record shorter than its 22 fixed bytes',
)


class McapFormatError(ValueError):
    """A record that is not well-formed MCAP (the message says which and why)."""


@dataclass
class Piece:
    """Consecutive messages of one channel: log and publish times (uint64 ns, < 2**63), the
    payloads as the rows of an (n, size) uint8 array when all have one size, else as ``blobs``."""

    log: NDArray[np.uint64]
    pub: NDArray[np.uint64]
    rows: NDArray[np.uint8] | None
    blobs: list[bytes] | None

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.log.size)

    def payloads(self) -> list[bytes]:
        """The payloads as bytes."""
        return rows_to_bytes(self.rows) if self.blobs is None else self.blobs  # type: ignore[arg-type]


def rows_to_bytes(rows: NDArray[np.uint8]) -> list[bytes]:
    """The rows of a (n, size) uint8 array as n bytes objects."""
    count, size = rows.shape
    if size == 0:
        return [b''] * count
    blob = rows.tobytes()
    return [blob[i : i + size] for i in range(0, count * size, size)]


@contextmanager
def open_mcap(path: Path) -> Iterator[tuple[BinaryIO, int]]:
    """The file, open, and its size; BagError if it cannot be opened or is not MCAP."""
    try:
        handle = open(path, 'rb')
    except OSError as exc:
        raise BagError(path, f'cannot open ({exc.strerror})') from None
    with handle:
        size = handle.seek(0, 2)
        handle.seek(0)
        if handle.read(len(MAGIC)) != MAGIC:
            raise BagError(path, 'is not an MCAP file (bad magic at the start)')
        yield handle, size


def footer(handle: BinaryIO, size: int) -> tuple[int, int] | None:
    """``(summary_start, summary_crc)`` of the footer record that ends a finished file before
    its closing magic; None when the file does not end so (an unfinished or truncated file)."""
    start = size - len(MAGIC) - _FOOTER.size
    if start < len(MAGIC):
        return None
    handle.seek(start)
    raw = handle.read(_FOOTER.size + len(MAGIC))
    opcode, length, summary_start, _offsets, crc = _FOOTER.unpack_from(raw)
    if raw[_FOOTER.size :] != MAGIC or opcode != OP_FOOTER or length != 20:
        return None
    return (summary_start, crc) if summary_start <= start else None


def records(handle: BinaryIO, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """``(opcode, offset, length)`` of every complete top-level record from ``start`` on, framed
    by their lengths; ends before the first record that does not end by ``end``."""
    position = start
    while position + _HEAD.size <= end:
        handle.seek(position)
        opcode, length = _HEAD.unpack(handle.read(_HEAD.size))
        if length > end - position - _HEAD.size:
            return
        yield opcode, position, length
        position += _HEAD.size + length


def chunk_records(handle: BinaryIO, start: int, length: int) -> bytes:
    """The records of the chunk record at ``start``, decompressed and CRC-checked by mcap."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream

    handle.seek(start + _HEAD.size)
    chunk = Chunk.read(ReadDataStream(io.BytesIO(handle.read(length))))
    if chunk.compression not in ('', 'zstd', 'lz4'):  # mcap would take it as uncompressed
        raise McapFormatError(f'chunk at {start}: compression {chunk.compression!r} unsupported')
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    if size != chunk.uncompressed_size:
        raise McapFormatError(
            f'chunk at {start}: {size} bytes of records, header says {chunk.uncompressed_size}'
        )
    return bytes(stream.read(size))


@njit(cache=True, nogil=True, inline='always')
def _u64(data, at):
    """The little-endian uint64 at ``data[at:at + 8]``."""
    value = np.uint64(0)
    for i in range(7, -1, -1):
        value = (value << np.uint64(8)) | np.uint64(data[at + i])
    return value


@njit(cache=True, nogil=True)
def _walk(data, op_message, offset, length, channel, log, pub):
    """Fill, per message record of the records ``data`` (uint8), its offset, body length,
    channel id and times; returns (messages, problem: an index of `_PROBLEMS`, 0 if none)."""
    end = data.size
    pos = 0
    k = 0
    while pos < end:
        if end - pos < 9:
            return k, 1
        if data[pos + 8] != 0:  # a length >= 2**56 cannot end inside a chunk
            return k, 2
        size = np.int64(_u64(data, pos + 1))
        if size > end - pos - 9:
            return k, 2
        if data[pos] == op_message:
            if size < 22:
                return k, 3
            offset[k] = pos
            length[k] = size
            channel[k] = np.uint16(data[pos + 9]) | (np.uint16(data[pos + 10]) << np.uint16(8))
            log[k] = _u64(data, pos + 15)
            pub[k] = _u64(data, pos + 23)
            k += 1
        pos += 9 + size
    return k, 0


def _gather(data: NDArray[np.uint8], offsets: NDArray[np.int64], width: int) -> NDArray[np.uint8]:
    """``width`` bytes at each of ``offsets``, shape (n, width): whole rows of a sliding-window
    view taken by index (a copy per row, no index per byte: 10-40x faster at any width; made
    here, not by numpy's sliding_window_view, whose checks cost 17 us a call)."""
    return np.ndarray((data.size - width + 1, width), np.uint8, data, 0, (1, 1))[offsets]


def _groups(channel: NDArray[np.uint16]) -> list[tuple[int, Any]]:
    """(channel id, indices or a slice, in record order) per channel."""
    first = channel[0]
    if bool((channel == first).all()):
        return [(int(first), slice(None))]
    # topics interleaved sample by sample (a lockstep loop): every p-th record, no sort
    for p in range(2, min(_MAX_PERIOD, channel.size // 2) + 1):
        head = channel[:p].tolist()
        if len(set(head)) == p and bool((channel[p:] == channel[:-p]).all()):
            return [(c, slice(j, None, p)) for j, c in enumerate(head)]
    order = np.argsort(channel, kind='stable')
    ordered = channel[order]
    cuts = (np.flatnonzero(ordered[1:] != ordered[:-1]) + 1).tolist()
    bounds = [0, *cuts, int(channel.size)]
    return [(int(ordered[a]), order[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]


class Collector:
    """The messages of one file, as `Piece` lists per channel, and how many were wanted.

    ``channels`` maps every channel id of the file's summary to whether its messages are kept.
    """

    def __init__(self, channels: Mapping[int, bool]) -> None:
        self.channels = channels
        self.pieces: dict[int, list[Piece]] = {}
        self.count = 0

    def scan(self, data: bytes) -> None:
        """Collect the message records of a chunk's (or a file's) records ``data``."""
        raw = np.frombuffer(data, dtype=np.uint8)
        cap = raw.size // (_HEAD.size + _MESSAGE_FIXED) + 1
        offset, length = np.empty(cap, np.int64), np.empty(cap, np.int64)
        channel = np.empty(cap, np.uint16)
        log, pub = np.empty(cap, np.uint64), np.empty(cap, np.uint64)
        n, problem = _walk(raw, OP_MESSAGE, offset, length, channel, log, pub)
        if problem:
            raise McapFormatError(_PROBLEMS[problem])
        if n == 0:
            return
        starts = offset[:n] + _HEAD.size + _MESSAGE_FIXED
        sizes = length[:n] - _MESSAGE_FIXED
        for channel_id, idx in _groups(channel[:n]):
            try:
                if not self.channels[channel_id]:
                    continue
            except KeyError:
                raise McapFormatError(
                    f'message on channel {channel_id}, which the summary does not list'
                ) from None
            # copies (a slice is a view): a view would keep the whole chunk alive
            own_log, own_pub = np.array(log[:n][idx]), np.array(pub[:n][idx])
            if bool(own_log.max() >= _INT64_LIMIT) or bool(own_pub.max() >= _INT64_LIMIT):
                raise McapFormatError(f'channel {channel_id}: a message time >= 2**63 ns')
            own, at = sizes[idx], starts[idx]
            rows, blobs = None, None
            if bool((own == own[0]).all()):
                rows = _gather(raw, at, int(own[0]))
            else:
                blobs = [data[s : s + z] for s, z in zip(at.tolist(), own.tolist())]
            self.pieces.setdefault(channel_id, []).append(Piece(own_log, own_pub, rows, blobs))
            self.count += int(own_log.size)
