"""Ctrl-C, SIGTERM and SIGKILL of `ude-piezo experiment`: prompt stop, a finished bag, no
orphans.  The CLI runs as a subprocess of the test, signalled by its pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

CLI = [sys.executable, '-m', 'ude_piezo_control.cli']
WALLCLOCK = ['--mode', 'wallclock', '--frequency', '100'] + [
    a for c in ('plant', 'controller', 'reference') for a in ('--set', f'{c}.sample_period_s=1e-3')
]


def children_of(pid: int) -> list[int]:
    """Direct children of ``pid``, from /proc."""
    out = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for its reaper counts as gone)."""
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except OSError:
        return False
    return state != 'Z'


def wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def start(args: list[str], bag: Path, domain_id: int) -> subprocess.Popen[str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    return subprocess.Popen(
        CLI + ['experiment', *args, '--bag', str(bag)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_samples(bag: Path, proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Until the writer's progress file says the loop has run (the run is under way)."""
    progress = next(iter([bag / 'run_0.mcap.progress.json']))

    def running() -> bool:
        assert proc.poll() is None, proc.communicate()
        try:
            counts = json.loads(progress.read_text())['message_counts']
        except (OSError, ValueError, KeyError):
            return False
        return counts.get('/displacement', 0) > 0

    assert wait_for(running, timeout_s), 'the run did not start'


@pytest.mark.parametrize(
    'args,signum',
    [
        ([], signal.SIGINT),
        (['--processes'], signal.SIGINT),
        (WALLCLOCK, signal.SIGINT),
        ([], signal.SIGTERM),
    ],
    ids=['lockstep', 'processes', 'wallclock', 'sigterm'],
)
def test_signal_stops_the_run_and_closes_the_bag(
    tmp_path: Path, domain_id: int, args: list[str], signum: int
) -> None:
    bag = tmp_path / 'run'
    proc = start(args + ['--duration', '100'], bag, domain_id)
    try:
        wait_for_samples(bag, proc)
        time.sleep(0.5)  # well into the run
        t0 = time.monotonic()
        proc.send_signal(signum)
        _out, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signum, err
    assert took < 2.0, f'{took:.2f} s to stop'
    assert 'Traceback' not in err and 'recorded:' in err and str(bag) in err
    analysed = subprocess.run(
        CLI + ['analyze', str(bag), '--json'], capture_output=True, text=True, timeout=120
    )
    assert analysed.returncode == 0, analysed.stderr
    got = json.loads(analysed.stdout)
    assert got['paired_samples'] > 0
    assert (bag / 'metadata.yaml').is_file()  # a finished bag, not one for `bag recover`


def test_killed_cli_leaves_no_node_process_or_directory(tmp_path: Path, domain_id: int) -> None:
    bag = tmp_path / 'run'
    proc = start(['--processes', '--duration', '100'], bag, domain_id)
    try:
        wait_for_samples(bag, proc)
        nodes = children_of(proc.pid)
        assert len(nodes) == 3, nodes
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        # Each node gets SIGTERM from the kernel (PR_SET_PDEATHSIG) and ends with its final
        # report and rclpy's shutdown: within 2 s here, but more on a loaded machine (a
        # clean-clone CI run); what matters is that none outlives its parent.
        gone = wait_for(lambda: not any(alive(p) for p in nodes), 10.0)
        left = [p for p in nodes if alive(p)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in children_of(proc.pid) + [p for p in nodes if alive(p)]:
            os.kill(p, signal.SIGKILL)  # only processes this test started
    assert gone, f'node processes {left} outlived their killed parent'
    leftovers = list(Path(tempfile.gettempdir()).glob(f'ude_piezo_graph_{proc.pid}_*'))
    assert leftovers == []
