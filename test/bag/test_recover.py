"""recover(): a bag whose writer was SIGKILLed becomes a finished bag with every complete chunk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from bag_samples import Y_TOPIC, write_sample_bag, write_values, y_value

from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.bag.recover import recover

REPO = Path(__file__).resolve().parents[2]
PER_CHUNK = 18_290  # ceil(786432 / 43): 43-byte records of 12-byte Float64 payloads
CHUNKS = 5
WRITTEN = CHUNKS * PER_CHUNK + 1234  # the last 1234 sit in the open chunk when killed

CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[2])
    from ude_piezo_control.bag.cdr import typestore
    from ude_piezo_control.bag.writer import BagWriter
    writer = BagWriter(sys.argv[1], flush_interval_s=None)  # chunks by size only
    writer.add_topic('/plant/y', 'std_msgs/msg/Float64')
    writer.add_topic('/idle', 'std_msgs/msg/Float64')
    writer.write_run_info({'sample_period_s': 1e-4}, '0.1.0')
    store, float64 = typestore(), 'std_msgs/msg/Float64'
    for i in range(int(sys.argv[3])):
        y = bytes(store.serialize_cdr(store.types[float64](data=float(i)), float64))
        writer.write('/plant/y', y, 1_000 + 100 * i, 900 + 100 * i)
    writer.checkpoint()
    print('written', flush=True)
    sys.stdin.read()  # block until killed; the writer is never closed
""")


@pytest.fixture
def killed_bag(tmp_path: Path) -> Path:
    directory = tmp_path / 'killed'
    child = subprocess.Popen(
        [sys.executable, '-c', CHILD, str(directory), str(REPO), str(WRITTEN)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == 'written'
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=30)
    return directory


def test_killed_writer_leaves_an_unreadable_file(killed_bag: Path) -> None:
    from rosbags.highlevel import AnyReader

    assert not (killed_bag / 'metadata.yaml').exists()
    with pytest.raises(BagError, match='killed_0.mcap.*recover'):
        read_bag(killed_bag / 'killed_0.mcap')
    with pytest.raises(Exception):  # noqa: B017 - any refusal of rosbags' reader will do
        with AnyReader([killed_bag / 'killed_0.mcap']) as reader:
            list(reader.messages())


def test_recover_gets_every_complete_chunk(killed_bag: Path) -> None:
    from rosbags.highlevel import AnyReader

    original = (killed_bag / 'killed_0.mcap').read_bytes()
    report = recover(killed_bag)
    n = CHUNKS * PER_CHUNK
    assert report.rewritten and not report.had_footer
    assert report.recovered == {'/plant/y': n, '/idle': 0}
    assert report.chunks_recovered == CHUNKS and report.chunks_damaged == 0
    assert report.expected == {'/plant/y': WRITTEN, '/idle': 0}
    assert report.lost_at_least == {'/plant/y': WRITTEN - n, '/idle': 0}
    assert report.unreadable_tail_bytes == 0  # chunks go out whole: the open one never did
    assert report.file_size == len(original) == report.readable_bytes
    assert report.metadata_records == ['ude_piezo_control.parameters', 'ude_piezo_control.version']
    # the damaged original is kept byte for byte
    assert report.source == killed_bag / 'killed_0.mcap.damaged'
    assert report.source.read_bytes() == original
    assert (killed_bag / 'killed_0.mcap.damaged.progress.json').exists()

    bag = read_bag(killed_bag)
    y = bag[Y_TOPIC]
    assert np.array_equal(y.values, np.arange(n, dtype=float))  # type: ignore[arg-type]
    assert np.array_equal(y.log_time_ns, 1_000 + 100 * np.arange(n))
    assert np.array_equal(y.publish_time_ns, 900 + 100 * np.arange(n))
    assert bag.parameters == {'sample_period_s': 1e-4}
    assert bag.package_version == '0.1.0'
    with AnyReader([killed_bag]) as reader:
        values = [
            reader.deserialize(raw, c.msgtype).data
            for c, _, raw in reader.messages(connections=reader.connections)
        ]
    assert values == [float(i) for i in range(n)]
    assert 'recovered' in report.summary() and str(n) in report.summary()


def test_recovering_a_finished_bag_does_nothing(tmp_path: Path) -> None:
    bag = write_sample_bag(tmp_path / 'run', n=10)
    before = (bag / 'run_0.mcap').read_bytes()
    report = recover(bag)
    assert not report.rewritten and report.had_footer
    assert (bag / 'run_0.mcap').read_bytes() == before
    assert sorted(p.name for p in bag.iterdir()) == ['metadata.yaml', 'run_0.mcap']


def test_tail_cut_inside_a_chunk_is_reported(tmp_path: Path) -> None:
    from ude_piezo_control.bag.writer import BagWriter

    n = 3 * PER_CHUNK + 10
    with BagWriter(tmp_path / 'cut', progress_interval_s=None, flush_interval_s=None) as w:
        w.add_topic('/y', 'std_msgs/msg/Float64')
        write_values(w, '/y', np.arange(n, dtype=float), np.arange(n) * 10)
    from mcap.reader import make_reader

    mcap = tmp_path / 'cut' / 'cut_0.mcap'
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    third = summary.chunk_indexes[2].chunk_start_offset
    cut = third + 1000  # a SIGKILL in the middle of writing the third chunk
    mcap.write_bytes(mcap.read_bytes()[:cut])
    (tmp_path / 'cut' / 'metadata.yaml').unlink()
    report = recover(mcap)
    assert report.recovered == {'/y': 2 * PER_CHUNK}
    assert report.readable_bytes == third
    assert report.unreadable_tail_bytes == 1000
    assert report.expected is None and report.lost_at_least is None
    back = read_bag(tmp_path / 'cut')['/y']
    assert np.array_equal(back.values, np.arange(2 * PER_CHUNK, dtype=float))  # type: ignore


def test_recover_missing_or_foreign(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='absent'):
        recover(tmp_path / 'absent')
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'\x00' * 100)
    with pytest.raises(BagError, match='junk.mcap.*not an MCAP'):
        recover(junk)


