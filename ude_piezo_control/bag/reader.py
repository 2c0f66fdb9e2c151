"""Read finished rosbag2 MCAP bags into numpy arrays, one set per topic.

A bag directory (``metadata.yaml``, or exactly one ``.mcap`` file) or a bare ``.mcap``, written
by `BagWriter`, rosbag2, rosbags or mcap's Writer. The summary (channels, statistics, metadata)
is read by ``mcap`` after the footer's summary CRC is checked (mcap does not); the data section
is walked by `fastread` (a 1e6-sample lockstep bag, 4e6 messages, in about 0.45 s; mcap's
``iter_messages`` takes about 11 s for 1e6 messages). Each topic comes out in log-time order (a
stable sort). An unfinished file (no footer, as a SIGKILLed writer leaves it), a damaged record,
any error of ``mcap``, and a message count per channel other than the statistics record's are a
`BagError` naming the file.
"""

from __future__ import annotations

import json
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import yaml
from numpy.typing import NDArray

from . import cdr, fastread
from .cdr import CLOCK, FLOAT64
from .errors import BagError
from .writer import PARAMETERS_METADATA, VERSION_METADATA

__all__ = ['BagContents', 'CLOCK', 'FLOAT64', 'TopicData', 'read_bag', 'resolve_bag_files']

ProgressCallback = Callable[[int, int], None]
_PROGRESS_EVERY = 16384
_RECOVER_HINT = '`ude-piezo bag recover` rewrites the intact chunks'


@dataclass(frozen=True)
class TopicData:
    """The messages of one topic, in log-time order: the channel's QoS metadata string, the
    RIHS01 hash of the channel or ``metadata.yaml`` (``''`` if none), int64 ns times, ``values``
    (Float64 ``data`` as float64, a Clock's time in int64 ns; None for other types, whose raw CDR
    ``payloads`` are kept, as for every type with ``keep_payloads``)."""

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
    """What `read_bag` found: the path, its MCAP files, the topics (in channel order), every
    metadata record by name, the run info of `BagWriter.write_run_info` (empty / None if not
    recorded) and ``metadata.yaml``'s ``rosbag2_bagfile_information`` (None without one)."""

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
    storage = info.get('storage_identifier')
    if storage != 'mcap':
        raise BagError(path, f'storage_identifier is {storage!r}; only mcap bags are read')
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
    if not meta.is_file():
        found = sorted(path.glob('*.mcap'))
        if len(found) != 1:
            raise BagError(path, f'has no metadata.yaml and {len(found)} .mcap files (need one)')
        return found, None
    info = _load_metadata_yaml(meta)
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
            f'relative_file_paths lists {", ".join(doubled)} more than once (its messages '
            'would be read twice)',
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
            f'does not list {", ".join(unlisted)}, which lies in the bag directory: add it to '
            'relative_file_paths, or remove it, or read the .mcap file by name',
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


class _Topic:
    """One topic's messages while reading: `fastread.Piece` lists of its channels, in order."""

    def __init__(self, name: str, type_name: str, qos: str, digest: str) -> None:
        self.name, self.type_name, self.qos, self.hash = name, type_name, qos, digest
        self.pieces: list[fastread.Piece] = []


