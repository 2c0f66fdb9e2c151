"""Design report and tuner: linear verdict against simulation, margins, notches, tuned YAML."""

import dataclasses
import math

import numpy as np
import pytest

from ude_piezo_control.analysis.linear import closed_loop
from ude_piezo_control.analysis.runs import simulate_run
from ude_piezo_control.config import build_config
from ude_piezo_control.core.design_model import DesignModel, first_order_model
from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.plant import PlantParameters
from ude_piezo_control.core.ude import ControllerParameters
from ude_piezo_control.design.report import (
    design_report,
    disturbance_response,
    hysteresis_gain_range,
    jsonable,
    plot_design,
)
from ude_piezo_control.design.tune import (
    _Loops,
    default_harmonics,
    large_signal_gains,
    model_plant,
    robust_plants,
    tune,
    write_tuned_yaml,
)

PAPER_1100 = 'config/paper_1100hz.yaml'


def paper_cfg(preset, f=1100.0):
    return build_config(preset, files=[PAPER_1100], frequency_hz=f)


@pytest.fixture(scope='module')
def reports():
    return {name: design_report(paper_cfg(name)) for name in ('default', 'low-damping', 'fn-low')}


def test_gain_range_is_documented_slopes():
    cfg = paper_cfg('default')
    h = cfg.plant.hysteresis()
    r = hysteresis_gain_range(cfg.plant, cfg.reference)
    assert r['after_reversal_m_per_v'] == pytest.approx(
        h.linear_gain_m_per_v + h.weights_m_per_v[0]
    )
    assert r['monotone_branch_m_per_v'] == pytest.approx(
        h.linear_gain_m_per_v + sum(h.weights_m_per_v)
    )
    # 2 um peak to peak: operators of threshold 0 and 3 V move (a branch of ~9.4 V).
    assert 6.0 < r['branch_travel_v'] < 12.0
    assert r['operating_m_per_v'][1] == pytest.approx(
        h.linear_gain_m_per_v + sum(h.weights_m_per_v[:2])
    )


@pytest.mark.parametrize('preset', ['default', 'low-damping', 'fn-low'])
def test_linear_verdict_agrees_with_simulation(reports, preset):
    rep = reports[preset]
    sim = simulate_run(paper_cfg(preset), 0.1)
    assert rep['stable'] == sim['stable']
    assert rep['stable'] == (preset == 'default')
    assert (not rep['stable']) == any('UNSTABLE' in w for w in rep['warnings'])


def test_large_amplitude_leaves_the_stable_interval_as_the_report_says(reports):
    # Default: stable for the paper's amplitude, not on a long branch (slope a0 + sum a_i).
    rep = reports['default']
    lo, hi = rep['stable_gain_interval_m_per_v']
    assert hi < rep['hysteresis_gain']['monotone_branch_m_per_v']
    assert not rep['large_signal_stable']
    big = build_config(
        'default',
        files=[PAPER_1100],
        overrides=['reference.amplitude_m=8.0e-6', 'reference.offset_m=8.0e-6'],
    )
    assert design_report(big)['stable'] is False
    assert simulate_run(big, 0.1)['stable'] is False
    # The interval edge is where the eigenvalues cross the unit circle.
    pm, cd = paper_cfg('default').plant.model(), paper_cfg('default').controller.discretise()
    assert closed_loop(pm, cd, 0.995 * hi).is_stable()
    assert not closed_loop(pm, cd, 1.005 * hi).is_stable()


def test_margins_finite_on_default_and_low_damping_flagged(reports):
    d = reports['default']
    assert math.isfinite(d['gain_margin_db']) and math.isfinite(d['phase_margin_deg'])
    assert 0.0 < d['gain_margin_db'] < 6.0
    assert 0.0 < d['phase_margin_deg'] < 180.0
    # The gain margin at the top of the range equals the interval edge (python-control
    # crossing vs eigenvalues).
    top = d['points'][-1]
    edge = d['stable_gain_interval_m_per_v'][1]
    assert 20 * math.log10(edge / top['gain_m_per_v']) == pytest.approx(
        top['gain_margin_db'], abs=0.05
    )
    ld = reports['low-damping']
    assert ld['stable'] is False and ld['max_abs_pole'] > 1.0
    assert ld['warnings'] and 'UNSTABLE' in ld['warnings'][0]
    import json

    json.dumps(jsonable(ld), allow_nan=False)


def test_fast_margins_agree_with_python_control(reports):
    cfg = paper_cfg('default')
    g = reports['default']['points'][0]['gain_m_per_v']
    r = _Loops([cfg.plant], [g]).check(cfg.controller.discretise())
    p0 = reports['default']['points'][0]
    assert r['gain_margin_db'] == pytest.approx(p0['gain_margin_db'], abs=0.05)
    assert r['phase_margin_deg'] == pytest.approx(p0['phase_margin_deg'], abs=0.5)


