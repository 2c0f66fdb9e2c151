"""Samples paired by time, not by message index; run info checked against the data.

The foreign bags are written by rosbags' own Writer; the expected errors are computed here by
hand from the signals that went into the bag (an explicit loop over the samples), not by our
pairing code.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from foreign_bags import write_timed_bag

from ude_piezo_control.analysis.bagrun import analyze
from ude_piezo_control.analysis.pairing import PairingError, pair_by_log_time, pair_by_sample
from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate

TS_NS = 10_000  # 10 us
T0_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope='module')
def sim_1000() -> Any:
    """1000 Hz: 100 samples a period, so the whole-period window is easy to count by hand."""
    cfg = build_config(frequency_hz=1000.0)
    return simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=5004)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def hand_window(n: int, samples_per_period: int) -> slice:
    """The README's window: the second half, shortened at its start to whole periods."""
    half = n - n // 2
    length = (half // samples_per_period) * samples_per_period
    return slice(n - length, n)


def test_shifted_reference_pairs_by_time(tmp_path: Path, sim_1000: Any) -> None:
    # /reference holds samples 0..N-4, /displacement samples 3..N-1: equal counts, shifted by
    # three samples. Pairing by index would subtract y_k from r_(k-3).
    r, y = sim_1000.reference_m, sim_1000.measurement_m
    n_all = r.size
    k_ref = np.arange(0, n_all - 3)
    k_y = np.arange(3, n_all)
    bag = write_timed_bag(
        tmp_path / 'shifted',
        {
            '/reference': (T0_NS + TS_NS * k_ref, r[k_ref]),
            '/displacement': (T0_NS + TS_NS * k_y, y[k_y]),
        },
    )
    got = analyze(bag, frequency_hz=1000.0)
    # By hand: displacement k pairs with the reference of the same time, or the newest one
    # before it held for at most two reference spacings (20 us): k = N-3, N-2 take r[N-4];
    # k = N-1 is 30 us past the last reference and dropped.
    pairs = []
    for k in k_y:
        newest = max(j for j in k_ref if j <= k)
        if (k - newest) * TS_NS <= 2 * TS_NS:
            pairs.append((r[newest], y[k]))
    e_r = np.array([a - b for a, b in pairs])
    assert got['paired_samples'] == len(pairs) == n_all - 4
    w = hand_window(len(pairs), 100)
    assert math.isclose(got['rms_ref_error_m'], rms(e_r[w]), rel_tol=1e-9)
    assert math.isclose(got['max_abs_ref_error_m'], float(np.max(np.abs(e_r[w]))), rel_tol=1e-9)
    index_paired = r[k_ref] - y[k_y]  # what pairing by message index gives
    assert abs(rms(index_paired[w]) / got['rms_ref_error_m'] - 1.0) > 0.3
    assert got['pairing'] == 'log_time'
    assert got['dropped_samples'] == 1
    assert got['unpaired_samples'] == {'/displacement': 1, '/reference': 3}  # r[0..2] unused
    assert any('1 sample(s) at the end had no partner' in w for w in got['warnings'])


def test_unequal_rates_hold_the_reference(tmp_path: Path, sim_1000: Any) -> None:
    # A 10 kHz reference (every 10th sample) against 100 kHz displacement samples.
    r, y = sim_1000.reference_m, sim_1000.measurement_m
    k_ref = np.arange(0, 5000, 10)
    k_y = np.arange(0, 5000)
    bag = write_timed_bag(
        tmp_path / 'rates',
        {
            '/reference': (T0_NS + TS_NS * k_ref, r[k_ref]),
            '/displacement': (T0_NS + TS_NS * k_y, y[k_y]),
        },
    )
    got = analyze(bag, frequency_hz=1000.0)
    e_r = np.array([r[10 * (k // 10)] - y[k] for k in k_y])
    w = hand_window(e_r.size, 100)
    assert got['paired_samples'] == 5000 and got['dropped_samples'] == 0
    assert got['sample_period_s'] == pytest.approx(1e-5, rel=1e-12)
    assert math.isclose(got['rms_ref_error_m'], rms(e_r[w]), rel_tol=1e-9)
    assert got['unpaired_samples'] == {'/displacement': 0, '/reference': 0}
    assert got['warnings'] == []


def test_wallclock_style_times_pair_with_the_newest_reference(
    tmp_path: Path, sim_1000: Any
) -> None:
    # Jittered receive times; each reference arrives up to 3 us before or after "its"
    # displacement, so a displacement often sees only the previous reference.
    rng = np.random.default_rng(7)
    r, y = sim_1000.reference_m[:5000], sim_1000.measurement_m[:5000]
    t_y = T0_NS + TS_NS * np.arange(5000) + rng.integers(-2000, 2000, 5000)
    t_r = T0_NS + TS_NS * np.arange(5000) + rng.integers(-3000, 3000, 5000)
    t_r.sort()
    bag = write_timed_bag(tmp_path / 'jitter', {'/reference': (t_r, r), '/displacement': (t_y, y)})
    got = analyze(bag, frequency_hz=1000.0, sample_period_s=1e-5)
    pairs = []
    for k in range(5000):
        before = [j for j in range(max(0, k - 3), min(5000, k + 3)) if t_r[j] <= t_y[k]]
        if before:
            pairs.append(r[max(before)] - y[k])
    e_r = np.array(pairs)
    head = 5000 - e_r.size
    assert got['paired_samples'] == e_r.size and got['unpaired_samples']['/displacement'] == head
    w = hand_window(e_r.size, 100)
    assert math.isclose(got['rms_ref_error_m'], rms(e_r[w]), rel_tol=1e-9)


def test_extra_topics_change_nothing(tmp_path: Path, sim_1000: Any) -> None:
    r, y = sim_1000.reference_m, sim_1000.measurement_m
    t = T0_NS + TS_NS * np.arange(r.size)
    plain = analyze(
        write_timed_bag(tmp_path / 'plain', {'/reference': (t, r), '/displacement': (t, y)})
    )
    extra = analyze(
        write_timed_bag(
            tmp_path / 'extra',
            {'/reference': (t, r), '/displacement': (t, y), '/other_value': (t[::7], y[::7])},
            extra_string_topics={'/chatter': t[::3], '/rosout_like': t[::11]},
        )
    )
    for key in (
        'rms_error_m',
        'rms_ref_error_m',
        'max_abs_ref_error_m',
        'paired_samples',
        'frequency_hz',
        'sample_period_s',
        'window_s',
    ):
        assert extra[key] == plain[key], key


def test_no_overlap_or_backwards_times_are_refused() -> None:
    t = np.arange(10, dtype=np.int64) * TS_NS
    with pytest.raises(PairingError, match='do not overlap'):
        pair_by_log_time(t, {'/reference': t + 10**9}, {})
    with pytest.raises(PairingError, match='backwards'):
        pair_by_log_time(t[::-1].copy(), {'/reference': t}, {})


def test_answers_are_the_first_message_at_or_after_the_sample() -> None:
    # A controller's command logged 4 us after its measurement belongs to that sample; one
    # that misses a sample leaves the topic out rather than shifting it.
    t = np.arange(100, dtype=np.int64) * TS_NS
    p = pair_by_log_time(t, {'/reference': t}, {'/voltage': t + 4000})
    assert np.array_equal(p.index['/voltage'], np.arange(100))
    late = t + 4000
    late[50] += TS_NS  # the command of sample 50 arrives after sample 51
    q = pair_by_log_time(t, {'/reference': t}, {'/voltage': late})
    assert '/voltage' not in q.index and '/voltage' in q.left_out
    assert any('/voltage left out' in w for w in q.warnings)


def test_sample_pairing_checks_the_stamps() -> None:
    ticks = np.arange(100, dtype=np.int64) * TS_NS
    good = {'/displacement': ticks, '/voltage': ticks[:99] + TS_NS}  # stamped a tick late
    p = pair_by_sample(good, ticks, TS_NS)
    assert (p.paired, p.dropped_samples, p.unpaired) == (
        99,
        1,
        {'/displacement': 1, '/voltage': 0},
    )
    late_start = {'/displacement': ticks, '/voltage': ticks[10:]}  # first 10 not recorded
    with pytest.raises(PairingError, match=r'/voltage: message \d+ .*\+10 samples.*median \+10'):
        pair_by_sample(late_start, ticks, TS_NS)
    # A recorder whose /clock queue lags its /reference queue for a while (seen: -5 ticks under
    # load) is still one message per sample.
    lagging = ticks.copy()
    lagging[40:60] -= 5 * TS_NS
    assert (
        pair_by_sample({'/displacement': ticks, '/reference': lagging}, ticks, TS_NS).paired == 100
    )


# -- run info and metadata.yaml against the data ------------------------------------------------


@pytest.fixture(scope='module')
def lockstep_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real lockstep bag of ``experiment`` (1100 Hz, 0.05 s), through the ROS graph."""
    import ude_test_domains

    from ude_piezo_control.nodes.experiment import experiment_run

    bag = tmp_path_factory.mktemp('lockstep') / 'run'
    experiment_run(
        build_config(frequency_hz=1100.0),
        0.05,
        bag_dir=str(bag),
        domain_id=ude_test_domains.next_domain(),
    )
    return bag


def rewrite_with_run_info(src: Path, dst: Path, edit: Any) -> Path:
    """Copy every message of ``src`` into a new bag whose run info ``edit`` changed."""
    from ude_piezo_control.bag.reader import read_bag
    from ude_piezo_control.bag.writer import BagWriter

    bag = read_bag(src, keep_payloads=True)
    info = json.loads(json.dumps(bag.parameters))
    edit(info)
    with BagWriter(dst) as w:
        for name, t in bag.topics.items():
            w.add_topic(name, t.type_name)
        w.write_run_info(info, bag.package_version or '0')
        rows = sorted(
            (int(lt), i, name, p)
            for name, t in bag.topics.items()
            for i, (lt, p) in enumerate(zip(t.log_time_ns, t.payloads or []))
        )
        for lt, _i, name, payload in rows:
            w.write(name, payload, lt, lt)
    return dst


@pytest.mark.parametrize('stated_hz', [1700.0, 1101.0])
def test_edited_run_info_frequency_is_caught(
    tmp_path: Path, lockstep_bag: Path, stated_hz: float
) -> None:
    truth = analyze(lockstep_bag)
    assert truth['warnings'] == [] and truth['frequency_hz'] == 1100.0

    def edit(info: dict[str, Any]) -> None:
        info['nodes']['reference_generator']['frequency_hz'] = stated_hz

    got = analyze(rewrite_with_run_info(lockstep_bag, tmp_path / 'edited', edit))
    assert any(f'run info says the reference is {stated_hz:g} Hz' in w for w in got['warnings'])
    assert got['frequency_hz'] == pytest.approx(1100.0, rel=1e-7)
    assert got['frequency_source'] == 'estimated'
    # The data's frequency gives the true window and errors back.
    for key in ('window_s', 'rms_error_m', 'rms_ref_error_m', 'max_abs_error_m'):
        assert got[key] == pytest.approx(truth[key], rel=1e-6), key


def test_metadata_listing_a_file_twice_is_refused(tmp_path: Path, lockstep_bag: Path) -> None:
    import shutil

    bag = tmp_path / 'twice'
    shutil.copytree(lockstep_bag, bag)
    meta = bag / 'metadata.yaml'
    doc = yaml.safe_load(meta.read_text())
    names = doc['rosbag2_bagfile_information']['relative_file_paths']
    doc['rosbag2_bagfile_information']['relative_file_paths'] = names + names
    meta.write_text(yaml.safe_dump(doc))
    with pytest.raises(BagError, match='more than once'):
        analyze(bag)


@pytest.mark.parametrize(
    'key,value',
    [
        ('relative_file_paths', 'run_0.mcap'),
        ('relative_file_paths', {'a': 1}),
        ('message_count', 'many'),
        ('topics_with_message_count', 3),
    ],
)
def test_wrong_types_in_metadata_give_one_line(
    tmp_path: Path, lockstep_bag: Path, key: str, value: Any
) -> None:
    import shutil

    bag = tmp_path / 'typed'
    shutil.copytree(lockstep_bag, bag)
    meta = bag / 'metadata.yaml'
    doc = yaml.safe_load(meta.read_text())
    doc['rosbag2_bagfile_information'][key] = value
    meta.write_text(yaml.safe_dump(doc))
    proc = subprocess.run(
        [sys.executable, '-m', 'ude_piezo_control.cli', 'analyze', str(bag)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert 'Traceback' not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and key in lines[0], proc.stderr


def test_unlisted_mcap_in_the_bag_directory_is_refused(tmp_path: Path, lockstep_bag: Path) -> None:
    import shutil

    bag = tmp_path / 'unlisted'
    shutil.copytree(lockstep_bag, bag)
    first = sorted(bag.glob('*.mcap'))[0]
    shutil.copy(first, bag / 'stray.mcap')
    with pytest.raises(BagError, match='does not list stray.mcap'):
        analyze(bag)


def test_resent_clock_ticks_are_one_sample(tmp_path: Path, lockstep_bag: Path) -> None:
    """A stalled plant re-sends its last /clock tick (README): the bag still pairs exactly."""
    from ude_piezo_control.bag.reader import read_bag
    from ude_piezo_control.bag.writer import BagWriter

    truth = analyze(lockstep_bag)
    bag = read_bag(lockstep_bag, keep_payloads=True)
    with BagWriter(tmp_path / 'resent') as w:
        for name, t in bag.topics.items():
            w.add_topic(name, t.type_name)
        w.write_run_info(bag.parameters, bag.package_version or '0')
        rows = sorted(
            (int(lt), i, name, p)
            for name, t in bag.topics.items()
            for i, (lt, p) in enumerate(zip(t.log_time_ns, t.payloads or []))
        )
        for lt, i, name, payload in rows:
            w.write(name, payload, lt, lt)
            if name == '/clock' and i in (100, 2000):  # re-ticked twice, as a stall does
                w.write(name, payload, lt, lt)
    got = analyze(tmp_path / 'resent')
    assert got['warnings'] == [] and got['paired_samples'] == truth['paired_samples']
    for key in ('rms_error_m', 'rms_ref_error_m', 'max_abs_error_m', 'window_s'):
        assert got[key] == truth[key], key
