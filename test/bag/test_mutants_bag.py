"""Tests written to kill surviving mutants of the bag writer and reader (docs/mutation.md).

Expected values come from the MCAP specification (record layout) or from what was written, read
back with the ``mcap`` package's own readers, never from our reader.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from bag_samples import float64_cdr

from ude_piezo_control.bag.writer import BagWriter


@pytest.mark.parametrize('size', [0, -1])
def test_a_chunk_size_below_one_byte_is_refused(tmp_path: Path, size: int) -> None:
    with pytest.raises(ValueError, match='chunk_size'):
        BagWriter(tmp_path / 'bag', chunk_size=size)


def test_a_one_byte_chunk_size_puts_every_message_in_its_own_chunk(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    with BagWriter(tmp_path / 'bag', chunk_size=1, progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for i in range(5):
            bag.write('/y', float64_cdr(float(i)), 10 + i)
    with open(next((tmp_path / 'bag').glob('*.mcap')), 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes] == [
        (10 + i, 10 + i) for i in range(5)
    ]


def test_after_a_failed_write_writes_raise_or_return_as_defer_errors_says(tmp_path: Path) -> None:
    """The documented contract: the first write error is kept; later writes raise it, or return
    silently with ``defer_errors`` (a recorder callback must not die mid-sample)."""
    import errno

    from ude_piezo_control.bag.errors import BagError

    bag = BagWriter(tmp_path / 'bag', progress_interval_s=None)
    bag.add_topic('/y', 'std_msgs/msg/Float64')
    bag.write('/y', float64_cdr(1.0), 10)

    def disk_full(data: object) -> int:
        raise OSError(errno.ENOSPC, 'No space left on device')

    bag._file.write = disk_full  # type: ignore[method-assign]
    with pytest.raises(BagError) as first:
        bag.flush()
    assert bag.error is first.value
    assert 'disk full' in str(first.value)  # ENOSPC is named as such
    with pytest.raises(BagError) as again:
        bag.write('/y', float64_cdr(2.0), 11)
    assert again.value is first.value
    bag.defer_errors = True
    assert bag.write('/y', float64_cdr(3.0), 12) is None
    assert bag.error is first.value


@pytest.mark.parametrize('size', [16, 30, 44])
def test_a_file_too_short_for_a_footer_is_called_truncated(tmp_path: Path, size: int) -> None:
    """MCAP spec: magic (8) + footer record (1 + 8 + 20) + magic (8) = 45 bytes at least; a
    shorter file that starts and ends with the magic cannot be finished."""
    from ude_piezo_control.bag.errors import BagError
    from ude_piezo_control.bag.reader import read_bag

    MAGIC = b'\x89MCAP0\r\n'  # noqa: N806 - the spec's name

    path = tmp_path / 'short.mcap'
    path.write_bytes(MAGIC + b'\x00' * (size - 2 * len(MAGIC)) + MAGIC)
    with pytest.raises(BagError, match='truncated'):
        read_bag(path)


def test_an_empty_bag_has_zero_duration_and_count(tmp_path: Path) -> None:
    """No messages: duration 0 and starting time 0 in metadata.yaml (as rosbag2 writes it)."""
    import yaml

    with BagWriter(tmp_path / 'bag', progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information'
    ]
    assert info['message_count'] == 0
    assert info['duration'] == {'nanoseconds': 0}
    assert info['starting_time'] == {'nanoseconds_since_epoch': 0}
    assert info['files'][0]['duration'] == {'nanoseconds': 0}


def test_a_finished_file_without_a_summary_section_is_refused_saying_so(tmp_path: Path) -> None:
    """MCAP spec: a footer with summary_start 0 means no summary; read_bag needs one."""
    from mcap.writer import IndexType, Writer

    from ude_piezo_control.bag.errors import BagError
    from ude_piezo_control.bag.reader import read_bag

    path = tmp_path / 'nosummary.mcap'
    with open(path, 'wb') as f:
        writer = Writer(
            f,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
        writer.start('ros2', 'test')
        writer.finish()
    assert path.read_bytes()[-8 - 20 : -8 - 12] == bytes(8)  # the footer's summary_start: 0
    with pytest.raises(BagError, match='summary'):
        read_bag(path)


def test_chunks_of_messages_at_time_zero_end_at_zero(tmp_path: Path) -> None:
    """Every chunk's time range is that of its own messages (read back by mcap's reader)."""
    from mcap.reader import make_reader

    with BagWriter(tmp_path / 'bag', chunk_size=1, progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for i in range(3):
            bag.write('/y', float64_cdr(float(i)), 0)
    with open(next((tmp_path / 'bag').glob('*.mcap')), 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes] == [
        (0, 0)
    ] * 3


def test_message_index_is_sorted_by_log_time_and_points_at_the_messages(tmp_path: Path) -> None:
    """MCAP spec: Message Index records list (log_time, offset) pairs sorted by log time, each
    offset the start of that message record in the uncompressed chunk; parsed here by hand."""
    import struct

    times = [5, 1, 4, 2, 3]  # below the record offsets (43 bytes apart)
    with BagWriter(tmp_path / 'bag', progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for i, t in enumerate(times):
            bag.write('/y', float64_cdr(float(i)), t)
    data = next((tmp_path / 'bag').glob('*.mcap')).read_bytes()
    pos, chunk, index = 8, None, None
    while pos < len(data) - 8:
        op, length = struct.unpack_from('<BQ', data, pos)
        if op == 0x06:
            chunk = (pos, length)
        if op == 0x07:
            index = data[pos + 9 : pos + 9 + length]
        pos += 9 + length
    assert chunk is not None and index is not None
    start = chunk[0] + 9 + 8 + 8 + 8 + 4
    name_length = struct.unpack_from('<I', data, start)[0]
    records_start = start + 4 + name_length + 8
    records = data[records_start : chunk[0] + 9 + chunk[1]]
    n = struct.unpack_from('<I', index, 2)[0] // 16
    pairs = [struct.unpack_from('<QQ', index, 6 + 16 * k) for k in range(n)]
    assert [t for t, _ in pairs] == sorted(times)
    for t, offset in pairs:
        op, _, _, _, log_time = struct.unpack_from('<BQHIQ', records, offset)
        assert (op, log_time) == (0x05, t)


def test_a_chunk_of_log_times_beyond_2_63_keeps_its_start_time(tmp_path: Path) -> None:
    """Log times are uint64 (MCAP spec): a chunk's start is its earliest message's, whatever."""
    from mcap.reader import make_reader

    t0 = 2**63 + 5
    with BagWriter(tmp_path / 'bag', progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        bag.write('/y', float64_cdr(1.0), t0)
        bag.write('/y', float64_cdr(2.0), t0 + 7)
    with open(next((tmp_path / 'bag').glob('*.mcap')), 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[0]
    assert (chunk.message_start_time, chunk.message_end_time) == (t0, t0 + 7)
