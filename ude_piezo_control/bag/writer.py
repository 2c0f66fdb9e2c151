"""Write rosbag2 bag directories: ``<dir>/<dir>_0.mcap`` (profile ros2, ros2msg schemas, cdr
channels), ``metadata.yaml`` (version 9, on close) and, while writing, the message counts in
``<dir>_0.mcap.progress.json`` (for `recover`'s loss report).

Records are written by mcap's Writer, schema texts and RIHS01 hashes come from rosbags' typesys,
QoS profiles are rosbags' ``Qos`` (why not ``rosbags.rosbag2.Writer``: see the README).  Ours:
the chunk policy, ``metadata.yaml``, the progress file and the disk-full error.  The open chunk's
messages are held here and handed to mcap, sorted by log time, when the chunk closes: at
``chunk_size`` bytes of message records or ``flush_interval_s`` after its first message, which
bounds what a SIGKILL loses.
"""

from __future__ import annotations

import errno
import json
import math
import os
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Mapping

import numpy as np
import yaml
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys.msg import normalize_msgtype

from .cdr import typestore
from .errors import BagError

__all__ = ['BagWriter', 'bag_file_name', 'qos_text', 'write_metadata_yaml']

DEFAULT_CHUNK_SIZE = 768 * 1024
PARAMETERS_METADATA = 'ude_piezo_control.parameters'
VERSION_METADATA = 'ude_piezo_control.version'
PROGRESS_SUFFIX = '.progress.json'
_MESSAGE_OVERHEAD = 31  # opcode, length, channel, sequence, log and publish time
_U64 = 2**64


def bag_file_name(directory: str | Path) -> str:
    """Name rosbag2 gives the first (and here only) file of a bag directory: ``<dir>_0.mcap``."""
    return f'{Path(directory).resolve().name}_0.mcap'


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False, width=math.inf)


def qos_text(profiles: Any) -> str:
    """The ``offered_qos_profiles`` channel metadata string of one Qos or a sequence of them."""
    items = [profiles] if isinstance(profiles, Qos) else list(profiles)
    return _dump_yaml(dump_qos_v9(items)).strip() if items else ''


def write_metadata_yaml(directory: str | Path, info: Mapping[str, Any]) -> Path:
    """Write ``<directory>/metadata.yaml`` (``info``) atomically: temporary file, fsync, rename."""
    target = Path(directory) / 'metadata.yaml'
    tmp = target.with_name('.metadata.yaml.tmp')
    with open(tmp, 'w', encoding='utf-8') as out:
        out.write(_dump_yaml({'rosbag2_bagfile_information': dict(info)}))
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, target)
    return target


class _Topic:
    __slots__ = ('id', 'name', 'type_name', 'qos', 'hash', 'count')

    def __init__(self, channel_id: int, name: str, type_name: str, qos: str, digest: str) -> None:
        self.id, self.name, self.type_name = channel_id, name, type_name
        self.qos, self.hash, self.count = qos, digest, 0


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f'{type(value).__name__} is not JSON serialisable')


