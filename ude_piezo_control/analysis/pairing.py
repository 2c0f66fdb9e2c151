"""Pair the messages of a recorded run into samples, by sample number or by log time.

A bag holds one message stream per topic; the metrics need one (y_r, y_m, y, u) tuple per
sample. Two rules, chosen by what the bag is:

``sample`` (lockstep bags of this package, recognised by their run info)
    The lockstep protocol publishes exactly one message per loop topic per sample, in sample
    order, from sample 0, over reliable links; message i of every topic is sample i.  The
    recorder stamps each message with the newest ``/clock`` tick it has seen, which is near the
    sample's own but not equal to it when the recorder's queues lag one another (measured:
    mostly 0 or +1 tick, -5 once under load in process mode).  The rule is checked against the
    stamps: the median over a topic of (stamp - tick of sample i) must lie within
    ``MEDIAN_SLACK`` ticks, and no message may lie ``MAX_LAG`` ticks (the loop's QoS depth) or
    more from its sample; a bag that fails (a recorder that started late, messages dropped at
    the head) is refused rather than paired wrongly.  A message lost in the middle of a topic
    shifts the later stamps by one tick only, which these checks cannot tell from lag: the
    recorder's counts against the published counts, checked when the run ends, catch that.
    Topics of unequal length pair over the common prefix: the samples beyond it (a node killed
    mid-sample, a truncated file) are *dropped*.

``log_time`` (every other bag)
    The samples are the messages of ``/displacement``, at their log times.  Each is paired with
    the newest ``/reference`` at or before its log time (the zero-order hold a wall-clock
    controller applies), held for at most ``HOLD_FACTOR`` reference spacings: displacement
    samples before the first reference are unpaired (head), those later than the last
    reference plus the hold are dropped (tail).  Inside the run a longer gap keeps the newest
    reference and is counted as stale (a warning when more than ``STALE_WARNING_FRACTION`` of
    the samples are, else a note).  The controller's outputs (``/voltage`` and the
    diagnostics) answer a measurement: each sample takes the first such message logged at or
    after its own log time and before the next sample's; a topic that does not answer every
    paired sample is left out (and said so), never shifted.

Nothing here reads files; `bagrun` feeds it the arrays a bag gave.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    'HOLD_FACTOR',
    'MAX_LAG',
    'MEDIAN_SLACK',
    'STALE_WARNING_FRACTION',
    'PairingError',
    'Pairing',
    'pair_by_log_time',
    'pair_by_sample',
]

IntArray = NDArray[np.int64]

#: Ticks the median stamp of a lockstep topic may differ from its samples' own ticks.
MEDIAN_SLACK = 1.0
#: No stamp may be this many ticks from its sample (the loop's QoS history depth).
MAX_LAG = 10_000
#: A reference is held for at most this many of its own median spacings (log-time pairing).
HOLD_FACTOR = 2.0


class PairingError(ValueError):
    """The bag's times make pairing impossible; the message says why."""


@dataclass(frozen=True)
class Pairing:
    """Which message of each topic belongs to each paired sample.

    Attributes
    ----------
    method : str
        ``'sample'`` or ``'log_time'``.
    index : dict of str to ndarray of int64
        Per topic that takes part, the message index for each paired sample (all the same
        length, `paired`).
    paired : int
        Samples with a partner on every topic that takes part.
    unpaired : dict of str to int
        Per topic, messages that belong to no paired sample.
    dropped_samples : int
        Samples at the end of the run without a partner (what a fault leaves); 0 normally.
    head_samples : int
        ``/displacement`` samples before the first partner (log-time pairing only).
    stale_samples : int
        Paired samples whose reference was older than the hold (log-time pairing only).
    left_out : dict of str to str
        Topics that could not be paired with every sample, and why (log-time pairing).
    warnings : list of str
        Sentences for the user (dropped, left-out samples, many stale ones).
    notes : list of str
        Sentences on what is normal but worth knowing (a few stale samples).
    """

    method: str
    index: dict[str, IntArray]
    paired: int
    unpaired: dict[str, int]
    dropped_samples: int = 0
    head_samples: int = 0
    stale_samples: int = 0
    left_out: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


