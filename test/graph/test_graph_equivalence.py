"""The ROS graph reproduces the offline core sample for sample."""

import numpy as np
import pytest

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.nodes.graph import run_graph

STEPS = 5000
COMPARED = [
    'reference_m',
    'measurement_m',
    'command_v',
    'reference_model_m',
    'tracking_error_m',
    'disturbance_estimate',
]


def assert_matches_core(cfg, run):
    core = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=run.steps)
    assert run.steps == STEPS
    for name in COMPARED:
        ros, off = run.signals[name], getattr(core, name)
        assert ros.size == STEPS, name
        assert np.max(np.abs(ros - off)) <= 1e-12 * np.ptp(off), name
    # The comparison is not vacuous: the loop moved and the error is the physical one.
    assert np.ptp(run.signals['measurement_m']) > 1.5e-6


@pytest.mark.parametrize('f', [100.0, 1100.0])
def test_lockstep_one_process_equals_simulate(f, domain_id):
    cfg = build_config(frequency_hz=f)
    run = run_graph(cfg, STEPS * cfg.sample_period_s, domain_id=domain_id)
    assert_matches_core(cfg, run)
    # Lockstep publishes the loop's four topics per sample and the diagnostics in blocks.
    diag = run.counts.pop('/ude_controller/diagnostics')
    assert run.counts == {t: STEPS for t in ('/clock', '/reference', '/displacement', '/voltage')}
    assert diag == -(-STEPS // 1000)


def test_lockstep_one_process_per_node_equals_simulate(domain_id):
    cfg = build_config(frequency_hz=1100.0, overrides=['plant.sensor_noise_std_m=1e-9'])
    run = run_graph(cfg, STEPS * cfg.sample_period_s, domain_id=domain_id, processes=True)
    assert_matches_core(cfg, run)
