"""Wall-clock mode: the plant samples on a timer and counts late commands."""

import pytest

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.graph import InProcessGraph, node_parameters, run_graph

TS = 1.0e-3  # 1 kHz: a rate this machine sustains (README)


def config():
    return build_config(overrides=[f'{c}.sample_period_s={TS}'
                                   for c in ('plant', 'controller', 'reference')]
                        + ['controller.error_gain_per_s=100.0'])


def test_missing_controller_makes_every_sample_a_deadline_miss(domain_id):
    cfg = config()
    params = node_parameters(cfg, 0.05, 'wallclock', False, True)
    params['piezo_plant']['min_subscribers'] = 0
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('reference', 'plant')) as g:
        g.run_until_finished(30.0)
        plant = g.plant
        assert plant.ticks == 50
        # No command ever arrives: every sample after the first is late.
        assert plant.deadline_misses == plant.ticks - 1


def test_wallclock_run_counts_and_reports(domain_id):
    cfg = config()
    run = run_graph(cfg, 0.2, mode='wallclock', domain_id=domain_id)
    assert run.steps == 200
    assert run.counts['/displacement'] == 200
    # Each measurement is answered once (after the first reference).
    assert 190 <= run.counts['/voltage'] <= 200
    assert run.counts['/clock'] == 0
    assert 0 <= run.deadline_misses <= 200
    assert run.wall_s == pytest.approx(0.2, rel=0.5)
