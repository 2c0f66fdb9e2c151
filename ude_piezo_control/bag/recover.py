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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from mcap.opcode import Opcode

from .errors import BagError
from .fastread import MAGIC, OP_CHUNK, OP_FOOTER, footer, records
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
    file_size: int
    readable_bytes: int
    had_footer: bool
    expected: dict[str, int] | None = None
    expected_source: str | None = None
    recovered: dict[str, int] = field(default_factory=dict)
    chunks_recovered: int = 0
    chunks_damaged: int = 0
    orphan_messages: int = 0
    metadata_records: list[str] = field(default_factory=list)
    renamed: dict[str, str] = field(default_factory=dict)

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


def _parse(raw: bytes) -> list[Any]:
    """Records of one complete top-level record (a chunk yields its inner records), parsed and
    CRC-checked by mcap's stream reader."""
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


def _walk(handle: BinaryIO, size: int) -> Iterator[tuple[int, int, list[Any] | None]]:
    """``(opcode, end offset, records)`` of every complete top-level record up to the footer;
    records of a kind not carried over are ``[]``, those that do not parse None."""
    for opcode, offset, length in records(handle, len(MAGIC), size):
        parsed: list[Any] | None = []
        if opcode in _KEPT:
            handle.seek(offset)
            try:
                parsed = _parse(handle.read(9 + length))
            except Exception:  # noqa: BLE001 - a damaged record is skipped, not fatal
                parsed = None
        yield opcode, offset + 9 + length, parsed
        if opcode == OP_FOOTER:
            return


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
        metadata_yaml = directory / 'metadata.yaml'
        progress_path = mcap_path.with_name(mcap_path.name + PROGRESS_SUFFIX)
        expected = _read_progress(progress_path) if progress_path.is_file() else None
        expected_source = 'progress file' if expected is not None else None
        finished = footer(handle, size) is not None
        bad_chunks = 0
        if finished:  # chunks failing their CRC, plus 1 if framing stops before the footer
            walked = [(op, parsed is None) for op, _, parsed in _walk(handle, size)]
            bad_chunks = sum(op == OP_CHUNK and bad for op, bad in walked)
            bad_chunks += not walked or walked[-1][0] != OP_FOOTER
        if bad_chunks:
            # A finished file with a damaged chunk: its statistics say what should be there.
            counts = _statistics_counts(mcap_path)
            if counts is not None:
                expected, expected_source = counts, 'statistics'
        if finished and not bad_chunks and (metadata_yaml.is_file() or not in_bag):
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
    from mcap.records import Channel, Chunk, Message, Metadata, Schema

    schemas: dict[int, Any] = {}
    topics: dict[int, str] = {}
    pending: dict[int, Any] = {}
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

    def take(record: Any) -> None:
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
                found['orphan_messages'] += 1
                return
            writer.write(topic, record.data, record.log_time, record.publish_time)
            recovered[topic] += 1
        elif isinstance(record, Metadata) and record.name != 'rosbag2':
            writer.add_metadata(record.name, dict(record.metadata))
            metadata_names.append(record.name)
            if record.name == VERSION_METADATA and 'package_version' in record.metadata:
                version = record.metadata['package_version']
                writer.custom_data['ude_piezo_control.package_version'] = version

    for opcode, end, parsed in _walk(handle, size):
        found['readable_bytes'] = end
        if opcode == OP_FOOTER:
            found |= {'readable_bytes': size, 'had_footer': True}
            break
        if opcode == OP_CHUNK:
            found['chunks_damaged' if parsed is None else 'chunks_recovered'] += 1
        for record in parsed or []:
            if not isinstance(record, Chunk):
                take(record)
    return found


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
