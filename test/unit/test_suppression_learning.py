"""The harmonic suppression's learning against theory (core/suppression.py, issue 15).

The learning's law, per learned harmonic n (module notes): after block j the error's phasor
E_j is fitted, and U_{j+1} = Q_n (U_j + (L_n / PS_n) E_j). On a linear stage with an additive
periodic disturbance d (phasor D) and r = 0, each block's error is, in steady state,
E_j = -S_d D - PS* U_j (S_d: the closed loop's response from d to y; PS*: the true plant's
command response), so

    E_{j+1} = Q_n (1 - L_n PS*_n / PS_n) E_j - (1 - Q_n) S_d D,

and on a plant equal to the design model (PS* = PS), from U_0 = 0 (E_0 = -S_d D):

    E_{j+1} = Q_n (1 - L_n) E_j + (1 - Q_n) E_0,

which shrinks by Q_n (1 - L_n) per block towards (1 - Q_n) E_0 / (1 - Q_n (1 - L_n)). S_d, PS
and the robustness set's PS* come from python-control (``control.c2d`` ZOH of the resonance,
the amplifier gain and the design model's mean hysteresis slope, z^-D, the controller's y-path
as a state space of its realisation, ``control.feedback``), the phasors from a least-squares
fit of our own over each block; L_n = (the design's L_n / PS_n) x PS_n(python-control).
"""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from ude_piezo_control.config import build_config
from ude_piezo_control.core.design_model import ROBUST_SET
from ude_piezo_control.core.plant import PlantParameters
from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers
from ude_piezo_control.core.suppression import (
    block_samples,
    learned_harmonics,
    learning_contraction,
    learning_design,
    model_plant,
    slowest_learned_mode_s,
)
from ude_piezo_control.core.ude import ControllerParameters

TUNED_1100 = 'config/tuned_default_1100hz.yaml'
TUNED_100 = 'config/tuned_default_100hz.yaml'
#: The learning's settings the tests assume (set explicitly: the defaults are being tuned).
LEARNING = {
    'learning': True,
    'learning_gain': 0.5,
    'learning_cutoff_hz': 10000.0,
    'learning_delay_samples': 1,
    'learning_reset_ratio': 4.0,
    'learning_reset_floor_m': 5e-9,
}


def tuned(name: str, **fields: object) -> ControllerParameters:
    overrides = [f'harmonic_suppression.{k}={str(v).lower()}' for k, v in fields.items()]
    return build_config(files=[name], overrides=overrides).controller


def paper(**fields: object) -> ControllerParameters:
    """The package's default UDE (the paper's gains at 1100 Hz) with the learning on."""
    return ControllerParameters(**{**LEARNING, 'learning_block_s': 0.005, **fields})


def mean_slope(p: ControllerParameters) -> float:
    """The design model's hysteresis as one slope: the mean of a_0 and a_0 + sum a_i (m/V)."""
    return p.hysteresis_linear_gain_m_per_v + 0.5 * sum(p.hysteresis_weights_m_per_v)


def design_model_linear_plant(p: ControllerParameters) -> PlantParameters:
    """The design model's stage with its hysteresis replaced by that one slope: PS* = PS."""
    return PlantParameters(
        hysteresis_thresholds_v=(),
        hysteresis_weights_m_per_v=(),
        hysteresis_linear_gain_m_per_v=mean_slope(p),
        hysteresis_rate_coefficient_s=0.0,
        sensor_resolution_m=0.0,
        resonance_frequency_hz=p.resonance_frequency_hz,
        damping_ratio=p.damping_ratio,
        amplifier_gain=p.amplifier_gain,
        input_delay_samples=p.learning_delay_samples,
    )


