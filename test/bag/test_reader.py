"""read_bag: our bags, rosbags' bags, progress, and clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bag_samples import CLOCK_TOPIC, PERIOD_NS, START_NS, U_TOPIC, Y_TOPIC, write_values, y_value

from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.reader import read_bag

N = 1000


@pytest.mark.parametrize('bare', [False, True], ids=['directory', 'bare-mcap'])
def test_values_and_times_round_trip(sample_bag: Path, bare: bool) -> None:
    bag = read_bag(sample_bag / 'run_0.mcap' if bare else sample_bag)
    times = START_NS + np.arange(N, dtype=np.int64) * PERIOD_NS
    y = bag[Y_TOPIC]
    assert y.type_name == 'std_msgs/msg/Float64'
    assert y.values is not None
    assert y.values.tobytes() == np.array([y_value(i) for i in range(N)]).tobytes()
    assert np.array_equal(y.log_time_ns, times)
    assert np.array_equal(y.publish_time_ns, times - 7_000)
    u = bag[U_TOPIC].values
    assert u is not None and np.array_equal(u, -np.arange(N, dtype=float))
    assert np.array_equal(bag[U_TOPIC].log_time_ns, times + 1)
    assert np.array_equal(bag[CLOCK_TOPIC].values, times)  # type: ignore[arg-type]
    assert y.type_description_hash.startswith('RIHS01_705ba9c3d1a09df4')  # Float64.json
    assert y.offered_qos_profiles.startswith('- history: keep_last\n  depth: 10\n')
    assert bag.parameters == {'plant': {'gain_m_per_v': 1.5e-6}, 'sample_period_s': 1e-4}
    assert bag.package_version == '0.1.0'
    assert bag.message_count == 3 * N
    assert (bag.bag_info is None) == bare


def test_topic_filter_and_progress(sample_bag: Path) -> None:
    calls: list[tuple[int, int]] = []
    bag = read_bag(sample_bag, topics=[Y_TOPIC], progress=lambda n, t: calls.append((n, t)))
    assert list(bag.topics) == [Y_TOPIC]
    assert calls[-1] == (N, 3 * N)
    with pytest.raises(KeyError, match='/nope'):
        bag['/nope']


def test_progress_is_called_while_streaming(tmp_path: Path) -> None:
    from ude_piezo_control.bag.writer import BagWriter

    n = 50_000
    with BagWriter(tmp_path / 'big') as w:
        w.add_topic('/y', 'std_msgs/msg/Float64')
        write_values(w, '/y', np.arange(n, dtype=float), np.arange(n) * 10)
    calls: list[tuple[int, int]] = []
    bag = read_bag(tmp_path / 'big', progress=lambda k, t: calls.append((k, t)))
    assert calls == [(16384, n), (32768, n), (49152, n), (n, n)]
    assert np.array_equal(bag['/y'].values, np.arange(n, dtype=float))  # type: ignore[arg-type]


def test_bag_from_rosbags_writer(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    values = [0.5 * i - 3.0 for i in range(300)]
    path = tmp_path / 'rb'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/y', 'std_msgs/msg/Float64', typestore=store)
        for i, v in enumerate(values):
            writer.write(conn, 1000 + 10 * i, store.serialize_cdr(float64(data=v), conn.msgtype))
    for target in (path, next(path.glob('*.mcap'))):
        y = read_bag(target)['/y']
        assert y.values is not None
        assert y.values.tolist() == values
        assert y.log_time_ns.tolist() == [1000 + 10 * i for i in range(300)]
        assert y.publish_time_ns.tolist() == y.log_time_ns.tolist()


def test_missing_path_names_it(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='nothing_here'):
        read_bag(tmp_path / 'nothing_here')


def test_truncated_file_gives_bag_error_naming_it(sample_bag: Path) -> None:
    mcap = sample_bag / 'run_0.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    for target in (sample_bag, mcap):
        with pytest.raises(BagError) as info:
            read_bag(target)
        assert 'run_0.mcap' in str(info.value)
        assert 'recover' in str(info.value)
        assert info.value.path == mcap
        assert isinstance(info.value, ValueError)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    bad = tmp_path / 'noise.mcap'
    bad.write_bytes(b'not an mcap file at all' * 10)
    with pytest.raises(BagError, match='noise.mcap.*bad magic'):
        read_bag(bad)


def test_corrupt_chunk_gives_bag_error_without_mcap_traceback(sample_bag: Path) -> None:
    from mcap.reader import make_reader

    mcap = sample_bag / 'run_0.mcap'
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[0].chunk_start_offset
    data = bytearray(mcap.read_bytes())
    assert data[chunk] == 0x06
    # flip message bytes inside the first chunk: its CRC no longer matches
    for k in range(chunk + 200, chunk + 260):
        data[k] ^= 0xFF
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError) as info:
        read_bag(mcap)
    assert str(info.value).startswith(f'{mcap}: corrupt MCAP data')
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_corrupt_metadata_yaml(sample_bag: Path) -> None:
    (sample_bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed')
    with pytest.raises(BagError, match='metadata.yaml'):
        read_bag(sample_bag)
