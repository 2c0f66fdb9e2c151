"""read_bag (numpy parsing in bag/fastread.py) gives exactly what mcap's own reader gives.

Every bag here is read by `read_bag` and by a reference built on the ``mcap`` package alone
(``make_reader(f).iter_messages(log_time_order=False)``, each topic stably sorted by log time,
payloads decoded with ``struct``), and the two are compared field by field (values bit for bit,
dtypes, times, order, payloads, metadata).  Where mcap fails on a damaged file, `read_bag` must
raise a `BagError` naming the file; the progress calls are checked against their documented
pattern (every multiple of 16384, then the total).

Timing is not asserted.  ``UDE_PIEZO_BIG_BAG=1`` adds a check on a bag of ``ude-piezo
experiment`` size (1e6 samples x 7 topics) that prints both read times.
"""

from __future__ import annotations

import os
import shutil
import struct
import time
import zlib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from bag_samples import (
    CLOCK_TOPIC,
    U_TOPIC,
    Y_TOPIC,
    clock_cdr,
    float64_cdr,
    qos,
    write_sample_bag,
    write_values,
)

from ude_piezo_control.bag.cdr import CDR_LE_HEADER
from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.reader import BagContents, read_bag, resolve_bag_files
from ude_piezo_control.bag.writer import BagWriter, write_metadata_yaml

BLOB_TYPE = 'test_msgs/msg/Blob'


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def mcap_reference(
    path: Path, topics: list[str] | None = None, keep_payloads: bool = False
) -> dict[str, Any]:
    """Per topic: log times, publish times, values (None for other types), payloads (None when
    decoded and not kept), read with mcap's reader (chunk CRCs checked) and decoded with struct;
    raises on errors, and when a channel's message count is not the statistics record's."""
    from mcap.reader import make_reader

    files = resolve_bag_files(path)[0]
    got: dict[str, list[tuple[int, int, bytes]]] = {}
    types: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    for file in files:
        with open(file, 'rb') as f:
            mcap = make_reader(f, validate_crcs=True)
            summary = mcap.get_summary()
            assert summary is not None
            for channel in summary.channels.values():
                if topics is None or channel.topic in topics:
                    got.setdefault(channel.topic, [])
                    types[channel.topic] = summary.schemas[channel.schema_id].name
            counts = dict.fromkeys(summary.channels, 0)
            for _schema, channel, message in mcap.iter_messages(log_time_order=False):
                counts[channel.id] += 1
                if channel.topic in got:
                    got[channel.topic].append(
                        (message.log_time, message.publish_time, message.data)
                    )
            if summary.statistics is not None:
                listed = summary.statistics.channel_message_counts
                assert all(counts[c] == n for c, n in listed.items()), (counts, listed)
            for record in mcap.iter_metadata():
                metadata[record.name] = dict(record.metadata)
    out = {}
    for topic, rows in got.items():
        rows.sort(key=lambda r: r[0])  # stable: same-time messages keep their file order
        values = None
        data = [bytes(r[2]) for r in rows]
        if types[topic] in ('std_msgs/msg/Float64', 'rosgraph_msgs/msg/Clock'):
            assert all(d[:4] == CDR_LE_HEADER for d in data), 'not little-endian CDR'
        if types[topic] == 'std_msgs/msg/Float64':
            values = np.array([struct.unpack_from('<d', d, 4)[0] for d in data], np.float64)
        elif types[topic] == 'rosgraph_msgs/msg/Clock':
            pairs = [struct.unpack_from('<iI', d, 4) for d in data]
            values = np.array([sec * 1_000_000_000 + ns for sec, ns in pairs], np.int64)
        payloads = data if keep_payloads or values is None else None
        out[topic] = ([r[0] for r in rows], [r[1] for r in rows], values, payloads)
    out['@metadata'] = metadata
    return out


