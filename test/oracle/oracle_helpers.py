"""Helpers of the oracle tests: expected values from theory and from libraries we did not write.

Named ``oracle_helpers`` (not ``conftest``): every test directory's conftest is a module called
``conftest`` and they collide. The test modules of this directory import it by name (pytest puts
this directory on ``sys.path``).

What lives here is deliberately independent of the package's own equations:

- `sine_coefficients`: least-squares amplitude and phase of a sampled signal (sine in, sine out);
- `nominal_responses`: y/y_r and y/u_d of our loop on the nominal plant, measured that way;
- `paper_loop`: eq. (2), (9), (10), (22), (23) of the paper written as python-control transfer
  functions straight from the paper's formulas (not from our realisation);
- `scipy_stage`: the linear stage w_n^2 / (s^2 + 2 zeta w_n s + w_n^2) discretised by scipy;
- `open_loop_controller`: a controller that passes the reference through as the command, so
  `simulate` (and its compiled kernel) can be driven with a command sequence of our choosing;
- `indexed_messages`: every message of an MCAP file reached through the chunk index and the
  message indexes only (seek, parse the record found there with the ``mcap`` package).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

REPO = Path(__file__).resolve().parents[2]
FloatArray = NDArray[np.float64]


# -- sine in, sine out ---------------------------------------------------------------------------


def sine_coefficients(
    x: FloatArray, t: FloatArray, omegas_rad_s: Sequence[float]
) -> NDArray[np.complex128]:
    """Complex amplitudes X_i of x(t) = c + sum_i Re(X_i exp(j w_i t)), by least squares.

    The columns are 1, cos(w_i t), sin(w_i t); with x = A cos + B sin the complex amplitude is
    X = A - j B, so that a ratio of two such amplitudes is the frequency response at w_i.
    """
    cols = [np.ones_like(t)]
    for w in omegas_rad_s:
        cols += [np.cos(w * t), np.sin(w * t)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), x, rcond=None)
    return coef[1::2] - 1j * coef[2::2]


def sine_ratio(y: FloatArray, u: FloatArray, t: FloatArray, omega_rad_s: float) -> complex:
    """Y(w) / U(w) from two sampled signals (the response measured from a time series)."""
    return complex(
        sine_coefficients(y, t, [omega_rad_s])[0] / sine_coefficients(u, t, [omega_rad_s])[0]
    )


# -- the nominal loop, sine in / sine out --------------------------------------------------------

#: 13 frequencies from 10 Hz to 2 kHz, denser around the internal-model frequency 1100 Hz.
FREQS_HZ = (
    10.0,
    20.0,
    50.0,
    100.0,
    200.0,
    400.0,
    700.0,
    1000.0,
    1050.0,
    1150.0,
    1300.0,
    1600.0,
    2000.0,
)
_R_AMP_M = 1.0e-6
_UD_AMP_M_PER_S = 0.1
_SETTLE_S = 0.04  # slowest closed-loop pole: the filter's alpha = 1000 rad/s -> exp(-40)


@functools.cache
def nominal_responses(
    f_im: float, ts: float, delay: int, fr: float, engine: str = 'compiled'
) -> tuple[complex, complex]:
    """(y/y_r, y/u_d) at ``fr`` Hz of our loop on the nominal plant, from time series.

    The paper's gains with the internal model at ``f_im``, sample period ``ts``, ``delay``
    samples of DAC delay. Two runs from rest: a 1 um sine on the reference, and a 0.1 m/s sine
    on u_d (eq. 5: y' = -a y + b u + u_d, i.e. u_d / b on the plant's input). Each response is
    the least-squares ratio of output to input sine over the steady state (after 40 ms, at
    least one period and 2 ms).
    """
    from ude_piezo_control.core.plant import PlantModel
    from ude_piezo_control.core.simulate import simulate
    from ude_piezo_control.core.ude import ControllerParameters

    # the paper's loop: without the internal-model correction (it has a test of its own)
    p = ControllerParameters(
        internal_model_frequency_hz=f_im, sample_period_s=ts, internal_model_correction=False
    )
    b = p.first_order_gain_m_per_v_s
    plant = PlantModel.first_order(p.first_order_pole_rad_s, b, ts, delay)
    start = round(_SETTLE_S / ts)
    steps = start + round(max(1.0 / fr, 2e-3) / ts)
    t = np.arange(steps) * ts
    w = 2.0 * math.pi * fr
    r = _R_AMP_M * np.sin(w * t)
    ud = _UD_AMP_M_PER_S * np.sin(w * t)
    res_r = simulate(plant, p, lambda tt: _R_AMP_M * np.sin(w * tt), steps=steps, engine=engine)
    res_d = simulate(
        plant, p, lambda tt: np.zeros_like(tt), steps=steps, engine=engine, disturbance=ud / b
    )
    assert np.array_equal(res_r.reference_m, r)
    win = slice(start, steps)
    return (
        sine_ratio(res_r.position_m[win], r[win], t[win], w),
        sine_ratio(res_d.position_m[win], ud[win], t[win], w),
    )


# -- the paper's loop in python-control ----------------------------------------------------------


@dataclass(frozen=True)
class PaperLoop:
    """The paper's transfer functions for one parameter set (python-control objects).

    ``n`` and ``d`` are N(s) and D(s) of eq. (10): 1 - G_f = N / D.
    """

    n: Any
    d: Any
    gf: Any
    hm: Any
    hd: Any
    ky: Any
    kv: Any


def paper_loop(
    a: float,
    b: float,
    am: float,
    bm: float,
    k: float,
    alpha: float,
    omega_rad_s: float,
    harmonics: Sequence[tuple[int, float, float]],
) -> PaperLoop:
    """Eq. (2), (9), (10), (22), (23) of Dai, Ren and Zhong as python-control transfer functions.

    Parameters are those of the paper (SI units): the model b / (s + a), the reference model
    b_m / (s + a_m), the error gain k, the filter pole alpha, the base frequency w and the
    harmonics (n, alpha_n, beta_n) of eq. (10).

    - eq. (10): 1 - G_f = N / D, N = s prod (s^2 + (n w)^2), D = (s + alpha) prod
      (s^2 + alpha_n s + beta_n);
    - eq. (22): H_m = b_m / (s + a_m);  eq. (23): H_d = (1 - G_f) / (s + k);
    - eq. (9) over one denominator: b U = [a N - s (D - N) - k D] / N Y + D / N V with
      V = (k - a_m) Y_m + b_m Y_r; ``ky`` and ``kv`` are U/Y and U/V.
    """
    import control as ct

    s = ct.tf('s')
    n = s
    d = s + alpha
    for mult, a_n, b_n in harmonics:
        n = n * (s * s + (mult * omega_rad_s) ** 2)
        d = d * (s * s + a_n * s + b_n)
    gf = ct.minreal((d - n) / d, verbose=False)
    hm = bm / (s + am)
    hd = n / (d * (s + k))
    ky = ct.minreal((a * n - s * (d - n) - k * d) / (b * n), verbose=False)
    kv = d / (b * n)
    return PaperLoop(n, d, gf, hm, hd, ky, kv)


def paper_loop_of(p: Any) -> PaperLoop:
    """`paper_loop` for a ``ControllerParameters`` (reads its fields, nothing else)."""
    return paper_loop(
        p.first_order_pole_rad_s,
        p.first_order_gain_m_per_v_s,
        p.reference_model_pole_rad_s,
        p.reference_model_gain_rad_s,
        p.error_gain_per_s,
        p.filter_alpha_rad_s,
        2.0 * math.pi * p.internal_model_frequency_hz,
        list(
            zip(
                p.internal_model_harmonics,
                p.internal_model_alpha_rad_s,
                p.internal_model_beta_rad2_s2,
                strict=True,
            )
        ),
    )


def tf_coefficients(sys: Any) -> tuple[FloatArray, FloatArray]:
    """Numerator and denominator of a SISO python-control tf, leading zeros trimmed."""
    num = np.trim_zeros(np.asarray(sys.num[0][0], dtype=float), 'f')
    den = np.trim_zeros(np.asarray(sys.den[0][0], dtype=float), 'f')
    return num, den


# -- the stage in scipy --------------------------------------------------------------------------


def scipy_stage(resonance_hz: float, damping: float, ts: float) -> Any:
    """The resonance w_n^2 / (s^2 + 2 zeta w_n s + w_n^2) discretised (ZOH) by scipy.

    scipy's own realisation of the transfer function (``tf2ss``), not the plant's.
    """
    from scipy import signal

    wn = 2.0 * math.pi * resonance_hz
    abcd = signal.tf2ss([wn * wn], [1.0, 2.0 * damping * wn, wn * wn])
    a, b, c, d, dt = signal.cont2discrete(abcd, ts, method='zoh')
    return signal.StateSpace(a, b, c, d, dt=dt)


def stage_response(resonance_hz: float, damping: float, ts: float, h: FloatArray) -> FloatArray:
    """y_k of the discretised stage driven by h_k (h_k held over [k, k + 1)), from rest."""
    from scipy import signal

    y = signal.dlsim(scipy_stage(resonance_hz, damping, ts), np.asarray(h, float))[1]
    return np.ravel(y)


# -- driving simulate open loop ------------------------------------------------------------------


def open_loop_controller(sample_period_s: float) -> Any:
    """A ``DiscreteUDE`` whose command is the reference: u_k = r_k exactly.

    With k = a_m and b_m = 1 the controller input is v = (k - a_m) y_m + b_m r = r; every state
    gain and the measurement gain are zero and d_v = 1, so u = r bit for bit. Its limits (and
    the amplifier limits it is told of) are the widest allowed, +-100 V: whatever clipping
    happens inside them is the plant's own amplifier (-2 .. 12 V by default).
    """
    from ude_piezo_control.core.ude import ControllerParameters

    f = min(1100.0, 0.1 / sample_period_s)
    p = ControllerParameters(
        sample_period_s=sample_period_s,
        internal_model_frequency_hz=f,
        reference_model_gain_rad_s=1.0,
        reference_model_pole_rad_s=1.0,
        error_gain_per_s=1.0,
        voltage_min_v=-100.0,
        voltage_max_v=100.0,
        input_voltage_min_v=-100.0,
        input_voltage_max_v=100.0,
        anti_windup=False,
    )
    d = p.discretise()
    zero = np.zeros(d.order)
    return dataclasses.replace(
        d,
        phi=np.eye(d.order),
        gamma_y=zero,
        gamma_v=zero.copy(),
        c=zero.copy(),
        gamma_aw=zero.copy(),
        d_y=0.0,
        d_v=1.0,
    )


def run_open_loop(
    plant: Any,
    commands_v: FloatArray,
    engine: str = 'compiled',
    disturbance: FloatArray | None = None,
) -> Any:
    """``simulate`` with the command sequence ``commands_v`` (u_k for sample k)."""
    from ude_piezo_control.core.simulate import simulate

    u = np.ascontiguousarray(commands_v, dtype=float)
    ctrl = open_loop_controller(plant.sample_period_s)
    res = simulate(
        plant, ctrl, lambda t: u.copy(), steps=u.size, engine=engine, disturbance=disturbance
    )
    assert np.array_equal(res.command_v, u), 'the open-loop controller must pass u through'
    return res


# -- MCAP through its indexes --------------------------------------------------------------------


@dataclass(frozen=True)
class IndexedMessage:
    """One message found through the chunk index and a message index."""

    topic: str
    channel_id: int
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    chunk_start_offset: int
    offset_in_chunk: int


@dataclass(frozen=True)
class IndexedBag:
    """What the indexes of a finished MCAP file lead to."""

    messages: list[IndexedMessage]
    summary: Any
    # (chunk_start_offset, channel_id) -> the (log_time, offset) entries in file order
    index_entries: dict[tuple[int, int], list[tuple[int, int]]]
    # chunk_start_offset -> number of message records in the chunk's data (a linear scan)
    chunk_message_counts: dict[int, int]


_OP_MESSAGE = 0x05
_RECORD_PREFIX = 9  # opcode (1) + length (8)


def indexed_messages(path: str | Path) -> IndexedBag:
    """Read every message of ``path`` by seeking through its chunk and message indexes.

    For each chunk index of the summary (parsed by ``mcap``): seek to ``chunk_start_offset``
    and parse the Chunk record there; for each channel, seek to its
    ``message_index_offsets`` entry and parse the MessageIndex record there; for each
    (log_time, offset) entry, parse the record at that offset of the decompressed chunk data
    and require a Message record of that channel and log time which ends inside the chunk.
    Any mismatch raises AssertionError naming the place. ``mcap``'s own ``iter_messages``
    reads whole chunks and sorts them itself, so it never exercises the message indexes.
    """
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message, MessageIndex
    from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

    def record_at(stream: Any, offset: int) -> Any:
        stream.seek(offset)
        return next(StreamReader(stream, skip_magic=True, emit_chunks=True).records)

    messages: list[IndexedMessage] = []
    entries: dict[tuple[int, int], list[tuple[int, int]]] = {}
    counts: dict[int, int] = {}
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
        assert summary is not None, f'{path}: no summary section'
        assert summary.chunk_indexes, f'{path}: no chunk index'
        for ci in summary.chunk_indexes:
            chunk = record_at(f, ci.chunk_start_offset)
            assert isinstance(chunk, Chunk), (
                f'chunk index points at {type(chunk).__name__} @ {ci.chunk_start_offset}'
            )
            assert f.tell() == ci.chunk_start_offset + ci.chunk_length, (
                f'chunk @ {ci.chunk_start_offset}: chunk_length {ci.chunk_length} is wrong'
            )
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            data = stream.read(size)
            assert len(data) == ci.uncompressed_size == chunk.uncompressed_size
            counts[ci.chunk_start_offset] = sum(
                isinstance(r, Message) for r in breakup_chunk(chunk, validate_crc=True)
            )
            index_end = ci.chunk_start_offset + ci.chunk_length
            for channel_id, index_offset in ci.message_index_offsets.items():
                index = record_at(f, index_offset)
                assert isinstance(index, MessageIndex), (
                    f'message index offset {index_offset} points at {type(index).__name__}'
                )
                assert index.channel_id == channel_id
                index_end = max(index_end, f.tell())
                entries[(ci.chunk_start_offset, channel_id)] = list(index.records)
                topic = summary.channels[channel_id].topic
                for log_time, offset in index.records:
                    where = (
                        f'chunk @ {ci.chunk_start_offset}, channel {channel_id}, entry '
                        f'(log_time {log_time}, offset {offset})'
                    )
                    assert 0 <= offset and offset + _RECORD_PREFIX <= len(data), (
                        f'{where}: offset outside the chunk data ({len(data)} bytes)'
                    )
                    assert data[offset] == _OP_MESSAGE, (
                        f'{where}: opcode {data[offset]:#04x} there, not a Message record'
                    )
                    length = int.from_bytes(data[offset + 1 : offset + 9], 'little')
                    assert offset + _RECORD_PREFIX + length <= len(data), (
                        f'{where}: the record there runs past the end of the chunk'
                    )
                    msg = record_at(io.BytesIO(data), offset)
                    assert isinstance(msg, Message), f'{where}: {type(msg).__name__}'
                    assert msg.channel_id == channel_id, (
                        f'{where}: a message of channel {msg.channel_id}'
                    )
                    assert msg.log_time == log_time, f'{where}: log_time {msg.log_time}'
                    messages.append(
                        IndexedMessage(
                            topic,
                            channel_id,
                            msg.log_time,
                            msg.publish_time,
                            msg.sequence,
                            bytes(msg.data),
                            ci.chunk_start_offset,
                            offset,
                        )
                    )
            assert (
                index_end - ci.chunk_start_offset - ci.chunk_length == ci.message_index_length
            ), f'chunk @ {ci.chunk_start_offset}: message_index_length is wrong'
    return IndexedBag(messages, summary, entries, counts)
