"""A /clock of another graph in the same domain must not pass for a stalled plant's re-sends."""

from ude_piezo_control.nodes.graph import _check_counts, _clock_resends


def test_repeated_ticks_are_resends():
    assert _clock_resends([0, 10, 20, 20, 20, 30]) == (2, None)
    assert _clock_resends([]) == (0, None)


def test_ticks_of_another_plant_are_reported():
    # Two plants ticking in one domain: the recorder sees their ticks interleaved.
    resends, problem = _clock_resends([0, 10, 0, 20, 10, 30])
    assert problem is not None and 'another publisher of /clock' in problem


def test_counts_must_match_what_was_published():
    counts = {'/clock': 12, '/reference': 10, '/displacement': 10}
    assert _check_counts(counts, 10, 2) == []
    assert _check_counts(counts, 10, 0) == ['/clock: recorded 12 of 10 published']
    counts['/reference'] = 25  # a foreign /reference publisher
    assert _check_counts(counts, 10, 2) == ['/reference: recorded 25 of 10 published']
