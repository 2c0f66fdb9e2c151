"""Rewrite what is readable of an MCAP bag whose writer died (SIGKILL), or of a finished file
with a damaged chunk, into a finished bag.

A killed writer leaves no summary and no footer, so the seeking readers (mcap's, mcap-ros2's,
rosbags) refuse the file.  Its records are still there up to the last complete one: the
records are walked in file order, each complete top-level record is parsed and CRC-checked with
mcap's `StreamReader`, and schemas, channels, metadata and the messages of every intact chunk
are written again with `BagWriter`.  The chunk that was open when the writer died never reached
the file and is lost; a record cut short at the end is counted as unreadable tail.  A
finished file is left alone only if every chunk decompresses to its stated size and CRC;
otherwise its intact chunks are rewritten the same way, and its statistics record says how
many messages the damaged ones held.

Nothing is deleted: the damaged file is renamed ``<name>.damaged`` (``.damaged.1``, ... if that
exists), as are its progress file and an old ``metadata.yaml``.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from .errors import BagError
from .fastread import OP_CHANNEL, OP_CHUNK, OP_MESSAGE, OP_SCHEMA
from .reader import MAGIC
from .writer import (
    PROGRESS_SUFFIX,
    VERSION_METADATA,
    BagWriter,
    bag_file_name,
    write_metadata_yaml,
)

__all__ = ['RecoveryReport', 'recover']

OP_HEADER, OP_FOOTER, OP_METADATA = 0x01, 0x02, 0x0C
RECORD_PREFIX = struct.Struct('<BQ')

# A length beyond this cannot be a record this package (or rosbag2) writes; it means the
# length field itself is garbage, and nothing after it can be framed.
_MAX_RECORD = 4 * 2**30


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` found and wrote.

    ``source`` is the damaged file under its new ``.damaged`` name (its own name if nothing
    was rewritten), ``output`` the finished file written in its place.  ``recovered``: messages
    per topic written; ``expected``: the counts the killed writer's progress file (or a finished
    file's statistics, ``expected_source``) lists; ``lost_at_least``: ``expected - recovered``
    where positive (a lower bound: the writer may have written more after its last progress
    update).  Chunks rewritten / skipped as damaged, messages without a channel, file size,
    bytes up to the last complete record and the cut-short tail, whether the file had a footer,
    the metadata records carried over and every file renamed (old -> new) complete it.
    """

    source: Path
    output: Path | None
    rewritten: bool
    recovered: dict[str, int]
    expected: dict[str, int] | None
    lost_at_least: dict[str, int] | None
    chunks_recovered: int
    chunks_damaged: int
    orphan_messages: int
    file_size: int
    readable_bytes: int
    unreadable_tail_bytes: int
    had_footer: bool
    metadata_records: list[str] = field(default_factory=list)
    renamed: dict[str, str] = field(default_factory=dict)
    expected_source: str | None = None

    @property
    def total_recovered(self) -> int:
        """Messages recovered, all topics."""
        return sum(self.recovered.values())

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [
            f'{self.source}: {self.file_size} bytes, {self.readable_bytes} readable, '
            f'{self.unreadable_tail_bytes} unreadable at the tail'
        ]
        if not self.rewritten:
            lines.append('  already finished; nothing rewritten')
            return '\n'.join(lines)
        lines.append(
            f'  -> {self.output}: {self.total_recovered} messages from '
            f'{self.chunks_recovered} chunks ({self.chunks_damaged} damaged chunks, '
            f'{self.orphan_messages} orphan messages dropped)'
        )
        if self.had_footer and self.chunks_damaged:
            lines.append(
                f'  the file was finished, but {self.chunks_damaged} chunk(s) failed '
                'their CRC or did not parse: their messages are lost'
            )
        said = (
            'writer had recorded'
            if self.expected_source != 'statistics'
            else "file's statistics listed"
        )
        for topic, n in self.recovered.items():
            line = f'  {topic}: {n} recovered'
            if self.expected is not None and topic in self.expected:
                line += (
                    f', {said} {self.expected[topic]}, '
                    f'lost >= {(self.lost_at_least or {}).get(topic, 0)}'
                )
            lines.append(line)
        return '\n'.join(lines)