class BagWriter:
    """Context manager writing one rosbag2 (MCAP storage) bag directory.

    ``directory`` is created if missing and must not hold the bag file or a ``metadata.yaml``.
    ``compression``: None (rosbag2's default) or ``'zstd'``.  ``file_name`` (default
    ``<dir>_0.mcap``) and ``listed_file_name`` (the name ``metadata.yaml`` lists, default the
    real one; `recover` renames its output) name the file; ``write_metadata_yaml=False`` leaves
    a bare, finished ``.mcap``.  The progress file is written at most every
    ``progress_interval_s`` (None: never); a chunk closes at ``chunk_size`` bytes of message
    records or ``flush_interval_s`` after its first message (checked on `write` and
    `flush_if_due`; None: by size only).
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str | None = None,
        file_name: str | None = None,
        write_metadata_yaml: bool = True,
        progress_interval_s: float | None = 0.5,
        listed_file_name: str | None = None,
        flush_interval_s: float | None = 1.0,
    ) -> None:
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

        if chunk_size < 1:
            raise ValueError(f'chunk_size = {chunk_size!r}: must be >= 1 byte')
        if compression not in (None, '', 'zstd'):
            raise ValueError(f"compression = {compression!r}: must be None or 'zstd'")
        for name, value in (('progress', progress_interval_s), ('flush', flush_interval_s)):
            if value is not None and not value > 0:
                raise ValueError(f'{name}_interval_s = {value!r}: must be > 0 or None')
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / (file_name or bag_file_name(self.directory))
        self.progress_path = self.path.with_name(self.path.name + PROGRESS_SUFFIX)
        self._listed_name = listed_file_name or self.path.name
        self._write_yaml = write_metadata_yaml
        if write_metadata_yaml and (self.directory / 'metadata.yaml').exists():
            raise BagError(
                self.directory / 'metadata.yaml', 'already exists; refusing to overwrite a bag'
            )
        try:
            self._file = open(self.path, 'xb')
        except FileExistsError:
            raise BagError(self.path, 'already exists; refusing to overwrite a bag') from None
        self.custom_data: dict[str, str] = {}  # of metadata.yaml
        self._chunk_size = int(chunk_size)
        self._progress_ns = None if progress_interval_s is None else int(progress_interval_s * 1e9)
        self._flush_ns = None if flush_interval_s is None else int(flush_interval_s * 1e9)
        #: The first write error (a `BagError` naming the bag); nothing is written after it.
        self.error: BagError | None = None
        #: When True, `write` after a failed write returns instead of raising (a subscription
        #: callback must not die mid-sample); whoever runs the recorder checks `error`.
        self.defer_errors = False
        self.closed = False
        self._info: dict[str, Any] | None = None
        self._topics: dict[str, _Topic] = {}
        self._lookup = self._topics  # emptied on close
        self._schemas: dict[str, int] = {}
        self._pending: list[tuple[int, int, int, int, bytes]] = []
        self._pending_bytes = 0
        self._in_order = True
        self._last_log = self._start = self._end = -1
        self._flush_due = self._progress_due = _U64  # monotonic ns
        self._mcap = Writer(
            self._file,
            chunk_size=2**62,  # chunks are closed here, by `_close_chunk`
            compression=CompressionType.ZSTD if compression == 'zstd' else CompressionType.NONE,
        )
        typestore()  # loaded now (0.5 s), not at a recording's first message, mid-loop
        self._io(self._mcap.start, 'ros2', f'ude_piezo_control.bag, {LIBRARY_IDENTIFIER}')
        self._io(self._file.flush)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()  # finish the file even when the body raised: what was written stays

    def add_topic(
        self,
        name: str,
        type_name: str,
        qos: Any = None,
        *,
        type_description_hash: str | None = None,
        definition: str | None = None,
        definition_encoding: str = 'ros2msg',
    ) -> int:
        """Register a topic (an MCAP channel with its schema); returns the channel id.

        ``type_name`` is ``pkg/msg/Name`` (or ``pkg/Name``); ``qos`` the QoS profiles the
        topic's publishers offer: rosbags ``Qos`` objects or an ``offered_qos_profiles`` string
        (default none known, ``''``, as rosbag2 writes it for a topic without publishers).
        Schema text and RIHS01 hash default to rosbags' (Jazzy store); a type not in the store
        needs ``definition`` (its hash is then ``''`` unless given).
        """
        self._check_open()
        if not name:
            raise ValueError('topic name must not be empty')
        if name in self._topics:
            raise ValueError(f'topic {name!r} is already registered')
        full = normalize_msgtype(type_name)
        if len(full.split('/')) != 3 or not all(full.split('/')):
            raise ValueError(f'type {type_name!r}: expected package/msg/Name')
        store = typestore()
        known = full in store.types
        if definition is None and not known:
            raise ValueError(f"type {full!r} is not in rosbags' Jazzy store; give its definition")
        if full not in self._schemas:
            if definition is None:
                definition = str(store.generate_msgdef(full, ros_version=2)[0])
                definition_encoding = 'ros2msg'
            self._schemas[full] = self._io(
                self._mcap.register_schema, full, definition_encoding, definition.encode()
            )
        digest = type_description_hash
        if digest is None:
            digest = store.hash_rihs01(full) if known else ''
        text = qos if isinstance(qos, str) else qos_text([] if qos is None else qos)
        meta = {'offered_qos_profiles': text, 'topic_type_hash': digest}
        channel_id = self._io(self._mcap.register_channel, name, 'cdr', self._schemas[full], meta)
        self._topics[name] = _Topic(channel_id, name, full, text, digest)
        self._write_progress()
        return int(channel_id)

    def add_metadata(self, name: str, entries: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (string map) now; ``rosbag2`` is the writer's own."""
        self._check_open()
        if name == 'rosbag2':
            raise ValueError("metadata record name 'rosbag2' is reserved for the bag writer")
        self._io(self._mcap.add_metadata, name, {str(k): str(v) for k, v in entries.items()})
        self._io(self._file.flush)  # in the file now: it survives a SIGKILL

    def write_run_info(self, parameters: Mapping[str, Any], package_version: str) -> None:
        """Store the run's parameters (JSON per key, numpy accepted) and the package version as
        the metadata records `PARAMETERS_METADATA` and `VERSION_METADATA`, in the file when this
        returns (they survive a SIGKILL); the version also goes into ``custom_data``."""
        entries = {
            str(k): json.dumps(v, sort_keys=True, default=_jsonable) for k, v in parameters.items()
        }
        self.add_metadata(PARAMETERS_METADATA, entries)
        self.add_metadata(VERSION_METADATA, {'package_version': str(package_version)})
        self.custom_data['ude_piezo_control.package_version'] = str(package_version)

    def write(
        self,
        topic: str,
        data: bytes | bytearray | memoryview,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message: its CDR bytes, receive and send times in ns (uint64).

        ValueError for an unknown topic, a closed writer or a time outside uint64; `BagError`
        if writing failed now or before (unless `defer_errors`).
        """
        if self.error is not None:
            if self.defer_errors:
                return
            raise self.error
        try:
            topic_ = self._lookup[topic]
        except KeyError:
            raise self._unknown(topic) from None
        pub = log_time_ns if publish_time_ns is None else publish_time_ns
        if not (0 <= log_time_ns < _U64 and 0 <= pub < _U64):
            raise ValueError(
                f'{topic}: times must be uint64 nanoseconds, got log_time_ns='
                f'{log_time_ns!r}, publish_time_ns={publish_time_ns!r}'
            )
        if log_time_ns < self._last_log:
            self._in_order = False
        self._last_log = log_time_ns
        payload = bytes(data)
        now = time.monotonic_ns()
        if not self._pending and self._flush_ns is not None:
            self._flush_due = now + self._flush_ns
        self._pending.append((log_time_ns, topic_.id, pub, topic_.count & 0xFFFFFFFF, payload))
        topic_.count += 1
        self._pending_bytes += _MESSAGE_OVERHEAD + len(payload)
        if self._pending_bytes >= self._chunk_size:
            self._deferred(self._close_chunk)
        elif now >= self._flush_due or now >= self._progress_due:
            self._deferred(self.flush_if_due)

    def flush_if_due(self) -> None:
        """Close the open chunk if it is `flush_interval_s` old; write the progress file if due."""
        self._check_open()
        now = time.monotonic_ns()
        if self._pending and now >= self._flush_due:
            self._close_chunk()
        elif now >= self._progress_due:
            self._write_progress(now)

    def checkpoint(self) -> None:
        """Write the progress file now, without closing the open chunk."""
        self._check_open()
        self._write_progress()

    def flush(self) -> None:
        """Write the open chunk (even if small) and the progress file now."""
        self._check_open()
        self._close_chunk()

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far (including the open chunk's), per topic."""
        return {t.name: t.count for t in self._topics.values()}

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics."""
        return sum(t.count for t in self._topics.values())

    def close(self) -> None:
        """Write the last chunk, the ``rosbag2`` record, summary and footer, ``metadata.yaml``.

        Idempotent.  After a write error only the file is closed (left for `recover`).
        """
        if self.closed:
            return
        try:
            if self.error is None:
                self._close_chunk()
                self._info = info = self._bag_information()
                record = {'serialized_metadata': _dump_yaml(info)}
                self._io(self._mcap.add_metadata, 'rosbag2', record)
                self._io(self._mcap.finish)
                self._io(self._file.flush)
                self._io(os.fsync, self._file.fileno())
        finally:
            self.closed, self._lookup = True, {}
            try:
                self._file.close()
            except OSError:  # the buffer after a write error: the file is left for `recover`
                if self.error is None:
                    raise
        if self.error is not None:
            return
        if self._write_yaml:
            write_metadata_yaml(self.directory, info)
        self.progress_path.unlink(missing_ok=True)

    def bag_information(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` written on close (ValueError before)."""
        if self._info is None:
            raise ValueError(f'{self.path}: bag information is final only after close()')
        return self._info

    def _check_open(self) -> None:
        if self.closed:
            raise ValueError(f'{self.path}: bag writer is closed')

    def _unknown(self, topic: str) -> ValueError:
        if self.closed:
            return ValueError(f'{self.path}: bag writer is closed')
        known = ', '.join(sorted(self._topics)) or 'none'
        return ValueError(f'topic {topic!r} is not registered (registered: {known})')

    def _io(self, action: Any, *args: Any) -> Any:
        """Run a call that writes to the file; the first OSError becomes `error` (a BagError)."""
        if self.error is not None:
            raise self.error
        try:
            return action(*args)
        except OSError as exc:
            displacement = self._topics.get('/displacement')
            held = f'{self.message_count} messages' + (
                f' ({displacement.count} samples)' if displacement is not None else ''
            )
            self.error = BagError(
                self.directory,
                f'{"disk full" if exc.errno == errno.ENOSPC else "write failed"} after {held}: '
                f'{exc.strerror or exc}; the bag is unfinished: `ude-piezo bag recover '
                f'{self.directory}` (where there is room: copy the directory first) rescues '
                'every complete chunk',
            )
            raise self.error from None

    def _deferred(self, action: Any) -> None:
        try:
            action()
        except BagError:
            if not self.defer_errors:
                raise

    def _close_chunk(self) -> None:
        """Hand the open chunk's messages (sorted by log time) to mcap and write the chunk."""
        pending = self._pending
        if pending:
            if not self._in_order:
                pending.sort(key=lambda m: m[0])  # stable: same-time messages keep their order
            add = self._mcap.add_message
            for log, channel_id, pub, sequence, payload in pending:
                add(channel_id, log, payload, pub, sequence)
            first, last = pending[0][0], pending[-1][0]
            self._start = first if self._start < 0 else min(self._start, first)
            self._end = max(self._end, last)
            self._pending, self._pending_bytes, self._in_order = [], 0, True
            self._flush_due = _U64
            self._io(self._mcap.flush)
        self._write_progress()

    def _bag_information(self) -> dict[str, Any]:
        start, end = (self._start, self._end) if self._end >= 0 else (0, 0)
        count, name = self.message_count, self._listed_name

        def span() -> dict[str, Any]:  # fresh dicts: no YAML anchors
            return {
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': end - start},
            }

        topics = [
            {
                'topic_metadata': {
                    'name': t.name,
                    'type': t.type_name,
                    'serialization_format': 'cdr',
                    'offered_qos_profiles': yaml.safe_load(t.qos) or [],
                    'type_description_hash': t.hash,
                },
                'message_count': t.count,
            }
            for t in self._topics.values()
        ]
        return {
            'version': 9,
            'storage_identifier': 'mcap',
            **span(),
            'message_count': count,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name, **span(), 'message_count': count}],
            'custom_data': dict(self.custom_data) or None,
            'ros_distro': 'jazzy',
        }

    def _write_progress(self, now: int | None = None) -> None:
        if self._progress_ns is None or self.closed:
            return
        now = time.monotonic_ns() if now is None else now
        self._progress_due = now + self._progress_ns
        tmp = self.progress_path.with_name('.' + self.progress_path.name + '.tmp')
        try:
            tmp.write_text(json.dumps({'message_counts': self.counts}), encoding='utf-8')
            os.replace(tmp, self.progress_path)
        except OSError:
            tmp.unlink(missing_ok=True)  # best effort (a full disk): the last one stays
