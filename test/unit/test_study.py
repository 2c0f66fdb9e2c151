"""compare and sweeps: every controller x frequency, JSON keys, 2 workers, sane values."""

import json
import math

import pytest

from ude_piezo_control import study
from ude_piezo_control.cli import main
from ude_piezo_control.config import build_config
from ude_piezo_control.core.ude import ControllerParameters

ROW_KEYS = {
    'controller',
    'controller_type',
    'design',
    'frequency_hz',
    'rms_error_m',
    'max_abs_error_m',
    'rma',
    'rms_ref_error_m',
    'startup_max_abs_ref_error_m',
    'settling_time_s',
    'stable',
    'stable_reason',
    'linear_stable',
    'max_abs_pole',
    'max_abs_ref_error_m',
    'duration_s',
    'window_s',
    'source',
}


def run_cli(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_compare_json_has_every_controller_and_frequency(capsys):
    code, out, _ = run_cli(capsys, 'compare', '--json', '--duration', '0.04', '--no-progress')
    assert code == 0
    res = json.loads(out)
    assert set(res) == {
        'command',
        'preset',
        'duration_s',
        'controllers',
        'frequencies_hz',
        'rows',
        'designs',
        'notes',
    }
    assert res['controllers'] == list(study.CONTROLLERS)
    assert res['frequencies_hz'] == [100.0, 1100.0]
    pairs = {(r['controller'], r['frequency_hz']) for r in res['rows']}
    assert pairs == {(c, f) for c in study.CONTROLLERS for f in (100.0, 1100.0)}
    assert len(res['rows']) == 2 * len(study.CONTROLLERS)
    for r in res['rows']:
        assert set(r) == ROW_KEYS
        kind, _, design = r['controller'].partition(':')
        assert (r['controller_type'], r['design']) == (kind, design or 'default')
        assert r['stable'], r
        assert 0.0 < r['rms_error_m'] <= r['max_abs_error_m']
    # The tuned designs at 100 and 1100 Hz come from the tuned files, not a fresh tuning.
    assert 'tuned_default_1100hz.yaml' in res['designs']['ude:tuned@1100']


def test_compare_table_text(capsys):
    code, out, _ = run_cli(
        capsys,
        'compare',
        '--frequency',
        '300',
        '--duration',
        '0.04',
        '--controllers',
        'pid',
        'ude:paper',
        '--no-progress',
        '--no-tune',
    )
    assert code == 0
    lines = [ln for ln in out.splitlines() if ln.startswith(('PID', 'UDE'))]
    assert len(lines) == 2 and all(' 300 ' in ln for ln in lines)
    for word in ('RMS e_m', 'max |e_m|', 'RMA', 'RMS e_r'):
        assert word in out


def test_compare_ranks_the_designs_as_measured():
    """At 1100 Hz over 0.2 s: tuned < paper < inverse-PI+PI < conventional UDE, PID."""
    cfg = build_config('default')
    res = study.compare(cfg, [1100.0], duration_s=0.2)
    rms = {r['controller']: r['rms_error_m'] for r in res['rows']}
    assert rms['ude:tuned'] < rms['ude:paper'] < rms['inverse-pi+pi']
    assert rms['inverse-pi+pi'] < min(rms['ude:conventional'], rms['pid'])
    assert rms['ude:tuned'] < 22.2e-9  # the paper's experimental figure at 1100 Hz


def test_unknown_controller_and_bad_options_are_one_line_errors(capsys):
    code, _, err = run_cli(capsys, 'compare', '--controllers', 'lqr')
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(capsys, 'sweep', '--frequency', '100')
    assert code == 2 and 'frequencies' in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(capsys, 'sweep', '--frequencies', '0', '--no-progress')
    assert code == 2 and 'frequency_hz' in err
    code, _, err = run_cli(capsys, 'sweep', '--workers', '0', '--no-progress')
    assert code == 2 and 'workers' in err


def test_tiny_sweep_two_workers_is_sane_and_deterministic():
    cfg = build_config('default')
    kw = dict(controllers=['pid', 'inverse-pi+pi'], duration_s=0.04, progress=False)
    two = study.frequency_sweep(cfg, [50.0, 200.0, 800.0], workers=2, **kw)
    one = study.frequency_sweep(cfg, [800.0, 50.0, 200.0], workers=1, **kw)
    assert two['rows'] == one['rows']
    assert two['frequencies_hz'] == [50.0, 200.0, 800.0]
    for c in kw['controllers']:
        rms = study.sweep_series(two, 'rms_error_m')[c]
        ref = study.sweep_series(two, 'rms_ref_error_m')[c]
        # Below the resonance the feedback loses gain as f grows: the error grows with f.
        assert rms[0] < rms[1] < rms[2], (c, rms)
        assert all(0.0 < x < 1e-6 for x in rms + ref)
    # 10 periods at least in the window (the second half): at 50 Hz the run lasts 0.4 s.
    row50 = next(r for r in two['rows'] if r['frequency_hz'] == 50.0)
    assert row50['duration_s'] == pytest.approx(0.4)
    assert all(r['stable'] is True for r in two['rows']), two['rows']


def test_sweep_cli_json_and_plot(capsys, tmp_path):
    png = tmp_path / 'sweep.png'
    code, out, _ = run_cli(
        capsys,
        'sweep',
        '--frequencies',
        '100',
        '1100',
        '--controllers',
        'ude:tuned',
        'pid',
        '--duration',
        '0.04',
        '--plot',
        str(png),
        '--json',
        '--no-progress',
    )
    assert code == 0
    res = json.loads(out)
    assert res['plot'] == str(png) and png.stat().st_size > 10000
    assert {(r['controller'], r['frequency_hz']) for r in res['rows']} == {
        (c, f) for c in ('ude:tuned', 'pid') for f in (100.0, 1100.0)
    }


def test_robustness_map_paper_gains_fail_on_low_damping_tuned_do_not(capsys, tmp_path):
    png = tmp_path / 'map.png'
    code, out, _ = run_cli(
        capsys,
        'sweep',
        '--robustness',
        '--frequency',
        '1100',
        '--dampings',
        '0.05',
        '0.3',
        '--resonance-factors',
        '1.0',
        '--duration',
        '0.04',
        '--json',
        '--plot',
        str(png),
        '--no-progress',
    )
    assert code == 0
    res = json.loads(out)
    assert res['damping_ratios'] == [0.05, 0.3]
    paper, tuned = res['maps']['ude:paper'], res['maps']['ude:tuned']
    # DESIGN.md 5: the paper's gains are unstable for zeta < 0.12, stable with more damping.
    assert not paper['cells'][0][0]['stable'] and paper['cells'][1][0]['stable']
    assert tuned['cells'][0][0]['stable'] and tuned['cells'][1][0]['stable']
    assert paper['presets_stable'] is False and tuned['presets_stable'] is True
    assert png.stat().st_size > 10000


def test_rescale_design_moves_the_internal_model():
    p = study.load_controller(study.tuned_yaml('default', 100.0))
    assert p.internal_model_harmonics == (1, 3, 5)
    same = study.rescale_design(p, 100.0)
    assert same == p
    moved = study.rescale_design(p, 300.0)
    # 5 x 300 Hz is above half the lowest resonance of the robustness set (1160 Hz).
    assert moved.internal_model_harmonics == (1, 3)
    assert moved.internal_model_beta_rad2_s2[1] == pytest.approx(
        9.0 * p.internal_model_beta_rad2_s2[1]
    )
    assert moved.internal_model_alpha_rad_s[0] == pytest.approx(
        3.0 * p.internal_model_alpha_rad_s[0]
    )
    assert moved.error_gain_per_s == p.error_gain_per_s


def test_tuned_yaml_lookup(tmp_path):
    assert study.tuned_yaml('low-damping', 1100.0).name == 'tuned_default_1100hz.yaml'
    assert study.tuned_yaml('default', 123.0) is None
    (tmp_path / 'tuned_fn-low_1100hz.yaml').write_text(
        study.tuned_yaml('default', 1100.0).read_text()
    )
    assert study.tuned_yaml('fn-low', 1100.0, [tmp_path]).name == 'tuned_fn-low_1100hz.yaml'
    d = study.tuned_design(build_config('default'), 900.0, mode='rescale')
    assert 'rescaled from' in d.source and 'tuned_default_1100hz' in d.source
    assert d.ude.internal_model_frequency_hz == 900.0


def test_designer_paper_is_the_configured_controller():
    cfg = build_config('default', overrides=['controller.error_gain_per_s=1.0e5'])
    d = study.Designer(cfg).design('ude:paper', 100.0)
    assert d.ude == ControllerParameters(error_gain_per_s=1e5, internal_model_frequency_hz=100.0)
    with pytest.raises(ValueError, match='controller'):
        study.Designer(cfg).design('lqr', 100.0)


def test_run_pool_keeps_task_order():
    out = study.run_pool(math.sqrt, [9.0, 4.0, 1.0, 16.0], workers=2, progress=False)
    assert out == [3.0, 2.0, 1.0, 4.0]


@pytest.mark.parametrize('old, new', [('paper-ude', 'ude:paper'), ('tuned-ude', 'ude:tuned')])
def test_the_old_row_names_are_refused_with_their_new_name(old, new):
    with pytest.raises(ValueError, match=f"is now called '{new}'"):
        study.check_controllers([old])