def _unique(path: Path) -> Path:
    if not path.exists():
        return path
    k = 1
    while path.with_name(f'{path.name}.{k}').exists():
        k += 1
    return path.with_name(f'{path.name}.{k}')


def _locate(path: Path) -> tuple[Path, Path, bool]:
    """The MCAP file, its directory, and whether the directory is a bag directory."""
    if path.is_dir():
        candidate = path / bag_file_name(path)
        if candidate.is_file():
            return candidate, path, True
        found = sorted(path.glob('*.mcap'))
        if len(found) != 1:
            raise BagError(path, f'has {len(found)} .mcap files; name the one to recover')
        return found[0], path, True
    if path.is_file():
        directory = path.parent
        in_bag = path.name == bag_file_name(directory) or (directory / 'metadata.yaml').is_file()
        return path, directory, in_bag
    raise BagError(path, 'no such bag file or directory')


def _frame(handle: io.BufferedReader, size: int) -> Iterator[tuple[int, int, bytes]]:
    """Complete top-level records ``(opcode, offset, raw record bytes)`` after the magic."""
    position = len(MAGIC)
    while position + RECORD_PREFIX.size <= size:
        handle.seek(position)
        prefix = handle.read(RECORD_PREFIX.size)
        opcode, length = RECORD_PREFIX.unpack(prefix)
        end = position + RECORD_PREFIX.size + length
        if length > _MAX_RECORD or end > size:
            return
        body = handle.read(length)
        if len(body) != length:
            return
        yield opcode, position, prefix + body
        position = end


