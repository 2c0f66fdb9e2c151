"""Wall-clock mode: the plant samples on a timer and counts late commands."""

import pytest

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes.graph import InProcessGraph, node_parameters, run_graph

TS = 1.0e-3  # 1 kHz: a rate this machine sustains (README)


def config():
    # 100 Hz: the internal model must lie below the Nyquist frequency of 1 kHz sampling.
    return build_config(frequency_hz=100.0, overrides=[f'{c}.sample_period_s={TS}'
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
        # No command ever arrives: the loop never closes, every sample is start-up.
        assert plant.startup_samples == plant.ticks
        assert plant.deadline_misses == 0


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


@pytest.mark.parametrize('qos', ['reliable', 'best_effort'])
def test_late_commands_are_counted_as_deadline_misses(domain_id, qos):
    # A controller that answers only every other measurement (as if every other command were
    # dropped on a best-effort link): half the samples miss, none is taken as a valid command.
    from std_msgs.msg import Float64

    cfg = config()
    params = node_parameters(cfg, 0.1, 'wallclock', False, True, qos_reliability=qos)
    with InProcessGraph(params, mode='wallclock', domain_id=domain_id,
                        nodes=('reference', 'plant')) as g:
        from rclpy.node import Node

        from ude_piezo_control.nodes.common import loop_qos

        lazy = Node('lazy_controller', context=g.context)
        pub = lazy.create_publisher(Float64, 'voltage', loop_qos(qos))
        seen = [0]

        def on_y(msg):
            seen[0] += 1
            if seen[0] % 2:
                pub.publish(Float64(data=0.5))
        lazy.create_subscription(Float64, 'displacement', on_y, loop_qos(qos))
        g.executor.add_node(lazy)
        g.nodes.append(lazy)
        g.run_until_finished(30.0)
        plant = g.plant
        closed = plant.ticks - plant.startup_samples
        assert plant.ticks == 100
        assert closed > 80
        # After the loop closed, every second sample had no fresh command.
        assert abs(plant.deadline_misses - closed / 2) <= 2
        assert plant.commands_received == (seen[0] + 1) // 2
        assert plant.options.qos_reliability == qos
