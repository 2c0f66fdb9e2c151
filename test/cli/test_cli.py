"""The ``ude-piezo`` command line: help, JSON output, one-line errors."""

import json
import os
import shutil
import subprocess
import sys

import matplotlib.image
import numpy as np
import pytest

EXE = shutil.which('ude-piezo') or None


def run(*args, env=None):
    cmd = [EXE] if EXE else [sys.executable, '-m', 'ude_piezo_control.cli']
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=300, env=env)


def test_help_on_every_subcommand():
    top = run('--help')
    assert top.returncode == 0 and 'simulate' in top.stdout
    for sub in ['simulate', 'experiment', 'analyze', 'replay', 'design', 'compare', 'sweep']:
        r = run(sub, '--help')
        assert r.returncode == 0 and 'usage' in r.stdout
    for sub in ['simulate', 'experiment']:
        r = run(sub, '--help')
        assert '--frequency' in r.stdout and '--json' in r.stdout
    assert run('bag', 'recover', '--help').returncode == 0


@pytest.mark.parametrize('f, lo, hi', [(100.0, 5e-9, 20e-9), (1100.0, 15e-9, 60e-9)])
def test_simulate_json(f, lo, hi):
    r = run('simulate', '--frequency', str(f), '--duration', '0.2', '--json')
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in [
        'rms_error_m',
        'max_abs_error_m',
        'rma',
        'rms_ref_error_m',
        'max_abs_ref_error_m',
        'stable',
        'frequency_hz',
        'sample_period_s',
        'steps',
        'window_s',
    ]:
        assert key in m
    assert m['stable'] is True
    assert lo < m['rms_error_m'] < hi
    assert m['steps'] == 20000 and m['sample_period_s'] == 1e-5 and m['frequency_hz'] == f
    assert m['max_abs_error_m'] >= m['rms_error_m']
    assert m['rma'] == pytest.approx(m['max_abs_error_m'] / 2e-6, rel=1e-3)


def test_simulate_table_and_unstable_preset():
    r = run('simulate', '--preset', 'low-damping', '--duration', '0.05')
    assert r.returncode == 0
    assert 'RMS' in r.stdout and 'NO' in r.stdout
    j = json.loads(
        run('simulate', '--preset', 'low-damping', '--duration', '0.05', '--json').stdout
    )
    assert j['stable'] is False


@pytest.mark.parametrize(
    'args, needle',
    [
        (['simulate', '--set', 'plant.damping_ratio=-1'], 'damping_ratio'),
        (
            ['simulate', '--set', 'design_model.first_order_gain_m_per_v_s=0'],
            'first_order_gain_m_per_v_s',
        ),
        (['simulate', '--frequency', 'fast'], '--frequency'),
        (['simulate', '--duration', '-1'], '--duration'),
        (['simulate', '--config', '/nonexistent.yaml'], 'nonexistent.yaml'),
        (['simulate', '--preset', 'soft'], 'soft'),
        (['simulate', '--set', 'plant.sample_period_s=0'], 'sample_period_s'),
    ],
)
def test_bad_input_is_one_line_nonzero(args, needle):
    r = run(*args)
    assert r.returncode != 0
    assert 'Traceback' not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


METRIC_KEYS = [
    'rms_error_m',
    'max_abs_error_m',
    'rma',
    'rms_ref_error_m',
    'max_abs_ref_error_m',
    'stable',
    'frequency_hz',
    'sample_period_s',
    'steps',
    'window_s',
]


@pytest.mark.parametrize('extra', [[], ['--processes']])
def test_experiment_agrees_with_simulate(extra, tmp_path, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    args = ['--frequency', '1100', '--duration', '0.05', '--json']
    sim = json.loads(run('simulate', *args).stdout)
    r = run('experiment', *args, '--bag', str(tmp_path / 'bag'), *extra, env=env)
    assert r.returncode == 0, r.stderr
    exp = json.loads(r.stdout)
    for key in METRIC_KEYS:
        assert exp[key] == sim[key], key
    assert exp['steps_per_s'] == pytest.approx(exp['steps'] / exp['wall_s'], rel=1e-9)
    assert 0 < exp['wall_s'] < 300  # the run's own wall time, within the subprocess timeout
    # Every sample of the loop's topics; the controller's diagnostics in blocks of 1000.
    assert exp['recorded'] == {
        **{t: 5000 for t in ('/clock', '/reference', '/displacement', '/voltage')},
        '/ude_controller/diagnostics': 5,
    }
    assert (tmp_path / 'bag' / 'metadata.yaml').exists()
    assert (tmp_path / 'bag' / 'bag_0.mcap').exists()


def test_analyze_reproduces_experiment_and_writes_figure(tmp_path, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    bag = tmp_path / 'run'
    exp = json.loads(
        run(
            'experiment',
            '--frequency',
            '100',
            '--duration',
            '0.03',
            '--json',
            '--bag',
            str(bag),
            env=env,
        ).stdout
    )
    r = run('analyze', str(bag), '--json', '--plots', str(tmp_path / 'figs'))
    assert r.returncode == 0, r.stderr
    ana = json.loads(r.stdout)
    for key in METRIC_KEYS:
        assert ana[key] == exp[key], key
    image = matplotlib.image.imread(tmp_path / 'figs' / 'fig6.png')
    assert image.ndim == 3 and min(image.shape[:2]) > 300, image.shape
    assert float(np.std(image[..., :3])) > 0.05  # a decoded picture with something drawn
    bad = tmp_path / 'broken.mcap'
    bad.write_bytes((bag / 'run_0.mcap').read_bytes()[:5000])
    r = run('analyze', str(bad))
    assert r.returncode == 2 and 'broken.mcap' in r.stderr and 'Traceback' not in r.stderr
    r = run('replay', str(bad))
    assert r.returncode == 2 and 'broken.mcap' in r.stderr and 'Traceback' not in r.stderr