def compare(
    path: Path, reference: Path | None = None, refuse: bool = False, **kwargs: Any
) -> BagContents | BagError:
    """read_bag against `mcap_reference` of ``reference`` (default ``path``): the same result,
    or a BagError where mcap fails (or, with ``refuse``, where read_bag refuses by design)."""
    calls: list[tuple[int, int]] = []
    try:
        ours: BagContents | BagError = read_bag(
            path, progress=lambda n, t: calls.append((n, t)), **kwargs
        )
    except BagError as exc:
        ours = exc
    try:
        expected = mcap_reference(reference or path, **kwargs)
    except (NameError, TypeError, AttributeError):
        raise  # a mistake in the reference itself
    except Exception as exc:  # noqa: BLE001 - whatever mcap (or the decoding) refuses
        assert isinstance(ours, BagError), f'read_bag read what mcap refuses ({exc!r})'
        assert str(ours).startswith(str(ours.path)) and ours.path.suffix == '.mcap'
        return ours
    if refuse:
        assert isinstance(ours, BagError) and str(ours).startswith(str(ours.path)), ours
        return ours
    assert not isinstance(ours, BagError), f'read_bag refused what mcap reads: {ours}'
    assert ours.metadata == expected.pop('@metadata')
    assert sorted(ours.topics) == sorted(expected)
    for name, (log, pub, values, payloads) in expected.items():
        a = ours[name]
        for x, y in ((a.log_time_ns, log), (a.publish_time_ns, pub)):
            assert x.dtype == np.int64 and x.tolist() == y, name
        if values is None:
            assert a.values is None, name
        else:
            assert a.values is not None and a.values.dtype == values.dtype, name
            assert a.values.tobytes() == values.tobytes(), name
        if payloads is None:
            assert a.payloads is None, name
        else:
            assert a.payloads is not None and all(type(p) is bytes for p in a.payloads)
            assert a.payloads == payloads, name
    steps = [n for n, _ in calls[:-1]]
    assert steps == list(range(16384, ours.message_count + 1, 16384)), steps
    assert calls[-1][0] == ours.message_count <= calls[-1][1]
    return ours


def chunk_offsets(mcap: Path) -> list[tuple[int, int]]:
    """(start, length) of every chunk, from the summary."""
    from mcap.reader import make_reader

    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def records_start(data: bytes | bytearray, chunk: int) -> int:
    """Offset of the first record inside an uncompressed chunk."""
    name_length = struct.unpack_from('<I', data, chunk + 9 + 28)[0]
    return chunk + 9 + 32 + name_length + 8


def first_message(data: bytes | bytearray, chunk: int) -> int:
    """Offset of the first message record in an uncompressed chunk (the first chunk starts
    with the schema and channel records)."""
    pos = records_start(data, chunk)
    while data[pos] != 0x05:
        pos += 9 + struct.unpack_from('<Q', data, pos + 1)[0]
    return pos


def patch_chunk(
    mcap: Path, edit: Callable[[bytearray, int], None], zero_crc: bool, chunk_number: int = 0
) -> None:
    """Apply ``edit(data, first_message_offset)`` inside a chunk; its CRC zeroed or kept."""
    data = bytearray(mcap.read_bytes())
    chunk = chunk_offsets(mcap)[chunk_number][0]
    edit(data, first_message(data, chunk))
    if zero_crc:
        struct.pack_into('<I', data, chunk + 9 + 24, 0)
    mcap.write_bytes(bytes(data))


# --------------------------------------------------------------------------------------------
# (a) our writer
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize('compression', [None, 'zstd'])
@pytest.mark.parametrize('keep_payloads', [False, True])
def test_our_bag(
    tmp_path: Path,
    compression: str | None,
    keep_payloads: bool,
) -> None:
    # 20000 samples x 3 topics: several chunks, several progress calls
    bag = write_sample_bag(tmp_path / 'run', n=20_000, compression=compression)
    for target in (bag, bag / 'run_0.mcap'):
        got = compare(target, keep_payloads=keep_payloads)
        assert isinstance(got, BagContents) and got.message_count == 60_000
    compare(bag, topics=[U_TOPIC, CLOCK_TOPIC], keep_payloads=keep_payloads)


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_small_chunks_and_batch_writes(
    tmp_path: Path,
    compression: str | None,
) -> None:
    n = 5000
    with BagWriter(tmp_path / 'b', chunk_size=1000, compression=compression) as w:
        w.add_topic('/a', 'std_msgs/msg/Float64')
        w.add_topic('/b', 'std_msgs/msg/Float64')
        w.add_topic('/empty', 'std_msgs/msg/Float64')
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        t = np.arange(n) * 10
        write_values(w, '/a', np.sin(np.arange(n)), t)
        write_values(w, '/b', -np.arange(n, dtype=float), t + 3, t)
        for k in range(0, n, 7):
            w.write('/clock', clock_cdr(int(t[k])), int(t[k]))
    got = compare(tmp_path / 'b', keep_payloads=True)
    assert isinstance(got, BagContents)
    assert got['/empty'].count == 0 and got['/a'].count == n


