"""A run with ROS_AUTOMATIC_DISCOVERY_RANGE unset sends no DDS packet off loopback.

``ude-piezo experiment --processes`` (four processes, each its own DDS participant) runs while
tcpdump captures every UDP packet on every interface (``-i any``, cooked v2 headers with the
interface index). Asserted: DDS packets on loopback (the control: the capture works and
recognises RTPS, so the test can fail) and none at all on any other interface. Interface
byte counters would not do: other programs on the machine use the network.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections import Counter

#: Every variable that could widen or redirect discovery is removed, to test the default.
UNSET = (
    'ROS_AUTOMATIC_DISCOVERY_RANGE',
    'ROS_LOCALHOST_ONLY',
    'ROS_STATIC_PEERS',
    'FASTRTPS_DEFAULT_PROFILES_FILE',
    'FASTDDS_DEFAULT_PROFILES_FILE',
    'FASTDDS_BUILTIN_TRANSPORTS',
    'RMW_IMPLEMENTATION',
)


def test_default_run_sends_no_dds_packet_off_loopback(tmp_path, net, domain_id):
    env = net.venv_env(ROS_DOMAIN_ID=str(domain_id))
    for name in UNSET:
        env.pop(name, None)
    cmd = [
        os.path.join(os.path.dirname(sys.executable), 'ude-piezo'),
        'experiment',
        '--processes',
        '--duration',
        '0.05',
        '--bag',
        str(tmp_path / 'bag'),
    ]
    with net.Capture(tmp_path / 'capture.pcap') as cap:
        run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=50)
    assert run.returncode == 0, run.stdout + run.stderr
    # Every sample recorded; /clock may hold re-ticks (the plant re-sends a tick after 0.5 s
    # without a command, which a loaded machine can cause).
    counts = dict(
        re.findall(r'(/\S+) (\d+)', run.stdout.split('recorded: ', 1)[1].splitlines()[0])
    )
    assert int(counts['/displacement']) == 5000 and int(counts['/clock']) >= 5000, run.stdout

    names = net.interfaces()
    lo = [i for i, n in names.items() if n == 'lo']
    assert lo, names
    ports = net.domain_ports(domain_id)
    # Ports tell this run's DDS packets apart only if no other program can hold one of them.
    assert ports.stop <= net.ephemeral_ports().start, (ports, net.ephemeral_ports())
    dds = [p for p in cap.packets if p.rtps or p.sport in ports or p.dport in ports]
    on_lo = [p for p in dds if p.ifindex in lo]
    off_lo = [p for p in dds if p.ifindex not in lo]
    per_if = Counter(names.get(p.ifindex, f'ifindex {p.ifindex}') for p in dds)
    print(
        f'\nUDP packets captured: {len(cap.packets)}; DDS packets per interface: '
        f'{dict(per_if)}; RTPS on loopback {sum(p.rtps for p in on_lo)}, '
        f'elsewhere {len(off_lo)} (interfaces: {sorted(names.values())}); '
        f'dropped by kernel: {cap.dropped}'
    )
    assert cap.dropped == 0, cap.report  # a lossy capture proves nothing
    # Nothing on any other interface (eth0 and whatever else exists or comes up).
    assert off_lo == [], [
        f'{names.get(p.ifindex, p.ifindex)} {p.src}:{p.sport} -> {p.dst}:{p.dport}'
        for p in off_lo[:20]
    ]
    # Control: the capture sees this run's DDS traffic, on loopback, between local addresses.
    assert sum(p.rtps for p in on_lo) >= 20, per_if
    assert all(
        p.src.startswith('127.') and p.dst.startswith('127.') for p in on_lo if '.' in p.src
    ), {(p.src, p.dst) for p in on_lo}
