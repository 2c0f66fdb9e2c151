"""Read finished rosbag2 MCAP bags into numpy arrays, one set per topic.

Accepts a bag directory (with ``metadata.yaml``, or holding exactly one ``.mcap`` file) or a bare
``.mcap`` file, written by `BagWriter`, rosbag2 or rosbags.  Unfinished files (no footer, as a
SIGKILLed writer leaves them) are refused with a `BagError` pointing to `recover`; every error
from the ``mcap`` package is reported as a `BagError` naming the file.

The summary (channels, statistics, chunk indexes, metadata) is read with the ``mcap`` package;
the chunks themselves go through `fastread` (numpy; a 7e6-message loop run reads in about 1 s
instead of 50 s), which gives the same messages in the same order.  Whenever a file has
anything `fastread` does not handle exactly as mcap would (no chunk indexes, an unknown
compression, a CRC mismatch, a damaged record, two channels of one topic, ...), that file is
read with mcap's ``iter_messages`` instead (logged at DEBUG level), so results and errors are
those of mcap.  One difference remains: the fast path reports progress chunk by chunk, so a
file found damaged late may have had progress reported before its `BagError` (mcap parses all
chunks of a file before it yields the first message, and so fails before reporting any).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import yaml
from numpy.typing import NDArray

from . import cdr, fastread
from .errors import BagError
from .writer import PARAMETERS_METADATA, VERSION_METADATA

MAGIC = b'\x89MCAP0\r\n'

__all__ = [
    'BagContents',
    'FLOAT64',
    'CLOCK',
    'ProgressCallback',
    'TopicData',
    'read_bag',
    'resolve_bag_files',
]

FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'

ProgressCallback = Callable[[int, int], None]
"""Called as ``progress(messages_read, messages_total)`` while reading."""

_PROGRESS_EVERY = 16384
_INT64_LIMIT = 2**63
_FOOTER_SIZE = 9 + 20 + len(MAGIC)
_log = logging.getLogger(__name__)

#: Read chunks with `fastread` when possible; False reads every file with mcap's iter_messages
#: (the reference the fast path is tested against).
USE_FAST_PATH = True


@dataclass(frozen=True)
class TopicData:
    """The messages of one topic, in log-time order.

    ``offered_qos_profiles`` is the channel's metadata string, ``type_description_hash`` the
    RIHS01 hash of the channel or ``metadata.yaml`` (``''`` if neither has one); times are int64
    ns; ``values`` holds ``data`` (float64) of ``std_msgs/msg/Float64``, the time in ns (int64)
    of ``rosgraph_msgs/msg/Clock``, None for other types, whose raw CDR ``payloads`` are kept
    (for every type with ``keep_payloads``).
    """

    name: str
    type_name: str
    offered_qos_profiles: str
    type_description_hash: str
    log_time_ns: NDArray[np.int64]
    publish_time_ns: NDArray[np.int64]
    values: NDArray[Any] | None
    payloads: list[bytes] | None = None

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.log_time_ns.size)


@dataclass(frozen=True)
class BagContents:
    """Everything `read_bag` found: the path read, its MCAP files, the topics (in channel
    order), every metadata record by name, the run's parameters and package version (from
    `BagWriter.write_run_info`; empty / None if not recorded) and ``metadata.yaml``'s
    ``rosbag2_bagfile_information`` (None without one)."""

    path: Path
    files: list[Path]
    topics: dict[str, TopicData]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    parameters: dict[str, Any] = field(default_factory=dict)
    package_version: str | None = None
    bag_info: dict[str, Any] | None = None

    def __getitem__(self, topic: str) -> TopicData:
        try:
            return self.topics[topic]
        except KeyError:
            known = ', '.join(self.topics) or 'none'
            raise KeyError(f'{self.path}: no topic {topic!r} (topics: {known})') from None

    @property
    def message_count(self) -> int:
        """Messages read, all topics."""
        return sum(t.count for t in self.topics.values())


def _load_metadata_yaml(path: Path) -> dict[str, Any]:
    try:
        loaded = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise BagError(path, f'cannot read metadata.yaml ({type(exc).__name__}: {exc})') from None
    info = loaded.get('rosbag2_bagfile_information') if isinstance(loaded, dict) else None
    if not isinstance(info, dict):
        raise BagError(path, 'has no rosbag2_bagfile_information mapping')
    return info


def resolve_bag_files(path: str | Path) -> tuple[list[Path], dict[str, Any] | None]:
    """The MCAP files of a bag directory or ``.mcap`` file, in order, and the directory's
    ``rosbag2_bagfile_information`` (None without ``metadata.yaml``); BagError if nothing
    readable is there or ``metadata.yaml`` contradicts the directory."""
    path = Path(path)
    if path.is_file():
        return [path], None
    if not path.exists():
        raise BagError(path, 'no such bag file or directory')
    if not path.is_dir():
        raise BagError(path, 'is neither a file nor a directory')
    meta = path / 'metadata.yaml'
    if meta.is_file():
        info = _load_metadata_yaml(meta)
        storage = info.get('storage_identifier')
        if storage != 'mcap':
            raise BagError(meta, f'storage_identifier is {storage!r}; only mcap bags are read')
        names = info.get('relative_file_paths')
        if names is None or names == []:
            raise BagError(meta, 'relative_file_paths is empty')
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            raise BagError(
                meta,
                'relative_file_paths must be a list of file names, not '
                f'{type(names).__name__} {str(names)[:60]!r}',
            )
        doubled = sorted({n for n in names if names.count(n) > 1})
        if doubled:
            raise BagError(
                meta,
                f'relative_file_paths lists {", ".join(doubled)} more than '
                'once (its messages would be read twice)',
            )
        files = [path / n for n in names]
        for f in files:
            if not f.is_file():
                raise BagError(f, 'listed in metadata.yaml but missing')
        listed = {f.resolve() for f in files}
        unlisted = sorted(f.name for f in path.glob('*.mcap') if f.resolve() not in listed)
        if unlisted:
            raise BagError(
                meta,
                f'does not list {", ".join(unlisted)}, which lies in the bag '
                'directory: add it to relative_file_paths, or remove it, or read '
                'the .mcap file by name',
            )
        for key, kind in (
            ('message_count', int),
            ('topics_with_message_count', list),
            ('version', int),
        ):
            value = info.get(key)
            if value is not None and (not isinstance(value, kind) or isinstance(value, bool)):
                raise BagError(
                    meta,
                    f'{key} must be {"an integer" if kind is int else "a list"}'
                    f', not {type(value).__name__} {str(value)[:60]!r}',
                )
        return files, info
    found = sorted(path.glob('*.mcap'))
    if len(found) != 1:
        raise BagError(path, f'has no metadata.yaml and {len(found)} .mcap files (need one)')
    return found, None


class _Accumulator:
    """One topic's messages: `fastread.Piece` arrays and lists of the mcap path, in order."""

    __slots__ = ('name', 'type_name', 'qos', 'hash', 'log', 'pub', 'data', 'parts')

    def __init__(self, name: str, type_name: str, qos: str, digest: str) -> None:
        self.name = name
        self.type_name = type_name
        self.qos = qos
        self.hash = digest
        self.log: list[int] = []
        self.pub: list[int] = []
        self.data: list[bytes] = []
        self.parts: list[fastread.Piece | tuple[list[int], list[int], list[bytes]]] = []

    def begin_lists(self) -> None:
        """Start a new part that the mcap path appends to (``log``, ``pub``, ``data``)."""
        self.log, self.pub, self.data = [], [], []
        self.parts.append((self.log, self.pub, self.data))


