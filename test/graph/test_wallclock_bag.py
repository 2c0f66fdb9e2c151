"""A wall-clock bag of ours: e_r by log-time pairing, checked against a hand pairing of the
messages read with mcap's own reader (not ours)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ude_piezo_control.analysis.bagrun import analyze
from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.experiment import experiment_run

TS = 1.0e-3  # 1 kHz: a rate this machine sustains in wall-clock mode (README)


def read_with_mcap(bag: Path, topic: str) -> tuple[list[int], list[float]]:
    import struct

    from mcap.reader import make_reader

    times, values = [], []
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=[topic]):
            times.append(message.log_time)
            values.append(struct.unpack_from('<d', message.data, 4)[0])  # CDR header, float64
    return times, values


def test_wallclock_bag_pairs_reference_and_displacement_by_log_time(
    tmp_path: Path, domain_id: int
) -> None:
    cfg = build_config(
        frequency_hz=20.0,
        overrides=[f'{c}.sample_period_s={TS}' for c in ('plant', 'controller', 'reference')]
        + ['controller.error_gain_per_s=100.0'],
    )
    bag = tmp_path / 'wall'
    experiment_run(cfg, 1.0, mode='wallclock', bag_dir=str(bag), domain_id=domain_id)
    got = analyze(bag)
    assert got['mode'] == 'wallclock' and got['pairing'] == 'log_time'
    t_r, r = read_with_mcap(bag, '/reference')
    t_y, y = read_with_mcap(bag, '/displacement')
    # By hand: each displacement takes the newest reference logged at or before it.
    e_r, j = [], -1
    for ty, yk in zip(t_y, y):
        while j + 1 < len(t_r) and t_r[j + 1] <= ty:
            j += 1
        if j >= 0:
            e_r.append(r[j] - yk)
    paired = len(e_r) - got['dropped_samples']
    assert got['paired_samples'] == paired > 0.8 * len(t_y)
    e = np.asarray(e_r[:paired])
    window = e[e.size - round(got['window_s'] / TS) :]
    assert math.isclose(got['rms_ref_error_m'], float(np.sqrt(np.mean(window**2))), rel_tol=1e-9)
