"""MCAP records parsed with numpy: the top-level framing that `read_bag` and `recover` walk
(`records`, `footer`), and `Collector.scan`, which cuts the message records out of a chunk
without a Python step per message.

A run of message records whose lengths repeat with a short period (one 43-byte record per message
when every payload is 12 bytes, as a loop run is recorded) is verified and read through a strided
structured view; anything else is walked record by record and the messages gathered with numpy
afterwards (schema, channel and unknown records are skipped by their length).  Messages are kept
per channel in record order, as `Piece` arrays.  What is not well-formed (a record running past
its chunk, a channel the summary does not list, a time >= 2**63, ...) raises `McapFormatError`.
"""

from __future__ import annotations

import io
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Mapping, Sequence

import numpy as np
from mcap.opcode import Opcode
from numpy.typing import NDArray

from .errors import BagError

OP_CHUNK, OP_MESSAGE = int(Opcode.CHUNK), int(Opcode.MESSAGE)
OP_FOOTER, OP_DATA_END = int(Opcode.FOOTER), int(Opcode.DATA_END)
MAGIC = b'\x89MCAP0\r\n'

__all__ = ['Collector', 'McapFormatError', 'chunk_records', 'footer', 'open_mcap', 'records']

# opcode, length | channel id, sequence, log time, publish time: the fixed part of a message
_MESSAGE_FIXED = 22
_HEAD = struct.Struct('<BQ')  # opcode, record length
_FOOTER = struct.Struct('<BQQQI')  # opcode, length, summary start, summary offset start, crc
# Message records looked at one by one before a run is tried: a period of up to half this many
# records (7 topics interleaved with different payload sizes: period 7) is recognised.
_WINDOW = 32
_INT64_LIMIT = np.uint64(2**63)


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


@lru_cache(maxsize=64)
def _message_dtype(payload_size: int) -> np.dtype[Any]:
    """A whole message record with a payload of ``payload_size`` bytes (packed)."""
    fields = [('op', 'u1'), ('length', '<u8'), ('channel', '<u2'), ('sequence', '<u4')]
    return np.dtype([*fields, ('log', '<u8'), ('pub', '<u8'), ('data', 'u1', (payload_size,))])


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


