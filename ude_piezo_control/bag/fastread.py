"""Fast path of `read_bag`: the chunks of a finished MCAP file parsed with numpy.

`read_messages` reads every chunk the summary's chunk indexes list, in their order (as mcap's
``SeekingReader.iter_messages(log_time_order=False)`` does), decompresses it (zstd, lz4 if the
``lz4`` package is there), checks its CRC, and cuts its records out with numpy:

- a run of message records whose lengths repeat with a short period (one 43-byte record per
  message when every payload is 12 bytes, as `BagWriter` writes a loop run) is verified and read
  through a strided structured view, without a Python step per message;
- anything else (schema or channel records inside a chunk, messages of irregular sizes) is
  walked record by record, the message records being gathered with numpy afterwards.

Every message is returned, in record order per channel, as `Piece` arrays.  Whatever is not
exactly what mcap's reader would give the same answer for raises `Unsupported` (unknown
compression, CRC mismatch, a record running past its chunk, a chunk index not pointing to a
chunk, messages of a channel the summary does not list, times >= 2**63, ...), and the caller
reads the file with the ``mcap`` package instead, which then gives its usual result or error.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, BinaryIO, Callable, Mapping, Sequence

import numpy as np
from mcap.opcode import Opcode
from numpy.typing import NDArray

OP_CHANNEL, OP_CHUNK = int(Opcode.CHANNEL), int(Opcode.CHUNK)
OP_MESSAGE, OP_SCHEMA = int(Opcode.MESSAGE), int(Opcode.SCHEMA)

__all__ = ['Piece', 'Unsupported', 'read_messages']

# opcode, length | channel id, sequence, log time, publish time: the fixed part of a message
_MESSAGE_FIXED = 22
_HEAD = struct.Struct('<BQ')  # opcode, record length
_CHUNK_FIXED = struct.Struct('<QQQII')  # start, end, uncompressed size, crc, compression length
_U64 = struct.Struct('<Q')
# Message records looked at one by one before a run is tried: a period of up to half this many
# records (7 topics interleaved with different payload sizes: period 7) is recognised.
_WINDOW = 32
_INT64_LIMIT = np.uint64(2**63)


class Unsupported(Exception):
    """Something the fast path does not handle exactly like mcap's reader; use that instead."""


@dataclass
class Piece:
    """Consecutive messages of one channel (record order).

    Attributes
    ----------
    log, pub : ndarray of uint64
        Log and publish times, ns (all < 2**63).
    rows : ndarray of uint8, shape (n, size), or None
        The payloads when they all have the same size.
    blobs : list of bytes or None
        The payloads otherwise.
    """

    log: NDArray[np.uint64]
    pub: NDArray[np.uint64]
    rows: NDArray[np.uint8] | None
    blobs: list[bytes] | None

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.log.size)


@lru_cache(maxsize=64)
def _head_dtype(record_size: int) -> np.dtype[Any]:
    """Opcode and length of a record of ``record_size`` bytes (the rest skipped)."""
    return np.dtype(
        {
            'names': ['op', 'length'],
            'formats': ['u1', '<u8'],
            'offsets': [0, 1],
            'itemsize': record_size,
        }
    )


@lru_cache(maxsize=64)
def _message_dtype(payload_size: int) -> np.dtype[Any]:
    """A whole message record with a payload of ``payload_size`` bytes (packed)."""
    return np.dtype(
        [
            ('op', 'u1'),
            ('length', '<u8'),
            ('channel', '<u2'),
            ('sequence', '<u4'),
            ('log', '<u8'),
            ('pub', '<u8'),
            ('data', 'u1', (payload_size,)),
        ]
    )


def _decompressor(compression: str) -> Callable[[bytes, int], bytes] | None:
    if compression == '':
        return None
    if compression == 'zstd':
        import zstandard

        return lambda data, size: zstandard.decompress(data, size)
    if compression == 'lz4':
        try:
            import lz4.frame
        except ImportError:
            raise Unsupported('lz4 chunk and no lz4 package') from None
        return lambda data, size: lz4.frame.decompress(data)
    raise Unsupported(f'chunk compression {compression!r}')