def test_out_of_order_times_are_sorted_the_same(tmp_path: Path) -> None:
    times = [50, 10, 40, 20, 30, 20, 10, 60]
    with BagWriter(tmp_path / 'o', chunk_size=100) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for i, t in enumerate(times):
            bag.write('/y', float64_cdr(float(i)), t, 1000 - i)
    got = compare(tmp_path / 'o', keep_payloads=True)
    assert isinstance(got, BagContents)
    assert got['/y'].log_time_ns.tolist() == sorted(times)


def test_mixed_payload_sizes(tmp_path: Path) -> None:
    """16-byte clocks between 12-byte Float64s (a period of 2 records), then irregular blobs."""
    rng = np.random.default_rng(5)
    with BagWriter(tmp_path / 'm', chunk_size=4096) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        w.add_topic('/y', 'std_msgs/msg/Float64')
        w.add_topic('/blob', BLOB_TYPE, definition='uint8[] data', type_description_hash='')
        w.add_topic('/z', 'std_msgs/msg/Float64')
        for k in range(3000):
            t = 1000 * k
            w.write('/clock', clock_cdr(t) + b'\0\0\0\0', t)
            w.write('/y', float64_cdr(k * 0.25), t)
            if k < 1000:  # a period of 3 records: 16 + 12 + 12 byte payloads
                w.write('/z', float64_cdr(k), t + 1)
                continue
            if k % 5 == 0:
                w.write('/blob', CDR_LE_HEADER + rng.bytes(int(rng.integers(0, 40))), t)
            if k % 3 == 0:  # /z in some samples only: the pattern breaks up
                w.write('/z', float64_cdr(-k), t + 1)
    got = compare(tmp_path / 'm')
    assert isinstance(got, BagContents)
    assert got['/blob'].values is None and got['/blob'].payloads is not None
    assert np.array_equal(got['/clock'].values, np.arange(3000) * 1000)  # type: ignore[arg-type]
    compare(tmp_path / 'm', keep_payloads=True, topics=['/blob', '/z'])


def test_bad_cdr_payload_gives_the_same_error(tmp_path: Path) -> None:
    for name, payload in (
        ('short', b'\x00\x01\x00\x00\x01'),
        ('big-endian', b'\x00\x00\x00\x00' + 8 * b'\x01'),
    ):
        with BagWriter(tmp_path / name) as w:
            w.add_topic('/y', 'std_msgs/msg/Float64')
            w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
            for k in range(100):
                w.write('/y', payload if k == 57 else float64_cdr(k), k)
                w.write('/clock', payload if k == 58 else clock_cdr(k), k)
        got = compare(tmp_path / name)
        assert isinstance(got, BagError) and 'topic /y' in str(got)
        got = compare(tmp_path / name, topics=['/clock'])
        assert isinstance(got, BagError) and 'topic /clock' in str(got)


