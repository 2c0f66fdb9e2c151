"""Bags left by faults analyse over their common prefix, with a warning, and exit 0.

Each fault is made for real: a node SIGKILLed mid-run (process mode), the recorder SIGKILLed
with the whole `ude-piezo experiment` process, a finished file cut short, a disk that fills
up (a small tmpfs).  The expected numbers are those of the offline loop run for exactly the
samples the bag pairs: lockstep runs are sample-exact, so pairing a sample with the wrong
partner on any topic would show.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from ude_piezo_control import __version__
from ude_piezo_control.analysis.runs import build_reference, metrics_of, run_parameters
from ude_piezo_control.bag.writer import BagWriter
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.nodes.graph import GraphError, node_parameters, run_graph

KEYS = (
    'rms_error_m',
    'max_abs_error_m',
    'rms_ref_error_m',
    'max_abs_ref_error_m',
    'window_s',
    'steps',
)
CLI = [sys.executable, '-m', 'ude_piezo_control.cli']


def offline_metrics(cfg: Any, steps: int) -> dict[str, Any]:
    ref = build_reference(cfg)
    return metrics_of(cfg, simulate(cfg.plant, cfg.controller, ref, steps=steps), ref)


def assert_offline_prefix(got: dict[str, Any], cfg: Any) -> None:
    """The bag's metrics are the offline loop's over the same number of samples."""
    want = offline_metrics(cfg, got['paired_samples'])
    for key in KEYS:
        assert math.isclose(got[key], want[key], rel_tol=1e-12, abs_tol=0.0), (
            f'{key}: {got[key]!r} != {want[key]!r}'
        )


def analyze_cli(bag: Path) -> tuple[dict[str, Any], str]:
    proc = subprocess.run(
        CLI + ['analyze', str(bag), '--json'], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    return json.loads(proc.stdout), proc.stderr


def check_fault_bag(bag: Path, cfg: Any) -> dict[str, Any]:
    got, stderr = analyze_cli(bag)
    counts = got['recorded']
    assert got['pairing'] == 'sample'
    assert got['paired_samples'] == min(counts.values())
    assert got['dropped_samples'] == max(counts.values()) - min(counts.values())
    if got['dropped_samples']:
        assert f'{got["dropped_samples"]} sample(s) at the end had no partner' in stderr
    assert_offline_prefix(got, cfg)
    return got


@pytest.mark.parametrize('victim', ['plant', 'reference', 'controller'])
def test_bag_of_a_killed_node_analyses(tmp_path: Path, domain_id: int, victim: str) -> None:
    cfg = build_config(frequency_hz=1100.0)
    bag = tmp_path / 'run'
    writer = BagWriter(bag)
    writer.write_run_info(
        run_parameters(cfg, node_parameters(cfg, 5.0, 'lockstep', True, False)), __version__
    )
    killed: list[int] = []

    def kill(rec: Any, procs: Any) -> None:
        if not killed and rec.counts['/voltage'] >= 1500:
            procs[victim].send_signal(signal.SIGKILL)  # by its pid: a process of this test
            killed.append(rec.counts['/voltage'])

    try:
        with pytest.raises(GraphError, match=f'{victim}_node exited with status -9'):
            run_graph(
                cfg,
                5.0,
                processes=True,
                domain_id=domain_id,
                writer=writer,
                timeout_s=120.0,
                monitor=kill,
            )
    finally:
        writer.close()
    got = check_fault_bag(bag, cfg)
    # The controller's diagnostics of the sample whose command was seen may not have reached
    # the recorder when the run stopped; a killed controller takes its unsent block of
    # diagnostics (up to 999 samples) with it.
    lost = 999 if victim == 'controller' else 0
    assert got['paired_samples'] >= killed[0] - 1 - lost


def _wait_for(condition: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def test_bag_of_a_killed_recorder_analyses_after_recover(tmp_path: Path, domain_id: int) -> None:
    # The recorder lives in the experiment process: SIGKILL it there, mid-run.
    bag = tmp_path / 'run'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    proc = subprocess.Popen(
        CLI + ['experiment', '--frequency', '1100', '--duration', '5', '--bag', str(bag)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        mcap = bag / 'run_0.mcap'
        assert _wait_for(lambda: mcap.is_file() and mcap.stat().st_size > 3 * 768 * 1024, 120), (
            'the bag did not grow'
        )
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rec = subprocess.run(
        CLI + ['bag', 'recover', str(bag)], capture_output=True, text=True, timeout=120
    )
    assert rec.returncode == 0, rec.stderr
    check_fault_bag(bag, build_config(frequency_hz=1100.0))


@pytest.fixture(scope='module')
def finished_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import ude_test_domains

    from ude_piezo_control.nodes.experiment import experiment_run

    bag = tmp_path_factory.mktemp('finished') / 'run'
    experiment_run(
        build_config(frequency_hz=1100.0),
        0.1,
        bag_dir=str(bag),
        domain_id=ude_test_domains.next_domain(),
    )
    return bag


@pytest.mark.parametrize('fraction', [0.45, 0.8])
def test_truncated_file_analyses_after_recover(
    tmp_path: Path, finished_bag: Path, fraction: float
) -> None:
    bag = tmp_path / 'cut'
    shutil.copytree(finished_bag, bag)
    mcap = bag / 'run_0.mcap'
    with open(mcap, 'r+b') as f:
        f.truncate(int(mcap.stat().st_size * fraction))
    rec = subprocess.run(
        CLI + ['bag', 'recover', str(bag)], capture_output=True, text=True, timeout=120
    )
    assert rec.returncode == 0, rec.stderr
    got = check_fault_bag(bag, build_config(frequency_hz=1100.0))
    assert 0 < got['paired_samples'] < 10_000


def test_bag_of_a_full_disk_analyses_after_recover(tmp_path: Path, domain_id: int) -> None:
    mount = tmp_path / 'small_disk'
    mount.mkdir()
    made = subprocess.run(
        ['mount', '-t', 'tmpfs', '-o', 'size=2m', 'tmpfs', str(mount)],
        capture_output=True,
        text=True,
    )
    if made.returncode != 0:
        pytest.skip(f'cannot mount a 2 MB tmpfs here: {made.stderr.strip()}')
    try:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
        full = subprocess.run(
            CLI
            + [
                'experiment',
                '--frequency',
                '1100',
                '--duration',
                '0.5',
                '--bag',
                str(mount / 'run'),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert full.returncode != 0 and 'No space left on device' in full.stderr
        # One line naming the bag, what it holds and the next step; no traceback.
        assert 'Traceback' not in full.stderr and 'Exception in' not in full.stderr
        line = [ln for ln in full.stderr.splitlines() if 'No space left' in ln]
        assert len(line) == 1 and 'disk full after' in line[0] and 'samples)' in line[0]
        assert str(mount / 'run') in line[0] and 'bag recover' in line[0]
        # No room to recover in place: refused with where and how much, nothing left behind.
        before = sorted(q.name for q in (mount / 'run').iterdir())
        in_place = subprocess.run(
            CLI + ['bag', 'recover', str(mount / 'run')],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert in_place.returncode == 2 and 'Traceback' not in in_place.stderr
        assert 'room' in in_place.stderr and str(mount / 'run') in in_place.stderr
        assert sorted(q.name for q in (mount / 'run').iterdir()) == before
        bag = tmp_path / 'run'
        shutil.copytree(mount / 'run', bag)  # recover where there is room
    finally:
        subprocess.run(['umount', str(mount)], check=True)
    rec = subprocess.run(
        CLI + ['bag', 'recover', str(bag)], capture_output=True, text=True, timeout=120
    )
    assert rec.returncode == 0, rec.stderr
    check_fault_bag(bag, build_config(frequency_hz=1100.0))
