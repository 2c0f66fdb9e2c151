"""Bags from BagWriter, read by rosbags, mcap and mcap-ros2 as rosbag2 bags.

Schema texts and type hashes are checked against the Jazzy share files the ROS wheels install
(``<prefix>/share/<pkg>/msg/<Name>.msg`` and the rosidl-generated ``.json`` with its RIHS01
hash), not against rosbags, which writes them.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from bag_samples import (
    CLOCK_TOPIC,
    PERIOD_NS,
    START_NS,
    U_TOPIC,
    Y_TOPIC,
    float64_cdr,
    qos,
    write_sample_bag,
    write_values,
    y_value,
)

from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.writer import BagWriter, qos_text

N = 1000
SHARE = Path(sys.prefix) / 'share'
TYPES = ['std_msgs/msg/Float64', 'rosgraph_msgs/msg/Clock', 'std_msgs/msg/UInt64']


def share_hash(type_name: str) -> str:
    """RIHS01 hash rosidl generated for the type (its .json next to the .msg)."""
    entries = json.loads((SHARE / f'{type_name}.json').read_text())['type_hashes']
    return next(e['hash_string'] for e in entries if e['type_name'] == type_name)


def share_definition(type_name: str) -> str:
    """The .msg file without comments and blank lines, dependencies as rosbag2 appends them."""

    def fields(name: str) -> list[str]:
        text = (SHARE / f'{name}.msg').read_text()
        lines = [re.sub(r'\s*#.*', '', line).strip() for line in text.splitlines()]
        return [line for line in lines if line]

    out = fields(type_name)
    for line in list(out):
        field_type = line.split()[0]
        if '/' in field_type:
            pkg, name = field_type.split('/')
            out += ['=' * 80, f'MSG: {pkg}/{name}', *fields(f'{pkg}/msg/{name}')]
    return '\n'.join(out) + '\n'


def test_share_definition_helper_knows_the_layout() -> None:
    assert share_definition('std_msgs/msg/Float64') == 'float64 data\n'
    assert share_definition('rosgraph_msgs/msg/Clock') == (
        'builtin_interfaces/Time clock\n' + '=' * 80 + '\nMSG: builtin_interfaces/Time\n'
        'int32 sec\nuint32 nanosec\n'
    )


@pytest.mark.parametrize('type_name', TYPES)
def test_schemas_and_hashes_are_jazzys(tmp_path: Path, type_name: str) -> None:
    from mcap.reader import make_reader

    with BagWriter(tmp_path / 't') as bag:
        bag.add_topic('/x', type_name.replace('/msg/', '/'))  # the short form is accepted
    with open(tmp_path / 't' / 't_0.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (channel,) = summary.channels.values()
    schema = summary.schemas[channel.schema_id]
    assert (schema.name, schema.encoding) == (type_name, 'ros2msg')
    assert schema.data.decode() == share_definition(type_name)
    assert channel.metadata['topic_type_hash'] == share_hash(type_name)


def test_unknown_type_needs_a_definition(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'u') as bag:
        with pytest.raises(ValueError, match="'no_such_msgs/msg/Thing' is not in rosbags"):
            bag.add_topic('/x', 'no_such_msgs/msg/Thing')
        with pytest.raises(ValueError, match='package/msg/Name'):
            bag.add_topic('/x', 'not a type')
        bag.add_topic('/x', 'no_such_msgs/msg/Thing', definition='int8 a\n')


def _rosbags_values(path: Path) -> dict[str, list[tuple[int, float]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, float]]] = {}
    with AnyReader([path]) as reader:
        for conn, timestamp, raw in reader.messages(connections=reader.connections):
            msg = reader.deserialize(raw, conn.msgtype)
            value = (
                msg.data
                if conn.msgtype == 'std_msgs/msg/Float64'
                else (msg.clock.sec * 10**9 + msg.clock.nanosec)
            )
            out.setdefault(conn.topic, []).append((timestamp, value))
    return out


@pytest.mark.parametrize('bare', [False, True], ids=['directory', 'bare-mcap'])
def test_rosbags_anyreader_reads_our_bag(sample_bag: Path, bare: bool) -> None:
    path = sample_bag / 'run_0.mcap' if bare else sample_bag
    got = _rosbags_values(path)
    assert sorted(got) == sorted([Y_TOPIC, U_TOPIC, CLOCK_TOPIC])
    assert [v for _, v in got[Y_TOPIC]] == [y_value(i) for i in range(N)]
    assert [t for t, _ in got[Y_TOPIC]] == [START_NS + i * PERIOD_NS for i in range(N)]
    assert [v for _, v in got[U_TOPIC]] == [-float(i) for i in range(N)]
    assert [t for t, _ in got[U_TOPIC]] == [START_NS + i * PERIOD_NS + 1 for i in range(N)]
    assert [v for _, v in got[CLOCK_TOPIC]] == [START_NS + i * PERIOD_NS for i in range(N)]


def test_rosbags_parses_metadata_yaml(sample_bag: Path) -> None:
    from rosbags.rosbag2 import Reader

    with Reader(sample_bag) as reader:
        assert reader.message_count == 3 * N
        assert reader.start_time == START_NS
        assert reader.duration == (N - 1) * PERIOD_NS + 1 + 1
        assert reader.ros_distro == 'jazzy'
        assert reader.storage.metadata.custom == {'ude_piezo_control.package_version': '0.1.0'}
        conns = {c.topic: c for c in reader.connections}
        assert conns[Y_TOPIC].msgcount == N
        assert conns[Y_TOPIC].digest == share_hash('std_msgs/msg/Float64')
        qos = conns[Y_TOPIC].ext.offered_qos_profiles[0]
        assert qos.depth == 10
        assert qos.reliability.name == 'RELIABLE'
        assert qos.deadline.sec == 9223372036 and qos.deadline.nsec == 854775807
        assert sum(1 for _ in reader.messages()) == 3 * N


def test_metadata_yaml_is_complete_and_matches_channels(sample_bag: Path) -> None:
    from mcap.reader import make_reader

    text = (sample_bag / 'metadata.yaml').read_text()
    info = yaml.safe_load(text)['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['run_0.mcap']
    assert info['message_count'] == 3 * N
    assert info['starting_time'] == {'nanoseconds_since_epoch': START_NS}
    assert info['duration'] == {'nanoseconds': (N - 1) * PERIOD_NS + 1}
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['ros_distro'] == 'jazzy'
    assert info['files'] == [
        {
            'path': 'run_0.mcap',
            'starting_time': {'nanoseconds_since_epoch': START_NS},
            'duration': {'nanoseconds': (N - 1) * PERIOD_NS + 1},
            'message_count': 3 * N,
        }
    ]
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {k: v['message_count'] for k, v in topics.items()} == {
        Y_TOPIC: N,
        U_TOPIC: N,
        CLOCK_TOPIC: N,
    }
    with open(sample_bag / 'run_0.mcap', 'rb') as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            meta = topics[channel.topic]['topic_metadata']
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == 'cdr'
            assert schema.encoding == 'ros2msg'
            assert schema.name == meta['type']
            assert schema.data.decode() == share_definition(meta['type'])
            # metadata.yaml v9 (Jazzy) holds the profiles as a list, the channel as YAML text
            assert (
                yaml.safe_load(channel.metadata['offered_qos_profiles'])
                == meta['offered_qos_profiles']
            )
            assert channel.metadata['topic_type_hash'] == meta['type_description_hash']
            assert meta['serialization_format'] == 'cdr'
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    inner = yaml.safe_load(records['rosbag2']['serialized_metadata'])
    assert inner == info
    assert json.loads(records['ude_piezo_control.parameters']['plant']) == {'gain_m_per_v': 1.5e-6}
    assert records['ude_piezo_control.version'] == {'package_version': '0.1.0'}


def test_mcap_ros2_reader_gets_our_values(sample_bag: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    got: dict[str, list[tuple[int, int, object]]] = {}
    for m in read_ros2_messages(str(sample_bag / 'run_0.mcap')):
        got.setdefault(m.channel.topic, []).append((m.log_time_ns, m.publish_time_ns, m.ros_msg))
    assert [msg.data for _, _, msg in got[Y_TOPIC]] == [y_value(i) for i in range(N)]
    t0 = START_NS
    assert [(lt, pt) for lt, pt, _ in got[Y_TOPIC][:2]] == [
        (t0, t0 - 7_000),
        (t0 + PERIOD_NS, t0 + PERIOD_NS - 7_000),
    ]
    clock = got[CLOCK_TOPIC][5][2]
    assert clock.clock.sec * 10**9 + clock.clock.nanosec == t0 + 5 * PERIOD_NS


def test_qos_string_is_rosbag2s_format() -> None:
    from rosbags.interfaces import QosTime

    profile = qos(depth=0, reliability='BEST_EFFORT', history='KEEP_ALL')
    text = qos_text(profile._replace(deadline=QosTime(1, 500_000_000)))
    assert text == (
        '- history: keep_all\n'
        '  depth: 0\n'
        '  reliability: best_effort\n'
        '  durability: volatile\n'
        '  deadline:\n'
        '    sec: 1\n'
        '    nsec: 500000000\n'
        '  lifespan:\n'
        '    sec: 9223372036\n'
        '    nsec: 854775807\n'
        '  liveliness: automatic\n'
        '  liveliness_lease_duration:\n'
        '    sec: 9223372036\n'
        '    nsec: 854775807\n'
        '  avoid_ros_namespace_conventions: false'
    )
    assert qos_text([profile, profile]).count('- history') == 2
    assert qos_text([]) == ''


def test_custom_qos_reaches_rosbags(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader

    with BagWriter(tmp_path / 'q') as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64', qos(1, 'BEST_EFFORT'))
        bag.write('/y', float64_cdr(2.0), 5)
    with Reader(tmp_path / 'q') as reader:
        got = reader.connections[0].ext.offered_qos_profiles[0]
        assert (got.reliability.name, got.depth) == ('BEST_EFFORT', 1)
        assert [t for _, t, _ in reader.messages()] == [5]


def test_chunks_close_at_768_kib_of_messages_uncompressed(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    n = 60_000  # 43-byte message records: 18 290 reach 786 432 bytes
    with BagWriter(tmp_path / 'c', flush_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        write_values(bag, '/y', np.arange(n, dtype=float), np.arange(n) * 10)
    with open(tmp_path / 'c' / 'c_0.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    # log time 10 k: a chunk's first and last message say how many it holds
    per_chunk = [
        (c.message_end_time - c.message_start_time) // 10 + 1 for c in summary.chunk_indexes
    ]
    assert per_chunk == [18_290] * 3 + [n - 3 * 18_290]
    sizes = [c.uncompressed_size for c in summary.chunk_indexes]
    assert sizes[1:3] == [18_290 * 43] * 2  # the first also holds the schema and channel
    assert {c.compression for c in summary.chunk_indexes} == {''}
    assert summary.statistics is not None and summary.statistics.message_count == n


def messages_on_disk(path: Path) -> int:
    """Messages in the complete records of a file being written (mcap's stream reader)."""
    import io

    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    try:
        for record in StreamReader(io.BytesIO(path.read_bytes())).records:
            count += isinstance(record, Message)
    except EndOfFile:
        pass  # an unfinished file ends after its last complete record
    return count


def test_a_chunk_closes_after_flush_interval_s(tmp_path: Path) -> None:
    """A slow recording's samples reach the file within flush_interval_s (the SIGKILL bound)."""
    import time

    path = tmp_path / 'f' / 'f_0.mcap'
    bag = BagWriter(tmp_path / 'f', flush_interval_s=0.2, progress_interval_s=None)
    bag.add_topic('/y', 'std_msgs/msg/Float64')
    bag.write('/y', float64_cdr(1.0), 10)
    bag.write('/y', float64_cdr(2.0), 20)
    assert messages_on_disk(path) == 0  # the open chunk is held in memory
    time.sleep(0.25)
    bag.flush_if_due()  # the recorder's timer calls this
    assert messages_on_disk(path) == 2
    bag.write('/y', float64_cdr(3.0), 30)
    bag.flush_if_due()
    assert messages_on_disk(path) == 2  # a new chunk, not old enough yet
    time.sleep(0.25)
    bag.write('/y', float64_cdr(4.0), 40)  # every write checks the age too
    assert messages_on_disk(path) == 4
    bag.close()
    assert messages_on_disk(path) == 4


def test_zstd_bag_reads_back_smaller(tmp_path: Path) -> None:
    from ude_piezo_control.bag.reader import read_bag

    n = 20_000
    values = np.zeros(n)
    for comp, name in ((None, 'plain'), ('zstd', 'zstd')):
        with BagWriter(tmp_path / name, compression=comp) as bag:
            bag.add_topic('/y', 'std_msgs/msg/Float64')
            write_values(bag, '/y', values, np.arange(n) * 10)
    plain = (tmp_path / 'plain' / 'plain_0.mcap').stat().st_size
    small = (tmp_path / 'zstd' / 'zstd_0.mcap').stat().st_size
    assert small < plain / 2  # message indexes (16 B a message) stay uncompressed
    back = read_bag(tmp_path / 'zstd')
    assert back['/y'].count == n and not back['/y'].values.any()  # type: ignore[union-attr]
    assert len(_rosbags_values(tmp_path / 'zstd')['/y']) == n


def test_writer_refuses_misuse(tmp_path: Path) -> None:
    write_sample_bag(tmp_path / 'run', n=3)
    with pytest.raises(BagError, match='metadata.yaml'):
        BagWriter(tmp_path / 'run')
    with BagWriter(tmp_path / 'w') as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        with pytest.raises(ValueError, match='already registered'):
            bag.add_topic('/y', 'std_msgs/msg/Float64')
        with pytest.raises(ValueError, match="'/nope' is not registered"):
            bag.write('/nope', float64_cdr(1.0), 1)
        with pytest.raises(ValueError, match='uint64'):
            bag.write('/y', float64_cdr(1.0), -1)
        with pytest.raises(ValueError, match='reserved'):
            bag.add_metadata('rosbag2', {})
        bag.write('/y', float64_cdr(1.0), 1)
        assert bag.counts == {'/y': 1}
    with pytest.raises(ValueError, match='closed'):
        bag.write('/y', float64_cdr(1.0), 2)
    assert not (tmp_path / 'w' / 'w_0.mcap.progress.json').exists()


def test_messages_out_of_order_are_indexed_in_time_order(tmp_path: Path) -> None:
    from ude_piezo_control.bag.reader import read_bag

    times = [50, 10, 40, 20, 30]
    with BagWriter(tmp_path / 'o') as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for t in times:
            bag.write('/y', float64_cdr(t / 10), t)
    got = _rosbags_values(tmp_path / 'o')['/y']
    assert got == [(10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0), (50, 5.0)]
    back = read_bag(tmp_path / 'o')['/y']
    assert back.log_time_ns.tolist() == [10, 20, 30, 40, 50]
    assert back.values.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]  # type: ignore[union-attr]