def test_multi_harmonic_exact_notches():
    f = 300.0
    p = ControllerParameters(
        internal_model_frequency_hz=f,
        error_gain_per_s=1.0e5,
        internal_model_harmonics=(1, 3, 5),
        internal_model_alpha_rad_s=(3000.0, 2000.0, 2000.0),
        internal_model_beta_rad2_s2=(
            4.0e6,
            (3 * 2 * math.pi * f) ** 2,
            (5 * 2 * math.pi * f) ** 2,
        ),
    )
    cfg = build_config('default', frequency_hz=f)
    cfg = dataclasses.replace(cfg, controller=p)
    rep = design_report(cfg)
    rows = {r['n']: r for r in rep['hd']}
    for n in (1, 3, 5):
        assert rows[n]['internal_model']
        assert rows[n]['hd_db'] < -200.0
    # Off the internal model no notch: 2 f and 7 f stay above -140 dB.
    assert rows[2]['hd_db'] > -140.0 and rows[7]['hd_db'] > -140.0
    # Condition (25) holds at f (the exact notch) but not over a band reaching 2 f for a
    # delta below |H_d(j 2 w)|.
    at = rep['condition_25']
    assert at['holds'] and at['max_hd_db'] < -200.0
    delta = 0.5 * 10 ** (rows[2]['hd_db'] / 20)
    band = design_report(cfg, delta=delta, band_hz=(0.5 * f, 2.5 * f))['condition_25']
    assert band['max_hd_db'] >= rows[2]['hd_db'] - 1e-6 and not band['holds']
    hd = disturbance_response(
        cfg.plant.model(), p.discretise(), rep['hd_gain_m_per_v'], [1.001 * f]
    )
    assert 20 * np.log10(abs(hd[0])) > -160.0


def test_plot_design_writes_png(tmp_path):
    path = plot_design(paper_cfg('default'), str(tmp_path / 'd.png'))
    with open(path, 'rb') as fh:
        assert fh.read(8) == b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def tuned():
    return tune('default', 1100.0, harmonics=(1,), budget=150, time_limit_s=30.0)


def test_tuned_design_is_robust_and_beats_the_paper(tuned):
    params, rep = tuned
    assert rep['feasible']
    base = build_config('default', frequency_hz=1100.0)
    # Stable on every named preset (linear report over the large-signal slope range).
    for name in ('default', 'low-damping', 'fn-low', 'fn-high'):
        cfg = dataclasses.replace(build_config(name, frequency_hz=1100.0), controller=params)
        h = hysteresis_gain_range(cfg.plant)
        r = design_report(
            cfg,
            hysteresis_gain=(h['after_reversal_m_per_v'], h['monotone_branch_m_per_v']),
            gain_points=3,
        )
        assert r['stable'], name
        assert r['gain_margin_db'] >= 5.9 and r['phase_margin_deg'] >= 29.5, name
        assert simulate_run(cfg, 0.1)['stable'], name
    # Better than the paper's gains on the default plant at 1100 Hz (measured: 20.7 nm
    # against 34.7 nm with a budget of 150).
    paper = simulate_run(paper_cfg('default'), 0.1)['rms_error_m']
    mine = simulate_run(dataclasses.replace(base, controller=params), 0.1)['rms_error_m']
    assert mine == pytest.approx(rep['rms_error_m'], rel=1e-12)
    assert mine < 0.8 * paper


def _set_of(plants):
    return {(round(p.damping_ratio, 12), round(p.resonance_frequency_hz, 9)) for p in plants}


def test_tune_checks_every_plant_of_the_set_around_the_design_model():
    plant = build_config('default').plant
    plants = robust_plants(model_plant(plant, DesignModel()))
    assert len(plants) == 9
    # On the nominal model the set contains the presets (default, low-damping, fn-low, fn-high).
    assert _set_of(plants) >= {(0.15, 2900.0), (0.05, 2900.0), (0.15, 2320.0), (0.15, 3480.0)}
    # Resonators only well below the lowest resonance of the set (by hand: 0.8 x 2900 / 2 =
    # 1160 Hz; at 300 Hz the 3rd harmonic, 900 Hz, is in, the 5th, 1500 Hz, out).
    assert default_harmonics(100.0, 2900.0) == (1, 3, 5)
    assert default_harmonics(300.0, 2900.0) == (1, 3)
    assert default_harmonics(1100.0, 2900.0) == (1,)
    # Another design model moves the set and the harmonics with it (0.8 x 2000 / 2 = 800 Hz).
    other = DesignModel(resonance_frequency_hz=2000.0, damping_ratio=0.3)
    moved = robust_plants(model_plant(plant, other))
    assert _set_of(moved) == {(z, f) for z in (0.1, 0.3, 0.4) for f in (1600.0, 2000.0, 2400.0)}
    assert default_harmonics(300.0, 2000.0) == (1,)
    # The model's hysteresis, not the plant's, sets the slopes of the robustness check.
    steep = DesignModel(hysteresis_linear_gain_m_per_v=0.2e-6)
    assert large_signal_gains(model_plant(plant, steep))[0] == pytest.approx(
        0.2e-6 + 6.55e-8
    )  # a_0 + a_1


