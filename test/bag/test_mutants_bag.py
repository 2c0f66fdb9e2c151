"""Tests written to kill surviving mutants of the bag writer and reader (docs/mutation.md).

Expected values come from the MCAP specification (record layout) or from what was written, read
back with the ``mcap`` package's own readers, never from our reader.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ude_piezo_control.bag.cdr import encode_float64
from ude_piezo_control.bag.writer import BagWriter


@pytest.mark.parametrize('size', [0, -1])
def test_a_chunk_size_below_one_byte_is_refused(tmp_path: Path, size: int) -> None:
    with pytest.raises(ValueError, match='chunk_size'):
        BagWriter(tmp_path / 'bag', chunk_size=size)


def test_a_one_byte_chunk_size_puts_every_message_in_its_own_chunk(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    with BagWriter(tmp_path / 'bag', chunk_size=1, progress_interval_s=None) as bag:
        bag.add_topic('/y', 'std_msgs/msg/Float64')
        for i in range(5):
            bag.write('/y', encode_float64(float(i)), 10 + i)
    with open(next((tmp_path / 'bag').glob('*.mcap')), 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes] == [
        (10 + i, 10 + i) for i in range(5)]
