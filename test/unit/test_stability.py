"""The stability verdict: growth, limit cycles, saturation at the plant, short windows.

Synthetic errors have hand-computable answers: an envelope growing at a known rate, a tone off
the harmonics of the reference with a known RMS, quantisation noise of RMS LSB / sqrt(12). The
linear verdict is checked against python-control's closed loop built from the open loop, and
the unstable runs of the issue against the simulation alone (``linear=None``).
"""

import math

import numpy as np
import pytest

from ude_piezo_control.analysis.linear import linear_stability
from ude_piezo_control.analysis.metrics import (
    decidable_duration_s,
    plant_input_limits_v,
    steady_state_window,
    tracking_metrics,
)
from ude_piezo_control.analysis.runs import build_reference, fundamental_period_s, simulate_run
from ude_piezo_control.analysis.stability import (
    GROWTH_FACTOR,
    StabilityAccumulator,
    cut_window,
    floor_m,
    stability_verdict,
)
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate

TS = 1e-5
LSB = 1.2e-9
LIMITS = (-2.0, 12.0)


def verdict(e, f_hz=100.0, u=None, r=None, **kw):
    n = e.size
    u = np.zeros(n) if u is None else u
    r = np.full(n, 1e-6) if r is None else r
    return stability_verdict(e, u, r, TS, LIMITS, None if f_hz is None else 1.0 / f_hz, **kw)


def residue(t, f_hz=100.0):
    """A periodic tracking residue: harmonics 1, 3, 5 of f (10, 3, 1 nm)."""
    w = 2 * np.pi * f_hz * t
    return 10e-9 * np.sin(w + 0.3) + 3e-9 * np.sin(3 * w + 1.0) + 1e-9 * np.sin(5 * w + 2.0)


# --- envelope growth ---------------------------------------------------------------------------


@pytest.mark.parametrize('window_s', [0.1, 0.25, 1.0])
def test_envelope_growing_at_a_resolvable_rate_is_unstable(window_s):
    # e = A exp(beta t) sin(w t): the per-period peaks lie on exp(beta t) exactly, so the fit
    # reads exp(beta T_w) over the window; beta = 2 ln(1.25) / T_w gives 1.5625.
    t = np.arange(int(round(window_s / TS))) * TS
    beta = 2.0 * math.log(GROWTH_FACTOR) / window_s
    v = verdict(50e-9 * np.exp(beta * t) * np.sin(2 * np.pi * 100.0 * t))
    assert v['stable'] is False and 'envelope grows' in v['stable_reason']
    assert v['envelope_growth'] == pytest.approx(GROWTH_FACTOR**2, rel=1e-3)


def test_slow_growth_below_the_limit_and_decay_are_stable():
    t = np.arange(25_000) * TS  # 0.25 s, 25 periods
    for growth in (1.1, 0.5):
        beta = math.log(growth) / 0.25
        v = verdict(50e-9 * np.exp(beta * t) * np.sin(2 * np.pi * 100.0 * t))
        assert v['stable'] is True, v['stable_reason']
        assert v['envelope_growth'] == pytest.approx(growth, rel=1e-3)


def test_growth_of_a_sub_lsb_envelope_is_not_instability():
    # x4 over the window, but from 0.8 nm to 3.2 nm: a rise below the floor of 3 LSB (3.6 nm).
    t = np.arange(25_000) * TS
    e = 0.8e-9 * np.exp(math.log(4.0) / 0.25 * t) * np.sin(2 * np.pi * 100.0 * t)
    v = verdict(e)
    assert v['envelope_growth'] == pytest.approx(4.0, rel=1e-3)
    assert v['stable'] is True, v['stable_reason']
    assert verdict(10 * e)['stable'] is False  # from 8 nm to 32 nm: instability


# --- limit cycle -------------------------------------------------------------------------------


def dirichlet_kept(frac, n):
    """Fraction of a tone's energy left after averaging n periods of a fold (theory)."""
    d = math.sin(math.pi * n * frac) / (n * math.sin(math.pi * frac))
    return 1.0 - d * d