def _chunk_records(handle: BinaryIO, chunk_index: Any) -> bytes:
    """The (decompressed, CRC-checked) records of the chunk a chunk index points to."""
    start = int(chunk_index.chunk_start_offset)
    length = int(chunk_index.chunk_length)
    if length < _HEAD.size + _CHUNK_FIXED.size + _U64.size:
        raise Unsupported(f'chunk at {start}: length {length} in its index is too short')
    handle.seek(start)
    raw = handle.read(length)
    if len(raw) != length:
        raise Unsupported(f'chunk at {start}: its index points past the end of the file')
    opcode, record_length = _HEAD.unpack_from(raw, 0)
    if opcode != OP_CHUNK or record_length != length - _HEAD.size:
        raise Unsupported(f'chunk index at {start} does not frame a chunk record')
    _, _, size, crc, name_length = _CHUNK_FIXED.unpack_from(raw, _HEAD.size)
    pos = _HEAD.size + _CHUNK_FIXED.size
    if pos + name_length + _U64.size > length:
        raise Unsupported(f'chunk at {start}: compression name runs past the chunk')
    compression = raw[pos : pos + name_length].decode('utf-8')
    pos += name_length
    (data_length,) = _U64.unpack_from(raw, pos)
    pos += _U64.size
    if pos + data_length != length:
        raise Unsupported(f'chunk at {start}: records do not fill the chunk record')
    decompress = _decompressor(compression)
    records = raw[pos:] if decompress is None else decompress(raw[pos:], size)
    if len(records) != size:
        raise Unsupported(f'chunk at {start}: {len(records)} bytes of records, header says {size}')
    if crc != 0 and zlib.crc32(records) != crc:
        raise Unsupported(f'chunk at {start}: CRC mismatch')
    return records