class _Progress:
    """Calls ``progress(done, total)`` at every multiple of 16384 messages read, and at the end."""

    def __init__(self, callback: ProgressCallback | None, total_hint: int | None) -> None:
        self.callback, self.total_hint = callback, total_hint
        self.done, self.total = 0, total_hint or 0

    def add(self, count: int) -> None:
        before, self.done = self.done, self.done + count
        for step in range(before // _PROGRESS_EVERY + 1, self.done // _PROGRESS_EVERY + 1):
            self.report(step * _PROGRESS_EVERY)

    def report(self, value: int) -> None:
        if self.callback is not None:
            self.callback(value, max(self.total, value))


@contextmanager
def _parsing(path: Path) -> Iterator[None]:
    """Any failure to parse (ours or the ``mcap`` package's) as a BagError naming the file."""
    try:
        yield
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to parse means a bad file
        raise BagError(
            path, f'corrupt MCAP data ({type(exc).__name__}: {exc}); {_RECOVER_HINT}'
        ) from None


def _read_file(
    path: Path,
    wanted: set[str] | None,
    topics: dict[str, _Topic],
    metadata: dict[str, dict[str, str]],
    progress: _Progress,
) -> None:
    from mcap.reader import make_reader

    with fastread.open_mcap(path) as (handle, size):
        found = fastread.footer(handle, size)
        if found is None:
            raise BagError(
                path,
                f'is unfinished or truncated ({size} bytes, no footer at the end); '
                'ude_piezo_control.bag.recover can rewrite its complete chunks',
            )
        summary_start, crc = found
        if crc != 0 and summary_start != 0:  # mcap does not check it; 0: none written
            handle.seek(summary_start)  # it covers the footer up to its summary_crc field
            if zlib.crc32(handle.read(size - len(fastread.MAGIC) - 4 - summary_start)) != crc:
                raise BagError(
                    path, f'summary section fails its CRC (a damaged file); {_RECOVER_HINT}'
                )
        with _parsing(path):
            handle.seek(0)
            reader = make_reader(handle)
            summary = reader.get_summary()
            if summary is None:
                raise BagError(path, 'has no summary section')
            metadata.update((r.name, dict(r.metadata)) for r in reader.iter_metadata())
        stats = summary.statistics
        if progress.total_hint is None:
            progress.total = progress.done + (stats.message_count if stats else 0)
        by_channel: dict[int, _Topic | None] = {}
        for channel_id, channel in summary.channels.items():
            by_channel[channel_id] = None
            if wanted is None or channel.topic in wanted:
                schema = summary.schemas.get(channel.schema_id)
                if channel.topic not in topics:
                    topics[channel.topic] = _Topic(
                        channel.topic,
                        schema.name if schema is not None else '',
                        channel.metadata.get('offered_qos_profiles', ''),
                        channel.metadata.get('topic_type_hash', ''),
                    )
                by_channel[channel_id] = topics[channel.topic]
        collector = fastread.Collector({c: t is not None for c, t in by_channel.items()})
        end = summary_start or size - len(fastread.MAGIC) - 29
        reached = len(fastread.MAGIC)
        for opcode, offset, length in fastread.records(handle, reached, end):
            reached = offset + 9 + length
            before = collector.count
            with _parsing(path):
                if opcode == fastread.OP_CHUNK:
                    collector.scan(fastread.chunk_records(handle, offset, length))
                elif opcode == fastread.OP_MESSAGE:
                    handle.seek(offset)
                    collector.scan(handle.read(9 + length))
            if opcode == fastread.OP_DATA_END:
                reached = end
                break
            progress.add(collector.count - before)  # outside: what it raises, it raises
        if reached != end:
            raise BagError(path, f'corrupt MCAP data (the record at {reached} runs past the data)')
    short = []  # a damaged record length in a file without chunk CRCs must not lose messages
    for channel_id, topic in by_channel.items():
        pieces = collector.pieces.get(channel_id, [])
        if topic is not None:
            topic.pieces.extend(pieces)
            listed = stats.channel_message_counts.get(channel_id) if stats else None
            got = sum(p.count for p in pieces)
            if listed is not None and listed != got:
                short.append(f'{topic.name} {got} of {listed}')
    if short:
        raise BagError(
            path,
            'the chunks hold other message counts than the statistics record lists '
            f'({", ".join(short)}): a damaged file; {_RECOVER_HINT}',
        )


def _decode(topic: _Topic, keep_payloads: bool, source: Path) -> TopicData:
    """Times, values and (if kept or not decoded) payloads of a topic, sorted by log time."""
    pieces = topic.pieces
    # uint64 times viewed as int64 without a copy: every one was checked < 2**63 when read
    log = np.concatenate([np.zeros(0, np.uint64), *(p.log for p in pieces)]).view(np.int64)
    pub = np.concatenate([np.zeros(0, np.uint64), *(p.pub for p in pieces)]).view(np.int64)
    sizes = {-1 if p.rows is None else p.rows.shape[1] for p in pieces}
    rows: NDArray[np.uint8] = np.zeros((0, 0), np.uint8)
    blobs: list[bytes] | None = None  # the payloads when not all of one size, else from rows
    if -1 in sizes or len(sizes) > 1:
        blobs = [b for p in pieces for b in p.payloads()]
    elif pieces:
        rows = np.concatenate([p.rows for p in pieces])
    if log.size > 1 and bool(np.any(log[1:] < log[:-1])):
        order = np.argsort(log, kind='stable')
        log, pub, rows = log[order], pub[order], rows[order] if blobs is None else rows
        blobs = None if blobs is None else [blobs[i] for i in order.tolist()]
    values: NDArray[Any] | None = None
    if topic.type_name in (FLOAT64, CLOCK):
        values = None if blobs is not None else cdr.decode_rows(rows, topic.type_name)
        if values is None:  # unequal sizes, or a payload that is not CDR: one by one
            blobs = fastread.rows_to_bytes(rows) if blobs is None else blobs
            kind = np.float64 if topic.type_name == FLOAT64 else np.int64
            try:
                values = np.array([cdr.decode(d, topic.type_name) for d in blobs], kind)
            except cdr.CdrError as exc:
                raise BagError(source, f'topic {topic.name}: {exc}') from None
    payloads = None
    if keep_payloads or values is None:
        payloads = fastread.rows_to_bytes(rows) if blobs is None else blobs
    return TopicData(
        topic.name, topic.type_name, topic.qos, topic.hash, log, pub, values, payloads
    )


def read_bag(
    path: str | Path,
    *,
    topics: Iterable[str] | None = None,
    progress: ProgressCallback | None = None,
    keep_payloads: bool = False,
) -> BagContents:
    """Read a finished bag (directory or ``.mcap`` file) into per-topic numpy arrays.

    ``topics``: only these (default all).  ``progress(messages_read, messages_total)`` is
    called every 16384 messages and at the end (e.g. ``lambda n, total: bar.update(n - bar.n)``
    for a tqdm bar); what it raises ends the read unchanged.  ``keep_payloads``: also keep the
    raw CDR payloads of topics with decoded `TopicData.values`.  `BagError` (naming the file)
    if the bag is missing, unfinished, truncated or corrupt.
    """
    root = Path(path)
    files, info = resolve_bag_files(root)
    wanted = None if topics is None else set(topics)
    found: dict[str, _Topic] = {}
    metadata: dict[str, dict[str, str]] = {}
    total_hint = None
    if info is not None and len(files) > 1 and isinstance(info.get('message_count'), int):
        total_hint = int(info['message_count'])
    counter = _Progress(progress, total_hint)
    for file in files:
        _read_file(file, wanted, found, metadata, counter)
    counter.report(counter.done)
    entries = (info or {}).get('topics_with_message_count') or []
    listed = [t.get('topic_metadata') for t in entries if isinstance(t, dict)]
    hashes = {
        str(m['name']): str(m.get('type_description_hash') or '')
        for m in listed
        if isinstance(m, dict)
    }
    for topic in found.values():
        topic.hash = topic.hash or hashes.get(topic.name, '')
    decoded = {name: _decode(topic, keep_payloads, files[0]) for name, topic in found.items()}
    parameters: dict[str, Any] = {}
    for key, text in metadata.get(PARAMETERS_METADATA, {}).items():
        try:
            parameters[key] = json.loads(text)
        except ValueError:
            parameters[key] = text
    version = metadata.get(VERSION_METADATA, {}).get('package_version')
    return BagContents(root, files, decoded, metadata, parameters, version, info)
