"""Replay: a recorded reference drives a live controller + plant; a bag replays into a bag."""

import pytest

from ude_piezo_control.bag.reader import read_bag
from ude_piezo_control.config import build_config
from ude_piezo_control.nodes import replay_node
from ude_piezo_control.nodes.graph import InProcessGraph, node_parameters
from ude_piezo_control.runs import experiment_run

DURATION = 0.02  # 2000 samples


@pytest.fixture
def recorded(tmp_path, domain_id):
    cfg = build_config(frequency_hz=1100.0)
    bag = tmp_path / 'original'
    metrics = experiment_run(cfg, DURATION, bag_dir=str(bag), domain_id=domain_id)
    return cfg, bag, metrics


def attach(g, node):
    g.executor.add_node(node)
    g.nodes.append(node)


def test_recorded_reference_drives_live_controller_and_plant(recorded, domain_id):
    cfg, bag, _ = recorded
    params = node_parameters(cfg, DURATION, 'lockstep', True, True)
    # No reference generator: /clock goes to the replay, the controller's clock and the
    # recorder.
    params['piezo_plant']['min_clock_subscribers'] = 3
    with InProcessGraph(params, domain_id=domain_id + 1,
                        nodes=('recorder', 'controller', 'plant')) as g:
        replay = replay_node.make_node(replay_node.topics_from_bag(str(bag), ['/reference']),
                                       mode='lockstep', min_subscribers=2, context=g.context)
        attach(g, replay)
        g.run_until_finished(60.0)
        g.spin_until(lambda: min(g.recorder.counts[t] for t in g.recorder.counts
                                 if t != '/clock') >= 2000, 5.0)
        live = g.recorder.payloads
        original = read_bag(str(bag), keep_payloads=True)
        for topic in ('/reference', '/displacement', '/voltage',
                      '/ude_controller/tracking_error'):
            assert live[topic] == list(original.topics[topic].payloads), topic
        assert replay.published['/reference'] == 2000


def test_bag_replayed_into_recorder_gives_identical_messages(recorded, domain_id):
    _, bag, _ = recorded
    original = read_bag(str(bag), keep_payloads=True)
    topics = replay_node.topics_from_bag(str(bag), list(original.topics))
    with InProcessGraph({}, domain_id=domain_id + 2, nodes=('recorder',)) as g:
        replay = replay_node.make_node(topics, mode='fast', min_subscribers=1,
                                       context=g.context)
        attach(g, replay)
        assert g.spin_until(lambda: replay.finished, 60.0)
        assert g.spin_until(lambda: all(
            g.recorder.counts[t] >= original.topics[t].count for t in original.topics), 10.0)
        for topic, data in original.topics.items():
            assert g.recorder.payloads[topic] == list(data.payloads), topic
            assert data.count == 2000


def test_unknown_topic_is_refused(recorded):
    _, bag, _ = recorded
    from ude_piezo_control.bag.errors import BagError

    with pytest.raises(BagError, match='no topic /nonexistent'):
        replay_node.topics_from_bag(str(bag), ['/nonexistent'])
