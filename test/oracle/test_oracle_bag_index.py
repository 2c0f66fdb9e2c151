"""The bags the recorder writes, read through their indexes only.

Every message is reached the way an indexed reader seeks (`oracle_helpers.indexed_messages`):
chunk index -> seek to the chunk -> message index -> seek to the offset it names -> parse the
record there with the ``mcap`` package -> decode it with rclpy's own CDR deserialiser ->
compare with what was published. (``mcap``'s ``make_reader(f).iter_messages()`` on a seekable
file uses the chunk indexes but decodes each whole chunk and sorts its messages itself, and
rosbags does the same, so neither would notice a wrong message index.) The MCAP spec's message
index lists (log_time, offset) pairs of one channel in one chunk; they must be sorted by
log_time, every message of the chunk must appear in exactly one of them, and the summary's
statistics must count what was published.

Two writers: the recorder path (`experiment_run` with a bag: the ROS graph, our recorder node
and whatever writer it uses), and `BagWriter` itself with messages written out of log-time
order, across many small chunks, with and without compression.
"""

import os

import numpy as np
import pytest
import yaml
from oracle_helpers import indexed_messages

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.bag.writer import BagWriter
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate, step_count
from ude_piezo_control.nodes.experiment import experiment_run

FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'
DIAGNOSTICS = 'std_msgs/msg/Float64MultiArray'


def mcap_file(directory):
    files = list(directory.glob('*.mcap'))
    assert len(files) == 1, files
    return files[0]


def check_index_structure(bag):
    """Sorted indexes, every chunk message indexed once, chunk time ranges and statistics."""
    seen = set()
    for (chunk, channel), entries in bag.index_entries.items():
        times = [t for t, _ in entries]
        assert times == sorted(times), (
            f'message index of channel {channel} in chunk @ {chunk} is not sorted by log time'
        )
        for _, off in entries:
            assert (chunk, off) not in seen, f'two index entries name offset {off} @ {chunk}'
            seen.add((chunk, off))
    for ci in bag.summary.chunk_indexes:
        mine = [m for m in bag.messages if m.chunk_start_offset == ci.chunk_start_offset]
        assert len(mine) == bag.chunk_message_counts[ci.chunk_start_offset], (
            f'chunk @ {ci.chunk_start_offset}: indexes name {len(mine)} of '
            f'{bag.chunk_message_counts[ci.chunk_start_offset]} messages'
        )
        assert ci.message_start_time == min(m.log_time_ns for m in mine)
        assert ci.message_end_time == max(m.log_time_ns for m in mine)
    stats = bag.summary.statistics
    assert stats.message_count == len(bag.messages)
    assert stats.chunk_count == len(bag.summary.chunk_indexes)
    assert stats.channel_count == len(bag.summary.channels)
    assert stats.message_start_time == min(m.log_time_ns for m in bag.messages)
    assert stats.message_end_time == max(m.log_time_ns for m in bag.messages)
    per_channel = {}
    for m in bag.messages:
        per_channel[m.channel_id] = per_channel.get(m.channel_id, 0) + 1
    assert stats.channel_message_counts == per_channel


def by_topic(bag):
    out = {}
    for m in sorted(bag.messages, key=lambda m: (m.log_time_ns, m.sequence)):
        out.setdefault(m.topic, []).append(m)
    return out


def decode(msgs, type_name):
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64, Float64MultiArray

    cls = {FLOAT64: Float64, CLOCK: Clock, DIAGNOSTICS: Float64MultiArray}[type_name]
    return [deserialize_message(m.data, cls) for m in msgs]


def published_sample(n, seed=3):
    """Values and times of a bag written below: (topic -> list of (log, publish, value))."""
    rng = np.random.default_rng(seed)
    t0 = 1_700_000_000_000_000_000
    period = 10_000
    out = {'/clock': [], '/displacement': [], '/late': [], '/voltage': []}
    for k in range(n):
        t = t0 + k * period
        out['/clock'].append((t, t, t))
        out['/displacement'].append((t, t - 7, float(rng.normal(1e-6, 1e-7))))
        out['/voltage'].append((t + 3, t + 1, float(rng.uniform(-2, 12))))
    # A topic whose messages arrive late, five at a time in reverse log-time order.
    for k in range(0, n, 5):
        for j in reversed(range(5)):
            t = t0 + (k + j) * period + 5
            out['/late'].append((t, t, float(k + j) * 0.5 - 1e-9))
    return out