def test_multi_file_bag(tmp_path: Path) -> None:
    """Two files; the second has two channels of one topic."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    d = tmp_path / 'multi'
    n = 20_000
    with BagWriter(d, file_name='multi_0.mcap', write_metadata_yaml=False) as w:
        w.add_topic('/y', 'std_msgs/msg/Float64')
        write_values(w, '/y', np.arange(n, dtype=float), np.arange(n) * 10)
    info = dict(w.bag_information())
    with open(d / 'multi_1.mcap', 'wb') as f:
        mw = McapWriter(f, compression=CompressionType.ZSTD)
        mw.start('ros2', 'test')
        schema = mw.register_schema('std_msgs/msg/Float64', 'ros2msg', b'float64 data\n')
        chans = [mw.register_channel('/y', 'cdr', schema) for _ in range(2)]
        for k in range(n):
            mw.add_message(
                chans[k % 2],
                log_time=10 * (n + k),
                publish_time=0,
                data=float64_cdr(n + k),
                sequence=k,
            )
        mw.finish()
    info['relative_file_paths'] = ['multi_0.mcap', 'multi_1.mcap']
    info['message_count'] = 2 * n
    write_metadata_yaml(d, info)
    got = compare(d, keep_payloads=True)
    assert isinstance(got, BagContents)
    assert np.array_equal(got['/y'].values, np.arange(2 * n, dtype=float))  # type: ignore


# --------------------------------------------------------------------------------------------
# (b) other writers
# --------------------------------------------------------------------------------------------
def test_rosbags_writer(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    path = tmp_path / 'rb'
    n = 30_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        y = writer.add_connection('/y', 'std_msgs/msg/Float64', typestore=store)
        u = writer.add_connection('/u', 'std_msgs/msg/Float64', typestore=store)
        for i in range(n):
            writer.write(
                y, 1000 + 10 * i, store.serialize_cdr(float64(data=0.5 * i - 3.0), y.msgtype)
            )
            if i % 3 == 0:
                writer.write(u, 1001 + 10 * i, store.serialize_cdr(float64(data=-i), u.msgtype))
    for target in (path, next(path.glob('*.mcap'))):
        got = compare(target)
        assert isinstance(got, BagContents)
        assert got['/y'].values.tolist() == [0.5 * i - 3.0 for i in range(n)]  # type: ignore
    compare(path, keep_payloads=True, topics=['/u'])


@pytest.mark.parametrize('compression', ['NONE', 'ZSTD'])
def test_mcap_package_writer(
    tmp_path: Path,
    compression: str,
) -> None:
    """mcap's own writer puts schema and channel records inside the chunks."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    path = tmp_path / 'plain.mcap'
    with open(path, 'wb') as f:
        mw = McapWriter(f, compression=getattr(CompressionType, compression), chunk_size=2000)
        mw.start('ros2', 'test')
        schema = mw.register_schema('std_msgs/msg/Float64', 'ros2msg', b'float64 data\n')
        a = mw.register_channel('/a', 'cdr', schema)
        for k in range(500):
            mw.add_message(a, log_time=k, publish_time=k, data=float64_cdr(k), sequence=k)
            if k == 250:  # a new channel in the middle of a chunk
                b = mw.register_channel('/b', 'cdr', schema, metadata={'x': 'y'})
            if k > 250:
                mw.add_message(b, log_time=k, publish_time=k, data=float64_cdr(-k), sequence=k)
        mw.add_metadata('extra', {'k': 'v'})
        mw.finish()
    got = compare(path, keep_payloads=True)
    assert isinstance(got, BagContents) and got.metadata['extra'] == {'k': 'v'}


def test_channel_ids_above_255(tmp_path: Path) -> None:
    """Channel ids are uint16: a file with 300 channels, messages on ids 1, 256, 258 and 300,
    interleaved and alone, read as mcap reads them (a wrong high byte moves a message to
    another listed topic)."""
    from mcap.writer import Writer as McapWriter

    path = tmp_path / 'many.mcap'
    with open(path, 'wb') as f:
        mw = McapWriter(f, chunk_size=4000)
        mw.start('ros2', 'test')
        schema = mw.register_schema('std_msgs/msg/Float64', 'ros2msg', b'float64 data\n')
        ids = [mw.register_channel(f'/t{i}', 'cdr', schema) for i in range(300)]
        used = [ids[0], ids[255], ids[257], ids[299]]
        assert used == [1, 256, 258, 300]
        for k in range(400):
            for j, c in enumerate(used if k < 300 else used[3:]):
                mw.add_message(c, log_time=k, publish_time=k, data=float64_cdr(k + j / 8))
        mw.finish()
    got = compare(path)
    assert isinstance(got, BagContents) and got['/t299'].count == 400