def _parse(raw: bytes) -> list[Any]:
    """Records of one complete top-level record (a chunk yields its inner records)."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    out: list[Any] = []
    reader = StreamReader(io.BytesIO(raw), skip_magic=True, validate_crcs=True)
    try:
        for record in reader.records:
            out.append(record)
    except EndOfFile:
        pass
    return out


def _read_progress(path: Path) -> dict[str, int] | None:
    try:
        state = json.loads(path.read_text(encoding='utf-8'))
        counts = state['message_counts']
        return {str(k): int(v) for k, v in counts.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def recover(path: str | Path) -> RecoveryReport:
    """Rewrite the complete chunks of an unfinished MCAP bag into a finished bag.

    Parameters
    ----------
    path : str or Path
        A bag directory, or the ``.mcap`` file (inside a bag directory or bare).

    Returns
    -------
    RecoveryReport
        Messages recovered per topic, known losses, unreadable tail size, files renamed.

    Raises
    ------
    BagError
        If the path does not exist or is not an MCAP file at all.

    Notes
    -----
    In a bag directory the output is ``<dir>/<dir>_0.mcap`` (the damaged file's name) and a new
    ``metadata.yaml``; a bare file is replaced by a finished file of the same name only.  The
    output is written under a temporary name first and renamed into place at the end, so an
    interrupted recovery leaves the damaged file untouched.  Messages keep their file order.
    """

    mcap_path, directory, in_bag = _locate(Path(path))
    size = mcap_path.stat().st_size
    try:
        handle = open(mcap_path, 'rb')
    except OSError as exc:
        raise BagError(mcap_path, f'cannot open ({exc.strerror})') from None
    with handle:
        if handle.read(len(MAGIC)) != MAGIC:
            raise BagError(mcap_path, 'is not an MCAP file (bad magic at the start)')
        handle.seek(max(0, size - len(MAGIC)))
        tail_magic = handle.read(len(MAGIC)) == MAGIC
        metadata_yaml = directory / 'metadata.yaml'
        progress_path = mcap_path.with_name(mcap_path.name + PROGRESS_SUFFIX)
        expected = _read_progress(progress_path) if progress_path.is_file() else None

        records = tail_magic and _has_footer(handle, size)
        bad_chunks = _damaged_chunks(handle, size) if records else 0
        expected_source = 'progress file' if expected is not None else None
        if bad_chunks:
            # A finished file with a damaged chunk: its statistics say what should be there.
            counts = _statistics_counts(mcap_path)
            if counts is not None:
                expected, expected_source = counts, 'statistics'
        if records and not bad_chunks and (metadata_yaml.is_file() or not in_bag):
            return RecoveryReport(
                source=mcap_path,
                output=None,
                rewritten=False,
                recovered={},
                expected=expected,
                lost_at_least=None,
                chunks_recovered=0,
                chunks_damaged=0,
                orphan_messages=0,
                file_size=size,
                readable_bytes=size,
                unreadable_tail_bytes=0,
                had_footer=True,
            )

        final_name = mcap_path.name
        damaged = _unique(mcap_path.with_name(final_name + '.damaged'))
        temp_path = mcap_path.with_name(final_name + '.recovering')
        # A leftover of an interrupted recovery holds only copies of the damaged file's data.
        temp_path.unlink(missing_ok=True)
        _check_room(directory, size)
        try:
            return _rewrite(
                handle,
                mcap_path,
                directory,
                in_bag,
                size,
                expected,
                expected_source,
                damaged,
                temp_path,
                metadata_yaml,
                progress_path,
            )
        except OSError as exc:
            temp_path.unlink(missing_ok=True)  # never a partial file
            raise BagError(
                directory,
                f'recovery failed writing {temp_path.name}: '
                f'{exc.strerror or exc}; the damaged file is untouched',
            ) from None
        except BagError:
            temp_path.unlink(missing_ok=True)
            raise


def _check_room(directory: Path, needed: int) -> None:
    """Refuse to start a recovery that cannot finish: the output is about the input's size."""
    free = shutil.disk_usage(directory).free
    want = needed + (1 << 20)
    if free < want:
        raise BagError(
            directory,
            f'no room to recover in place: needs about {want / 1e6:.1f} '
            f'MB free there, has {free / 1e6:.1f} MB; copy the bag directory to a '
            'disk with room and recover the copy (nothing was changed)',
        )


def _rewrite(
    handle: io.BufferedReader,
    mcap_path: Path,
    directory: Path,
    in_bag: bool,
    size: int,
    expected: dict[str, int] | None,
    expected_source: str | None,
    damaged: Path,
    temp_path: Path,
    metadata_yaml: Path,
    progress_path: Path,
) -> RecoveryReport:
    """Write the intact records of ``handle`` to ``temp_path``, then swap the files."""
    from mcap.records import Channel, Chunk, Message, Metadata, Schema

    final_name = mcap_path.name
    writer = BagWriter(
        directory,
        file_name=temp_path.name,
        listed_file_name=final_name,
        write_metadata_yaml=False,
        progress_interval_s=None,
    )
    schemas: dict[int, Any] = {}
    topics: dict[int, str] = {}
    pending: dict[int, Any] = {}
    recovered: dict[str, int] = {}
    metadata_names: list[str] = []
    chunks_ok = 0
    chunks_bad = 0
    orphans = 0
    readable = len(MAGIC)
    had_footer = False
    with writer:

        def add_channel(ch: Any) -> None:
            schema = schemas.get(ch.schema_id)
            if schema is None:
                pending[ch.id] = ch
                return
            if ch.topic not in writer.counts:
                writer.add_topic(
                    ch.topic,
                    schema.name,
                    ch.metadata.get('offered_qos_profiles', ''),
                    type_description_hash=ch.metadata.get('topic_type_hash') or None,
                    definition=schema.data.decode('utf-8', errors='replace'),
                    definition_encoding=schema.encoding,
                )
            topics[ch.id] = ch.topic
            recovered.setdefault(ch.topic, 0)

        def take(record: Any) -> None:
            nonlocal orphans
            if isinstance(record, Schema):
                schemas.setdefault(record.id, record)
                for cid, ch in list(pending.items()):
                    if ch.schema_id == record.id:
                        del pending[cid]
                        add_channel(ch)
            elif isinstance(record, Channel):
                if record.id not in topics:
                    add_channel(record)
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic is None:
                    orphans += 1
                    return
                writer.write(topic, record.data, record.log_time, record.publish_time)
                recovered[topic] += 1
            elif isinstance(record, Metadata):
                if record.name == 'rosbag2':
                    return
                writer.add_metadata(record.name, dict(record.metadata))
                metadata_names.append(record.name)
                if record.name == VERSION_METADATA and 'package_version' in record.metadata:
                    writer.custom_data['ude_piezo_control.package_version'] = record.metadata[
                        'package_version'
                    ]

        for opcode, offset, raw in _frame(handle, size):
            readable = offset + len(raw)
            if opcode == OP_FOOTER:
                had_footer = True
                break
            if opcode not in (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_METADATA):
                continue  # indexes and summary records are rebuilt by the writer
            try:
                parsed = _parse(raw)
            except Exception:  # noqa: BLE001 - a bad chunk is skipped, not fatal
                if opcode == OP_CHUNK:
                    chunks_bad += 1
                continue
            if opcode == OP_CHUNK:
                chunks_ok += 1
            for record in parsed:
                if not isinstance(record, Chunk):
                    take(record)
        if had_footer:
            readable = size
        writer.custom_data['ude_piezo_control.recovered_from'] = damaged.name
    info = writer.bag_information()

    renamed: dict[str, str] = {}
    os.replace(mcap_path, damaged)
    renamed[mcap_path.name] = damaged.name
    os.replace(temp_path, mcap_path)
    if progress_path.is_file():
        target = _unique(damaged.with_name(damaged.name + PROGRESS_SUFFIX))
        os.replace(progress_path, target)
        renamed[progress_path.name] = target.name
    if in_bag:
        if metadata_yaml.is_file():
            target = _unique(metadata_yaml.with_name('metadata.yaml.damaged'))
            os.replace(metadata_yaml, target)
            renamed['metadata.yaml'] = target.name
        write_metadata_yaml(directory, info)
    lost = None
    if expected is not None:
        lost = {t: max(0, n - recovered.get(t, 0)) for t, n in expected.items()}
    return RecoveryReport(
        source=damaged,
        output=mcap_path,
        rewritten=True,
        recovered=recovered,
        expected=expected,
        lost_at_least=lost,
        chunks_recovered=chunks_ok,
        chunks_damaged=chunks_bad,
        orphan_messages=orphans,
        file_size=size,
        readable_bytes=readable,
        unreadable_tail_bytes=size - readable,
        had_footer=had_footer,
        metadata_records=metadata_names,
        renamed=renamed,
        expected_source=expected_source,
    )


def _chunk_intact(raw: bytes) -> bool:
    """Whether mcap's stream reader decompresses a complete chunk record and accepts its CRC."""
    try:
        _parse(raw)
    except Exception:  # noqa: BLE001 - any failure to decode means the chunk is damaged
        return False
    return True


def _damaged_chunks(handle: io.BufferedReader, size: int) -> int:
    """Chunks of a finished file that fail their CRC, plus 1 if framing stops early."""
    bad = 0
    for opcode, _offset, raw in _frame(handle, size):
        if opcode == OP_FOOTER:
            return bad
        if opcode == OP_CHUNK and not _chunk_intact(raw):
            bad += 1
    return bad + 1  # the records stop making sense before the footer


def _statistics_counts(path: Path) -> dict[str, int] | None:
    """Messages per topic that a finished file's statistics record lists (None: unreadable)."""
    try:
        from mcap.reader import make_reader

        with open(path, 'rb') as f:
            summary = make_reader(f).get_summary()
        if summary is None or summary.statistics is None:
            return None
        return {
            summary.channels[cid].topic: int(n)
            for cid, n in summary.statistics.channel_message_counts.items()
            if cid in summary.channels
        }
    except Exception:  # noqa: BLE001 - a damaged summary only means no expectation
        return None


def _has_footer(handle: io.BufferedReader, size: int) -> bool:
    """Whether the file ends in a well-formed footer record and magic."""
    start = size - len(MAGIC) - RECORD_PREFIX.size - 20
    if start < len(MAGIC):
        return False
    handle.seek(start)
    raw = handle.read(RECORD_PREFIX.size + 20)
    opcode, length = RECORD_PREFIX.unpack_from(raw)
    summary_start = struct.unpack_from('<Q', raw, 9)[0]
    return opcode == OP_FOOTER and length == 20 and summary_start <= start