def write_sample(directory, n, compression):
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    pub = published_sample(n)
    with BagWriter(directory, chunk_size=8 * 1024, compression=compression) as bag:
        bag.add_topic('/clock', CLOCK)
        bag.add_topic('/displacement', FLOAT64)
        bag.add_topic('/late', FLOAT64)
        bag.add_topic('/voltage', FLOAT64)
        late = iter(pub['/late'])
        for k in range(n):
            t, _, _ = pub['/clock'][k]
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(t, 1_000_000_000)
            bag.write('/clock', serialize_message(msg), t, t)
            log, p, v = pub['/displacement'][k]
            bag.write('/displacement', serialize_message(Float64(data=v)), log, p)
            log, p, v = next(late)
            bag.write('/late', serialize_message(Float64(data=v)), log, p)
        # One topic written after all the others: its messages land in the last chunks.
        for log, p, v in pub['/voltage']:
            bag.write('/voltage', serialize_message(Float64(data=v)), log, p)
    return pub


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_bag_writer_messages_through_the_indexes(tmp_path, compression):
    n = 2000
    directory = tmp_path / 'run'
    pub = write_sample(directory, n, compression)
    bag = indexed_messages(mcap_file(directory))
    assert len(bag.summary.chunk_indexes) > 10  # many chunks, each with its own indexes
    check_index_structure(bag)
    got = by_topic(bag)
    types = {'/clock': CLOCK, '/displacement': FLOAT64, '/late': FLOAT64, '/voltage': FLOAT64}
    assert sorted(got) == sorted(pub)
    for topic, sent in pub.items():
        sent = sorted(sent)
        msgs = got[topic]
        assert len(msgs) == len(sent) == n, topic
        assert [m.log_time_ns for m in msgs] == [x for x, _, _ in sent]
        assert [m.publish_time_ns for m in msgs] == [p for _, p, _ in sent]
        values = decode(msgs, types[topic])
        if topic == '/clock':
            assert [c.clock.sec * 10**9 + c.clock.nanosec for c in values] == [
                v for _, _, v in sent
            ]
        else:
            assert [x.data for x in values] == [v for _, _, v in sent]  # bit for bit
    # The late topic really was written out of order (the index had to sort it).
    late_chunks = {(m.chunk_start_offset, m.offset_in_chunk, m.log_time_ns) for m in got['/late']}
    in_file_order = [t for _, _, t in sorted(late_chunks)]
    assert in_file_order != sorted(in_file_order)
    # metadata.yaml (rosbag2) counts what was published.
    info = yaml.safe_load((directory / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == 4 * n
    assert {
        t['topic_metadata']['name']: t['message_count'] for t in info['topics_with_message_count']
    } == {t: n for t in pub}
    start = min(x for s in pub.values() for x, _, _ in s)
    end = max(x for s in pub.values() for x, _, _ in s)
    assert info['starting_time']['nanoseconds_since_epoch'] == start
    assert info['duration']['nanoseconds'] == end - start


def test_experiment_bag_through_the_indexes(tmp_path):
    """The recorder path: a lockstep run of the ROS graph, recorded, read through the index."""
    domain = int(os.environ['ROS_DOMAIN_ID'])
    cfg = build_config(frequency_hz=1100.0)
    duration = 0.02
    steps = step_count(duration, cfg.sample_period_s)
    directory = tmp_path / 'run'
    m = experiment_run(cfg, duration, bag_dir=str(directory), domain_id=domain)
    bag = indexed_messages(mcap_file(directory))
    check_index_structure(bag)
    got = by_topic(bag)
    # What the loop published: one message per sample on every loop topic, equal to the
    # offline loop (the README's sample-exact claim), at log time = simulated time k T_s.
    core = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=steps)
    period_ns = round(cfg.sample_period_s * 1e9)
    signals = {
        '/reference': core.reference_m,
        '/displacement': core.measurement_m,
        '/voltage': core.command_v,
    }
    assert set(signals) | {'/clock', '/ude_controller/diagnostics'} == set(got)
    # The controller's diagnostics: blocks of rows (sample index, y_m, e, u_d estimate),
    # decoded by rclpy here, equal to the offline loop's signals sample by sample.
    blocks = decode(got.pop('/ude_controller/diagnostics'), DIAGNOSTICS)
    rows = np.concatenate([np.asarray(b.data).reshape(-1, 4) for b in blocks])
    assert [b.layout.dim[0].size for b in blocks] == [1000, 1000]
    np.testing.assert_array_equal(rows[:, 0], np.arange(steps))
    np.testing.assert_array_equal(rows[:, 1], core.reference_model_m)
    np.testing.assert_array_equal(rows[:, 2], core.tracking_error_m)
    np.testing.assert_array_equal(rows[:, 3], core.disturbance_estimate)
    for topic, want in signals.items():
        msgs = got[topic]
        assert len(msgs) == steps, topic
        assert [x.log_time_ns for x in msgs] == [k * period_ns for k in range(steps)], topic
        np.testing.assert_array_equal([x.data for x in decode(msgs, FLOAT64)], want, err_msg=topic)
    clock = decode(got['/clock'], CLOCK)
    assert [c.clock.sec * 10**9 + c.clock.nanosec for c in clock] == [
        k * period_ns for k in range(steps)
    ]
    assert m['recorded'] == {**{t: steps for t in got}, '/ude_controller/diagnostics': 2}
    assert bag.summary.statistics.message_count == 4 * steps + 2