# --------------------------------------------------------------------------------------------
# (c) recovered bag
# --------------------------------------------------------------------------------------------
def test_recovered_bag(tmp_path: Path) -> None:
    from ude_piezo_control.bag.recover import recover

    bag = write_sample_bag(tmp_path / 'run', n=30_000)
    mcap = bag / 'run_0.mcap'
    chunks = chunk_offsets(mcap)
    assert len(chunks) >= 4
    mcap.write_bytes(mcap.read_bytes()[: chunks[3][0] + 500])  # killed inside the 4th chunk
    (bag / 'metadata.yaml').unlink()
    report = recover(bag)
    assert report.rewritten and report.chunks_recovered == 3
    got = compare(bag, keep_payloads=True)
    assert isinstance(got, BagContents) and got.message_count == report.total_recovered
    assert got[Y_TOPIC].count > 0


# --------------------------------------------------------------------------------------------
# (d) damaged files
# --------------------------------------------------------------------------------------------
def test_truncated_and_not_mcap(tmp_path: Path) -> None:
    bag = write_sample_bag(tmp_path / 'run', n=20_000)
    mcap = bag / 'run_0.mcap'
    data = mcap.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, 30):
        mcap.write_bytes(data[:cut])
        for target in (bag, mcap):
            got = compare(target)
            assert isinstance(got, BagError) and got.path == mcap and 'run_0.mcap' in str(got)
    mcap.write_bytes(b'not an mcap file at all' * 10)
    got = compare(mcap)
    assert isinstance(got, BagError) and 'bad magic' in str(got)


def test_crc_mismatch_falls_back_and_fails_alike(tmp_path: Path) -> None:
    bag = write_sample_bag(tmp_path / 'run', n=20_000)
    mcap = bag / 'run_0.mcap'

    def flip(data: bytearray, first: int) -> None:
        for k in range(first + 200, first + 260):
            data[k] ^= 0xFF

    patch_chunk(mcap, flip, zero_crc=False)
    got = compare(mcap)
    assert isinstance(got, BagError) and str(got).startswith(f'{mcap}: corrupt MCAP data')


@pytest.mark.parametrize('chunk_number', [0, 2], ids=['chunk0', 'chunk2'])
def test_crc_mismatch_in_a_later_chunk(
    tmp_path: Path,
    chunk_number: int,
) -> None:
    bag = write_sample_bag(tmp_path / 'run', n=20_000, compression='zstd')
    mcap = bag / 'run_0.mcap'
    data = bytearray(mcap.read_bytes())
    start, _ = chunk_offsets(mcap)[chunk_number]
    data[start + 9 + 24] ^= 0x01  # the stored CRC of the uncompressed records
    mcap.write_bytes(bytes(data))
    got = compare(mcap)
    assert isinstance(got, BagError) and 'CRC' in str(got)


def test_unknown_compression(tmp_path: Path) -> None:
    bag = write_sample_bag(tmp_path / 'run', n=20_000, compression='zstd')
    mcap = bag / 'run_0.mcap'
    data = bytearray(mcap.read_bytes())
    start, _ = chunk_offsets(mcap)[1]
    at = start + 9 + 32
    assert data[at : at + 4] == b'zstd'
    data[at : at + 4] = b'xxxx'
    mcap.write_bytes(bytes(data))
    compare(mcap)


def _set_length(value: int, record: int) -> Callable[[bytearray, int], None]:
    def edit(data: bytearray, first: int) -> None:
        struct.pack_into('<Q', data, first + 43 * record + 1, value)

    return edit


def _set_opcode(value: int, record: int) -> Callable[[bytearray, int], None]:
    def edit(data: bytearray, first: int) -> None:
        data[first + 43 * record] = value

    return edit


def _set_channel(value: int, record: int) -> Callable[[bytearray, int], None]:
    def edit(data: bytearray, first: int) -> None:
        struct.pack_into('<H', data, first + 43 * record + 9, value)

    return edit


def _set_log_time(value: int, record: int) -> Callable[[bytearray, int], None]:
    def edit(data: bytearray, first: int) -> None:
        struct.pack_into('<Q', data, first + 43 * record + 15, value)

    return edit