@pytest.mark.parametrize('damage', ['flip', 'zero'])
def test_finished_file_with_a_corrupt_chunk_is_salvaged(tmp_path: Path, damage: str) -> None:
    from mcap.reader import make_reader

    from ude_piezo_control.bag.writer import BagWriter

    n = 4 * PER_CHUNK
    with BagWriter(tmp_path / 'bad', progress_interval_s=None, flush_interval_s=None) as w:
        w.add_topic('/y', 'std_msgs/msg/Float64')
        write_values(w, '/y', np.arange(n, dtype=float), np.arange(n) * 10)
    mcap = tmp_path / 'bad' / 'bad_0.mcap'
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 4
    second = summary.chunk_indexes[1]
    raw = bytearray(mcap.read_bytes())
    middle = second.chunk_start_offset + second.chunk_length // 2
    if damage == 'flip':
        raw[middle] ^= 0x10
    else:
        raw[middle : middle + 64] = bytes(64)
    mcap.write_bytes(bytes(raw))
    with pytest.raises(BagError, match='bag recover'):
        read_bag(tmp_path / 'bad')
    report = recover(tmp_path / 'bad')
    assert report.rewritten and report.had_footer
    assert report.chunks_damaged == 1 and report.chunks_recovered == 3
    assert report.recovered == {'/y': 3 * PER_CHUNK}
    assert report.expected == {'/y': n} and report.expected_source == 'statistics'
    assert report.lost_at_least == {'/y': PER_CHUNK}
    text = report.summary()
    assert "file's statistics listed" in text and 'chunk(s) failed their CRC' in text
    back = read_bag(tmp_path / 'bad')['/y']
    want = np.concatenate((np.arange(PER_CHUNK), np.arange(2 * PER_CHUNK, n))).astype(float)
    assert np.array_equal(back.values, want)  # type: ignore[arg-type]
    assert (tmp_path / 'bad' / 'bad_0.mcap.damaged').read_bytes() == bytes(raw)


def test_run_info_survives_a_kill_before_the_first_chunk(tmp_path: Path) -> None:
    """The run info is a metadata record written when the bag opens; messages (and, in
    mcap's layout, the channels) of the open chunk are lost."""
    directory = tmp_path / 'early'
    child = subprocess.Popen(
        [sys.executable, '-c', CHILD, str(directory), str(REPO), '10'],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == 'written'
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=30)
    report = recover(directory)
    assert report.rewritten and report.recovered == {} and report.chunks_recovered == 0
    assert report.expected == {'/plant/y': 10, '/idle': 0}  # from the progress file
    assert '/plant/y: 0 recovered, writer had recorded 10, lost >= 10' in report.summary()
    bag = read_bag(directory)
    assert bag.parameters == {'sample_period_s': 1e-4} and bag.package_version == '0.1.0'
    assert bag.message_count == 0


def test_a_finished_file_whose_summary_fails_its_crc_is_rewritten(tmp_path: Path) -> None:
    """read_bag refuses a file whose summary section fails its CRC and says to run recover;
    recover must then rewrite it (its chunks are whole), not call it finished and do nothing.
    The footer is located by hand from the MCAP spec: magic (8) at the end, before it the
    footer record (opcode 1, length 8, summary_start 8, summary_offset_start 8, crc 4)."""
    import struct

    bag = write_sample_bag(tmp_path / 'run', n=5000)
    mcap = bag / 'run_0.mcap'
    data = bytearray(mcap.read_bytes())
    (summary_start,) = struct.unpack_from('<Q', data, len(data) - 8 - 29 + 9)
    data[summary_start + 30] ^= 0xFF  # inside the summary's first record
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match='summary section fails its CRC.*bag recover'):
        read_bag(bag)
    report = recover(bag)
    assert report.rewritten and report.chunks_damaged == 0
    back = read_bag(bag)
    assert back.message_count == 3 * 5000
    y = back[Y_TOPIC]
    assert y.values is not None
    assert y.values.tolist() == [y_value(i) for i in range(5000)]