def _period(lengths: Sequence[int]) -> int:
    """Smallest period of ``lengths`` seen at least twice; 0 if none."""
    n = len(lengths)
    for period in range(1, n // 2 + 1):
        if lengths[period:] == lengths[: n - period]:
            return period
    return 0


def _run_periods(records: bytes, pos: int, end: int, lengths: Sequence[int]) -> int:
    """How many whole periods of message records of ``lengths`` follow from ``pos``."""
    stride = sum(_HEAD.size + n for n in lengths)
    good = (end - pos) // stride
    column = 0
    for n in lengths:
        heads = np.ndarray(
            (good,),
            dtype=_head_dtype(_HEAD.size + n),
            buffer=records,
            offset=pos + column,
            strides=(stride,),
        )
        bad = (heads['op'] != OP_MESSAGE) | (heads['length'] != n)
        if bool(bad.any()):
            good = int(bad.argmax())
        column += _HEAD.size + n
    return good


def _gather(data: NDArray[np.uint8], offsets: NDArray[np.int64], width: int) -> NDArray[np.uint8]:
    """``width`` bytes at each of ``offsets``, shape (n, width)."""
    return data[offsets[:, None] + np.arange(width, dtype=np.int64)]


def _groups(channel: NDArray[np.uint16]) -> list[tuple[int, Any]]:
    """(channel id, indices or a slice, in record order) per channel; None = all of them."""
    first = channel[0]
    if bool((channel == first).all()):
        return [(int(first), None)]
    # topics interleaved sample by sample (a lockstep loop): every p-th record, no sort
    for p in range(2, min(_WINDOW, channel.size // 2) + 1):
        head = channel[:p].tolist()
        if len(set(head)) == p and np.array_equal(channel[p:], channel[:-p]):
            return [(c, slice(j, None, p)) for j, c in enumerate(head)]
    order = np.argsort(channel, kind='stable')
    ordered = channel[order]
    cuts = (np.flatnonzero(ordered[1:] != ordered[:-1]) + 1).tolist()
    bounds = [0, *cuts, int(channel.size)]
    return [(int(ordered[a]), order[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]


class _Collector:
    """Pieces per channel of one file, and the count of wanted messages."""

    def __init__(self, channels: Mapping[int, bool]) -> None:
        self.channels = channels
        self.pieces: dict[int, list[Piece]] = {}
        self.count = 0

    def wanted(self, channel_id: int) -> bool:
        try:
            return self.channels[channel_id]
        except KeyError:
            raise Unsupported(
                f'message on channel {channel_id}, which the summary does not list'
            ) from None

    def add(
        self,
        channel_id: int,
        log: NDArray[np.uint64],
        pub: NDArray[np.uint64],
        rows: NDArray[np.uint8] | None,
        blobs: list[bytes] | None,
    ) -> None:
        if bool(log.max() >= _INT64_LIMIT) or bool(pub.max() >= _INT64_LIMIT):
            raise Unsupported(f'channel {channel_id}: a time >= 2**63 ns')
        self.pieces.setdefault(channel_id, []).append(Piece(log, pub, rows, blobs))
        self.count += int(log.size)

    def run(self, records: bytes, pos: int, periods: int, payload_size: int) -> None:
        """``periods`` message records of one size from ``pos``, read through a strided view."""
        view = np.ndarray(
            (periods,), dtype=_message_dtype(payload_size), buffer=records, offset=pos
        )
        channel = view['channel']
        for channel_id, idx in _groups(channel):
            if not self.wanted(channel_id):
                continue
            if idx is None:
                self.add(
                    channel_id,
                    np.array(view['log'], dtype=np.uint64),
                    np.array(view['pub'], dtype=np.uint64),
                    np.array(view['data']),
                    None,
                )
            else:
                self.add(  # copies: a view would keep the whole chunk alive
                    channel_id,
                    np.array(view['log'][idx], dtype=np.uint64),
                    np.array(view['pub'][idx], dtype=np.uint64),
                    np.array(view['data'][idx]),
                    None,
                )

    def gathered(
        self, records: bytes, offsets: NDArray[np.int64], lengths: NDArray[np.int64]
    ) -> None:
        """Message records at ``offsets`` (record order) with body ``lengths``."""
        if not offsets.size:
            return
        data = np.frombuffer(records, dtype=np.uint8)
        channel = _gather(data, offsets + 9, 2).view('<u2').reshape(-1)
        log = _gather(data, offsets + 15, 8).view('<u8').reshape(-1).astype(np.uint64)
        pub = _gather(data, offsets + 23, 8).view('<u8').reshape(-1).astype(np.uint64)
        sizes = lengths - _MESSAGE_FIXED
        for channel_id, idx in _groups(channel):
            if not self.wanted(channel_id):
                continue
            sel = slice(None) if idx is None else idx
            starts = offsets[sel] + _HEAD.size + _MESSAGE_FIXED
            own = sizes[sel]
            if bool((own == own[0]).all()):
                rows = _gather(data, starts, int(own[0]))
                self.add(channel_id, log[sel], pub[sel], rows, None)
            else:
                blobs = [records[s : s + n] for s, n in zip(starts.tolist(), own.tolist())]
                self.add(channel_id, log[sel], pub[sel], None, blobs)


def _check_other(records: bytes, pos: int, opcode: int, length: int) -> None:
    """A schema or channel record in a chunk must parse to exactly its length (as mcap does)."""
    if opcode not in (OP_SCHEMA, OP_CHANNEL):
        return  # skipped by its length, as mcap does
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    stream = ReadDataStream(io.BytesIO(records[pos + _HEAD.size :]))
    (Schema if opcode == OP_SCHEMA else Channel).read(stream)
    if stream.count != length:
        raise Unsupported(
            f'opcode {opcode:#04x} record of length {length} parses to {stream.count} bytes'
        )


def _scan(records: bytes, collector: _Collector) -> None:
    end = len(records)
    pos = 0
    head = _HEAD.unpack_from
    single_offsets: list[int] = []
    single_lengths: list[int] = []

    def flush() -> None:
        if single_offsets:
            collector.gathered(
                records,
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
                raise Unsupported('record header cut off at the end of a chunk')
            opcode, length = head(records, p)
            if length > end - p - _HEAD.size:
                raise Unsupported('record runs past the end of its chunk')
            if opcode != OP_MESSAGE:
                other = (opcode, length)
                break
            if length < _MESSAGE_FIXED:
                raise Unsupported(f'message record of length {length}')
            window.append(length)
            p += _HEAD.size + length
        period = _period(window)
        if period:
            lengths = window[:period]
            periods = _run_periods(records, pos, end, lengths)
            if periods < 2:
                raise Unsupported('run verification disagrees with the record walk')
            stride = sum(_HEAD.size + n for n in lengths)
            flush()
            if period == 1:
                collector.run(records, pos, periods, lengths[0] - _MESSAGE_FIXED)
            else:
                columns = np.cumsum([0] + [_HEAD.size + n for n in lengths[:-1]])
                offsets = (
                    pos + columns[None, :] + stride * np.arange(periods, dtype=np.int64)[:, None]
                ).reshape(-1)
                collector.gathered(
                    records,
                    offsets.astype(np.int64),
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
        if whole and other is not None:
            _check_other(records, pos, *other)
            pos += _HEAD.size + other[1]
    flush()


def read_messages(
    handle: BinaryIO,
    chunk_indexes: Sequence[Any],
    channels: Mapping[int, bool],
    on_chunk: Callable[[int], None] | None = None,
) -> dict[int, list[Piece]]:
    """Every message of the chunks listed, per channel, in chunk-index then record order.

    Parameters
    ----------
    handle : binary file
        The MCAP file, seekable.
    chunk_indexes : sequence of mcap.records.ChunkIndex
        The summary's chunk indexes, in summary order.
    channels : mapping of int to bool
        Every channel of the summary: whether its messages are wanted.
    on_chunk : callable, optional
        Called after each chunk with the number of wanted messages it held.

    Returns
    -------
    dict of int to list of Piece
        Wanted channels that have messages.

    Raises
    ------
    Unsupported
        If anything is unusual (then read the file with mcap instead); other exceptions
        (``struct.error``, ``UnicodeDecodeError``, decompression errors) mean the same.
    """
    if not chunk_indexes:
        raise Unsupported('the summary lists no chunks')
    collector = _Collector(channels)
    for chunk_index in chunk_indexes:
        before = collector.count
        _scan(_chunk_records(handle, chunk_index), collector)
        if on_chunk is not None:
            on_chunk(collector.count - before)
    return collector.pieces
