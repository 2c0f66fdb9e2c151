"""Bags written by rosbags' own Writer (not by this package): the foreign cases of analysis."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


def write_timed_bag(
    path: Path,
    streams: Mapping[str, tuple[Sequence[int], Sequence[float]]],
    extra_string_topics: Mapping[str, Sequence[int]] | None = None,
) -> Path:
    """A rosbag2 MCAP bag of Float64 topics with explicit log times, in log-time order.

    ``streams`` maps a topic to (log times in ns, values); ``extra_string_topics`` adds
    std_msgs/String topics (times only) that an analysis must ignore.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    string = store.types['std_msgs/msg/String']
    events: list[tuple[int, int, str, bytes]] = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for order, (topic, (times, values)) in enumerate(streams.items()):
            conns[topic] = writer.add_connection(topic, 'std_msgs/msg/Float64', typestore=store)
            for t, v in zip(times, np.asarray(values, dtype=float).tolist()):
                events.append(
                    (
                        int(t),
                        order,
                        topic,
                        store.serialize_cdr(float64(data=v), 'std_msgs/msg/Float64'),
                    )
                )
        for order, (topic, times) in enumerate((extra_string_topics or {}).items(), 100):
            conns[topic] = writer.add_connection(topic, 'std_msgs/msg/String', typestore=store)
            for t in times:
                events.append(
                    (
                        int(t),
                        order,
                        topic,
                        store.serialize_cdr(string(data='x'), 'std_msgs/msg/String'),
                    )
                )
        events.sort(key=lambda e: (e[0], e[1]))
        for t, _order, topic, data in events:
            writer.write(conns[topic], t, data)
    return path
