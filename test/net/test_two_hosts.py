"""The closed loop across two hosts: two network namespaces joined by a veth pair.

Host A (10.231.0.1) runs plant_node and recorder_node, host B (10.231.0.2) reference_node and
controller_node, each node its own process started from its executable with a parameter file,
in lockstep. Discovery is set up for the link only, in the two ways the README gives for two
real machines:

- ``xml``: a Fast DDS profile (FASTRTPS_DEFAULT_PROFILES_FILE) with a UDPv4 transport
  restricted to the host's veth address (interface whitelist), no built-in transports (so no
  shared memory between the namespaces, which share /dev/shm) and unicast discovery to the two
  addresses only (initial peers);
- ``env``: environment variables only: ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET,
  ROS_STATIC_PEERS=<the other host>, FASTDDS_BUILTIN_TRANSPORTS=UDPv4.

The plant waits for a start message (autostart False, as ``ude-piezo experiment --processes``
runs it): a starter in host A publishes /piezo_plant/start once the ROS graph shows every
publisher and subscription of the loop and discovery has had a moment to settle on both sides.
(With autostart True the first sample can be lost: the plant's gate counts its own matches, and
a Fast DDS volatile reader that matches the plant's writer later drops what was sent before.)
The starter stays as a witness: it subscribes the compared topics with the loop's QoS and ends
once it holds every sample of each, so the recorder is stopped when nothing is in flight to host
A any more (a condition with a timeout, not a fixed wait).

The recorded displacement, voltage and reference must equal the offline core's within 1e-12
of their peak-to-peak, and a capture on host A's veth must see the loop's RTPS traffic (the
loop really ran over the link). Without the right to create namespaces (CAP_NET_ADMIN) the
test is skipped with the reason; every namespace and process is removed at the end.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.nodes.graph import executable, node_parameters

ADDR = {'a': '10.231.0.1', 'b': '10.231.0.2'}
PREFIX = 24
STEPS = 5000
RUN_TIMEOUT_S = 45.0
#: After the plant ends: the longest wait for the last samples to reach host A.
DRAIN_TIMEOUT_S = 15.0
#: The recorded topics compared with the offline core (and witnessed by the starter).
CHECKED = ('/displacement', '/voltage', '/reference', '/ude_controller/tracking_error')
#: Variables of the caller's environment that would change discovery; each run sets its own.
DISCOVERY_VARS = (
    'ROS_AUTOMATIC_DISCOVERY_RANGE',
    'ROS_LOCALHOST_ONLY',
    'ROS_STATIC_PEERS',
    'FASTRTPS_DEFAULT_PROFILES_FILE',
    'FASTDDS_DEFAULT_PROFILES_FILE',
    'FASTDDS_BUILTIN_TRANSPORTS',
    'RMW_IMPLEMENTATION',
)

PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>link_only</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>{own}</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="two_hosts" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>link_only</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <initialPeersList>
          <locator><udpv4><address>{own}</address></udpv4></locator>
          <locator><udpv4><address>{peer}</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


#: Runs in host A: starts the plant once the graph is complete (see the module docstring),
#: repeats the start (the plant ignores repeats) until the loop's first sample is seen, then
#: witnesses the run: it ends (status 0) once it has received every sample of every checked
#: topic, i.e. nothing the recorder must get is still on its way into host A.
STARTER = r"""
import sys, time
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Empty, Float64

SETTLE_S, TIMEOUT_S, STEPS = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
CHECKED = sys.argv[4:]
# Subscriptions: the controller's, the recorder's and (for the checked topics) this starter's.
WANT = {'/displacement': (1, 3), '/voltage': (1, 3), '/reference': (1, 3),
        '/ude_controller/tracking_error': (1, 2), '/clock': (1, 2), '/piezo_plant/start': (0, 1)}
rclpy.init()
node = Node('two_hosts_starter')
pub = node.create_publisher(Empty, '/piezo_plant/start', 10)
got = {t: 0 for t in CHECKED}
def counter(topic):
    def cb(_msg):
        got[topic] += 1
    return cb
# The loop's QoS (reliable, KEEP_LAST 10000: more than a run's samples, nothing is dropped).
for t in CHECKED:
    node.create_subscription(Float64, t, counter(t),
                             QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE))
deadline = time.monotonic() + TIMEOUT_S
def counts():
    return {t: (node.count_publishers(t), node.count_subscribers(t)) for t in WANT}
while not (pub.get_subscription_count() >= 1 and all(
        p >= WANT[t][0] and s >= WANT[t][1] for t, (p, s) in counts().items())):
    rclpy.spin_once(node, timeout_sec=0.05)
    if time.monotonic() > deadline:
        print(f'starter: graph incomplete after {TIMEOUT_S} s: {counts()}', flush=True)
        sys.exit(3)