class _CallbackFailed(Exception):
    """The progress callback raised (inside the fast path); re-raised as it is."""

    def __init__(self, error: Exception) -> None:
        super().__init__(str(error))
        self.error = error


def _check_finished(path: Path, handle: Any) -> None:
    handle.seek(0, 2)
    size = handle.tell()
    handle.seek(0)
    head = handle.read(len(MAGIC))
    if head != MAGIC:
        raise BagError(path, 'is not an MCAP file (bad magic at the start)')
    if size < 2 * len(MAGIC) + _FOOTER_SIZE - len(MAGIC):
        raise BagError(path, f'is truncated ({size} bytes, no footer)')
    handle.seek(size - len(MAGIC))
    if handle.read(len(MAGIC)) != MAGIC:
        raise BagError(
            path,
            'is unfinished or truncated (no footer magic at the end); '
            'ude_piezo_control.bag.recover can rewrite its complete chunks',
        )
    _check_summary_crc(path, handle, size)
    handle.seek(0)


def _check_summary_crc(path: Path, handle: Any, size: int) -> None:
    """The footer's summary CRC against the summary section (0: the writer wrote none).

    The CRC covers the summary section and the footer up to its summary_crc field; mcap's
    reader does not check it, and a damaged Channel record there would rename a topic.
    """
    import struct
    import zlib

    footer = size - len(MAGIC) - _FOOTER_SIZE + len(MAGIC)
    handle.seek(footer)
    raw = handle.read(_FOOTER_SIZE - len(MAGIC))
    if len(raw) != 29 or raw[0] != 0x02:
        return  # not a well-formed footer: mcap's reader reports it
    summary_start, _offsets, crc = struct.unpack_from('<QQI', raw, 9)
    if crc == 0 or summary_start == 0 or summary_start > footer:
        return
    handle.seek(summary_start)
    covered = handle.read(footer + 1 + 8 + 8 + 8 - summary_start)
    if zlib.crc32(covered) != crc:
        raise BagError(
            path,
            'summary section fails its CRC (a damaged file); '
            '`ude-piezo bag recover` rewrites the intact chunks',
        )


