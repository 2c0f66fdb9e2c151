"""The lockstep stream hands every sample on, whatever order the last messages arrive in.

The controller's diagnostics block and the plant's/controller's last Float64 values come from
different publishers; a loaded CI run delivered the final block before the final ``/voltage``
and the run ended with "4999 of 5000 samples fed". Payloads here are serialized by rclpy.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from ude_piezo_control.analysis.streaming import TrackingAccumulator
from ude_piezo_control.diagnostics import DiagnosticsBatcher
from ude_piezo_control.nodes.graph import SignalStream
from ude_piezo_control.topics import DIAGNOSTICS_TOPIC

N, BATCH, TS = 2500, 1000, 1e-5


def _signals() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    t = np.arange(N) * TS
    r = 1e-5 * np.sin(2 * np.pi * 100.0 * t)
    return {
        '/reference': r,
        'ym': r + 1e-8 * rng.normal(size=N),
        '/displacement': r + 2e-8 * rng.normal(size=N),
        '/voltage': rng.normal(size=N),
    }


def _f64(x: float) -> bytes:
    return bytes(serialize_message(Float64(data=float(x))))


def _blocks(s: dict[str, np.ndarray]) -> list[bytes]:
    sent: list[bytes] = []
    b = DiagnosticsBatcher(
        lambda m: sent.append(bytes(serialize_message(m))),
        Float64MultiArray,
        MultiArrayDimension,
        BATCH,
    )
    for k in range(N):
        b.add(k, s['ym'][k], s['ym'][k] - s['/displacement'][k], 0.0)
    b.flush()
    return sent


def _accumulator() -> TrackingAccumulator:
    return TrackingAccumulator(N, TS, (-2.0, 10.0), period_s=0.01, frequency_hz=100.0)


@pytest.mark.parametrize('late', [1, 7])
def test_values_arriving_after_the_last_block_are_fed_by_finish(late: int) -> None:
    s = _signals()
    blocks = _blocks(s)
    stream = SignalStream(_accumulator())
    sent_blocks = 0
    for k in range(N - late):
        for topic in ('/reference', '/displacement', '/voltage'):
            stream.on_message(topic, _f64(s[topic][k]), 0)
        if (k + 1) % BATCH == 0:
            stream.on_message(DIAGNOSTICS_TOPIC, blocks[sent_blocks], 0)
            sent_blocks += 1
    # The last block overtakes the last `late` samples' values.
    stream.on_message(DIAGNOSTICS_TOPIC, blocks[sent_blocks], 0)
    for k in range(N - late, N):
        for topic in ('/reference', '/displacement', '/voltage'):
            stream.on_message(topic, _f64(s[topic][k]), 0)
    assert stream.update() == N and stream.problems == []
    with pytest.raises(ValueError, match=f'{N - late} of {N} samples fed'):
        stream.accumulator.metrics()
    stream.finish()
    m = stream.accumulator.metrics()
    # By hand over the steady-state window (the second half of the run, whole periods).
    w = stream.accumulator.window
    er = (s['/reference'] - s['/displacement'])[w.start : w.stop]
    e = (s['ym'] - s['/displacement'])[w.start : w.stop]
    assert m['rms_ref_error_m'] == pytest.approx(np.sqrt(np.mean(er**2)), rel=1e-12)
    assert m['rms_error_m'] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    assert m['max_abs_error_m'] == pytest.approx(np.max(np.abs(e)), rel=1e-15)
