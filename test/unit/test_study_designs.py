"""Where the study's tuned designs come from, and the tables it prints.

The tuned files are the package's own: the same designs whatever the working directory, and a
``config/`` folder in the working directory is never read. The tables are checked against
hand-made result dicts (each value written by hand in SI units, its printed form worked out by
hand in nm and %), so a value printed under another column's heading fails.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ude_piezo_control import study
from ude_piezo_control.config import build_config

REPO = Path(__file__).resolve().parents[2]
REPO_CONFIG = REPO / 'config'


def _decoy(text: str, frequency_hz: float) -> str:
    """A valid tuned file like ``text`` but for ``frequency_hz`` and with k = 1e5 1/s."""
    lines = []
    for line in text.splitlines():
        key = line.strip().split(':')[0]
        if key == 'error_gain_per_s':
            line = line.split(':')[0] + ': 100000.0'
        elif key in ('frequency_hz', 'internal_model_frequency_hz'):
            line = line.split(':')[0] + f': {frequency_hz!r}'
        lines.append(line)
    return '\n'.join(lines) + '\n'


@pytest.fixture
def decoy_cwd(tmp_path, monkeypatch):
    """Run in ``tmp_path`` holding ``config/`` with decoy tuned files at 700 and 1100 Hz."""
    text = (REPO_CONFIG / 'tuned_default_1100hz.yaml').read_text()
    (tmp_path / 'config').mkdir()
    for f in (700.0, 1100.0):
        (tmp_path / 'config' / f'tuned_default_{f:g}hz.yaml').write_text(_decoy(text, f))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_tuned_designs_are_found_from_another_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert study.tuned_dirs(), 'no package config directory found'
    files = study.tuned_files()
    assert {100.0, 1100.0} <= set(files)
    for f in (100.0, 1100.0):
        got = study.load_controller(study.tuned_yaml('default', f))
        want = study.load_controller(REPO_CONFIG / f'tuned_default_{f:g}hz.yaml')
        assert got == want
    d = study.Designer(build_config('default'), tuned_mode='rescale').design('ude:tuned', 1100.0)
    assert d.source.startswith('tuned file ') and d.source.endswith('tuned_default_1100hz.yaml')


def test_a_config_folder_in_the_working_directory_is_not_read(decoy_cwd):
    package_1100 = study.load_controller(REPO_CONFIG / 'tuned_default_1100hz.yaml')
    assert all(not Path(p).is_relative_to(decoy_cwd) for p in study.tuned_dirs())
    assert 700.0 not in study.tuned_files()
    designer = study.Designer(build_config('default'), tuned_mode='rescale')
    exact = designer.design('ude:tuned', 1100.0)
    assert exact.ude == package_1100 and exact.ude.error_gain_per_s != 1.0e5
    # No package file at 700 Hz: the package's 500 Hz design rescaled (nearest in log f),
    # not the working directory's tuned_default_700hz.yaml.
    package_500 = study.load_controller(REPO_CONFIG / 'tuned_default_500hz.yaml')
    moved = designer.design('ude:tuned', 700.0)
    assert moved.source.startswith('rescaled from ') and 'tuned_default_500hz' in moved.source
    assert moved.ude == study.rescale_design(package_500, 700.0)


def test_explicit_dirs_replace_the_package_config(decoy_cwd):
    cfg = build_config('default')
    d = study.Designer(cfg, tuned_mode='rescale', dirs=[decoy_cwd / 'config'])
    assert d.design('ude:tuned', 700.0).ude.error_gain_per_s == 1.0e5
    assert study.tuned_design(cfg, 700.0, dirs=[decoy_cwd / 'config']).ude.error_gain_per_s == (
        1.0e5
    )
    with pytest.raises(ValueError, match='no tuned_default'):
        study.tuned_design(cfg, 700.0, mode='rescale', dirs=[decoy_cwd])


def test_ament_index_share_directory(tmp_path, monkeypatch):
    from ude_piezo_control.study import designs

    prefix = tmp_path / 'install'
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
    marker.mkdir(parents=True)
    (marker / 'ude_piezo_control').write_text('')
    config = prefix / 'share' / 'ude_piezo_control' / 'config'
    config.mkdir(parents=True)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert designs._ament_config() == config
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'elsewhere'))
    assert designs._ament_config() is None
    monkeypatch.delenv('AMENT_PREFIX_PATH')
    assert designs._ament_config() is None


def test_installed_copy_uses_its_share_directory_from_anywhere(decoy_cwd):
    """The installed package (no checkout on sys.path) finds share/ude_piezo_control/config."""
    code = (
        'import sys, ude_piezo_control.study as s\n'
        "print(s.tuned_yaml('default', 1100.0))\n"
        "print(s.tuned_yaml('default', 700.0))\n"
        "print(','.join(m for m in ('matplotlib', 'tqdm', 'rclpy') if m in sys.modules))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    out = subprocess.run(
        [sys.executable, '-c', code],
        cwd=decoy_cwd,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    share = (Path(sys.prefix) / 'share' / 'ude_piezo_control' / 'config').resolve()
    assert out == [str(share / 'tuned_default_1100hz.yaml'), 'None', '']


# --- tables -----------------------------------------------------------------------------------


def _compare_result() -> dict:
    row = {
        'controller': 'pid',
        'frequency_hz': 300.0,
        'rms_error_m': 1.234e-8,
        'max_abs_error_m': 5.6789e-8,
        'rma': 0.0321,
        'rms_ref_error_m': 9.87e-9,
        'startup_max_abs_ref_error_m': 4.321e-7,
        'settling_time_s': 0.0125,
        'stable': False,
        'stable_reason': 'envelope grows',
    }
    return {
        'preset': 'default',
        'duration_s': 0.1,
        'rows': [
            row,
            {
                **row,
                'controller': 'ude:tuned',
                'rms_error_m': math.inf,
                'settling_time_s': None,
                'stable': None,
            },
        ],
        'designs': {'pid@300': 'rule'},
        'notes': ['a note'],
    }


def _columns(table: str, header_start: str) -> list[dict[str, str]]:
    """Each data line below the header, cut at the header's right-aligned column ends."""
    lines = table.splitlines()
    h = next(i for i, ln in enumerate(lines) if ln.startswith(header_start))
    head = lines[h]
    names = ['RMS e_r', 'RMS e_m', 'max |e_m|', 'RMA', 'start-up', 'settle', 'stable']
    ends = [head.index(n) + len(n) for n in names]
    starts = [28 + 8] + ends[:-1]
    rows = []
    for ln in lines[h + 2 :]:
        if not ln.strip():
            break
        rows.append({n: ln[s:e].strip() for n, s, e in zip(names, starts, ends)})
    return rows