@pytest.mark.parametrize('f_ref, f_tone', [(100.0, 2530.0), (1100.0, 2530.0)])
def test_a_tone_off_the_harmonics_is_a_limit_cycle_of_known_rms(f_ref, f_tone):
    n = 50_000  # 0.5 s: 50 (550) periods, 25 (275) in each half
    t = np.arange(n) * TS
    b = 40e-9
    e = residue(t, f_ref) + b * np.sin(2 * np.pi * f_tone * t + 0.7)
    v = verdict(e, f_ref)
    # Over the last half, folding keeps 1 - D^2 of the tone, D the Dirichlet kernel of the
    # tone's phase step per period (f_tone / f_ref mod 1) over the periods of the half; the
    # periodic residue is removed exactly (a whole number of samples per 1 or 11 periods).
    periods_half = int(round(n * TS * f_ref)) // 2
    kept = dirichlet_kept((f_tone / f_ref) % 1.0, periods_half)
    assert v['non_periodic_rms_m'] == pytest.approx(b / math.sqrt(2) * math.sqrt(kept), rel=0.01)
    assert v['stable'] is False and 'limit cycle' in v['stable_reason']
    # The same residue alone repeats exactly: nothing left.
    clean = verdict(residue(t, f_ref), f_ref)
    assert clean['stable'] is True and clean['non_periodic_rms_m'] < 1e-12


def test_harmonics_of_any_order_are_periodic_not_a_limit_cycle():
    t = np.arange(50_000) * TS
    w = 2 * np.pi * 1100.0 * t
    e = sum(20e-9 / k * np.sin(k * w + k) for k in range(1, 40, 2))  # up to 42.9 kHz
    v = verdict(e, 1100.0)
    assert v['stable'] is True and v['non_periodic_rms_m'] < 1e-3 * np.sqrt(np.mean(e**2))


def test_quantisation_noise_is_below_the_absolute_floor():
    # Uniform quantisation error: RMS LSB / sqrt(12) = 0.35 nm, all of it non-periodic, on a
    # sub-nanometre residue: the relative bound alone would call it a limit cycle.
    rng = np.random.default_rng(1)
    t = np.arange(50_000) * TS
    e = 0.3 * residue(t) / 10 + rng.uniform(-LSB / 2, LSB / 2, t.size)
    v = verdict(e)
    assert v['non_periodic_rms_m'] == pytest.approx(
        LSB / math.sqrt(12) * math.sqrt(1 - 1 / 25), rel=0.03
    )
    assert v['non_periodic_rms_m'] > 0.2 * np.sqrt(np.mean(e[25_000:] ** 2))
    assert v['non_periodic_bound_m'] == pytest.approx(3 * LSB)
    assert v['stable'] is True
    # A quantised measurement of a sine whose period is not a whole number of samples.
    y_true = 1e-6 * np.sin(2 * np.pi * 1234.567 * t)
    y = np.round(y_true / LSB) * LSB
    assert verdict(y_true - y, 1234.567)['stable'] is True


def test_noise_raises_the_floor():
    rng = np.random.default_rng(2)
    t = np.arange(50_000) * TS
    e = residue(t) + rng.normal(0.0, 5e-9, t.size)  # 5 nm white sensor noise
    assert verdict(e)['stable'] is False  # unexplained 5 nm: not periodic
    v = verdict(e, noise_std_m=5e-9)
    assert v['non_periodic_bound_m'] == pytest.approx(3 * LSB + 15e-9)
    assert v['stable'] is True
    assert floor_m(0.0) == 1e-12


def test_a_decaying_transient_is_not_settled():
    # A 2.53 kHz tone decaying with tau = 0.1 s: from the first to the last half of a 0.25 s
    # window its RMS falls by about e^-1.25 = 0.29 (< 0.8), while still above the bound.
    t = np.arange(25_000) * TS
    e = residue(t) + 100e-9 * np.exp(-t / 0.1) * np.sin(2 * np.pi * 2530.0 * t)
    v = verdict(e)
    assert v['non_periodic_rms_m'] > v['non_periodic_bound_m']
    assert v['non_periodic_rms_m'] / v['non_periodic_first_half_rms_m'] == pytest.approx(
        math.exp(-1.25), rel=0.1
    )
    assert v['stable'] is None and 'not settled' in v['stable_reason']
    # A second later it has died out.
    later = residue(t) + 100e-9 * np.exp(-(t + 1.0) / 0.1) * np.sin(2 * np.pi * 2530.0 * t)
    assert verdict(later)['stable'] is True


def test_constant_reference_and_a_tone_and_a_chirp():
    t = np.arange(20_000) * TS  # 0.2 s; blocks of 1 ms without a period
    quiet = 0.4e-9 * np.sin(2 * np.pi * 37.0 * t)
    v = verdict(quiet, None)
    assert v['stable'] is True and v['window_blocks'] == 200 and v['block_s'] == 1e-3
    tone = quiet + 20e-9 * np.sin(2 * np.pi * 2530.0 * t)
    v = verdict(tone, None)  # a step's steady state must be constant: a tone is a cycle
    assert v['stable'] is False and 'limit cycle' in v['stable_reason']
    chirp = 1e-6 + 1e-6 * np.sin(2 * np.pi * (100.0 * t + 2000.0 * t**2))
    v = verdict(tone, None, r=chirp)
    assert v['stable'] is True and 'not tested' in v['stable_reason']
    grow = 20e-9 * np.exp(math.log(2.0) / 0.2 * t) * np.sin(2 * np.pi * 2530.0 * t)
    assert verdict(grow, None, r=chirp)['stable'] is False


