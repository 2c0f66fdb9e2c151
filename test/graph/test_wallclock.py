"""Wall-clock mode: the plant samples on a timer and counts late commands."""

import time

import numpy as np
import pytest

from ude_piezo_control.config import build_config
from ude_piezo_control.nodes import graph
from ude_piezo_control.nodes.graph import InProcessGraph, node_parameters, run_graph

TS = 1.0e-3  # 1 kHz: a rate this machine sustains (README)


def observe(log, inputs=(), outputs=()):
    """Append ``(tag, monotonic ns)`` to ``log`` when a message reaches one of ``inputs`` ((tag,
    rclpy subscription) pairs) or leaves by one of ``outputs`` ((tag, gated publisher) pairs):
    the nodes' I/O in the order the graph's single executor runs it (callbacks never
    interleave)."""
    for tag, sub in inputs:

        def on_msg(msg, cb=sub.callback, tag=tag):
            log.append((tag, time.monotonic_ns()))
            cb(msg)

        sub.callback = on_msg
    for tag, gated in outputs:

        def publish(msg, send=gated.publisher.publish, tag=tag):
            log.append((tag, time.monotonic_ns()))
            send(msg)

        gated.publisher.publish = publish
        if gated.open:  # the gate hands out the rclpy publisher's method once open
            gated.publish = publish


def recount(log):
    """(start-up, missed, on-time) samples from the plant's I/O log ('u' in, 'y' out).

    The plant publishes y at each sample it takes; a sample is on time if a command arrived
    since the previous sample, missed if none did, start-up before the first command ever.
    """
    startup = missed = on_time = 0
    commands, fresh = 0, False
    for tag, _t in log:
        if tag == 'u':
            commands, fresh = commands + 1, True
            continue
        if commands == 0:
            startup += 1
        elif fresh:
            on_time += 1
        else:
            missed += 1
        fresh = False
    return startup, missed, on_time


def config():
    # 100 Hz: the internal model must lie below the Nyquist frequency of 1 kHz sampling.
    return build_config(
        frequency_hz=100.0,
        overrides=[f'{c}.sample_period_s={TS}' for c in ('plant', 'controller', 'reference')]
        + ['controller.error_gain_per_s=100.0'],
    )


def test_missing_controller_makes_every_sample_a_deadline_miss(domain_id):
    cfg = config()
    params = node_parameters(cfg, 0.05, 'wallclock', False, True)
    params['piezo_plant']['min_subscribers'] = 0
    with InProcessGraph(
        params, mode='wallclock', domain_id=domain_id, nodes=('reference', 'plant')
    ) as g:
        g.run_until_finished(30.0)
        plant = g.plant
        assert plant.ticks == 50
        # No command ever arrives: the loop never closes, every sample is start-up.
        assert plant.startup_samples == plant.ticks
        assert plant.deadline_misses == 0


def test_wallclock_run_counts_and_reports(domain_id, monkeypatch):
    # run_graph's own graph, with the I/O of plant and controller logged in executor order.
    plant_log, ctrl_log, graphs = [], [], []

    class Observed(InProcessGraph):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            graphs.append(self)
            p, c = self.plant, self.controller
            observe(plant_log, inputs=[('u', p.sub_u)], outputs=[('y', p.pub_y)])
            observe(ctrl_log, inputs=[('y', c.sub_y), ('r', c.sub_r)])

    monkeypatch.setattr(graph, 'InProcessGraph', Observed)

    cfg = config()
    run = run_graph(cfg, 0.2, mode='wallclock', domain_id=domain_id)
    plant_tags = [tag for tag, _ in plant_log]
    ctrl_tags = [tag for tag, _ in ctrl_log]
    assert run.steps == 200
    assert run.counts['/displacement'] == 200 == plant_tags.count('y')
    assert run.counts['/clock'] == 0
    # Each measurement that reaches the controller after its first reference is answered once;
    # the commands reach the recorder and the plant (reliable), but the last one or two may
    # still be on their way when the plant has taken its last sample and the run ends.
    answered = ctrl_tags[ctrl_tags.index('r') :].count('y')
    assert ctrl_tags.count('y') == 200 and answered > 150
    assert graphs[0].controller.samples == answered
    assert answered - 2 <= run.counts['/voltage'] <= answered
    assert answered - 2 <= plant_tags.count('u') <= answered
    # The reported deadline misses and start-up samples are those of the samples as taken.
    startup, missed, on_time = recount(plant_log)
    sample_ns = np.array([t for tag, t in plant_log if tag == 'y'])
    spacing_s = float(np.median(np.diff(sample_ns))) * 1e-9
    print(
        f'\nwall clock 1 kHz, 200 samples: start-up {startup}, missed {missed}, '
        f'on time {on_time}; median sample spacing {spacing_s * 1e3:.3f} ms, '
        f'first to last {(sample_ns[-1] - sample_ns[0]) * 1e-9:.3f} s'
    )
    assert (run.startup_samples, run.deadline_misses) == (startup, missed)
    assert startup + missed + on_time == run.steps
    assert startup >= 1  # the first sample is taken before any command can exist
    # Sampled at 1 / T_s: the timer never fires early (198 periods at least from the first
    # sample to the last); most samples are one period apart (a loaded machine delays some).
    assert (sample_ns[-1] - sample_ns[0]) * 1e-9 >= 198 * TS
    assert spacing_s == pytest.approx(TS, rel=0.1)


@pytest.mark.parametrize('qos', ['reliable', 'best_effort'])
def test_late_commands_are_counted_as_deadline_misses(domain_id, qos):
    # A controller that answers only every other measurement (as if every other command were
    # dropped on a best-effort link): half the samples miss, none is taken as a valid command.
    from std_msgs.msg import Float64

    cfg = config()
    params = node_parameters(cfg, 0.1, 'wallclock', False, True, qos_reliability=qos)
    with InProcessGraph(
        params, mode='wallclock', domain_id=domain_id, nodes=('reference', 'plant')
    ) as g:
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
        log = []
        plant = g.plant
        observe(log, inputs=[('u', plant.sub_u)], outputs=[('y', plant.pub_y)])
        g.run_until_finished(30.0)
        closed = plant.ticks - plant.startup_samples
        assert plant.ticks == 100
        assert closed > 80
        # After the loop closed, every second sample had no fresh command.
        assert abs(plant.deadline_misses - closed / 2) <= 2
        startup, missed, on_time = recount(log)
        assert (plant.startup_samples, plant.deadline_misses, closed - plant.deadline_misses) == (
            startup,
            missed,
            on_time,
        )
        published = (seen[0] + 1) // 2
        received = [t for t, _ in log].count('u')
        assert plant.commands_received == received
        if qos == 'reliable':
            assert received == published
        else:  # best effort may drop a message on a loaded machine: never more, hardly fewer
            assert published - 3 <= received <= published
        assert plant.options.qos_reliability == qos