def loop_responses(
    p: ControllerParameters, fn_hz: float, zeta: float, freqs_hz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(PS, S_d) of the design model's stage with resonance fn, damping zeta (python-control;
    ``freqs_hz`` increasing, as python-control returns them)."""
    assert np.all(np.diff(freqs_hz) > 0)
    ts = p.sample_period_s
    wn = 2.0 * math.pi * fn_hz
    stage = ct.c2d(ct.ss(ct.tf([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn])), ts, 'zoh')
    delay = ct.ss(ct.tf([1.0], [1.0] + [0.0] * p.learning_delay_samples, ts))
    plant = stage * (p.amplifier_gain * mean_slope(p)) * delay
    z = p.discretise().realisation()
    c_y = ct.ss(z.phi, z.gamma_y.reshape(-1, 1), z.c.reshape(1, -1), z.d_y, ts)
    w = 2.0 * math.pi * np.asarray(freqs_hz, dtype=float)
    ps = ct.frequency_response(ct.feedback(plant, c_y, sign=+1), w)
    s_d = ct.frequency_response(
        stage * ct.feedback(ct.ss([], [], [], [[1.0]], ts), plant * c_y, sign=+1), w
    )
    return np.asarray(ps.complex).ravel(), np.asarray(s_d.complex).ravel()


def block_phasors(
    e: np.ndarray, block: int, f0: float, ts: float, harmonics: list[int]
) -> np.ndarray:
    """E[j, i]: phasor of harmonic harmonics[i] in block j, e = Re(E exp(j n w0 k T_s)) at the
    absolute sample k (least squares with a constant and the first 40 harmonics)."""
    rows = []
    for j in range(e.size // block):
        k = np.arange(j * block, (j + 1) * block, dtype=float)
        cols = [np.ones(block)]
        for n in range(1, 41):
            cols += [
                np.cos(n * 2.0 * math.pi * f0 * ts * k),
                np.sin(n * 2.0 * math.pi * f0 * ts * k),
            ]
        c = np.linalg.lstsq(np.column_stack(cols), e[j * block : (j + 1) * block], rcond=None)[0]
        rows.append([c[2 * n - 1] - 1j * c[2 * n] for n in harmonics])
    return np.array(rows)


def disturbance(
    p: ControllerParameters, steps: int, harmonics: list[int], amplitude_m: float = 2e-8
) -> tuple[np.ndarray, np.ndarray]:
    """d_k = sum A cos(n w0 t_k + 0.3 n) and the phasors D_n = A exp(0.3 j n)."""
    w0_ts = 2.0 * math.pi * p.internal_model_frequency_hz * p.sample_period_s
    k = np.arange(steps, dtype=float)
    d = sum(amplitude_m * np.cos(n * w0_ts * k + 0.3 * n) for n in harmonics)
    return np.asarray(d), amplitude_m * np.exp(0.3j * np.asarray(harmonics, dtype=float))


# --- the design ---------------------------------------------------------------------------------


@pytest.mark.parametrize('which', ['tuned-100', 'tuned-1100', 'paper-1100'])
def test_learned_harmonics_leave_out_the_internal_model(which):
    """The UDE's resonators already hold e = 0 at the internal-model harmonics (PS = 0 there):
    the learning leaves them out and takes the others (2 f0 and 4 f0 among them)."""
    p = {
        'tuned-100': lambda: tuned(TUNED_100, **LEARNING),
        'tuned-1100': lambda: tuned(TUNED_1100, **LEARNING),
        'paper-1100': paper,
    }[which]()
    internal = set(p.internal_model_harmonics)
    candidates = learned_harmonics(p)
    design = learning_design(p)
    assert not internal & set(candidates)
    assert not internal & set(design.harmonics)
    assert {2, 4} <= set(design.harmonics)
    assert set(design.harmonics) | set(design.dropped) == set(candidates)
    top = min(1.5 * p.learning_cutoff_hz, 0.5 / p.sample_period_s)
    assert all(n * p.internal_model_frequency_hz < top for n in candidates)


@pytest.mark.parametrize('which', ['tuned-100', 'tuned-1100', 'paper-1100'])
def test_robust_design_contracts_on_the_nine_plants_of_python_control(which):
    """Per learned harmonic, |Q_n (1 - L_n PS*_n / PS_n)| over the robustness set (damping x
    1/3, 1, 4/3; resonance x 0.8, 1, 1.2), recomputed with python-control's PS*, is the design's
    ``contraction`` and below 1; L_n is at most L and turned by at most 80 degrees; Q_n at most
    the 4th-order Butterworth's zero-phase gain 1 / (1 + (f / f_c)^8), and where it is lowered
    it is lowered just to the contraction bound."""
    p = {
        'tuned-100': lambda: tuned(TUNED_100, **LEARNING),
        'tuned-1100': lambda: tuned(TUNED_1100, **LEARNING),
        'paper-1100': paper,
    }[which]()
    cases = [(z, f) for z in (1.0 / 3.0, 1.0, 4.0 / 3.0) for f in (0.8, 1.0, 1.2)]
    np.testing.assert_allclose(sorted(ROBUST_SET), sorted(cases), rtol=1e-15)
    design = learning_design(p)
    f = np.asarray(design.harmonics, dtype=float) * p.internal_model_frequency_hz
    ps, _ = loop_responses(p, p.resonance_frequency_hz, p.damping_ratio, f)
    gains = design.steps * ps  # L_n
    worst = np.zeros(f.size)
    for z, g in cases:
        ps_true, _ = loop_responses(p, g * p.resonance_frequency_hz, z * p.damping_ratio, f)
        worst = np.maximum(worst, np.abs(design.q * (1.0 - design.steps * ps_true)))
    np.testing.assert_allclose(design.contraction, worst, rtol=1e-6)
    assert np.all(worst < 1.0)
    assert learning_contraction(
        p,
        [
            model_plant(
                p,
                damping_ratio=z * p.damping_ratio,
                resonance_frequency_hz=g * p.resonance_frequency_hz,
            )
            for z, g in cases
        ],
    )[0] == pytest.approx(worst.max(), rel=1e-6)
    assert np.all(np.abs(gains) <= p.learning_gain * (1.0 + 1e-9))
    assert np.all(np.abs(np.angle(gains)) <= math.radians(80.0) + 1e-9)
    q_butterworth = 1.0 / (1.0 + (f / p.learning_cutoff_hz) ** 8)
    assert np.all(design.q <= q_butterworth * (1.0 + 1e-12))
    assert np.all(design.q >= 0.05)
    lowered = design.q < q_butterworth * (1.0 - 1e-9)
    np.testing.assert_allclose(design.contraction[lowered], 0.97, rtol=1e-9)


def test_low_harmonics_are_learned_with_the_full_gain():
    """Well below the resonance (f <= 1 kHz, 2.3 kHz being the lowest resonance of the set)
    the robustness set's PS* / PS stay near 1 and the design takes L_n = L itself and Q_n
    unchanged (module notes); L_n from python-control's PS, so a wrong PS in the design (its
    delay, its slope) shows here."""
    p = tuned(TUNED_100, **LEARNING)
    design = learning_design(p)
    idx = [i for i, n in enumerate(design.harmonics) if n * p.internal_model_frequency_hz <= 1e3]
    assert len(idx) >= 5
    f = np.asarray([design.harmonics[i] for i in idx], dtype=float) * 100.0
    ps, _ = loop_responses(p, p.resonance_frequency_hz, p.damping_ratio, f)
    np.testing.assert_allclose(design.steps[idx] * ps, p.learning_gain, rtol=0.0, atol=1e-7)
    np.testing.assert_allclose(design.q[idx], 1.0 / (1.0 + (f / 1e4) ** 8), rtol=1e-12)


# --- the learning in the loop ----------------------------------------------------------------


def test_learning_converges_block_by_block_as_designed():
    """The package's default UDE at 1100 Hz, 5 ms blocks (545 samples), r = 0, a linear stage
    equal to the design model (PS* = PS) and a disturbance at 2, 3, 5 and 9 f0 (9 f0 = 9.9 kHz
    is at the cut-off: Q = 0.52, a biased fixed point): every block's phasor follows
    E_{j+1} = Q (1 - L) E_j + (1 - Q) E_0 from the theoretical E_0 = -S_d D (module notes).

    Tolerance: the loop's transients (the start of the disturbance, each block's change of the
    learned command) are left in the fit: within 10 % of |E_0| over the first four blocks, 1 %
    from the fifth on (measured: 6 % in block 0, 0.3 % from block 4).
    """
    p = paper()
    ts, f0 = p.sample_period_s, p.internal_model_frequency_hz
    block = block_samples(p)
    assert block == 545
    harmonics = [2, 3, 5, 9]
    design = learning_design(p)
    idx = [design.harmonics.index(n) for n in harmonics]
    f = np.asarray(harmonics, dtype=float) * f0
    ps, s_d = loop_responses(p, p.resonance_frequency_hz, p.damping_ratio, f)
    gain, q = design.steps[idx] * ps, design.q[idx]

    blocks = 10
    d, d_phasor = disturbance(p, blocks * block, harmonics)
    loop = ClosedLoop(design_model_linear_plant(p), p, reference=lambda t: 0.0 * t)
    out = signal_buffers(blocks * block, ts)
    loop.advance(out, disturbance=d)
    assert loop.suppression.updates == blocks and loop.suppression.resets == []
    measured = block_phasors(out.reference_m - out.measurement_m, block, f0, ts, harmonics)

    e0 = -s_d * d_phasor
    expected = [e0]
    for _ in range(1, blocks):
        expected.append(q * (1.0 - gain) * expected[-1] + (1.0 - q) * e0)
    miss = np.abs(measured - np.array(expected)) / np.abs(e0)
    assert np.all(miss[:4] < 0.1), miss
    assert np.all(miss[4:] < 0.01), miss
    # and the harmonic at 2 f0 has gone: 0.5^9 of its start
    assert abs(measured[-1, 0]) < 0.01 * abs(e0[0])


@pytest.mark.parametrize('block_s', [0.005, 0.0], ids=['5ms-blocks', 'one-period-blocks'])
def test_learning_converges_where_the_design_says_it_contracts(block_s):
    """The design certifies |Q_n (1 - L_n PS*_n / PS_n)| <= 0.97 on every plant of the
    robustness set, the design model among them; on that plant (linear, PS* = PS) with a
    disturbance at 2 f0 and r = 0 the learning must then converge, whatever the block.

    Found by this test: with blocks of one period (91 samples at 1100 Hz) the learning did
    not converge on the package's default UDE (the learned command grew until the command
    saturated, |e_r| ~ 7.7 um after 0.2 s; with 5 ms blocks 4e-13 m). The per-harmonic
    condition assumes each block's error is the settled response to that block's command;
    this loop has a lightly damped closed-loop pair at 2.99 kHz (time constant 2.8 ms, three
    one-period blocks). The block now lasts at least 1.5 time constants of such a mode
    (``slowest_learned_mode_s``): 5 periods, 455 samples, for ``learning_block_s = 0``.
    """
    p = paper(learning_block_s=block_s)
    assert learning_contraction(p, [model_plant(p)])[0] <= 0.97
    assert block_samples(p) >= 1.5 * slowest_learned_mode_s(p) / p.sample_period_s
    ts = p.sample_period_s
    steps = 20000
    d, _ = disturbance(p, steps, [2])
    loop = ClosedLoop(design_model_linear_plant(p), p, reference=lambda t: 0.0 * t)
    out = signal_buffers(steps, ts)
    loop.advance(out, disturbance=d)
    e = np.abs(out.reference_m - out.measurement_m)
    first = float(np.max(e[:1000]))
    last = float(np.max(e[-2000:]))
    assert last < 0.01 * first, (
        f'block of {loop.suppression.block} samples: max |e_r| {first:.3g} m in the first 10 ms, '
        f'{last:.3g} m in the last 20 ms'
    )


def test_a_disturbance_five_times_larger_trips_the_guard_and_the_learning_starts_again():
    """What happens (observed, and asserted): the default UDE on the trajectory path tracks
    r = 1 um (1 - cos w0 t) on the linear design-model stage, a disturbance at 2 and 5 f0 is
    learned (block RMS e_r 0.09 nm after 15 blocks: the Q < 1 at 5 f0 leaves a small fixed
    point); in the middle of block 15 the disturbance becomes five times larger.

    - The guard trips at the end of that block (its RMS e_r relative to the reference's RMS
      about its mean is hundreds of times the best since the start, and its RMS e_r is above
      the 5 nm floor): one reset, at sample 16 B; that block is not learned from.
    - The learned command restarts from zero: block 16 carries the whole new error, 5 E_0 at
      2 f0 (E_0 = -S_d D, python-control), not the 4 E_0 the old learned command would have
      left.
    - It is learned again at the designed rate, (1 - L) = 0.5 per block at 2 f0, to a fixed
      point five times the old one (linear in the disturbance).
    """
    p = paper(reference_path='trajectory')
    ts, f0 = p.sample_period_s, p.internal_model_frequency_hz
    block = block_samples(p)
    blocks, change = 30, 15 * block + block // 2
    d, d_phasor = disturbance(p, blocks * block, [2, 5])
    d[change:] *= 5.0
    w0 = 2.0 * math.pi * f0
    loop = ClosedLoop(
        design_model_linear_plant(p), p, reference=lambda t: 1e-6 * (1.0 - np.cos(w0 * t))
    )
    out = signal_buffers(blocks * block, ts)
    loop.advance(out, disturbance=d)
    sup = loop.suppression
    e = out.reference_m - out.measurement_m
    rms = np.sqrt(np.mean(e.reshape(blocks, block) ** 2, axis=1))

    assert rms[14] < 0.5e-9  # learned before the change
    assert sup.resets == [16 * block]
    assert sup.updates == blocks - 1
    _, s_d = loop_responses(p, p.resonance_frequency_hz, p.damping_ratio, np.array([2.0 * f0]))
    e0 = -s_d[0] * d_phasor[0]
    e2 = block_phasors(e, block, f0, ts, [2])[:, 0]
    assert abs(e2[16] / (5.0 * e0) - 1.0) < 0.1  # nothing learned: the whole new error
    shrink = np.abs(e2[18:24] / e2[17:23])
    np.testing.assert_allclose(shrink, 0.5, atol=0.05)
    assert rms[-1] / rms[14] == pytest.approx(5.0, rel=0.1)


def test_the_guard_also_trips_at_a_constant_reference():
    """A setpoint (r constant, its spread 0): the guard compares RMS e_r against the floor-
    limited spread, so a disturbance five times larger still starts the learning again (it
    could never fire here while the relative error divided by a zero spread)."""
    p = paper(reference_path='trajectory')
    block = block_samples(p)
    blocks, change = 30, 15 * block + block // 2
    d, _ = disturbance(p, blocks * block, [2, 5])
    d[change:] *= 5.0
    loop = ClosedLoop(design_model_linear_plant(p), p, reference=lambda t: 1e-6 + 0.0 * t)
    out = signal_buffers(blocks * block, p.sample_period_s)
    loop.advance(out, disturbance=d)
    assert loop.suppression.resets == [16 * block]


# --- the offline engines ----------------------------------------------------------------------


def engine_run(p, plant, ref, steps, engine, cuts):
    loop = ClosedLoop(plant, p, ref, engine=engine)
    out = signal_buffers(steps, p.sample_period_s)
    edges = [0, *cuts, steps]
    for a, b in zip(edges[:-1], edges[1:]):
        loop.advance(out, a, b)
    return out, loop


@pytest.mark.parametrize(
    'feedforward, learning, block_s',
    [(True, True, 0.005), (False, True, 0.005), (True, False, 0.005), (True, True, 0.0)],
    ids=['both', 'learning', 'feedforward', 'both-one-period'],
)
def test_offline_engines_agree_bit_for_bit_with_the_suppression_on(feedforward, learning, block_s):
    """The tuned 1100 Hz design on the default stage (hysteresis, rate term, quantiser) with
    the suppression on: the numba kernel in one call, the kernel in chunks and the Python
    steppers in the same chunks give the same bits, chunk boundaries in mid-block (one of one
    sample), and the learning ends in the same state (the next block's command)."""
    cfg = build_config(
        files=[TUNED_1100],
        overrides=[
            f'harmonic_suppression.feedforward={str(feedforward).lower()}',
            f'harmonic_suppression.learning={str(learning).lower()}',
            f'harmonic_suppression.learning_block_s={block_s}',
        ],
    )
    p, plant, ref = cfg.controller, cfg.plant, cfg.reference.build()
    block = block_samples(p)
    steps = 5 * block + 123
    cuts = [block // 2, block + 1, block + 2, 2 * block + block // 3, 4 * block - 7]
    assert all(c % block for c in cuts)
    whole, loop_w = engine_run(p, plant, ref, steps, 'compiled', [])
    chunked, loop_c = engine_run(p, plant, ref, steps, 'compiled', cuts)
    python, loop_p = engine_run(p, plant, ref, steps, 'python', cuts)
    for name in (
        'reference_m',
        'measurement_m',
        'position_m',
        'command_v',
        'unsaturated_command_v',
        'reference_model_m',
        'tracking_error_m',
        'disturbance_estimate',
    ):
        x = getattr(whole, name)
        for other in (chunked, python):
            assert np.array_equal(x.view(np.int64), getattr(other, name).view(np.int64)), name
    nxt = (steps // block + 1) * block
    sups = [loop.suppression for loop in (loop_w, loop_c, loop_p)]
    assert len({(s.updates, len(s.resets), s.skipped) for s in sups}) == 1
    if learning:
        assert sups[0].updates == steps // block
    ref_next = sups[0].values(nxt)
    for s in sups[1:]:
        assert np.array_equal(ref_next, s.values(nxt))
    assert np.any(whole.command_v != 0.0)