def _period(lengths: Sequence[int]) -> int:
    """Smallest period of ``lengths`` seen at least twice; 0 if none."""
    n = len(lengths)
    for period in range(1, n // 2 + 1):
        if lengths[period:] == lengths[: n - period]:
            return period
    return 0


def _run_periods(data: bytes, pos: int, end: int, lengths: Sequence[int]) -> int:
    """How many whole periods of message records of ``lengths`` follow from ``pos``."""
    stride = sum(_HEAD.size + n for n in lengths)
    good = (end - pos) // stride
    column = 0
    for n in lengths:
        op = np.ndarray((good,), 'u1', data, pos + column, strides=(stride,))
        length = np.ndarray((good,), '<u8', data, pos + column + 1, strides=(stride,))
        bad = (op != OP_MESSAGE) | (length != n)
        if bool(bad.any()):
            good = int(bad.argmax())
        column += _HEAD.size + n
    return good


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
    for p in range(2, min(_WINDOW, channel.size // 2) + 1):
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

    def _wanted(self, channel_id: int) -> bool:
        try:
            return self.channels[channel_id]
        except KeyError:
            raise McapFormatError(
                f'message on channel {channel_id}, which the summary does not list'
            ) from None

    def _add(self, channel_id: int, log: Any, pub: Any, rows: Any, blobs: Any) -> None:
        # copies: a view would keep the whole chunk alive
        log, pub = np.array(log, dtype=np.uint64), np.array(pub, dtype=np.uint64)
        if bool(log.max() >= _INT64_LIMIT) or bool(pub.max() >= _INT64_LIMIT):
            raise McapFormatError(f'channel {channel_id}: a message time >= 2**63 ns')
        rows = None if rows is None else np.array(rows)
        self.pieces.setdefault(channel_id, []).append(Piece(log, pub, rows, blobs))
        self.count += int(log.size)

    def _run(self, data: bytes, pos: int, periods: int, payload_size: int) -> None:
        """``periods`` message records of one size from ``pos``, read through a strided view."""
        view = np.ndarray((periods,), dtype=_message_dtype(payload_size), buffer=data, offset=pos)
        for channel_id, idx in _groups(view['channel']):
            if self._wanted(channel_id):
                self._add(channel_id, view['log'][idx], view['pub'][idx], view['data'][idx], None)

    def _gathered(
        self, data: bytes, offsets: NDArray[np.int64], lengths: NDArray[np.int64]
    ) -> None:
        """Message records at ``offsets`` (record order) with body ``lengths``."""
        if not offsets.size:
            return
        raw = np.frombuffer(data, dtype=np.uint8)
        channel = _gather(raw, offsets + 9, 2).view('<u2').reshape(-1)
        log = _gather(raw, offsets + 15, 8).view('<u8').reshape(-1)
        pub = _gather(raw, offsets + 23, 8).view('<u8').reshape(-1)
        starts = offsets + _HEAD.size + _MESSAGE_FIXED
        sizes = lengths - _MESSAGE_FIXED
        for channel_id, idx in _groups(channel):
            if not self._wanted(channel_id):
                continue
            own, at = sizes[idx], starts[idx]
            if bool((own == own[0]).all()):
                self._add(channel_id, log[idx], pub[idx], _gather(raw, at, int(own[0])), None)
            else:
                blobs = [data[s : s + n] for s, n in zip(at.tolist(), own.tolist())]
                self._add(channel_id, log[idx], pub[idx], None, blobs)

    def scan(self, data: bytes) -> None:
        """Collect the message records of a chunk's (or a file's) records ``data``."""
        end = len(data)
        pos = 0
        head = _HEAD.unpack_from
        single_offsets: list[int] = []
        single_lengths: list[int] = []

        def flush() -> None:
            self._gathered(
                data,
                np.array(single_offsets, dtype=np.int64),
                np.array(single_lengths, dtype=np.int64),
            )
            single_offsets.clear()
            single_lengths.clear()

        while pos < end:
            window: list[int] = []
            other: tuple[int, int] | None = None
            p = pos
            while p < end and len(window) < _WINDOW:
                if end - p < _HEAD.size:
                    raise McapFormatError('record header cut off at the end of a chunk')
                opcode, length = head(data, p)
                if length > end - p - _HEAD.size:
                    raise McapFormatError('record runs past the end of its chunk')
                if opcode != OP_MESSAGE:
                    other = (opcode, length)
                    break
                if length < _MESSAGE_FIXED:
                    raise McapFormatError(f'message record of length {length}')
                window.append(length)
                p += _HEAD.size + length
            period = _period(window)
            if period:
                lengths = window[:period]
                periods = _run_periods(data, pos, end, lengths)
                if periods < 2:
                    raise McapFormatError('run verification disagrees with the record walk')
                stride = sum(_HEAD.size + n for n in lengths)
                flush()
                if period == 1:
                    self._run(data, pos, periods, lengths[0] - _MESSAGE_FIXED)
                else:
                    columns = np.cumsum([0] + [_HEAD.size + n for n in lengths[:-1]])
                    rows = stride * np.arange(periods, dtype=np.int64)[:, None]
                    self._gathered(
                        data,
                        (pos + columns[None, :] + rows).reshape(-1).astype(np.int64),
                        np.tile(np.array(lengths, dtype=np.int64), periods),
                    )
                pos += periods * stride
                continue
            whole = other is not None or len(window) < _WINDOW
            take = len(window) if whole else len(window) // 2
            for length in window[:take]:
                single_offsets.append(pos)
                single_lengths.append(length)
                pos += _HEAD.size + length
            if whole and other is not None:  # a schema, channel or unknown record: skipped
                pos += _HEAD.size + other[1]
        flush()
