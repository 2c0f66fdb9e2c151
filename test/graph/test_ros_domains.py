"""A test run uses only the block of ROS domains it derives from ROS_DOMAIN_ID.

The derivation (``test/ude_test_domains.py``) for every pair of values, the refusal of values
that leave 0..100, two child test runs with different ROS_DOMAIN_ID handing out disjoint domains
through the real fixtures, the guards that refuse any other domain in this run, and nodes (in
this process and a node executable) that run in their block domain and are not seen from the
block's other domains by plain rclpy clients.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ude_test_domains as domains

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.graph import InProcessGraph, executable, node_parameters

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]


def test_blocks_of_values_at_least_four_apart_are_disjoint():
    assert domains.domain_block('70') == range(70, 74)
    assert domains.domain_block(None) == domains.domain_block('') == range(42, 46)
    assert domains.domain_block('0') == range(0, 4)
    assert domains.domain_block('97') == range(97, 101)
    top = domains.HIGHEST_DOMAIN_ID - domains.BLOCK_SIZE + 1
    blocks = {a: set(domains.domain_block(str(a))) for a in range(top + 1)}
    for a, block_a in blocks.items():
        assert len(block_a) == 4 and max(block_a) <= 100
        for b, block_b in blocks.items():
            assert (not block_a & block_b) == (abs(a - b) >= 4), (a, b)


@pytest.mark.parametrize(
    'value, needle',
    [
        (
            '98',
            'ROS_DOMAIN_ID=98: the tests use the 4 domains 98..101, which must lie within 0..100',
        ),
        ('101', 'use ROS_DOMAIN_ID in 0..97'),
        ('-1', 'ROS_DOMAIN_ID=-1'),
        ('abc', "ROS_DOMAIN_ID='abc' is not an integer"),
        ('4.5', "ROS_DOMAIN_ID='4.5' is not an integer"),
    ],
)
def test_values_whose_block_leaves_the_range_are_refused(value, needle):
    with pytest.raises(domains.DomainError) as err:
        domains.domain_block(value)
    assert needle in str(err.value) and '\n' not in str(err.value)


def test_next_domain_goes_round_the_block(monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', '20')
    got = [domains.next_domain() for _ in range(8)]
    assert set(got) == {20, 21, 22, 23}
    assert all(a != b for a, b in zip(got, got[1:]))


def test_report_fixture_domains(domain_id, fresh_domain_id):
    # Prints what the fixtures hand out; two child runs of this test are compared below.
    got = [domain_id] + [fresh_domain_id() for _ in range(6)]
    assert all(d in domains.run_block() for d in got)
    print(f'\nFIXTURE-DOMAINS {" ".join(map(str, got))}')


def _child_run(value: str | None, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != domains.ENV}
    if value is not None:
        env[domains.ENV] = value
    with domains.unguarded():  # children outside this run's block that start no ROS graph
        return subprocess.run(
            [sys.executable, '-m', 'pytest', '-p', 'no:cacheprovider', '-s', str(HERE), *args],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )


def test_two_runs_with_different_ros_domain_ids_use_disjoint_domains():
    used = {}
    for value in ('10', '14', '12', None):
        run = _child_run(value, '-k', 'test_report_fixture_domains')
        assert run.returncode == 0, run.stdout + run.stderr
        found = re.search(r'^FIXTURE-DOMAINS ([\d ]+)$', run.stdout, re.M)
        assert found, run.stdout
        used[value] = set(map(int, found.group(1).split()))
        header = re.search(r'^ROS domains of this run: (\d+)\.\.(\d+)', run.stdout, re.M)
        assert header, run.stdout
        assert used[value] == set(range(int(header[1]), int(header[2]) + 1))
    assert used['10'] == {10, 11, 12, 13} and used['14'] == {14, 15, 16, 17}
    assert not used['10'] & used['14']  # 4 apart: disjoint
    assert used['10'] & used['12']  # closer: they overlap (the caller's responsibility)
    assert used[None] == {42, 43, 44, 45}  # unset: the documented default, not the pid


@pytest.mark.parametrize(
    'value, start', [('98', 'ERROR: ROS_DOMAIN_ID=98: '), ('x', "ERROR: ROS_DOMAIN_ID='x' is not")]
)
def test_a_bad_ros_domain_id_stops_the_run_with_one_line(value, start):
    run = _child_run(value, '--collect-only', '-q')
    assert run.returncode == 4, run.stdout + run.stderr
    assert 'Traceback' not in run.stdout + run.stderr
    lines = [line for line in (run.stdout + run.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(start), lines


def test_guards_refuse_other_domains_in_this_run():
    import rclpy
    from rclpy.context import Context

    block = domains.run_block()
    outside = block[-1] + 1 if block[-1] < domains.HIGHEST_DOMAIN_ID else block[0] - 1
    ctx = Context()
    with pytest.raises(domains.DomainError, match=f'ROS domain {outside}, outside'):
        rclpy.init(context=ctx, domain_id=outside)
    assert not ctx.ok()  # shut down again, before any node could join that domain
    ctx = Context()
    rclpy.init(context=ctx)  # no domain given: the environment's, the block's first
    try:
        assert ctx.get_domain_id() == block[0]
    finally:
        ctx.try_shutdown()
    env = dict(os.environ, ROS_DOMAIN_ID=str(outside))
    with pytest.raises(domains.DomainError, match=f'ROS_DOMAIN_ID={outside}'):
        subprocess.run(['true'], env=env, check=True)
    with domains.unguarded():
        subprocess.run(['true'], env=env, check=True)
    subprocess.run(['true'], env=dict(os.environ, ROS_DOMAIN_ID=str(block[-1])), check=True)


class Listeners:
    """Plain rclpy clients, one per domain, each in its own context."""

    def __init__(self, domain_ids):
        import rclpy
        from rclpy.context import Context

        self.nodes = {}
        for d in domain_ids:
            ctx = Context()
            rclpy.init(context=ctx, domain_id=d)
            self.nodes[d] = rclpy.create_node(f'domain_listener_{d}', context=ctx)

    def sees(self, d, name):
        return name in self.nodes[d].get_node_names()

    def wait(self, d, name, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not self.sees(d, name):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)  # polling the graph cache, which DDS discovery fills
        return True

    def close(self):
        for node in self.nodes.values():
            ctx = node.context
            node.destroy_node()
            ctx.try_shutdown()


def _seen_only_in(listeners, home, name):
    """Wait until the listener in ``home`` sees ``name``; then give the others as long again."""
    t0 = time.monotonic()
    assert listeners.wait(home, name, 15.0), f'{name} not discovered in its domain {home}'
    took = time.monotonic() - t0
    others = [d for d in listeners.nodes if d != home]
    deadline = time.monotonic() + max(took, 1.0)
    while time.monotonic() < deadline:
        heard = [d for d in others if listeners.sees(d, name)]
        assert not heard, f'{name} (domain {home}) is seen from domain(s) {heard}'
        time.sleep(0.02)
    return took


def test_nodes_run_in_their_block_domain_and_are_unseen_from_the_others(
    domain_id, fresh_domain_id
):
    block = domains.run_block()
    listeners = Listeners(block)
    try:
        params = node_parameters(build_config(), 0.01, 'lockstep', False, True)
        with InProcessGraph(params, domain_id=domain_id, nodes=('plant',)) as g:
            assert g.plant.context.get_domain_id() == domain_id and domain_id in block
            took = _seen_only_in(listeners, domain_id, 'piezo_plant')
        print(
            f'\nin-process plant in domain {domain_id}: discovered there in {took:.2f} s, '
            f'not from {[d for d in block if d != domain_id]}'
        )
        # A node executable gets its domain from the environment the tests give it.
        other = fresh_domain_id()
        assert other != domain_id
        proc = subprocess.Popen(
            [executable('plant_node'), '--ros-args', '-r', '__node:=domain_probe_plant'],
            env=dict(os.environ, ROS_DOMAIN_ID=str(other)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            took = _seen_only_in(listeners, other, 'domain_probe_plant')
        finally:
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        print(f'plant_node in domain {other}: discovered there in {took:.2f} s')
    finally:
        listeners.close()
