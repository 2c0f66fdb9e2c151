"""ClockTicks: lockstep /clock ticks to sample indices, by hand-made sequences."""

import pytest

from ude_piezo_control.nodes.common import ClockTicks


def test_next_samples_re_ticks_and_refusals():
    t = ClockTicks(10_000)
    assert t.last is None
    assert [t.next(0), t.next(10_000), t.next(20_000)] == [0, 1, 2]
    assert t.next(20_000) is None and t.repeated == 1  # the stalled plant's re-tick
    assert t.next(30_000) == 3 and t.last == 3
    with pytest.raises(ValueError, match='t = 50000 ns is not sample 4 of T_s = 10000 ns'):
        t.next(50_000)  # a tick lost
    with pytest.raises(ValueError, match=r'not sample 4 .*\(k = 3\.5\)'):
        t.next(35_000)  # another sample period
    assert t.last == 3 and t.repeated == 1  # refusals change nothing


def test_the_first_tick_must_be_sample_zero():
    with pytest.raises(ValueError, match='is not sample 0'):
        ClockTicks(10_000).next(10_000)