#: Stale samples above this fraction of the paired ones are a warning, below it a note (a
#: wall-clock reference timer that hiccups once).
STALE_WARNING_FRACTION = 1e-3


def pair_by_sample(
    log_time_ns: dict[str, IntArray], tick_ns: IntArray, sample_period_ns: float
) -> Pairing:
    """Pair message i of every topic as sample i (the module's ``sample`` rule).

    Parameters
    ----------
    log_time_ns : dict of str to ndarray
        Log times per topic (message order).
    tick_ns : ndarray
        The sample times t_k (the recorded ``/clock`` values, or t_0 + k T_s); at least as
        long as the longest topic, or extended by the sample period.
    sample_period_ns : float
        T_s in nanoseconds.

    Raises
    ------
    PairingError
        A topic is empty, or its stamps are not those of message i = sample i.
    """
    counts = {t: int(v.size) for t, v in log_time_ns.items()}
    if not counts or min(counts.values()) == 0:
        empty = [t for t, n in counts.items() if n == 0]
        raise PairingError(f'no messages on {", ".join(empty) or "any loop topic"}')
    longest = max(counts.values())
    ticks = np.asarray(tick_ns, dtype=np.int64)
    if ticks.size < longest:
        start = int(ticks[-1]) if ticks.size else 0
        extra = start + np.round(np.arange(1, longest - ticks.size + 1) * sample_period_ns).astype(
            np.int64
        )
        ticks = (
            np.concatenate((ticks, extra))
            if ticks.size
            else np.round(np.arange(longest) * sample_period_ns).astype(np.int64)
        )
    for topic, log in log_time_ns.items():
        lag = (np.asarray(log, np.int64) - ticks[: log.size]) / sample_period_ns
        median = float(np.median(lag))
        bad = np.flatnonzero(np.abs(lag) >= MAX_LAG)
        if abs(median) > MEDIAN_SLACK or bad.size:
            i = int(bad[0]) if bad.size else int(np.argmin(np.abs(lag - median)))
            raise PairingError(
                f'{topic}: message {i} is stamped {int(log[i])} ns, {lag[i]:+.0f} samples from '
                f'sample {i} (t = {int(ticks[i])} ns; median {median:+.1f} samples): the bag is '
                'not one message per topic per sample from sample 0 (a recorder started late, '
                'or messages lost)'
            )
    n = min(counts.values())
    index = {t: np.arange(n, dtype=np.int64) for t in log_time_ns}
    unpaired = {t: c - n for t, c in counts.items()}
    dropped = longest - n
    warnings = []
    if dropped:
        short = ', '.join(f'{t} {c}' for t, c in counts.items() if c < longest)
        warnings.append(
            f'{dropped} sample(s) at the end had no partner on every topic '
            f'({short} of {longest} messages: the run ended mid-sample, e.g. a '
            f'node or the recorder was killed); metrics over the first {n}'
        )
    return Pairing('sample', index, n, unpaired, dropped_samples=dropped, warnings=warnings)


def _median_spacing(log: IntArray) -> float | None:
    if log.size < 2:
        return None
    steps = np.diff(log)
    positive = steps[steps > 0]
    return float(np.median(positive)) if positive.size else None