# --- saturation, finiteness, short windows -----------------------------------------------------


def test_saturation_is_judged_at_the_given_limits():
    t = np.arange(20_000) * TS
    # A command from a controller we do not know (a foreign bag): judged at the plant's limits.
    u = 5.0 + np.sin(2 * np.pi * 100.0 * t)
    u[-1] = 12.0
    v = verdict(residue(t), u=u)
    assert v['stable'] is False and v['saturated_samples'] == 1
    assert '-2 .. 12 V' in v['stable_reason']
    assert plant_input_limits_v((-2.0, 12.0), (-100.0, 100.0)) == (-2.0, 12.0)
    assert plant_input_limits_v((-2.0, 12.0), (0.0, 10.0)) == (0.0, 10.0)
    bad = residue(t)
    bad[3] = math.nan
    assert verdict(bad)['stable'] is False
    # Without a recorded command, saturation is not judged, and the reason says so.
    y_r = 1e-6 + 1e-6 * np.sin(2 * np.pi * 100.0 * t)
    m = tracking_metrics(y_r, y_r, y_r - residue(t), None, TS, LIMITS, 0.01)
    assert m['stable'] is True and m['saturated_samples'] is None
    assert 'saturation not checked' in m['stable_reason']


@pytest.mark.parametrize(
    'steps, f_hz, decided',
    [
        (20_000, 100.0, True),  # window 10 000 samples = 10 periods
        (19_998, 100.0, False),  # 9 999 samples: 9 whole periods
        (2_000, 1100.0, True),  # 1 000 samples = 11 periods = 10 ms
        (1_998, 1100.0, False),  # 999 samples: 10 periods in 9.09 ms
        (2_000, None, True),  # 10 blocks of 1 ms
        (1_998, None, False),
    ],
)
def test_too_short_a_window_gives_none(steps, f_hz, decided):
    t = np.arange(steps) * TS
    y_r = 1e-6 + 1e-6 * np.sin(2 * np.pi * (f_hz or 100.0) * t)
    m = tracking_metrics(
        y_r,
        y_r,
        y_r - residue(t, f_hz or 100.0),
        np.zeros(steps),
        TS,
        LIMITS,
        None if f_hz is None else 1.0 / f_hz,
    )
    if decided:
        assert m['stable'] is True, m['stable_reason']
    else:
        assert m['stable'] is None and 'too short' in m['stable_reason']
    assert m['linear_stable'] is None and m['max_abs_pole'] is None


def test_decidable_duration_gives_a_decidable_window():
    for f in (10.0, 100.0, 1010.0, 1100.0, 1450.0, 2000.0, None):
        d = decidable_duration_s(0.001, TS, None if f is None else 1.0 / f)
        steps = int(round(d / TS))
        w = steady_state_window(steps, TS, None if f is None else 1.0 / f)
        b = cut_window(w.stop - w.start, TS, None if f is None else 1.0 / f)
        assert b.count >= 10 and (w.stop - w.start) * TS >= 0.01 - 1e-12, f


# --- accumulation in chunks ---------------------------------------------------------------------


def test_chunked_accumulation_equals_one_pass_in_bounded_memory():
    rng = np.random.default_rng(3)
    n = 60_001
    t = np.arange(n) * TS
    e = residue(t, 1100.0) + 5e-9 * np.sin(2 * np.pi * 2530.0 * t) + rng.normal(0, 1e-9, n)
    u, r = np.full(n, 3.0), np.full(n, 1e-6)
    whole = stability_verdict(e, u, r, TS, LIMITS, 1 / 1100.0)
    acc = StabilityAccumulator(n, TS, 1 / 1100.0, LIMITS)
    for k in range(0, n, 997):
        acc.update(e[k : k + 997], u[k : k + 997], r[k : k + 997])
    parts = acc.verdict()
    assert parts['stable'] == whole['stable']
    for key in ('envelope_growth', 'non_periodic_rms_m', 'non_periodic_bound_m'):
        assert parts[key] == pytest.approx(whole[key], rel=1e-9)
    # Memory: a fold of one period per half, one peak per period; never the window.
    held = acc._sum.size + acc._count.size + acc._peak.size
    assert held <= 4 * 1000 + acc.blocks.count < n // 10


