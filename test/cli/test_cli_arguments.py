"""Bad command-line arguments: one line naming the argument and the valid range, exit 2, no
traceback, no hang (`--config /dev/zero` used to read forever)."""

from __future__ import annotations

import subprocess
import sys

import pytest

CLI = [sys.executable, '-m', 'ude_piezo_control.cli']


@pytest.mark.parametrize(
    'argv,named,bound',
    [
        (['experiment', '--domain-id', '-1'], '--domain-id', '0..232'),
        (['experiment', '--domain-id', '300'], '--domain-id', '0..232'),
        (['replay', 'nowhere', '--domain-id', 'x'], '--domain-id', '0..232'),
        (['simulate', '--config', '/dev/zero'], '--config', 'regular file'),
        (['experiment', '--config', '/no/such/file.yaml'], '--config', 'No such file'),
        (['simulate', '--duration', '0'], '--duration', '> 0'),
        (['experiment', '--duration', 'inf'], '--duration', '> 0'),
        (['simulate', '--frequency', '1e-9'], 'frequency_hz', '>= '),
    ],
)
def test_bad_argument_gives_one_line(argv: list[str], named: str, bound: str) -> None:
    proc = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert named in lines[0] and bound in lines[0] and 'Traceback' not in proc.stderr