print(f'starter: graph complete: {counts()}', flush=True)
end = time.monotonic() + SETTLE_S
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
n = 0
while not got['/displacement']:
    pub.publish(Empty())
    n += 1
    end = time.monotonic() + 0.5
    while not got['/displacement'] and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    if time.monotonic() > deadline:
        print('starter: no sample after the start', flush=True)
        sys.exit(4)
print(f'starter: loop running after {n} start message(s)', flush=True)
while min(got.values()) < STEPS:
    rclpy.spin_once(node, timeout_sec=0.05)
    if time.monotonic() > deadline:
        print(f'starter: samples received by the deadline: {got} of {STEPS}', flush=True)
        sys.exit(5)
print(f'starter: every sample arrived: {got}', flush=True)
node.destroy_node()
rclpy.shutdown()
"""
SETTLE_S = 1.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(['ip', *args], capture_output=True, text=True, check=check, timeout=20)


class Hosts:
    """Two network namespaces ``a`` and ``b`` joined by a veth pair, and their processes."""

    def __init__(self) -> None:
        tag = str(os.getpid())
        self.ns = {'a': f'udepiezo{tag}a', 'b': f'udepiezo{tag}b'}
        self.veth = {'a': f'vude{tag}a', 'b': f'vude{tag}b'}
        self.procs: list[subprocess.Popen[bytes]] = []
        self.created: list[str] = []

    def create(self) -> None:
        _remove_stale()
        for host in 'ab':
            _ip('netns', 'add', self.ns[host])
            self.created.append(self.ns[host])
        _ip('link', 'add', self.veth['a'], 'type', 'veth', 'peer', 'name', self.veth['b'])
        for host in 'ab':
            ns, dev = self.ns[host], self.veth[host]
            _ip('link', 'set', dev, 'netns', ns)
            _ip('-n', ns, 'addr', 'add', f'{ADDR[host]}/{PREFIX}', 'dev', dev)
            _ip('-n', ns, 'link', 'set', dev, 'up')
            _ip('-n', ns, 'link', 'set', 'lo', 'up')

    def start(
        self, host: str, cmd: list[str], env: dict[str, str], log: Path
    ) -> subprocess.Popen[bytes]:
        with open(log, 'wb') as out:
            proc = subprocess.Popen(
                ['ip', 'netns', 'exec', self.ns[host], *cmd],
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for ns in self.created:
            # Anything still inside one of our namespaces was started by this test.
            pids = _ip('netns', 'pids', ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip('netns', 'del', ns, check=False)  # removes the veth end inside it too
        _ip('link', 'del', self.veth['a'], check=False)  # only if it never left this netns
        self.created = []


def _remove_stale() -> None:
    """Delete namespaces left by an earlier run of this test that was killed (dead pid)."""
    listing = _ip('netns', 'list', check=False).stdout
    for name in re.findall(r'^(udepiezo(\d+)[ab])\b', listing, flags=re.M):
        ns, pid = name
        if not Path(f'/proc/{pid}').exists():
            for p in _ip('netns', 'pids', ns, check=False).stdout.split():
                try:
                    os.kill(int(p), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip('netns', 'del', ns, check=False)


@pytest.fixture
def hosts():
    h = Hosts()
    try:
        h.create()
    except FileNotFoundError as exc:
        h.close()
        pytest.skip(
            f'cannot create network namespaces: {exc} (install iproute2: '
            'tools/install_system_deps.sh)'
        )
    except subprocess.CalledProcessError as exc:
        h.close()
        reason = (exc.stderr or '').strip() or f'exit status {exc.returncode}'
        msg = (
            f'cannot create network namespaces (needs CAP_NET_ADMIN): {" ".join(exc.cmd)}: '
            f'{reason}'
        )
        print(f'\nSKIPPED: {msg}')
        pytest.skip(msg)
    try:
        yield h
    finally:
        h.close()


def _params_file(path: Path, node: str, params: dict) -> Path:
    path.write_text(yaml.safe_dump({node: {'ros__parameters': params}}))
    return path


def _discovery_env(variant: str, host: str, tmp: Path) -> dict[str, str]:
    peer = ADDR['b' if host == 'a' else 'a']
    if variant == 'xml':
        profile = tmp / f'fastdds_{host}.xml'
        profile.write_text(PROFILE.format(own=ADDR[host], peer=peer))
        return {
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
            'FASTRTPS_DEFAULT_PROFILES_FILE': str(profile),
        }
    return {
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
        'ROS_STATIC_PEERS': peer,
        'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4',
    }


def _tail(path: Path, n: int = 6) -> str:
    try:
        return ' | '.join(path.read_text(errors='replace').strip().splitlines()[-n:])
    except OSError:
        return '(no log)'


@pytest.mark.parametrize('variant', ['xml', 'env'])
def test_closed_loop_across_two_hosts_equals_one_process(variant, hosts, tmp_path, net, domain_id):
    cfg = build_config(frequency_hz=1100.0)
    duration = STEPS * cfg.sample_period_s
    params = node_parameters(cfg, duration, 'lockstep', recording=True, autostart=False)
    # The diagnostics one message per sample (the starter counts them as they arrive).
    params['ude_controller']['diagnostics'] = 'per_sample'
    bag_dir = tmp_path / 'bag'
    files = {
        node: _params_file(tmp_path / f'{node}.yaml', node, params[node])
        for node in ('piezo_plant', 'reference_generator', 'ude_controller')
    }
    files['loop_recorder'] = _params_file(
        tmp_path / 'loop_recorder.yaml',
        'loop_recorder',
        {'mode': 'lockstep', 'qos_reliability': 'reliable', 'bag_directory': str(bag_dir)},
    )
    base = net.venv_env(ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1')
    for name in DISCOVERY_VARS:
        base.pop(name, None)
    envs = {h: {**base, **_discovery_env(variant, h, tmp_path)} for h in 'ab'}
    layout = [
        ('a', 'recorder_node', 'loop_recorder'),
        ('b', 'reference_node', 'reference_generator'),
        ('b', 'controller_node', 'ude_controller'),
        ('a', 'plant_node', 'piezo_plant'),
    ]
    logs = {exe: tmp_path / f'{exe}.log' for _h, exe, _n in layout}
    logs['starter'] = tmp_path / 'starter.log'

    with net.Capture(tmp_path / 'veth_a.pcap', netns=hosts.ns['a']) as cap:
        procs = {
            exe: hosts.start(
                h,
                [executable(exe), '--ros-args', '--params-file', str(files[node])],
                envs[h],
                logs[exe],
            )
            for h, exe, node in layout
        }
        starter = [
            sys.executable,
            '-c',
            STARTER,
            str(SETTLE_S),
            str(RUN_TIMEOUT_S + DRAIN_TIMEOUT_S),
            str(STEPS),
            *CHECKED,
        ]
        procs['starter'] = hosts.start('a', starter, envs['a'], logs['starter'])
        t0 = time.monotonic()
        plant = procs['plant_node']
        while plant.poll() is None:
            for exe, proc in procs.items():
                rc = proc.poll()
                if exe != 'plant_node' and not (rc is None or (exe == 'starter' and rc == 0)):
                    pytest.fail(f'{exe} exited with {rc}: {_tail(logs[exe])}', pytrace=False)
            if time.monotonic() - t0 > RUN_TIMEOUT_S:
                pytest.fail(
                    f'no end of the run within {RUN_TIMEOUT_S:.0f} s; '
                    + '; '.join(f'{exe}: {_tail(log)}' for exe, log in logs.items()),
                    pytrace=False,
                )
            time.sleep(0.05)
        wall = time.monotonic() - t0
        assert plant.returncode == 0, _tail(logs['plant_node'])
        # What is in flight reaches host A: the starter ends once it has every checked sample.
        try:
            procs['starter'].wait(timeout=DRAIN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(
                f'samples still missing {DRAIN_TIMEOUT_S:.0f} s after the plant ended: '
                f'{_tail(logs["starter"])}',
                pytrace=False,
            )
        assert procs['starter'].returncode == 0, _tail(logs['starter'])
        rec = procs['recorder_node']
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=15)
    assert rec.returncode == 0, _tail(logs['recorder_node'])

    bag = read_bag(bag_dir)
    core = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=STEPS)
    truths = {
        '/displacement': core.measurement_m,
        '/voltage': core.command_v,
        '/reference': core.reference_m,
        '/ude_controller/tracking_error': core.tracking_error_m,
    }
    assert set(truths) == set(CHECKED)
    for topic, truth in truths.items():
        got = bag[topic].values
        assert got.size == STEPS, f'{topic}: recorded {got.size} of {STEPS}'
        err = float(np.max(np.abs(got - truth)))
        assert err <= 1e-12 * np.ptp(truth), f'{topic}: max |error| {err:g}'
    assert np.ptp(bag['/displacement'].values) > 1.5e-6  # the loop moved: not vacuous

    # The loop ran over the link: host A's veth carried RTPS both ways, the loop's samples
    # included (/displacement and /clock out, /voltage and /reference in, for every sample).
    names = net.interfaces(hosts.ns['a'])
    veth = [i for i, n in names.items() if n == hosts.veth['a']]
    on_veth = [p for p in cap.packets if p.ifindex in veth and p.rtps]
    ways = Counter('a->b' if p.src == ADDR['a'] else 'b->a' for p in on_veth)
    print(
        f'\n[{variant}] {STEPS} samples in {wall:.1f} s (processes started to plant done) '
        f'across the veth pair; RTPS packets on host A veth: {dict(ways)}; recorded '
        f'{ {t: d.count for t, d in bag.topics.items()} }'
    )
    assert ways['a->b'] >= STEPS and ways['b->a'] >= STEPS, ways
    assert {p.dst for p in on_veth} <= {ADDR['a'], ADDR['b']} | {'239.255.0.1'}