def test_compare_table_puts_each_value_under_its_heading():
    table = study.format_compare(_compare_result())
    pid, tuned = _columns(table, 'controller  ')
    assert pid == {
        'RMS e_m': '12.34 nm',
        'max |e_m|': '56.79 nm',
        'RMA': '3.21 %',
        'RMS e_r': '9.87 nm',
        'start-up': '432.10 nm',
        'settle': '12.5 ms',
        'stable': 'NO',
    }
    assert tuned['RMS e_m'] == 'inf' and tuned['stable'] == '?' and tuned['settle'] == 'no'
    assert table.splitlines()[3].startswith('PID (Ziegler-Nichols)       ')
    assert 'not stable:\n  pid at 300 Hz: envelope grows\n  ude:tuned at 300 Hz:' in table


def test_sweep_table_marks_and_units():
    rows = []
    for c, (rms, stable) in {'pid': (2.5e-9, True), 'ude:tuned': (1.0e-8, False)}.items():
        for f in (100.0, 200.0):
            rows.append(
                {
                    'controller': c,
                    'frequency_hz': f,
                    'rms_error_m': rms * f / 100.0,
                    'rms_ref_error_m': 7.0e-9,
                    'rma': 0.015,
                    'startup_max_abs_ref_error_m': 3.0e-7,
                    'settling_time_s': 0.02 if c == 'pid' else None,
                    'stable': stable if f == 100.0 else None,
                }
            )
    result = {
        'preset': 'default',
        'duration_s': 0.2,
        'min_periods': 10,
        'controllers': ['pid', 'ude:tuned'],
        'frequencies_hz': [100.0, 200.0],
        'rows': rows,
    }
    lines = study.format_sweep(result).splitlines()
    i = lines.index('RMS e_m = y_m - y (nm)')
    assert lines[i + 2].split() == ['100', '2.50', '10.00*']
    assert lines[i + 3].split() == ['200', '5.00?', '20.00?']
    j = lines.index('RMA = max|e_m| / p-p y_r (%)')
    assert lines[j + 2].split() == ['100', '1.50', '1.50*']
    k = lines.index('RMS e_r = y_r - y (nm)')
    assert lines[k + 1].split() == ['f', '/', 'Hz', 'pid', 'ude:tuned']
    s = lines.index('settling time (e_r within 2x its RMS; inf: not settled) (ms)')
    assert lines[s + 2].split() == ['100', '20.00', 'inf*']
    u = lines.index('start-up max |e_r| (first 10 ms) (nm)')
    assert lines[u + 2].split() == ['100', '300.00', '300.00*']


def test_map_table_rows_are_dampings_columns_resonances():
    def cell(rms, stable):
        return {'rms_error_m': rms, 'stable': stable}

    result = {
        'frequency_hz': 1100.0,
        'damping_ratios': [0.05, 0.3],
        'resonance_frequencies_hz': [2320.0, 2900.0],
        'maps': {
            'ude:paper': {
                'source': 'configured',
                'presets_stable': False,
                'cells': [
                    [cell(1.0e-8, False), cell(2.0e-8, None)],
                    [cell(8.62e-9, True), cell(2.15e-8, True)],
                ],
            }
        },
    }
    lines = study.format_map(result).splitlines()
    assert lines[2].endswith(': NO')
    assert lines[3].split() == ['zeta', '2320', '2900']
    assert lines[4].split() == ['0.05', 'UNST', '?']
    assert lines[5].split() == ['0.3', '8.62', '21.50']


def test_a_preset_file_wins_over_the_default_file(tmp_path):
    text = (REPO_CONFIG / 'tuned_default_1100hz.yaml').read_text()
    for name in ('default', 'fn-low'):
        (tmp_path / f'tuned_{name}_1100hz.yaml').write_text(text)
    assert study.tuned_yaml('fn-low', 1100.0, [tmp_path]).name == 'tuned_fn-low_1100hz.yaml'
    assert study.tuned_yaml('fn-high', 1100.0, [tmp_path]).name == 'tuned_default_1100hz.yaml'
    # The first directory with a match wins, even with only the default file in it.
    first = tmp_path / 'first'
    first.mkdir()
    (first / 'tuned_default_1100hz.yaml').write_text(text)
    assert study.tuned_yaml('fn-low', 1100.0, [first, tmp_path]).parent == first