@pytest.mark.parametrize(
    'edit, refuse',
    [
        (_set_length(2**62, 100), False),  # a record running past its chunk
        (_set_length(10, 100), False),  # a message shorter than its fixed fields
        (_set_length(34 + 43, 100), False),  # two records read as one message
        (_set_opcode(0x99, 100), False),  # an unknown record: skipped by its length
        (_set_opcode(0x03, 100), False),  # a "schema" that does not parse to its length
        (_set_channel(77, 100), False),  # a channel the summary does not list
        (_set_channel(2, 100), False),  # a message moved to another topic
        (_set_log_time(2**63 + 5, 100), True),  # beyond int64: mcap reads it, we refuse
        (_set_log_time(5, 100), False),  # out of order: sorted
    ],
    ids=[
        'length-huge',
        'length-short',
        'length-merge',
        'opcode-unknown',
        'opcode-schema',
        'channel-unknown',
        'channel-other',
        'time-beyond-int64',
        'time-early',
    ],
)
@pytest.mark.parametrize('chunk_number', [0, 2], ids=['chunk0', 'chunk2'])
def test_damaged_records_without_crc(
    tmp_path: Path, edit: Callable[[bytearray, int], None], refuse: bool, chunk_number: int
) -> None:
    """With the chunk CRC zeroed (not checked), mcap reads whatever it finds; so must we (a
    time beyond int64 is refused: times are int64 arrays).  In chunk 2 progress has already
    been reported when the damage is met."""
    bag = write_sample_bag(tmp_path / 'run', n=20_000)
    mcap = bag / 'run_0.mcap'
    patch_chunk(mcap, edit, zero_crc=True, chunk_number=chunk_number)
    for keep in (False, True):
        compare(mcap, refuse=refuse, keep_payloads=keep)


def test_damage_in_the_first_column_of_a_longer_run(tmp_path: Path) -> None:
    """A run of two interleaved record sizes whose first column breaks while the second still
    matches further on: the run ends at the first break of any column, so the unknown record
    there is skipped, as mcap skips it, not read as a message (and the statistics, which count
    it, refuse the file for both readers)."""
    with BagWriter(tmp_path / 'p') as w:
        w.add_topic('/a', 'std_msgs/msg/Float64')
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for k in range(2000):
            w.write('/a', float64_cdr(float(k)), 1000 * k)
            w.write('/clock', clock_cdr(1000 * k) + b'\0\0\0\0', 1000 * k)  # 16 bytes
        for k in range(2000, 2100):  # /a alone: the second column breaks here, much later
            w.write('/a', float64_cdr(float(k)), 1000 * k)

    def edit(data: bytearray, first: int) -> None:
        data[first + (43 + 47) * 500] = 0x99  # the 501st /a record: unknown, same length

    mcap = tmp_path / 'p' / 'p_0.mcap'
    patch_chunk(mcap, edit, zero_crc=True)
    assert isinstance(compare(mcap), BagError)


def test_chunk_index_pointing_elsewhere(tmp_path: Path) -> None:
    """read_bag walks the records, not the summary's chunk indexes: a damaged index (mcap's
    reader fails on it) loses nothing, and the statistics still vouch for the counts."""
    bag = write_sample_bag(tmp_path / 'run', n=20_000)
    mcap = bag / 'run_0.mcap'
    shutil.copy(mcap, tmp_path / 'intact.mcap')
    data = bytearray(mcap.read_bytes())
    ((start, _length),) = chunk_offsets(mcap)[:1]
    # the chunk index records sit in the summary; find the first one by its start offset
    at = data.rfind(struct.pack('<Q', start))
    struct.pack_into('<Q', data, at, start + 1)
    # The footer's CRC covers the summary (the reader checks it): write the CRC the damaged
    # summary has, so that the index pointing elsewhere is what the readers meet.
    footer = len(data) - 8 - 29
    summary_start = struct.unpack_from('<Q', data, footer + 9)[0]
    struct.pack_into('<I', data, footer + 25, zlib.crc32(bytes(data[summary_start : footer + 25])))
    mcap.write_bytes(bytes(data))
    with pytest.raises(Exception):  # noqa: B017 - whatever mcap raises
        mcap_reference(mcap)
    got = compare(mcap, reference=tmp_path / 'intact.mcap')
    assert isinstance(got, BagContents) and got.message_count == 60_000


