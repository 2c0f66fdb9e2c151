"""The runs that used to read ``stable: true`` (issue: "stable: true for runs that are not
stable"), each by its command line, and the shipped designs that must still read true."""

import json

import pytest

from ude_piezo_control.cli import main


def run_cli(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def simulate_json(capsys, *argv):
    code, out, err = run_cli(capsys, 'simulate', *argv, '--json')
    assert code == 0, err
    m = json.loads(out)
    assert isinstance(m['stable_reason'], str) and m['stable_reason']
    return m


@pytest.mark.parametrize('zeta, fn', [('0.1', '2610'), ('0.09', '2900'), ('0.12', '2320')])
def test_bounded_limit_cycle_reads_false(capsys, zeta, fn):
    m = simulate_json(
        capsys,
        '--frequency',
        '100',
        '--set',
        f'plant.damping_ratio={zeta}',
        '--set',
        f'plant.resonance_frequency_hz={fn}',
    )
    assert m['stable'] is False
    assert m['linear_stable'] is False and m['max_abs_pole'] > 1.0
    # The oscillation itself is measured: not periodic with the reference.
    assert m['non_periodic_rms_m'] > m['non_periodic_bound_m']


def test_saturation_at_the_amplifier_not_the_controller_limits(capsys):
    code, out, err = run_cli(
        capsys,
        'simulate',
        '--preset',
        'low-damping',
        '--set',
        'controller.voltage_min_v=-100',
        '--set',
        'controller.voltage_max_v=100',
        '--json',
    )
    if code == 2:  # limits wider than the amplifier's may be refused: one line naming them
        lines = err.strip().splitlines()
        assert len(lines) == 1 and 'voltage' in lines[0]
        return
    assert code == 0, err
    m = json.loads(out)
    assert m['stable'] is False
    assert m['saturated_samples'] > 0  # at the amplifier's -2 .. 12 V


@pytest.mark.parametrize('duration', ['0.5', '1'])
def test_slow_growth_reads_false_where_design_says_unstable(capsys, duration):
    # |z| = 1.00002: the design report's largest pole for these settings.
    args = ['--frequency', '1100', '--set', 'plant.damping_ratio=0.1304']
    m = simulate_json(capsys, *args, '--duration', duration)
    assert m['stable'] is False and m['linear_stable'] is False
    assert 1.0 < m['max_abs_pole'] < 1.0001
    # A growing oscillation that saturates after ~1.1 s.
    g = simulate_json(
        capsys,
        '--frequency',
        '1100',
        '--set',
        'plant.damping_ratio=0.1165',
        '--duration',
        duration,
    )
    assert g['stable'] is False


def test_design_agrees(capsys):
    code, out, _ = run_cli(
        capsys, 'design', '--frequency', '1100', '--set', 'plant.damping_ratio=0.1304'
    )
    assert code == 0 and 'verdict: UNSTABLE (max|z| 1.00002' in out


def test_three_millisecond_run(capsys):
    m = simulate_json(capsys, '--preset', 'low-damping', '--duration', '0.003')
    assert m['stable'] is False and 'too short' in m['stable_reason']  # linear loop unstable
    m = simulate_json(capsys, '--duration', '0.003')
    assert m['stable'] is None and 'too short' in m['stable_reason']
    assert m['linear_stable'] is True


@pytest.mark.parametrize(
    'config',
    [
        'config/paper_100hz.yaml',
        'config/paper_1100hz.yaml',
        'config/tuned_default_100hz.yaml',
        'config/tuned_default_1100hz.yaml',
    ],
)
def test_shipped_designs_read_true(capsys, config):
    m = simulate_json(capsys, '--config', config)
    assert m['stable'] is True and m['linear_stable'] is True
    assert m['saturated_samples'] == 0