def _read_chunks_fast(
    path: Path,
    handle: Any,
    summary: Any,
    by_channel: Mapping[int, _Accumulator | None],
    progress: ProgressCallback | None,
    done: int,
    total: int,
) -> tuple[dict[int, list[fastread.Piece]] | None, int]:
    """The file's messages per channel via `fastread`, or None to read it with mcap.

    Also returns the last ``messages_read`` passed to ``progress`` (-1 if none), so that the
    mcap path, if it takes over, does not report those counts twice.
    """
    owners: dict[int, int] = {}
    for channel_id, acc in by_channel.items():
        if acc is not None and owners.setdefault(id(acc), channel_id) != channel_id:
            _log.debug(
                '%s: fast path not taken (channels %d and %d share topic %s); reading with mcap',
                path,
                owners[id(acc)],
                channel_id,
                acc.name,
            )
            return None, -1
    channels = {channel_id: acc is not None for channel_id, acc in by_channel.items()}
    state = {'read': 0, 'reported': -1}

    def on_chunk(count: int) -> None:
        before = state['read']
        state['read'] = after = before + count
        if progress is None:
            return
        for step in range(before // _PROGRESS_EVERY + 1, after // _PROGRESS_EVERY + 1):
            value = done + step * _PROGRESS_EVERY
            try:
                progress(value, max(total, value))
            except Exception as exc:  # noqa: BLE001 - the mcap path lets it become a BagError
                raise _CallbackFailed(exc) from None
            state['reported'] = value

    try:
        pieces = fastread.read_messages(handle, summary.chunk_indexes, channels, on_chunk)
    except _CallbackFailed as failed:
        raise failed.error from None
    except Exception as exc:  # noqa: BLE001 - anything unusual: let mcap read the file
        _log.debug(
            '%s: fast path not taken (%s: %s); reading with mcap', path, type(exc).__name__, exc
        )
        return None, state['reported']
    return pieces, state['reported']


def _read_file(
    path: Path,
    wanted: set[str] | None,
    accs: dict[str, _Accumulator],
    metadata: dict[str, dict[str, str]],
    progress: ProgressCallback | None,
    done: int,
    total_hint: int | None,
) -> tuple[int, int]:
    from mcap.reader import make_reader

    try:
        handle = open(path, 'rb')
    except OSError as exc:
        raise BagError(path, f'cannot open ({exc.strerror})') from None
    with handle:
        _check_finished(path, handle)
        try:
            reader = make_reader(handle, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise BagError(path, 'has no summary section')
            total = total_hint
            if total is None:
                stats = summary.statistics
                total = done + (stats.message_count if stats is not None else 0)
            by_channel: dict[int, _Accumulator | None] = {}
            for channel_id, channel in summary.channels.items():
                schema = summary.schemas.get(channel.schema_id)
                type_name = schema.name if schema is not None else ''
                if wanted is not None and channel.topic not in wanted:
                    by_channel[channel_id] = None
                    continue
                acc = accs.get(channel.topic)
                if acc is None:
                    acc = _Accumulator(
                        channel.topic,
                        type_name,
                        channel.metadata.get('offered_qos_profiles', ''),
                        channel.metadata.get('topic_type_hash', ''),
                    )
                    accs[channel.topic] = acc
                by_channel[channel_id] = acc
            pieces, reported = None, -1
            if USE_FAST_PATH:
                pieces, reported = _read_chunks_fast(
                    path, handle, summary, by_channel, progress, done, total
                )
            read: dict[int, int] = {}
            if pieces is not None:
                for channel_id, parts in pieces.items():
                    acc = by_channel[channel_id]
                    assert acc is not None
                    acc.parts.extend(parts)
                    read[channel_id] = sum(p.count for p in parts)
                    done += read[channel_id]
            else:
                for acc in {id(a): a for a in by_channel.values() if a is not None}.values():
                    acc.begin_lists()
                countdown = _PROGRESS_EVERY
                for _schema, channel, message in reader.iter_messages(log_time_order=False):
                    acc = by_channel.get(channel.id)
                    if acc is None:
                        continue
                    if message.log_time >= _INT64_LIMIT or message.publish_time >= _INT64_LIMIT:
                        raise BagError(
                            path,
                            f'{channel.topic}: a message time of '
                            f'{max(message.log_time, message.publish_time)} ns is '
                            'beyond 2**63 (a damaged record)',
                        )
                    read[channel.id] = read.get(channel.id, 0) + 1
                    acc.log.append(message.log_time)
                    acc.pub.append(message.publish_time)
                    acc.data.append(message.data)
                    done += 1
                    countdown -= 1
                    if not countdown:
                        countdown = _PROGRESS_EVERY
                        # after a late fast-path fallback: what it already reported, not again
                        if progress is not None and done > reported:
                            progress(done, max(total, done))
            _check_statistics(path, summary, by_channel, read)
            for record in reader.iter_metadata():
                metadata[record.name] = dict(record.metadata)
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure inside mcap means a bad file
            raise BagError(
                path,
                f'corrupt MCAP data ({type(exc).__name__}: {exc}); '
                '`ude-piezo bag recover` rewrites the intact chunks',
            ) from None
    return done, total


def _check_statistics(
    path: Path, summary: Any, by_channel: Mapping[int, Any], read: Mapping[int, int]
) -> None:
    """Messages read per channel against the file's statistics record: a damaged chunk index
    or record length in a file without chunk CRCs would otherwise lose messages silently."""
    stats = summary.statistics
    if stats is None:
        return
    short = []
    for channel_id, acc in by_channel.items():
        if acc is None:
            continue
        listed = stats.channel_message_counts.get(channel_id)
        got = read.get(channel_id, 0)
        if listed is not None and listed != got:
            short.append(f'{acc.name} {got} of {listed}')
    if short:
        raise BagError(
            path,
            'the chunks hold other message counts than the statistics record '
            f'lists ({", ".join(short)}): a damaged file; `ude-piezo bag recover` '
            'rewrites the intact chunks',
        )


def _rows_to_bytes(rows: NDArray[np.uint8]) -> list[bytes]:
    count, size = rows.shape
    if size == 0:
        return [b''] * count
    blob = rows.tobytes()
    return [blob[i : i + size] for i in range(0, count * size, size)]


def _flatten(acc: _Accumulator) -> tuple[NDArray[np.int64], NDArray[np.int64], list[bytes]]:
    """All parts as int64 times and a list of payloads (the mcap path's form)."""
    logs: list[NDArray[np.int64]] = []
    pubs: list[NDArray[np.int64]] = []
    data: list[bytes] = []
    for part in acc.parts:
        if isinstance(part, fastread.Piece):
            logs.append(part.log.astype(np.int64))
            pubs.append(part.pub.astype(np.int64))
            data.extend(_rows_to_bytes(part.rows) if part.rows is not None else part.blobs or [])
        else:
            logs.append(np.asarray(part[0], dtype=np.int64))
            pubs.append(np.asarray(part[1], dtype=np.int64))
            data.extend(part[2])
    if not logs:
        return np.asarray([], dtype=np.int64), np.asarray([], dtype=np.int64), data
    return np.concatenate(logs), np.concatenate(pubs), data


def _topic(
    acc: _Accumulator,
    log: NDArray[np.int64],
    pub: NDArray[np.int64],
    values: NDArray[Any] | None,
    payloads: list[bytes] | None,
) -> TopicData:
    return TopicData(
        name=acc.name,
        type_name=acc.type_name,
        offered_qos_profiles=acc.qos,
        type_description_hash=acc.hash,
        log_time_ns=log,
        publish_time_ns=pub,
        values=values,
        payloads=payloads,
    )


_CDR_LE_HEADER_U32 = int.from_bytes(cdr.CDR_LE_HEADER, 'little')


def _row_dtype(size: int, float64: bool) -> np.dtype[Any]:
    names = ['header', 'data'] if float64 else ['header', 'sec', 'nanosec']
    formats = ['<u4', '<f8'] if float64 else ['<u4', '<i4', '<u4']
    offsets = [0, 4] if float64 else [0, 4, 8]
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': size})


def _decode_rows(acc: _Accumulator, keep_payloads: bool) -> TopicData | None:
    """Vectorised `_decode` when every part is a `fastread.Piece` of one payload size.

    None when that is not so, or the payloads are anything but valid fixed-size CDR of the
    two known types: `_decode` then gives the result (or the error) the mcap path would.
    """
    parts = acc.parts
    if not parts or not all(isinstance(p, fastread.Piece) and p.rows is not None for p in parts):
        return None
    pieces: list[fastread.Piece] = parts  # type: ignore[assignment]
    size = pieces[0].rows.shape[1]  # type: ignore[union-attr]
    if any(p.rows.shape[1] != size for p in pieces):  # type: ignore[union-attr]
        return None
    log = np.concatenate([p.log for p in pieces]).astype(np.int64)
    pub = np.concatenate([p.pub for p in pieces]).astype(np.int64)
    rows = np.concatenate([p.rows for p in pieces])
    count = int(log.size)
    if count > 1 and bool(np.any(log[1:] < log[:-1])):
        order = np.argsort(log, kind='stable')
        log, pub, rows = log[order], pub[order], rows[order]
    values: NDArray[Any] | None = None
    if acc.type_name in (FLOAT64, CLOCK):
        if size < cdr.CLOCK_SIZE or (acc.type_name == FLOAT64 and size != cdr.FLOAT64_SIZE):
            return None
        # each row: the CDR header as one uint32, then the fields (packed, no copy)
        fields = rows.view(_row_dtype(size, acc.type_name == FLOAT64)).reshape(count)
        if not bool(np.all(fields['header'] == _CDR_LE_HEADER_U32)):
            return None
        if acc.type_name == FLOAT64:
            values = fields['data'].astype(np.float64)
        else:
            values = fields['sec'].astype(np.int64) * 1_000_000_000 + fields['nanosec']
    payloads = _rows_to_bytes(rows) if keep_payloads or values is None else None
    return _topic(acc, log, pub, values, payloads)


def _decode(acc: _Accumulator, keep_payloads: bool, source: Path) -> TopicData:
    fast = _decode_rows(acc, keep_payloads)
    if fast is not None:
        return fast
    log, pub, data = _flatten(acc)
    if log.size > 1 and bool(np.any(log[1:] < log[:-1])):
        order = np.argsort(log, kind='stable')
        log, pub = log[order], pub[order]
        data = [data[i] for i in order]
    values: NDArray[Any] | None = None
    try:
        if acc.type_name == FLOAT64:
            if all(len(d) == cdr.FLOAT64_SIZE for d in data):
                values = cdr.decode_float64_many(b''.join(data), len(data))
            else:
                values = np.array([cdr.decode_float64(d) for d in data], dtype=np.float64)
        elif acc.type_name == CLOCK:
            pairs = [cdr.decode_clock(d) for d in data]
            values = np.array([s * 1_000_000_000 + n for s, n in pairs], dtype=np.int64)
    except cdr.CdrError as exc:
        raise BagError(source, f'topic {acc.name}: {exc}') from None
    return _topic(acc, log, pub, values, list(data) if keep_payloads or values is None else None)


def read_bag(
    path: str | Path,
    *,
    topics: Iterable[str] | None = None,
    progress: ProgressCallback | None = None,
    keep_payloads: bool = False,
) -> BagContents:
    """Read a finished bag into per-topic numpy arrays.

    Parameters
    ----------
    path : str or Path
        Bag directory or ``.mcap`` file.
    topics : iterable of str, optional
        Only these topics (default: all).
    progress : callable, optional
        ``progress(messages_read, messages_total)``, called every 16384 messages and at the end;
        e.g. ``lambda n, total: bar.update(n - bar.n)`` for a tqdm bar with ``total=total``.
    keep_payloads : bool
        Also keep the raw CDR payloads of topics that have decoded `TopicData.values`.

    Returns
    -------
    BagContents
        Topics, metadata records and the run info.

    Raises
    ------
    BagError
        If the bag is missing, unfinished, truncated or corrupt (the message names the file).
    """
    root = Path(path)
    files, info = resolve_bag_files(root)
    wanted = None if topics is None else set(topics)
    accs: dict[str, _Accumulator] = {}
    metadata: dict[str, dict[str, str]] = {}
    total_hint: int | None = None
    if info is not None and len(files) > 1 and isinstance(info.get('message_count'), int):
        total_hint = int(info['message_count'])
    done = 0
    total = 0
    for file in files:
        done, total = _read_file(file, wanted, accs, metadata, progress, done, total_hint)
    if progress is not None:
        progress(done, max(total, done))
    hashes: Mapping[str, str] = {}
    if info is not None:
        hashes = {
            str(t['topic_metadata']['name']): str(
                t['topic_metadata'].get('type_description_hash') or ''
            )
            for t in info.get('topics_with_message_count') or []
            if isinstance(t, dict) and isinstance(t.get('topic_metadata'), dict)
        }
    for acc in accs.values():
        if not acc.hash:
            acc.hash = hashes.get(acc.name, '')
    decoded = {name: _decode(acc, keep_payloads, files[0]) for name, acc in accs.items()}
    parameters: dict[str, Any] = {}
    for key, text in metadata.get(PARAMETERS_METADATA, {}).items():
        try:
            parameters[key] = json.loads(text)
        except ValueError:
            parameters[key] = text
    version = metadata.get(VERSION_METADATA, {}).get('package_version')
    return BagContents(
        path=root,
        files=files,
        topics=decoded,
        metadata=metadata,
        parameters=parameters,
        package_version=version,
        bag_info=info,
    )
