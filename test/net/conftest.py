"""Helpers of the network tests: a packet capture that tells interfaces apart, and netns hosts.

Capture: one ``tcpdump -i any -y LINUX_SLL2`` of every UDP packet. Linux cooked v2 headers
carry the interface index of each packet, so a single capture gives the loopback count (the
control: the capture does see DDS) and the count on every other interface, including ones that
come up during the run. RTPS packets are recognised by the protocol's magic ``RTPS`` at the
start of the UDP payload (IPv4 and IPv6), and, independently of the magic, by the UDP ports of
the run's DDS domain (7400 + 250 * domain .. + 250, the Fast DDS/RTPS port mapping).

tcpdump comes from Debian's packages (``tools/install_system_deps.sh``); without it, or without
the right to capture, the tests fail with the reason.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest


@pytest.fixture(autouse=True, scope='module')
def _no_zombie_shared_memory():
    """The graph tests before these SIGKILL nodes on purpose: their Fast DDS segments go first
    (``ude_test_domains.clean_zombie_shared_memory``)."""
    import ude_test_domains

    ude_test_domains.clean_zombie_shared_memory()
    yield


LINKTYPE_LINUX_SLL2 = 276
RTPS_MAGIC = b'RTPS'
PORT_BASE, DOMAIN_GAIN = 7400, 250
INSTALL_HINT = 'run tools/install_system_deps.sh (as root) to install tcpdump'


def tcpdump_path() -> str:
    """tcpdump's path; fails the test (never skips) when it is not installed."""
    for path in (shutil.which('tcpdump'), '/usr/sbin/tcpdump', '/usr/bin/tcpdump'):
        if path and os.access(path, os.X_OK):
            return path
    pytest.fail(f'tcpdump not found: {INSTALL_HINT}', pytrace=False)


def domain_ports(domain_id: int) -> range:
    """UDP ports of one DDS domain under the RTPS well-known port mapping."""
    start = PORT_BASE + DOMAIN_GAIN * domain_id
    return range(start, start + DOMAIN_GAIN)


def ephemeral_ports() -> range:
    """The kernel's ephemeral port range: other programs' UDP sockets get ports from it."""
    low, high = Path('/proc/sys/net/ipv4/ip_local_port_range').read_text().split()
    return range(int(low), int(high) + 1)


@dataclass(frozen=True)
class Packet:
    """One captured UDP datagram."""

    ifindex: int
    src: str
    dst: str
    sport: int
    dport: int
    rtps: bool


def parse_pcap(data: bytes) -> list[Packet]:
    """UDP packets of a LINUX_SLL2 pcap file (other packets are ignored)."""
    if len(data) < 24:
        raise ValueError(f'pcap file too short ({len(data)} bytes)')
    magic = data[:4]
    if magic in (b'\xd4\xc3\xb2\xa1', b'\x4d\x3c\xb2\xa1'):
        end = '<'
    elif magic in (b'\xa1\xb2\xc3\xd4', b'\xa1\xb2\x3c\x4d'):
        end = '>'
    else:
        raise ValueError(f'not a pcap file (magic {magic.hex()})')
    linktype = struct.unpack(end + 'I', data[20:24])[0] & 0x0FFFFFFF
    if linktype != LINKTYPE_LINUX_SLL2:
        raise ValueError(f'pcap link type {linktype}, expected LINUX_SLL2 ({LINKTYPE_LINUX_SLL2})')
    out = []
    off = 24
    while off + 16 <= len(data):
        incl = struct.unpack(end + 'I', data[off + 8 : off + 12])[0]
        frame = data[off + 16 : off + 16 + incl]
        off += 16 + incl
        if len(frame) < 20:
            continue
        proto, _res, ifindex = struct.unpack('>HHI', frame[:8])  # SLL2 fields: big endian
        ip = frame[20:]
        if proto == 0x0800 and len(ip) >= 20 and ip[9] == 17:
            ihl = (ip[0] & 0x0F) * 4
            src, dst = '.'.join(map(str, ip[12:16])), '.'.join(map(str, ip[16:20]))
            udp = ip[ihl:]
        elif proto == 0x86DD and len(ip) >= 40 and ip[6] == 17:
            src, dst = ip[8:24].hex(), ip[24:40].hex()
            udp = ip[40:]
        else:
            continue
        if len(udp) < 8:
            continue
        sport, dport = struct.unpack('>HH', udp[:4])
        out.append(Packet(ifindex, src, dst, sport, dport, udp[8:12] == RTPS_MAGIC))
    return out


def interfaces(netns: str | None = None) -> dict[int, str]:
    """{ifindex: name} of the interfaces (of a network namespace, if given)."""
    if netns is None:
        root = Path('/sys/class/net')
        return {int((p / 'ifindex').read_text()): p.name for p in root.iterdir()}
    out = subprocess.run(
        ['ip', 'netns', 'exec', netns, 'ip', '-o', 'link', 'show'],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    found = {}
    for line in out.splitlines():
        m = re.match(r'(\d+):\s+([^:@\s]+)', line)
        if m:
            found[int(m.group(1))] = m.group(2)
    return found


class Capture:
    """``tcpdump -i any`` of every UDP packet into ``path`` while the ``with`` block runs."""

    def __init__(self, path: Path, netns: str | None = None) -> None:
        self.path = Path(path)
        self.netns = netns
        self.proc: subprocess.Popen[bytes] | None = None
        self.stderr_path = self.path.with_suffix('.stderr')
        self.packets: list[Packet] = []
        self.report = ''

    def __enter__(self) -> 'Capture':
        cmd = [
            tcpdump_path(),
            '-i',
            'any',
            '-y',
            'LINUX_SLL2',
            '-n',
            '-U',
            '--immediate-mode',
            '-s',
            '256',
            '-w',
            str(self.path),
            'udp',
        ]
        if self.netns:
            cmd = ['ip', 'netns', 'exec', self.netns] + cmd
        self._err = open(self.stderr_path, 'wb')
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._err)
        deadline = time.monotonic() + 15.0
        while 'listening on' not in self.stderr_path.read_text(errors='replace'):
            if self.proc.poll() is not None:
                self._err.close()
                pytest.fail(
                    f'tcpdump could not capture (exit {self.proc.returncode}): '
                    f'{self.stderr_path.read_text(errors="replace").strip()}',
                    pytrace=False,
                )
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail('tcpdump did not start listening within 15 s', pytrace=False)
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """End tcpdump (SIGINT flushes its file) and read what it captured."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None
        self._err.close()
        self.report = self.stderr_path.read_text(errors='replace')
        if self.path.exists():
            self.packets = parse_pcap(self.path.read_bytes())

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def dropped(self) -> int | None:
        """Packets the kernel dropped (from tcpdump's closing report)."""
        m = re.search(r'(\d+) packets? dropped by kernel', self.report)
        return int(m.group(1)) if m else None


def venv_env(**extra: str) -> dict[str, str]:
    """This environment for a child process, with the venv's bin first on PATH."""
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env['PATH'] = bindir + os.pathsep + env.get('PATH', '')
    env.setdefault('AMENT_PREFIX_PATH', str(Path(sys.executable).parent.parent))
    env.update(extra)
    return env


# Taken while this module is being imported: later, sys.modules['conftest'] may be another
# test directory's conftest (they share the module name).
_SELF = sys.modules[__name__]


@pytest.fixture
def net():
    """These helpers, as a fixture (test dirs share the module name ``conftest``)."""
    return _SELF
