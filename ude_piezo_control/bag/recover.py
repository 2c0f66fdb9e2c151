"""Rewrite what is readable of an MCAP bag whose writer died (SIGKILL: no summary, no footer,
refused by every seeking reader), or of a finished file with a damaged chunk, into a finished bag.

The complete top-level records are walked in file order, each parsed and CRC-checked by mcap's
`StreamReader`; the schemas, channels, metadata and messages of every intact chunk are written
again with `BagWriter`. A finished file is left alone if `read_bag` reads it (chunk CRCs,
framing, the summary's CRC); otherwise its statistics record says what the damaged chunks held.
Nothing is deleted: the damaged file, its progress file and an old ``metadata.yaml`` are renamed
``<name>.damaged``.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from mcap.opcode import Opcode

from .errors import BagError
from .fastread import MAGIC, OP_CHUNK, OP_FOOTER, footer, open_mcap, records
from .reader import read_bag
from .writer import (
    PROGRESS_SUFFIX,
    VERSION_METADATA,
    BagWriter,
    bag_file_name,
    write_metadata_yaml,
)

__all__ = ['RecoveryReport', 'recover']

# top-level records carried over; indexes and summary records are rebuilt by the writer
_KEPT = {int(op) for op in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA)}
_KEPT |= {int(Opcode.MESSAGE), OP_CHUNK}


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` found and wrote: ``source`` is the damaged file under its ``.damaged``
    name (its own if nothing was rewritten), ``output`` the file written in its place;
    ``recovered`` the messages per topic written, ``expected`` the counts of the killed writer's
    progress file (or a finished file's statistics: ``expected_source``)."""

    source: Path
    output: Path | None
    file_size: int
    readable_bytes: int
    had_footer: bool
    expected: dict[str, int] | None = None
    expected_source: str | None = None
    recovered: dict[str, int] = field(default_factory=dict)
    chunks_recovered: int = 0
    chunks_damaged: int = 0
    orphan_messages: int = 0  # without a channel
    metadata_records: list[str] = field(default_factory=list)
    renamed: dict[str, str] = field(default_factory=dict)  # old -> new name

    @property
    def rewritten(self) -> bool:
        """Whether a finished file was written in the damaged one's place."""
        return self.output is not None

    @property
    def lost_at_least(self) -> dict[str, int] | None:
        """``expected - recovered`` per expected topic, at least 0 (None without expectation)."""
        if self.expected is None or not self.rewritten:
            return None
        return {t: max(0, n - self.recovered.get(t, 0)) for t, n in self.expected.items()}

    @property
    def unreadable_tail_bytes(self) -> int:
        """Bytes after the last complete record."""
        return self.file_size - self.readable_bytes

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
            return '\n'.join([*lines, '  already finished; nothing rewritten'])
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
        said = 'writer had recorded'
        if self.expected_source == 'statistics':
            said = "file's statistics listed"
        lost = self.lost_at_least or {}
        for topic in {**self.recovered, **(self.expected or {})}:  # also those lost whole
            line = f'  {topic}: {self.recovered.get(topic, 0)} recovered'
            if self.expected is not None and topic in self.expected:
                line += f', {said} {self.expected[topic]}, lost >= {lost.get(topic, 0)}'
            lines.append(line)
        return '\n'.join(lines)


def _unique(path: Path) -> Path:
    k, candidate = 0, path
    while candidate.exists():
        k += 1
        candidate = path.with_name(f'{path.name}.{k}')
    return candidate


def _locate(path: Path) -> tuple[Path, Path, bool]:
    """The MCAP file, its directory, and whether the directory is a bag directory."""
    if path.is_dir():
        candidate = path / bag_file_name(path)
        found = [candidate] if candidate.is_file() else sorted(path.glob('*.mcap'))
        if len(found) != 1:
            raise BagError(path, f'has {len(found)} .mcap files; name the one to recover')
        return found[0], path, True
    if path.is_file():
        directory = path.parent
        in_bag = path.name == bag_file_name(directory) or (directory / 'metadata.yaml').is_file()
        return path, directory, in_bag
    raise BagError(path, 'no such bag file or directory')


