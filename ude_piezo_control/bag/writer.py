"""Write rosbag2 bag directories (one MCAP file plus ``metadata.yaml``) the way rosbag2 does.

Layout of a bag written here (``<dir>`` = the directory's name)::

    <dir>/<dir>_0.mcap                  profile ros2, ros2msg schemas, cdr channels
    <dir>/metadata.yaml                 rosbag2_bagfile_information, version 9 (on close)
    <dir>/<dir>_0.mcap.progress.json    message counts while writing; removed on close

Schemas, channels and metadata records go into the data section outside chunks, as soon as they
are added, so that a file whose writer was killed still names its topics; messages are grouped
in chunks of about 768 KiB, each written with its message indexes in one ``write`` call, so a
SIGKILL loses at most the open chunk (see `ude_piezo_control.bag.recover`).
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
import zlib
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from . import mcap_records as rec
from .cdr import CDR_LE_HEADER
from .errors import BagError
from .msgdefs import message_definition, split_type_name, type_hash
from .qos import Qos, serialize_qos_profiles

#: The offered QoS recorded for a topic when none is given (`Qos` defaults).
DEFAULT_QOS = Qos()

__all__ = [
    'BagWriter',
    'DEFAULT_CHUNK_SIZE',
    'PARAMETERS_METADATA',
    'PROGRESS_SUFFIX',
    'VERSION_METADATA',
    'bag_file_name',
    'write_metadata_yaml',
]

DEFAULT_CHUNK_SIZE = 768 * 1024
PARAMETERS_METADATA = 'ude_piezo_control.parameters'
VERSION_METADATA = 'ude_piezo_control.version'
PROGRESS_SUFFIX = '.progress.json'

_LIBRARY = 'ude_piezo_control.bag'
_ROS_DISTRO = 'jazzy'
_METADATA_VERSION = 9
# opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_PREFIX = struct.Struct('<BQHIQQ')
_MESSAGE_FIXED = _MESSAGE_PREFIX.size - rec.RECORD_PREFIX.size
_NO_TIME = 2**64
_PROGRESS_EVERY = 1024


def bag_file_name(directory: str | Path) -> str:
    """Name rosbag2 gives the first (and here only) file of a bag directory: ``<dir>_0.mcap``."""
    return f'{Path(directory).resolve().name}_0.mcap'


def write_metadata_yaml(directory: str | Path, info: Mapping[str, Any]) -> Path:
    """Write ``<directory>/metadata.yaml`` atomically (temporary file, fsync, rename).

    Parameters
    ----------
    directory : str or Path
        The bag directory.
    info : mapping
        The ``rosbag2_bagfile_information`` mapping.

    Returns
    -------
    Path
        The file written.
    """
    target = Path(directory) / 'metadata.yaml'
    text = yaml.safe_dump(
        {'rosbag2_bagfile_information': dict(info)},
        sort_keys=False,
        default_flow_style=False,
        width=math.inf,
    )
    tmp = target.with_name('.metadata.yaml.tmp')
    with open(tmp, 'w', encoding='utf-8') as out:
        out.write(text)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, target)
    return target


class _Channel:
    __slots__ = ('id', 'topic', 'type_name', 'qos', 'type_hash', 'count', 'index', 'index_parts')

    def __init__(
        self, channel_id: int, topic: str, type_name: str, qos: str, type_hash_: str
    ) -> None:
        self.id = channel_id
        self.topic = topic
        self.type_name = type_name
        self.qos = qos
        self.type_hash = type_hash_
        self.count = 0
        # (log_time, offset) pairs of the open chunk, flat; batches append whole arrays.
        self.index: list[int] = []
        self.index_parts: list[NDArray[np.uint64]] = []


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f'{type(value).__name__} is not JSON serialisable')


class BagWriter:
    """Context manager writing one rosbag2 (MCAP storage) bag directory.

    Parameters
    ----------
    directory : str or Path
        Bag directory; created if missing.  It must not already hold the bag file or a
        ``metadata.yaml``.
    chunk_size : int
        Chunk size in bytes at which a chunk is closed and written (rosbag2: 768 KiB).
    compression : {None, 'zstd'}
        Chunk compression; rosbag2's default is none.
    custom_data : mapping of str to str, optional
        ``custom_data`` of ``metadata.yaml``.
    file_name : str, optional
        Name of the MCAP file inside ``directory``; default ``<dir>_0.mcap``.
    write_metadata_yaml : bool
        Write ``metadata.yaml`` on close (False leaves a bare, finished ``.mcap`` file).
    progress_interval_s : float or None
        How often (at most) the per-topic message counts are written to the progress file, so
        that `recover` can tell how many messages a killed writer lost; None disables it.
    listed_file_name : str, optional
        File name to list in the bag information (``relative_file_paths``, ``files``) when the
        file will be renamed after closing (as `recover` does); default the real name.

    Examples
    --------
    >>> with BagWriter(tmp / 'run') as bag:                       # doctest: +SKIP
    ...     bag.add_topic('/y', 'std_msgs/msg/Float64')
    ...     bag.write('/y', encode_float64(1e-6), log_time_ns=10, publish_time_ns=9)
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str | None = None,
        custom_data: Mapping[str, str] | None = None,
        file_name: str | None = None,
        write_metadata_yaml: bool = True,
        progress_interval_s: float | None = 0.5,
        listed_file_name: str | None = None,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f'chunk_size = {chunk_size!r}: must be >= 1 byte')
        if compression not in (None, '', 'zstd'):
            raise ValueError(f"compression = {compression!r}: must be None or 'zstd'")
        if progress_interval_s is not None and not progress_interval_s > 0:
            raise ValueError(f'progress_interval_s = {progress_interval_s!r}: must be > 0 or None')
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / (file_name or bag_file_name(self.directory))
        self.metadata_path = self.directory / 'metadata.yaml'
        self.progress_path = self.path.with_name(self.path.name + PROGRESS_SUFFIX)
        self._listed_name = listed_file_name or self.path.name
        self._info: dict[str, Any] | None = None
        if write_metadata_yaml and self.metadata_path.exists():
            raise BagError(self.metadata_path, 'already exists; refusing to overwrite a bag')
        self.custom_data: dict[str, str] = dict(custom_data or {})
        self._chunk_size = int(chunk_size)
        self._compression = 'zstd' if compression == 'zstd' else ''
        self._compress: Callable[[bytes], bytes] | None = None
        if self._compression:
            import zstandard

            self._compress = zstandard.ZstdCompressor().compress
        self._write_yaml = write_metadata_yaml
        self._progress_interval_ns = (
            None if progress_interval_s is None else int(progress_interval_s * 1e9)
        )
        self._next_progress_ns = 0
        try:
            self._file = open(self.path, 'xb', buffering=0)
        except FileExistsError:
            raise BagError(self.path, 'already exists; refusing to overwrite a bag') from None
        self._pos = 0
        self._closed = False
        #: The first write error (a `BagError` naming the bag); nothing is written after it.
        self.error: BagError | None = None
        #: When True, `write` after a failed write returns instead of raising, so that a
        #: subscription callback does not die mid-sample; whoever runs the recorder checks
        #: `error` (the graph runner does, between spins).
        self.defer_errors = False
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._channels: list[_Channel] = []
        self._by_topic: dict[str, _Channel] = {}
        self._metadata_index: list[tuple[int, int, str]] = []
        self._chunk_index: list[bytes] = []
        self._buf = bytearray()
        self._chunk_start = _NO_TIME
        self._chunk_end = -1
        self._start = _NO_TIME
        self._end = -1
        self._until_progress = _PROGRESS_EVERY
        self._emit(rec.MAGIC + rec.header('ros2', _LIBRARY))

    # -- context manager -------------------------------------------------------------------------

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Finish the file even when the body raised: what was written stays readable.
        self.close()

    # -- registration ----------------------------------------------------------------------------

    def add_topic(
        self,
        name: str,
        type_name: str,
        qos: Qos | Sequence[Qos] | str = DEFAULT_QOS,
        *,
        type_description_hash: str | None = None,
        definition: str | None = None,
        definition_encoding: str = 'ros2msg',
    ) -> int:
        """Register a topic (an MCAP channel with its schema).

        Parameters
        ----------
        name : str
            Topic name, e.g. ``/plant/y``.
        type_name : str
            Message type, e.g. ``std_msgs/msg/Float64``.
        qos : Qos, sequence of Qos, or str
            Offered QoS profile(s), or an ``offered_qos_profiles`` string already serialised.
        type_description_hash : str, optional
            RIHS01 hash; default from `msgdefs.type_hash`.
        definition : str, optional
            Schema text; default the ``ros2msg`` text from `msgdefs.message_definition`.
        definition_encoding : str
            Schema encoding of ``definition`` (``ros2msg``, ``ros2idl``); used only with it.

        Returns
        -------
        int
            The MCAP channel id.

        Raises
        ------
        ValueError
            If the topic is already registered or the writer is closed.
        MessageDefinitionError
            If no definition of the type is found and none is given.
        """
        self._check_open()
        if not name:
            raise ValueError('topic name must not be empty')
        if name in self._by_topic:
            raise ValueError(f'topic {name!r} is already registered')
        package, namespace, short = split_type_name(type_name)
        full_type = f'{package}/{namespace}/{short}'
        if full_type not in self._schemas:
            if definition is None:
                text, encoding = message_definition(full_type), 'ros2msg'
            else:
                text, encoding = definition, definition_encoding
            schema_id = len(self._schemas) + 1
            data = rec.schema(schema_id, full_type, encoding, text.encode('utf-8'))
            self._schemas[full_type] = (schema_id, data)
            self._emit(data)
        schema_id = self._schemas[full_type][0]
        qos_text = (
            qos
            if isinstance(qos, str)
            else serialize_qos_profiles(qos if isinstance(qos, Qos) else list(qos))
        )
        digest = (
            type_description_hash if type_description_hash is not None else type_hash(full_type)
        )
        channel = _Channel(len(self._channels) + 1, name, full_type, qos_text, digest)
        self._channels.append(channel)
        self._by_topic[name] = channel
        self._emit(self._channel_record(channel))
        self._write_progress()
        return channel.id

    def add_metadata(self, name: str, entries: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (a named string-to-string map).

        Parameters
        ----------
        name : str
            Record name; ``rosbag2`` is reserved for the writer's own record.
        entries : mapping of str to str
            The key/value pairs.
        """
        self._check_open()
        if name == 'rosbag2':
            raise ValueError("metadata record name 'rosbag2' is reserved for the bag writer")
        self._add_metadata(name, entries)

    def write_run_info(self, parameters: Mapping[str, Any], package_version: str) -> None:
        """Store the run's parameters and the package version in the bag.

        Parameters
        ----------
        parameters : mapping of str to JSON-serialisable values
            E.g. one entry per node or component; numpy scalars and arrays are accepted.
        package_version : str
            Version of ``ude_piezo_control`` that made the run.

        Notes
        -----
        Written as metadata record `PARAMETERS_METADATA` (each value JSON-encoded under its key)
        and `VERSION_METADATA` (``package_version``); the version also goes into
        ``custom_data`` of ``metadata.yaml`` so that ``ros2 bag info`` shows it.
        """
        entries = {
            str(k): json.dumps(v, sort_keys=True, default=_jsonable) for k, v in parameters.items()
        }
        self.add_metadata(PARAMETERS_METADATA, entries)
        self.add_metadata(VERSION_METADATA, {'package_version': str(package_version)})
        self.custom_data['ude_piezo_control.package_version'] = str(package_version)

    # -- messages --------------------------------------------------------------------------------

    def write(
        self,
        topic: str,
        data: bytes | bytearray | memoryview,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one serialised message.

        Parameters
        ----------
        topic : str
            A registered topic.
        data : bytes-like
            The CDR payload.
        log_time_ns : int
            Receive time, ns (uint64).
        publish_time_ns : int, optional
            Send time, ns; defaults to ``log_time_ns``.

        Raises
        ------
        ValueError
            If the topic is unknown, the writer closed, or a time is not a uint64.
        """
        if self.error is not None:
            if self.defer_errors:
                return
            raise self.error
        try:
            channel = self._by_topic[topic]
        except KeyError:
            raise self._unknown(topic) from None
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        buf = self._buf
        offset = len(buf)
        try:
            buf += _MESSAGE_PREFIX.pack(
                rec.OP_MESSAGE,
                _MESSAGE_FIXED + len(data),
                channel.id,
                channel.count & 0xFFFFFFFF,
                log_time_ns,
                publish_time_ns,
            )
        except struct.error:
            raise ValueError(
                f'{topic}: times must be uint64 nanoseconds, got log_time_ns='
                f'{log_time_ns!r}, publish_time_ns={publish_time_ns!r}'
            ) from None
        buf += data
        channel.index += (log_time_ns, offset)
        channel.count += 1
        if log_time_ns < self._chunk_start:
            self._chunk_start = log_time_ns
        if log_time_ns > self._chunk_end:
            self._chunk_end = log_time_ns
        if len(buf) >= self._chunk_size:
            try:
                self._finish_chunk()
            except BagError:
                if not self.defer_errors:
                    raise
                return
        self._until_progress -= 1
        if not self._until_progress:
            self._until_progress = _PROGRESS_EVERY
            self._maybe_write_progress()

    def write_fixed_size(
        self,
        topic: str,
        payloads: ArrayLike,
        log_time_ns: ArrayLike,
        publish_time_ns: ArrayLike | None = None,
    ) -> None:
        """Append many messages whose payloads all have the same size (vectorised).

        Parameters
        ----------
        topic : str
            A registered topic.
        payloads : array_like of uint8, shape (n, k)
            One CDR payload per row.
        log_time_ns : array_like of int, shape (n,)
            Receive times, ns, each >= 0.
        publish_time_ns : array_like of int, shape (n,), optional
            Send times, ns; default ``log_time_ns``.

        Notes
        -----
        Gives the same file as ``n`` calls of `write` (same chunk boundaries), faster.
        """
        try:
            channel = self._by_topic[topic]
        except KeyError:
            raise self._unknown(topic) from None
        rows = np.ascontiguousarray(payloads, dtype=np.uint8)
        if rows.ndim != 2:
            raise ValueError(f'{topic}: payloads must have shape (n, k), got {rows.shape}')
        n, k = rows.shape
        log = self._times(topic, 'log_time_ns', log_time_ns, n)
        pub = (
            log
            if publish_time_ns is None
            else self._times(topic, 'publish_time_ns', publish_time_ns, n)
        )
        if n == 0:
            return
        size = _MESSAGE_PREFIX.size + k
        layout = np.dtype(
            [
                ('op', 'u1'),
                ('length', '<u8'),
                ('channel', '<u2'),
                ('sequence', '<u4'),
                ('log', '<u8'),
                ('pub', '<u8'),
                ('data', 'u1', (k,)),
            ]
        )
        records = np.empty(n, dtype=layout)
        records['op'] = rec.OP_MESSAGE
        records['length'] = _MESSAGE_FIXED + k
        records['channel'] = channel.id
        records['sequence'] = (
            np.arange(n, dtype=np.uint64) + np.uint64(channel.count)
        ) & np.uint64(0xFFFFFFFF)
        records['log'] = log
        records['pub'] = pub
        records['data'] = rows
        blob = memoryview(records.tobytes())
        done = 0
        while done < n:
            room = self._chunk_size - len(self._buf)
            take = min(n - done, max(1, -(-room // size)))
            offset = len(self._buf)
            self._buf += blob[done * size : (done + take) * size]
            part_log = log[done : done + take]
            offsets = np.arange(take, dtype=np.uint64) * np.uint64(size) + np.uint64(offset)
            if channel.index:
                channel.index_parts.append(np.array(channel.index, dtype=np.uint64))
                channel.index = []
            channel.index_parts.append(np.column_stack((part_log, offsets)).reshape(-1))
            channel.count += take
            self._chunk_start = min(self._chunk_start, int(part_log.min()))
            self._chunk_end = max(self._chunk_end, int(part_log.max()))
            done += take
            if len(self._buf) >= self._chunk_size:
                self._finish_chunk()
        self._maybe_write_progress()

    def write_float64_values(
        self,
        topic: str,
        values: ArrayLike,
        log_time_ns: ArrayLike,
        publish_time_ns: ArrayLike | None = None,
    ) -> None:
        """Append many ``std_msgs/msg/Float64`` messages given as numbers (vectorised).

        Parameters
        ----------
        topic : str
            A registered ``std_msgs/msg/Float64`` topic.
        values : array_like of float, shape (n,)
            The ``data`` fields.
        log_time_ns, publish_time_ns : array_like of int, shape (n,)
            As in `write_fixed_size`.
        """
        flat = np.ascontiguousarray(values, dtype='<f8').reshape(-1)
        rows = np.empty((flat.size, 12), dtype=np.uint8)
        rows[:, :4] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
        rows[:, 4:] = flat.view(np.uint8).reshape(-1, 8)
        self.write_fixed_size(topic, rows, log_time_ns, publish_time_ns)

    def checkpoint(self) -> None:
        """Write the progress file now, without closing the open chunk.

        After a crash, `recover` compares these counts with what it could read back.  Does
        nothing if the writer was made with ``progress_interval_s=None``.
        """
        self._check_open()
        self._write_progress()

    def flush(self) -> None:
        """Write the open chunk (even if small) and the progress file now."""
        self._check_open()
        self._finish_chunk()
        self._write_progress()

    # -- state -----------------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {c.topic: c.count for c in self._channels}

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics."""
        return sum(c.count for c in self._channels)

    @property
    def closed(self) -> bool:
        """Whether `close` has run."""
        return self._closed

    # -- closing ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Write the last chunk, the summary and footer, then ``metadata.yaml``; idempotent."""
        if self._closed:
            return
        if self.error is not None:
            # Nothing more can be written: leave the file (and its progress file) for `recover`.
            self._closed = True
            self._by_topic = {}
            self._file.close()
            return
        try:
            self._finish_chunk()
            info = self._bag_information()
            self._info = info
            serialized = yaml.safe_dump(
                info, sort_keys=False, default_flow_style=False, width=math.inf
            )
            self._add_metadata('rosbag2', {'serialized_metadata': serialized})
            self._emit(rec.data_end())
            self._emit_summary()
            os.fsync(self._file.fileno())
        finally:
            self._closed = True
            self._by_topic = {}
            self._file.close()
        if self._write_yaml:
            write_metadata_yaml(self.directory, info)
        self.progress_path.unlink(missing_ok=True)

    def bag_information(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping written on close.

        Returns
        -------
        dict
            The mapping (also stored in the ``rosbag2`` metadata record).

        Raises
        ------
        ValueError
            If the writer is not closed yet.
        """
        if self._info is None:
            raise ValueError(f'{self.path}: bag information is final only after close()')
        return self._info

    # -- internals -------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'{self.path}: bag writer is closed')

    def _unknown(self, topic: str) -> ValueError:
        if self._closed:
            return ValueError(f'{self.path}: bag writer is closed')
        known = ', '.join(sorted(self._by_topic)) or 'none'
        return ValueError(f'topic {topic!r} is not registered (registered: {known})')

    @staticmethod
    def _times(topic: str, name: str, values: ArrayLike, n: int) -> NDArray[np.uint64]:
        raw = np.asarray(values).reshape(-1)
        if raw.shape != (n,):
            raise ValueError(f'{topic}: {name} has {raw.size} entries, payloads {n}')
        if raw.dtype.kind not in 'iu':
            raise ValueError(f'{topic}: {name} must hold integers (ns), got {raw.dtype}')
        if raw.size and raw.dtype.kind == 'i' and int(raw.min()) < 0:
            raise ValueError(f'{topic}: {name} must be >= 0, got {int(raw.min())}')
        return raw.astype(np.uint64)

    def _emit(self, data: bytes | bytearray | memoryview) -> None:
        if self.error is not None:
            raise self.error
        view = memoryview(data)
        try:
            while view:
                written = self._file.write(view)
                if written is None:
                    raise OSError(f'{self.path}: non-blocking write refused')
                view = view[written:]
        except OSError as exc:
            self.error = self._write_failure(exc)
            raise self.error from None
        self._pos += len(data)

    def _write_failure(self, exc: OSError) -> BagError:
        """One line for a failed write: the bag, what it holds, and what to do next."""
        import errno

        messages = sum(c.count for c in self._channels)
        samples = (
            self._by_topic['/displacement'].count if '/displacement' in self._by_topic else None
        )
        what = 'disk full' if exc.errno == errno.ENOSPC else 'write failed'
        held = f'{messages} messages' + (f' ({samples} samples)' if samples is not None else '')
        return BagError(
            self.directory,
            f'{what} after {held}: {exc.strerror or exc}; the bag is '
            f'unfinished: `ude-piezo bag recover {self.directory}` (where there is '
            'room: copy the directory first) rescues every complete chunk',
        )

    def _channel_record(self, channel: _Channel) -> bytes:
        schema_id = self._schemas[channel.type_name][0]
        meta = {'offered_qos_profiles': channel.qos, 'topic_type_hash': channel.type_hash}
        return rec.channel(channel.id, schema_id, channel.topic, 'cdr', meta)

    def _add_metadata(self, name: str, entries: Mapping[str, str]) -> None:
        data = rec.metadata(name, {str(k): str(v) for k, v in entries.items()})
        self._metadata_index.append((self._pos, len(data), name))
        self._emit(data)

    def _finish_chunk(self) -> None:
        if not self._buf:
            return
        records = bytes(self._buf)
        self._buf = bytearray()
        payload = self._compress(records) if self._compress is not None else records
        chunk_offset = self._pos
        head = rec.chunk_header(
            self._chunk_start,
            self._chunk_end,
            len(records),
            zlib.crc32(records),
            self._compression,
            len(payload),
        )
        chunk_length = len(head) + len(payload)
        parts: list[bytes] = [head, payload]
        offsets: dict[int, int] = {}
        position = chunk_offset + chunk_length
        for channel in self._channels:
            if not channel.index and not channel.index_parts:
                continue
            pieces = channel.index_parts + [np.array(channel.index, dtype=np.uint64)]
            pairs = np.concatenate(pieces).reshape(-1, 2)
            if pairs.shape[0] > 1 and bool(np.any(pairs[1:, 0] < pairs[:-1, 0])):
                pairs = pairs[np.argsort(pairs[:, 0], kind='stable')]
            index = rec.message_index(channel.id, pairs.astype('<u8').tobytes())
            offsets[channel.id] = position
            position += len(index)
            parts.append(index)
            channel.index = []
            channel.index_parts = []
        index_length = position - chunk_offset - chunk_length
        self._emit(b''.join(parts))
        self._chunk_index.append(
            rec.chunk_index(
                self._chunk_start,
                self._chunk_end,
                chunk_offset,
                chunk_length,
                offsets,
                index_length,
                self._compression,
                len(payload),
                len(records),
            )
        )
        self._start = min(self._start, self._chunk_start)
        self._end = max(self._end, self._chunk_end)
        self._chunk_start = _NO_TIME
        self._chunk_end = -1
        self._maybe_write_progress()

    def _emit_summary(self) -> None:
        summary_start = self._pos
        start, end = (self._start, self._end) if self._end >= 0 else (0, 0)
        groups: list[tuple[int, bytes]] = [
            (rec.OP_SCHEMA, b''.join(data for _, data in self._schemas.values())),
            (rec.OP_CHANNEL, b''.join(self._channel_record(c) for c in self._channels)),
            (
                rec.OP_STATISTICS,
                rec.statistics(
                    self.message_count,
                    len(self._schemas),
                    len(self._channels),
                    len(self._metadata_index),
                    len(self._chunk_index),
                    start,
                    end,
                    {c.id: c.count for c in self._channels},
                ),
            ),
            (
                rec.OP_METADATA_INDEX,
                b''.join(rec.metadata_index(o, n, name) for o, n, name in self._metadata_index),
            ),
            (rec.OP_CHUNK_INDEX, b''.join(self._chunk_index)),
        ]
        body = bytearray()
        offsets = bytearray()
        for opcode, data in groups:
            if data:
                offsets += rec.summary_offset(opcode, summary_start + len(body), len(data))
                body += data
        summary_offset_start = summary_start + len(body)
        body += offsets
        footer_fields = struct.pack('<QQ', summary_start, summary_offset_start)
        footer_prefix = rec.RECORD_PREFIX.pack(rec.OP_FOOTER, 20) + footer_fields
        crc = zlib.crc32(bytes(body) + footer_prefix)
        self._emit(bytes(body) + footer_prefix + struct.pack('<I', crc) + rec.MAGIC)

    def _bag_information(self) -> dict[str, Any]:
        start, end = (self._start, self._end) if self._end >= 0 else (0, 0)
        count = self.message_count
        name = self._listed_name
        return {
            'version': _METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': c.topic,
                        'type': c.type_name,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': c.qos,
                        'type_description_hash': c.type_hash,
                    },
                    'message_count': c.count,
                }
                for c in self._channels
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [
                {
                    'path': name,
                    'starting_time': {'nanoseconds_since_epoch': start},
                    'duration': {'nanoseconds': end - start},
                    'message_count': count,
                }
            ],
            'custom_data': dict(self.custom_data) or None,
            'ros_distro': _ROS_DISTRO,
        }

    def _maybe_write_progress(self) -> None:
        if self._progress_interval_ns is None:
            return
        now = time.monotonic_ns()
        if now >= self._next_progress_ns:
            self._write_progress(now)

    def _write_progress(self, now: int | None = None) -> None:
        if self._progress_interval_ns is None or self._closed:
            return
        now = time.monotonic_ns() if now is None else now
        self._next_progress_ns = now + self._progress_interval_ns
        state = {
            'file': self.path.name,
            'message_counts': self.counts,
            'bytes_flushed': self._pos,
            'wall_time_ns': time.time_ns(),
        }
        tmp = self.progress_path.with_name('.' + self.progress_path.name + '.tmp')
        try:
            tmp.write_text(json.dumps(state), encoding='utf-8')
            os.replace(tmp, self.progress_path)
        except OSError:
            # Best effort (a full disk): the last progress file that made it stays.
            tmp.unlink(missing_ok=True)