def test_progress_callback_error(tmp_path: Path) -> None:
    """What the progress callback raises ends the read unchanged (it is not a damaged file)."""
    bag = write_sample_bag(tmp_path / 'run', n=20_000)
    calls: list[int] = []

    def progress(n: int, total: int) -> None:
        calls.append(n)
        if n >= 32768:
            raise RuntimeError('stop')

    with pytest.raises(RuntimeError, match='stop'):
        read_bag(bag, progress=progress)
    assert calls == [16384, 32768]


def test_no_messages_at_all(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'e') as w:
        w.add_topic('/y', 'std_msgs/msg/Float64')
        w.write_run_info({'a': 1}, '0.1.0')
    got = compare(tmp_path / 'e', keep_payloads=True)
    assert isinstance(got, BagContents) and got['/y'].count == 0


def test_crc_is_checked_per_chunk(tmp_path: Path) -> None:
    """The CRC read_bag compares is the one the writer stored (a sanity check)."""
    bag = write_sample_bag(tmp_path / 'run', n=1000)
    data = (bag / 'run_0.mcap').read_bytes()
    start, length = chunk_offsets(bag / 'run_0.mcap')[0]
    first = records_start(data, start)
    crc = struct.unpack_from('<I', data, start + 9 + 24)[0]
    assert zlib.crc32(data[first : start + length]) == crc


# --------------------------------------------------------------------------------------------
# the experiment-sized bag (opt-in)
# --------------------------------------------------------------------------------------------
@pytest.mark.skipif(
    os.environ.get('UDE_PIEZO_BIG_BAG') != '1',
    reason='set UDE_PIEZO_BIG_BAG=1 for the 1e6-sample bag (about 1 minute)',
)
@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_experiment_sized_bag(
    tmp_path: Path,
    compression: str | None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from ude_piezo_control.analysis.runs import build_reference
    from ude_piezo_control.config import build_config
    from ude_piezo_control.core.simulate import simulate
    from ude_piezo_control.nodes.common import LOOP_QOS_DEPTH
    from ude_piezo_control.nodes.recorder_node import DEFAULT_TOPICS

    n = 1_000_000
    cfg = build_config('default', [], [], None)
    result = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=n)
    period = round(cfg.sample_period_s * 1e9)
    times = np.arange(n, dtype=np.int64) * period
    fields = {
        '/displacement': 'measurement_m',
        '/reference': 'reference_m',
        '/voltage': 'command_v',
        '/ude_controller/reference_model': 'reference_model_m',
        '/ude_controller/tracking_error': 'tracking_error_m',
        '/ude_controller/disturbance_estimate': 'disturbance_estimate',
    }
    cols = []
    for topic, _type in DEFAULT_TOPICS:
        cols.append(
            (
                topic,
                [clock_cdr(int(t)) for t in times]
                if topic == '/clock'
                else [float64_cdr(v) for v in getattr(result, fields[topic]).tolist()],
            )
        )
    with BagWriter(tmp_path / 'exp', compression=compression) as w:
        for topic, type_name in DEFAULT_TOPICS:
            w.add_topic(topic, type_name, qos(LOOP_QOS_DEPTH))
        write = w.write
        for k, t in enumerate(times.tolist()):
            for topic, col in cols:
                write(topic, col[k], t, t)
    del cols
    t0 = time.perf_counter()
    got = read_bag(tmp_path / 'exp')
    ours_s = time.perf_counter() - t0
    assert got.message_count == 7 * n
    assert np.array_equal(got['/clock'].values, times)  # type: ignore[arg-type]
    for topic, name in fields.items():
        assert got[topic].values.tobytes() == getattr(result, name).tobytes()  # type: ignore
    t0 = time.perf_counter()
    expected = mcap_reference(tmp_path / 'exp')
    mcap_s = time.perf_counter() - t0
    for topic, (log, _pub, values, _payloads) in expected.items():
        if topic != '@metadata':
            assert got[topic].log_time_ns.tolist() == log
            assert got[topic].values.tobytes() == values.tobytes()  # type: ignore[union-attr]
    with capsys.disabled():
        print(
            f'\n[{compression or "uncompressed"}] read_bag of {7 * n} messages: '
            f'{ours_s:.2f} s, mcap reference {mcap_s:.2f} s, {mcap_s / ours_s:.1f}x'
        )