# --- linear stability ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    'preset, files',
    [('default', []), ('low-damping', []), ('low-damping', ['config/tuned_default_1100hz.yaml'])],
)
def test_linear_stability_against_python_control(preset, files):
    import control

    from ude_piezo_control.design.report import open_loop

    cfg = build_config(preset, files)
    lin = linear_stability(cfg)
    pm, cd = cfg.plant.model(), cfg.controller.discretise()
    rho = 0.0
    for g in lin['slopes_m_per_v']:
        # 1 + L = 0 closes the y-path; the reference model adds poles at 0 and e^{-a_m T_s}.
        cl = control.feedback(open_loop(pm, cd, g), 1, sign=-1)
        rho = max(rho, float(np.max(np.abs(cl.poles()))))
    assert lin['max_abs_pole'] == pytest.approx(rho, abs=1e-9)
    assert lin['linear_stable'] == (rho < 1.0)
    assert lin['linear_stable'] == (preset == 'default' or bool(files))


# --- the unstable runs of the issue, judged on the simulation alone ----------------------------


def sim_metrics(preset, freq, sets, duration_s):
    cfg = build_config(preset, [], sets, freq)
    ref = build_reference(cfg)
    res = simulate(cfg.plant, cfg.controller, ref, duration_s)
    return tracking_metrics(
        res.reference_m,
        res.reference_model_m,
        res.measurement_m,
        res.command_v,
        TS,
        (cfg.plant.input_voltage_min_v, cfg.plant.input_voltage_max_v),
        fundamental_period_s(ref),
        freq,
        linear=None,
    )


@pytest.mark.parametrize('zeta, fn', [(0.1, 2610.0), (0.09, 2900.0), (0.12, 2320.0)])
def test_bounded_limit_cycles_read_false_without_the_linear_verdict(zeta, fn):
    m = sim_metrics(
        'default',
        100.0,
        [f'plant.damping_ratio={zeta}', f'plant.resonance_frequency_hz={fn}'],
        0.5,
    )
    assert m['saturated_samples'] == 0 and m['envelope_growth'] < GROWTH_FACTOR
    assert m['stable'] is False and 'limit cycle' in m['stable_reason']


def test_slow_growth_reads_false_without_the_linear_verdict():
    # zeta 0.1165 at 1100 Hz: a 2.5 kHz oscillation that grows and saturates after ~1.1 s.
    sets = ['plant.damping_ratio=0.1165']
    m05 = sim_metrics('default', 1100.0, sets, 0.5)
    m1 = sim_metrics('default', 1100.0, sets, 1.0)
    assert m05['stable'] is False and m05['saturated_samples'] == 0
    assert m1['stable'] is False and 'envelope grows' in m1['stable_reason']


def test_a_command_that_saturates_at_the_amplifier_reads_false():
    # The paper's gains on low damping: the command runs into the amplifier's -2 .. 12 V.
    m = sim_metrics('low-damping', 1100.0, [], 0.1)
    assert m['saturated_samples'] > 0
    assert m['stable'] is False and 'plant input limits (-2 .. 12 V)' in m['stable_reason']


def test_input_limits_of_a_run_are_the_amplifiers_narrowed_by_the_controllers():
    from ude_piezo_control.analysis.runs import input_limits_v

    assert input_limits_v(build_config('default')) == (-2.0, 12.0)
    narrow = build_config(
        'default', overrides=['controller.voltage_min_v=0', 'controller.voltage_max_v=10']
    )
    assert input_limits_v(narrow) == (0.0, 10.0)


# --- the shipped designs ------------------------------------------------------------------------

STABLE_DESIGNS = [
    (preset, files, freq)
    for preset in ('default', 'low-damping', 'fn-low', 'fn-high')
    for files, freq in (
        ([], 10.0),
        ([], 300.0),
        (['config/paper_100hz.yaml'], None),
        (['config/paper_1100hz.yaml'], None),
        (['config/tuned_default_100hz.yaml'], None),
        (['config/tuned_default_1100hz.yaml'], None),
    )
]


@pytest.mark.parametrize('preset, files, freq', STABLE_DESIGNS)
def test_shipped_designs_read_true_where_the_design_is_stable(preset, files, freq):
    cfg = build_config(preset, files, [], freq)
    f = cfg.reference.frequency_hz
    m = simulate_run(cfg, decidable_duration_s(0.5, TS, 1.0 / f))
    lin = linear_stability(cfg)
    assert m['linear_stable'] == lin['linear_stable']
    assert m['max_abs_pole'] == lin['max_abs_pole']
    if lin['linear_stable']:
        assert m['stable'] is True, m['stable_reason']
    else:
        assert m['stable'] is False and 'linear loop unstable' in m['stable_reason']