def _walk(handle: BinaryIO, size: int) -> Iterator[tuple[int, int, list[Any] | None]]:
    """``(opcode, end offset, records)`` of every complete top-level record up to the footer:
    the records of a kind carried over (a chunk's inner records), parsed and CRC-checked by
    mcap's stream reader, ``[]`` for other kinds, None for one that does not parse."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    for opcode, offset, length in records(handle, len(MAGIC), size):
        parsed: list[Any] | None = []
        if opcode in _KEPT:
            handle.seek(offset)
            raw = io.BytesIO(handle.read(9 + length))
            reader = StreamReader(raw, skip_magic=True, validate_crcs=True)
            parsed = []
            try:
                parsed.extend(reader.records)
            except EndOfFile:
                pass
            except Exception:  # noqa: BLE001 - a damaged record is skipped, not fatal
                parsed = None
        yield opcode, offset + 9 + length, parsed
        if opcode == OP_FOOTER:
            return


def _readable(path: Path) -> bool:
    """Whether `read_bag` reads the file (chunk CRCs, framing, summary CRC), keeping nothing."""
    try:
        read_bag(path, topics=())
    except BagError:
        return False
    return True


def _read_progress(path: Path) -> dict[str, int] | None:
    try:
        counts = json.loads(path.read_text(encoding='utf-8'))['message_counts']
        return {str(k): int(v) for k, v in counts.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def recover(path: str | Path) -> RecoveryReport:
    """Rewrite the complete chunks of an unfinished MCAP bag (a bag directory, or a ``.mcap``
    file in one or bare) into a finished file of the same name (and, in a bag directory, a new
    ``metadata.yaml``), in file order; BagError if the path is missing or not MCAP.  The output
    is renamed into place at the end: an interrupted recovery leaves the damaged file untouched.
    """
    mcap_path, directory, in_bag = _locate(Path(path))
    with open_mcap(mcap_path) as (handle, size):
        metadata_yaml = directory / 'metadata.yaml'
        progress_path = mcap_path.with_name(mcap_path.name + PROGRESS_SUFFIX)
        expected = _read_progress(progress_path) if progress_path.is_file() else None
        expected_source = 'progress file' if expected is not None else None
        finished = footer(handle, size) is not None
        intact = finished and _readable(mcap_path)
        if finished and not intact:
            # A finished file with a damaged chunk: its statistics say what should be there.
            counts = _statistics_counts(handle)
            if counts is not None:
                expected, expected_source = counts, 'statistics'
        if intact and (metadata_yaml.is_file() or not in_bag):
            return RecoveryReport(mcap_path, None, size, size, True, expected)

        damaged = _unique(mcap_path.with_name(mcap_path.name + '.damaged'))
        temp_path = mcap_path.with_name(mcap_path.name + '.recovering')
        # A leftover of an interrupted recovery holds only copies of the damaged file's data.
        temp_path.unlink(missing_ok=True)
        _check_room(directory, size)
        try:
            with BagWriter(
                directory,
                file_name=temp_path.name,
                listed_file_name=mcap_path.name,
                write_metadata_yaml=False,
                progress_interval_s=None,
            ) as writer:
                found = _copy(handle, size, writer)
                writer.custom_data['ude_piezo_control.recovered_from'] = damaged.name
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

    renamed: dict[str, str] = {mcap_path.name: damaged.name}
    os.replace(mcap_path, damaged)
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
        write_metadata_yaml(directory, writer.bag_information())
    return RecoveryReport(
        damaged,
        mcap_path,
        size,
        expected=expected,
        expected_source=expected_source,
        renamed=renamed,
        **found,
    )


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


def _copy(handle: BinaryIO, size: int, writer: BagWriter) -> dict[str, Any]:
    """Write the intact records of ``handle`` with ``writer``; the `RecoveryReport` fields of
    what was found."""
    from mcap.records import Channel, Message, Metadata, Schema

    schemas: dict[int, Any] = {}
    topics: dict[int, str] = {}
    pending: dict[int, Any] = {}  # channels whose schema has not been seen yet
    recovered: dict[str, int] = {}
    metadata_names: list[str] = []
    found: dict[str, Any] = {'chunks_recovered': 0, 'chunks_damaged': 0, 'orphan_messages': 0}
    found |= {'recovered': recovered, 'metadata_records': metadata_names}
    found |= {'readable_bytes': len(MAGIC), 'had_footer': False}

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

    for opcode, end, parsed in _walk(handle, size):
        found['readable_bytes'] = end
        if opcode == OP_FOOTER:
            found |= {'readable_bytes': size, 'had_footer': True}
            break
        if opcode == OP_CHUNK:
            found['chunks_damaged' if parsed is None else 'chunks_recovered'] += 1
        for record in parsed or []:
            if isinstance(record, Schema):
                schemas.setdefault(record.id, record)
                for ch in [c for c in pending.values() if c.schema_id == record.id]:
                    add_channel(pending.pop(ch.id))
            elif isinstance(record, Channel) and record.id not in topics:
                add_channel(record)
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic is None:
                    found['orphan_messages'] += 1
                    continue
                writer.write(topic, record.data, record.log_time, record.publish_time)
                recovered[topic] += 1
            elif isinstance(record, Metadata) and record.name != 'rosbag2':
                writer.add_metadata(record.name, dict(record.metadata))
                metadata_names.append(record.name)
                if record.name == VERSION_METADATA and 'package_version' in record.metadata:
                    version = record.metadata['package_version']
                    writer.custom_data['ude_piezo_control.package_version'] = version
    return found


def _statistics_counts(handle: BinaryIO) -> dict[str, int] | None:
    """Messages per topic that a finished file's statistics record lists (None: unreadable)."""
    from mcap.reader import make_reader

    try:
        handle.seek(0)
        summary = make_reader(handle).get_summary()
        if summary is None or summary.statistics is None:
            return None
        return {
            summary.channels[cid].topic: int(n)
            for cid, n in summary.statistics.channel_message_counts.items()
            if cid in summary.channels
        }
    except Exception:  # noqa: BLE001 - a damaged summary only means no expectation
        return None
