"""The bag reader on damaged bytes of real bags: a correct result or a `BagError`, never a hang.

Two small finished MCAP files, one written by our `BagWriter` (several chunks, run info) and one
by rosbags' own ``Writer``, are damaged at random: cut short, one bit flipped, or a few bytes
overwritten. `read_bag` must then either raise `BagError` or return exactly the messages that
were written (every chunk carries a CRC, so a damaged message cannot be returned as if it were
whole); any other exception, or a read taking longer than `TIME_LIMIT_S`, fails.
"""

from __future__ import annotations

import shutil
import signal
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ude_piezo_control.bag.cdr import CLOCK, FLOAT64, typestore
from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.bag.writer import BagWriter

TIME_LIMIT_S = 5.0
N = 120
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000


def y_value(i: int) -> float:
    return 1e-6 * np.sin(0.01 * i) + i * 1e-12


def expected_topics() -> dict[str, tuple[list[int], list[Any]]]:
    """What both files hold, written down independently of any reader."""
    times = [T0_NS + i * PERIOD_NS for i in range(N)]
    return {'/y': (times, [y_value(i) for i in range(N)]), '/clock': (times, times)}


def write_ours(directory: Path) -> Path:
    with BagWriter(directory, chunk_size=1024, progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        bag.write_run_info({'plant': {'gain': 1.5}}, '0.1.0')
        store = typestore()
        for i in range(N):
            t = T0_NS + i * PERIOD_NS
            stamp = store.types['builtin_interfaces/msg/Time'](sec=t // 10**9, nanosec=t % 10**9)
            bag.write(
                '/clock', bytes(store.serialize_cdr(store.types[CLOCK](clock=stamp), CLOCK)), t
            )
            y = store.types[FLOAT64](data=y_value(i))
            bag.write('/y', bytes(store.serialize_cdr(y, FLOAT64)), t)
    return next(directory.glob('*.mcap'))


def write_rosbags(directory: Path) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    clock = store.types['rosgraph_msgs/msg/Clock']
    time_ = store.types['builtin_interfaces/msg/Time']
    with Writer(directory, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        cy = writer.add_connection('/y', 'std_msgs/msg/Float64', typestore=store)
        cc = writer.add_connection('/clock', 'rosgraph_msgs/msg/Clock', typestore=store)
        for i in range(N):
            t = T0_NS + i * PERIOD_NS
            stamp = time_(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
            writer.write(cc, t, store.serialize_cdr(clock(clock=stamp), cc.msgtype))
            writer.write(cy, t, store.serialize_cdr(float64(data=y_value(i)), cy.msgtype))
    return next(directory.glob('*.mcap'))


class Hang(Exception):
    """read_bag took longer than the time limit."""


def _alarm(signum: int, frame: Any) -> None:
    raise Hang(f'read_bag took more than {TIME_LIMIT_S} s')


def read_within_limit(path: Path) -> Any:
    """read_bag with a hard per-example time limit (SIGALRM interrupts a hang)."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, TIME_LIMIT_S)
    try:
        return read_bag(path)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


class Files(dict):  # type: ignore[type-arg]
    """name -> (original bytes, path to write a damaged copy to); short repr for reports."""

    def __repr__(self) -> str:
        return f'<{len(self)} bag files>'


@pytest.fixture(scope='module')
def bags() -> Iterator[dict[str, tuple[bytes, Path]]]:
    root = Path(tempfile.mkdtemp(prefix='bag-fuzz-'))
    try:
        files = {'ours': write_ours(root / 'ours'), 'rosbags': write_rosbags(root / 'rosbags')}
        yield Files(
            {
                name: (path.read_bytes(), root / f'damaged-{name}.mcap')
                for name, path in files.items()
            }
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


def assert_is_what_was_written(contents: Any) -> None:
    expected = expected_topics()
    assert set(contents.topics) == set(expected)
    for topic, (times, values) in expected.items():
        data = contents[topic]
        assert data.log_time_ns.tolist() == times, topic
        assert data.values is not None and data.values.tolist() == values, topic


@pytest.mark.parametrize('name', ['ours', 'rosbags'])
def test_undamaged_files_read_back_exactly(bags: dict[str, tuple[bytes, Path]], name: str) -> None:
    data, target = bags[name]
    target.write_bytes(data)
    assert_is_what_was_written(read_within_limit(target))


def damage() -> st.SearchStrategy[Callable[[bytes], bytes]]:
    """Truncations, single bit flips and short overwrites anywhere in a file."""

    class Change:
        def __init__(self, text: str, apply: Callable[[bytes], bytes]) -> None:
            self.text, self.apply = text, apply

        def __call__(self, b: bytes) -> bytes:
            return self.apply(b)

        def __repr__(self) -> str:
            return self.text

    def truncate(frac: float) -> Callable[[bytes], bytes]:
        return Change(f'truncate(at fraction {frac!r})', lambda b: b[: int(frac * len(b))])

    def flip(frac: float, bit: int) -> Callable[[bytes], bytes]:
        def apply(b: bytes) -> bytes:
            i = min(int(frac * len(b)), len(b) - 1)
            return b[:i] + bytes([b[i] ^ (1 << bit)]) + b[i + 1 :]

        return Change(f'flip(bit {bit} of the byte at fraction {frac!r})', apply)

    def overwrite(frac: float, new: bytes) -> Callable[[bytes], bytes]:
        def apply(b: bytes) -> bytes:
            i = min(int(frac * len(b)), len(b) - 1)
            return b[:i] + new + b[i + len(new) :]

        return Change(f'overwrite(at fraction {frac!r} with {new!r})', apply)

    def header_flip(k: int, byte: int, bit: int) -> Callable[[bytes], bytes]:
        """A bit of the opcode or length of the k-th top-level record (where parsers break)."""

        def apply(b: bytes) -> bytes:
            heads = _top_level_records(b)
            pos = heads[k % len(heads)] + byte
            return b[:pos] + bytes([b[pos] ^ (1 << bit)]) + b[pos + 1 :]

        return Change(f'header_flip(record {k}, byte {byte}, bit {bit})', apply)

    fraction = st.floats(0.0, 1.0, exclude_max=True)
    return st.one_of(
        st.tuples(st.integers(0, 200), st.integers(0, 8), st.integers(0, 7)).map(
            lambda a: header_flip(*a)
        ),
        fraction.map(truncate),
        st.tuples(fraction, st.integers(0, 7)).map(lambda a: flip(*a)),
        st.tuples(fraction, st.binary(min_size=1, max_size=16)).map(lambda a: overwrite(*a)),
        # the footer, the summary offsets and the end of the summary: most fields live there
        st.tuples(st.floats(0.9, 1.0, exclude_max=True), st.integers(0, 7)).map(
            lambda a: flip(*a)
        ),
    )


def read_damaged(
    bags: dict[str, tuple[bytes, Path]], name: str, change: Callable[[bytes], bytes]
) -> Any:
    """The damaged file's contents, or None for a `BagError` (which must name the file)."""
    data, target = bags[name]
    target.write_bytes(change(data))
    try:
        return read_within_limit(target)
    except BagError as exc:
        assert exc.path == target
        assert str(exc).startswith(str(target))
        return None


# Findings of these properties in bag/reader.py, fixed there (the explicit tests at the end hold
# the minimal inputs):
# F1 a flipped bit in a chunk index (summary) dropped that chunk silently, although the
#    statistics record the real message count;
# F2 a message log time >= 2**63 in a file without chunk CRCs raised OverflowError, not BagError;
# F3 a damaged record length in a file without chunk CRCs lost messages silently (fewer than
#    the statistics record says).
# F5 a flipped bit in a Channel record of the summary renamed the topic silently ('/clock'
#    became '.clock'), although the footer holds the summary's CRC (now checked).


@pytest.mark.parametrize('name', ['ours', 'rosbags'])
@settings(max_examples=150)
@given(change=damage())
def test_damaged_file_gives_a_result_or_a_bag_error_never_another_exception(
    bags: dict[str, tuple[bytes, Path]], name: str, change: Callable[[bytes], bytes]
) -> None:
    read_damaged(bags, name, change)


@settings(max_examples=150)
@given(change=damage())
def test_damaged_file_with_crcs_gives_exactly_the_written_messages_or_a_bag_error(
    bags: dict[str, tuple[bytes, Path]], change: Callable[[bytes], bytes]
) -> None:
    """Our writer puts a CRC on every chunk and on the summary: no damage can go unnoticed."""
    contents = read_damaged(bags, 'ours', change)
    if contents is not None:
        assert_is_what_was_written(contents)


@settings(max_examples=150)
@given(change=damage())
def test_damaged_file_without_crcs_gives_every_message_or_a_bag_error(
    bags: dict[str, tuple[bytes, Path]], change: Callable[[bytes], bytes]
) -> None:
    """rosbags writes no CRCs: a changed payload cannot be noticed, a lost message can."""
    contents = read_damaged(bags, 'rosbags', change)
    if contents is not None:
        assert {t: contents[t].count for t in contents.topics} == {'/y': N, '/clock': N}


def _top_level_records(data: bytes) -> list[int]:
    """Offsets of the records between the magics (stops at anything that does not parse)."""
    import struct

    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        out.append(pos)
        pos += 9 + struct.unpack_from('<Q', data, pos + 1)[0]
    return out


# -- the minimal failing inputs, exactly -----------------------------------------------------


def _summary_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the summary section's records, from the footer."""
    import struct

    footer = len(data) - 8 - 29
    summary_start, summary_offset_start = struct.unpack_from('<QQ', data, footer + 9)
    end = summary_offset_start or footer
    out, pos = [], summary_start
    while pos < end:
        op, length = struct.unpack_from('<BQ', data, pos)
        out.append((pos, op, length))
        pos += 9 + length
    return out


def _first_chunk_message_log_time(data: bytes) -> int:
    """Offset of the log time of the first message record in the first chunk (uncompressed)."""
    import struct

    pos = 8
    while True:
        op, length = struct.unpack_from('<BQ', data, pos)
        if op == 0x06:
            name_length = struct.unpack_from('<I', data, pos + 9 + 28)[0]
            records = pos + 9 + 32 + name_length + 8
            while data[records] != 0x05:
                records += 9 + struct.unpack_from('<Q', data, records + 1)[0]
            return records + 9 + 2 + 4
        pos += 9 + length


def test_f1_chunk_index_opcode_zeroed_is_not_a_silent_loss(
    bags: dict[str, tuple[bytes, Path]],
) -> None:
    data, target = bags['ours']
    first = next(pos for pos, op, _ in _summary_records(data) if op == 0x08)
    target.write_bytes(data[:first] + b'\x00' + data[first + 1 :])
    try:
        contents = read_within_limit(target)
    except BagError:
        return
    assert_is_what_was_written(contents)  # was: 108 of 120 messages, no error


def test_f2_log_time_beyond_int64_gives_a_bag_error(bags: dict[str, tuple[bytes, Path]]) -> None:
    data, target = bags['rosbags']
    at = _first_chunk_message_log_time(data) + 7  # most significant byte of the log time
    target.write_bytes(data[:at] + b'\x80' + data[at + 1 :])
    with pytest.raises(BagError):
        read_within_limit(target)  # was: OverflowError from reader._flatten


def test_f3_damaged_record_length_is_not_a_silent_loss(
    bags: dict[str, tuple[bytes, Path]],
) -> None:
    data, target = bags['rosbags']
    at = _first_chunk_message_log_time(data) - 2 - 4 - 8 + 40 * 43  # 41st record's length
    target.write_bytes(data[:at] + bytes([data[at] ^ 1]) + data[at + 1 :])
    try:
        contents = read_within_limit(target)
    except BagError:
        return
    # was: fewer messages than the statistics record (and the writer) say, no error
    assert {t: contents[t].count for t in contents.topics} == {'/y': N, '/clock': N}


def test_f5_a_damaged_channel_record_in_the_summary_is_not_a_silent_rename(
    bags: dict[str, tuple[bytes, Path]],
) -> None:
    data, target = bags['ours']
    channel = next(pos for pos, op, _ in _summary_records(data) if op == 0x04)
    at = data.index(b'/clock', channel)  # a topic name of the summary's channel records
    if at > data.index(b'/y', channel):
        at = data.index(b'/y', channel)
    target.write_bytes(data[:at] + bytes([data[at] ^ 1]) + data[at + 1 :])
    try:
        contents = read_within_limit(target)
    except BagError:
        return
    assert_is_what_was_written(contents)  # today: a topic named '.clock' or '.y', no error