def pair_by_log_time(
    base_ns: IntArray,
    held_ns: dict[str, IntArray],
    answers_ns: dict[str, IntArray],
    base_topic: str = '/displacement',
) -> Pairing:
    """Pair by log time (the module's ``log_time`` rule).

    Parameters
    ----------
    base_ns : ndarray
        Log times of the samples (``/displacement``), non-decreasing.
    held_ns : dict of str to ndarray
        Topics held by zero-order hold (``/reference``): newest at or before each sample.
    answers_ns : dict of str to ndarray
        Topics that answer a sample (``/voltage``, the controller's diagnostics): the first
        message at or after the sample and before the next.
    base_topic : str
        Name of the base topic, for messages.

    Raises
    ------
    PairingError
        Times that do not advance, or no sample with a partner on every held topic (e.g. the
        topics do not overlap in time).
    """
    base = np.asarray(base_ns, dtype=np.int64)
    if base.size == 0:
        raise PairingError(f'{base_topic} has no messages')
    if np.any(np.diff(base) < 0):
        raise PairingError(f'{base_topic}: log times go backwards')
    spacing = _median_spacing(base)
    ok = np.ones(base.size, dtype=bool)
    stale = np.zeros(base.size, dtype=bool)
    index: dict[str, IntArray] = {}
    for topic, raw in held_ns.items():
        log = np.asarray(raw, dtype=np.int64)
        if log.size == 0:
            raise PairingError(f'{topic} has no messages')
        idx = np.searchsorted(log, base, side='right') - 1
        ref_spacing = _median_spacing(log) or spacing or 0.0
        hold = HOLD_FACTOR * max(ref_spacing, spacing or 0.0)
        has = idx >= 0
        if not np.any(has):
            raise PairingError(
                f'{topic} (log times {int(log[0])}..{int(log[-1])} ns) and {base_topic} '
                f'({int(base[0])}..{int(base[-1])} ns) do not overlap: no {base_topic} sample '
                f'has a {topic} at or before it'
            )
        age = np.where(has, base - log[np.maximum(idx, 0)], 0)
        fresh = has & (age <= hold)
        # Past the last message, the hold ends the run; before the first, nothing pairs.
        after_last = has & (idx == log.size - 1) & ~fresh
        ok &= has & ~after_last
        stale |= has & ~fresh & ~after_last
        index[topic] = idx
    valid = np.flatnonzero(ok)
    if valid.size == 0:
        names = ', '.join(held_ns)
        raise PairingError(
            f'no {base_topic} sample has a recent {names} message: the topics '
            'do not overlap in time'
        )
    first, last = int(valid[0]), int(valid[-1])
    # Inside [first, last] every sample has a held partner (gaps are only possible after the
    # last message of a held topic, which ends the span).
    span = slice(first, last + 1)
    n = last - first + 1
    out_index = {base_topic: np.arange(first, last + 1, dtype=np.int64)}
    for topic, idx in index.items():
        out_index[topic] = idx[span].astype(np.int64)
    left_out: dict[str, str] = {}
    nxt = np.append(base[1:], np.iinfo(np.int64).max)
    if spacing is not None:
        nxt[-1] = base[-1] + int(round(spacing))
    for topic, raw in answers_ns.items():
        log = np.asarray(raw, dtype=np.int64)
        if log.size == 0:
            left_out[topic] = 'no messages'
            continue
        idx = np.searchsorted(log, base[span], side='left')
        inside = idx < log.size
        hit = np.zeros(n, dtype=bool)
        hit[inside] = log[idx[inside]] < nxt[span][inside]
        if not np.all(hit):
            left_out[topic] = (
                f'answers {int(np.count_nonzero(hit))} of the {n} paired '
                f'samples (first message at or after each {base_topic}, '
                'before the next)'
            )
            continue
        out_index[topic] = idx.astype(np.int64)
    unpaired = {base_topic: int(base.size - n)}
    for topic, raw in {**held_ns, **answers_ns}.items():
        used = np.unique(out_index[topic]).size if topic in out_index else 0
        unpaired[topic] = int(np.asarray(raw).size - used)
    dropped = int(base.size - 1 - last)
    n_stale = int(np.count_nonzero(stale[span]))
    warnings: list[str] = []
    notes: list[str] = []
    if dropped:
        warnings.append(
            f'{dropped} sample(s) at the end had no partner ({base_topic} went on '
            f'after the last {", ".join(held_ns)} message: the run ended early, '
            f'e.g. a node was killed); metrics over {n} paired samples'
        )
    if n_stale:
        said = warnings if n_stale > STALE_WARNING_FRACTION * n else notes
        said.append(
            f'{n_stale} paired sample(s) used a {", ".join(held_ns)} older than '
            f'{HOLD_FACTOR:g} of its spacings (a pause in the reference)'
        )
    for topic, why in left_out.items():
        warnings.append(f'{topic} left out: {why}')
    return Pairing(
        'log_time',
        out_index,
        n,
        unpaired,
        dropped_samples=dropped,
        head_samples=first,
        stale_samples=n_stale,
        left_out=left_out,
        warnings=warnings,
        notes=notes,
    )
