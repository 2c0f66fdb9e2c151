"""Imports point inward: the pure layers load no rclpy, no matplotlib."""

import subprocess
import sys

import pytest

FORBIDDEN = ('rclpy', 'matplotlib', 'std_msgs')


@pytest.mark.parametrize(
    'module',
    [
        'ude_piezo_control.core.simulate',
        'ude_piezo_control.core.kernel',
        'ude_piezo_control.analysis.linear',
        'ude_piezo_control.analysis.metrics',
        'ude_piezo_control.analysis.identify',
        'ude_piezo_control.analysis.identify_runs',
        'ude_piezo_control.core.excitation',
        'ude_piezo_control.config',
    ],
)
def test_pure_layers_import_no_ros_or_plotting(module):
    code = (
        f'import sys, {module}\n'
        f'bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n'
        'print(",".join(bad))'
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == ''