def test_the_tuner_follows_the_design_model_and_two_tunes_agree():
    cfg = build_config(
        'default',
        frequency_hz=300.0,
        overrides=[
            'design_model.resonance_frequency_hz=2000',
            'design_model.damping_ratio=0.3',
            'design_model.hysteresis_linear_gain_m_per_v=0.2e-6',
        ],
    )
    kw = dict(budget=12, time_limit_s=0.0, duration_s=0.1, seed=3)
    p1, r1 = tune(cfg, 300.0, **kw)
    p2, r2 = tune(cfg, 300.0, **kw)
    assert r1['feasible'] and r1['stopped_by'] in ('budget', 'converged')
    assert p1 == p2  # a fixed budget and seed, no wall clock: the same design
    assert _set_of(
        PlantParameters(damping_ratio=z, resonance_frequency_hz=f)
        for z, f in r1['margin_rule']['robust_plants']
    ) == {(z, f) for z in (0.1, 0.3, 0.4) for f in (1600.0, 2000.0, 2400.0)}
    assert p1.internal_model_harmonics == (1,)
    # a, b by Remark 5 from the design model, by hand: b/a = 1.25 x 10 x (0.2 + 0.21217) um/V
    assert p1.first_order_pole_rad_s == 60000.0 * math.pi
    assert p1.first_order_gain_m_per_v_s / p1.first_order_pole_rad_s == pytest.approx(
        1.25 * 10.0 * (0.2e-6 + 0.21216596e-6), rel=1e-6
    )
    kept, _ = tune(cfg, 300.0, first_order='keep', **kw)
    assert kept.first_order_gain_m_per_v_s == cfg.controller.first_order_gain_m_per_v_s


def test_tuned_yaml_round_trip(tuned, tmp_path):
    params, _ = tuned
    cfg = dataclasses.replace(build_config('default', frequency_hz=1100.0), controller=params)
    path = write_tuned_yaml(cfg, tmp_path / 'tuned.yaml', comment='tuned at 1100 Hz')
    text = path.read_text()
    assert 'ude_controller:' in text and 'reference_generator:' in text
    back = build_config(files=[path])
    assert back.controller == params
    assert back.reference == cfg.reference


def test_the_tuner_drops_a_harmonic_that_no_point_of_the_robustness_set_allows():
    # A lightly damped design model (zeta 0.05: the set goes down to 0.0167) at 100 Hz: with
    # 1, 3, 5 no point keeps the margin on every plant, with 1, 3 one does.
    cfg = build_config(
        'low-damping',
        frequency_hz=100.0,
        overrides=['design_model.damping_ratio=0.05', 'reference.ramp_in_s=0.05'],
    )
    params, info = tune(cfg, 100.0, budget=300, time_limit_s=0.0, duration_s=0.3)
    assert info['feasible'] and info['dropped_harmonics'] == [5]
    assert params.internal_model_harmonics == (1, 3)
    # With a budget too small for any, it goes down to the fundamental and says so.
    _, poor = tune(cfg, 100.0, budget=6, time_limit_s=0.0, duration_s=0.3)
    assert poor['dropped_harmonics'] == [5, 3]
    # Harmonics the caller names are never dropped.
    _, fixed = tune(cfg, 100.0, harmonics=(1, 3, 5), budget=12, time_limit_s=0.0, duration_s=0.3)
    assert not fixed['feasible'] and 'dropped_harmonics' not in fixed


def test_no_harmonic_is_dropped_for_lack_of_time_and_derive_keeps_a_and_the_sign_of_b():
    cfg = build_config(
        'low-damping',
        frequency_hz=100.0,
        overrides=['design_model.damping_ratio=0.05', 'reference.ramp_in_s=0.05'],
    )
    _, info = tune(cfg, 100.0, budget=300, time_limit_s=1e-3, duration_s=0.3)
    assert info['stopped_by'] == 'time limit' and 'dropped_harmonics' not in info
    with pytest.raises(ParameterError, match='time_limit_s'):
        tune(cfg, 100.0, time_limit_s=-1.0)
    # derive: the configured a (the bandwidth choice) stays, b/a follows the model, b keeps
    # the sign of the configured b.
    neg = build_config(
        frequency_hz=1100.0,
        overrides=[
            'design_model.first_order_pole_rad_s=100000',
            'design_model.first_order_gain_m_per_v_s=-0.5',
        ],
    )
    a, b = first_order_model(DesignModel(), pole_rad_s=1e5)
    p, _ = tune(neg, 1100.0, budget=3, time_limit_s=0.0, duration_s=0.1)
    assert p.first_order_pole_rad_s == 1e5 and p.first_order_gain_m_per_v_s == -b
