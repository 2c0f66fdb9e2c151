"""The bag layer is used offline: importing it must not pull in rclpy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_bag_modules_do_not_import_rclpy() -> None:
    code = (
        'import sys\n'
        f'sys.path.insert(0, {str(REPO)!r})\n'
        'import ude_piezo_control.bag.cdr, ude_piezo_control.bag.writer\n'
        'import ude_piezo_control.bag.reader, ude_piezo_control.bag.recover\n'
        'print(sorted(m for m in sys.modules if m.split(".")[0] in {"rclpy", "std_msgs"}))\n'
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == '[]'
