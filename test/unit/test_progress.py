"""The package's one progress bar: counts, stderr only, nothing when disabled."""

from __future__ import annotations

import subprocess
import sys

from ude_piezo_control.progress import ProgressBar
from ude_piezo_control.study import run_pool


def test_disabled_bar_writes_nothing_and_counts_nothing(capsys):
    with ProgressBar('quiet', total=3, enabled=False) as bar:
        bar.advance(2)
        bar.update(5, 10)
    assert (bar.enabled, bar.done, bar.total) == (False, 0, 0)
    assert capsys.readouterr() == ('', '')


def test_bar_counts_runs_and_follows_a_reader(capsys):
    bar = ProgressBar('runs', total=4, unit='run')
    bar.advance()
    bar.advance(2)
    assert (bar.done, bar.total) == (3, 4)
    # A reader's callback: the total becomes known (and changes) while reading.
    bar.update(5, 10)
    assert (bar.done, bar.total) == (5, 10)
    bar.close()
    bar.close()
    out, err = capsys.readouterr()
    assert out == '' and 'runs' in err and '5/10' in err


def test_pool_progress_goes_to_stderr_only(capsys):
    assert run_pool(abs, [-1, -2], workers=1, desc='pool bar', progress=True) == [1, 2]
    out, err = capsys.readouterr()
    assert out == '' and 'pool bar' in err
    run_pool(abs, [-1, -2], workers=1, desc='pool bar', progress=False)
    assert capsys.readouterr() == ('', '')


def test_study_and_progress_import_no_tqdm_matplotlib_or_ros():
    code = (
        'import sys, ude_piezo_control.study, ude_piezo_control.progress\n'
        "print(','.join(m for m in ('tqdm', 'matplotlib', 'rclpy') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == ''
