"""System identification (analysis/identify.py) against plants whose truth we chose.

The linear truth is built with scipy.signal.cont2discrete (not our discretisation); the
hysteresis truth for the PI fit is our plant's model, fitted by an independent play operator.
"""

import math

import numpy as np
import pytest
from scipy import signal

from ude_piezo_control.analysis import identify

TS = 1.0e-5


def discrete_truth(fn_hz, zeta, gain, delay_samples):
    """(num, den) in z of a ZOH second-order system with a whole-sample input delay."""
    wn = 2 * math.pi * fn_hz
    num, den, _ = signal.cont2discrete(
        ([gain * wn * wn], [1.0, 2 * zeta * wn, wn * wn]), TS, method='zoh'
    )
    num = np.concatenate([np.zeros(delay_samples), np.ravel(num)])
    den = np.concatenate([np.ravel(den), np.zeros(delay_samples)])
    return num, den


def inside(ci, value):
    return ci[0] <= value <= ci[1]


def multisine(period, periods, f_max_hz, rng):
    """Random-phase multisine over every bin 1 .. f_max of one period, unit RMS."""
    bins = np.arange(1, int(f_max_hz * period * TS) + 1)
    spec = np.zeros(period // 2 + 1, complex)
    spec[bins] = np.exp(2j * np.pi * rng.random(bins.size))
    one = np.fft.irfft(spec, period)
    return np.tile(one / np.std(one), periods)


SYSTEMS = [(2000.0, 0.08, 1.5e-6, 2), (4200.0, 0.3, 0.7e-6, 0)]


def check_fit(fit, fn_hz, zeta, gain, delay):
    assert fit.natural_frequency_hz == pytest.approx(fn_hz, rel=0.01)
    assert fit.damping_ratio == pytest.approx(zeta, rel=0.10)
    assert fit.static_gain_m_per_v == pytest.approx(gain, rel=0.02)
    assert abs(fit.delay_s - delay * TS) < TS


@pytest.mark.parametrize(('fn_hz', 'zeta', 'gain', 'delay'), SYSTEMS)
def test_white_noise_response_and_fit(fn_hz, zeta, gain, delay):
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    rng = np.random.default_rng(3)
    u = rng.standard_normal(2**17) * 0.2
    y = signal.lfilter(num, den, u)
    resp = identify.frequency_response(u, y, TS, nperseg=8192)
    band = (0.2 * fn_hz, 3.0 * fn_hz)
    in_band = (resp.freq_hz > band[0]) & (resp.freq_hz <= band[1])
    # Noiseless: only the Hann window's leakage at the resonance keeps it below 1.
    assert resp.coherence[in_band].min() > 0.99
    # H1 against the truth's own frequency response (scipy.signal.freqz).
    _, h_true = signal.freqz(num, den, worN=resp.freq_hz[in_band], fs=1 / TS)
    rel = np.abs(resp.response_m_per_v[in_band] / h_true - 1)
    assert np.median(rel) < 0.01
    fit = identify.fit_resonance(
        resp.freq_hz, resp.response_m_per_v, resp.coherence, TS, band_hz=band
    )
    print(fit)
    check_fit(fit, fn_hz, zeta, gain, delay)
    assert fit.rms_error_db < 0.1


@pytest.mark.parametrize('estimator', ['H1', 'H2'])
@pytest.mark.parametrize(('fn_hz', 'zeta', 'gain', 'delay'), SYSTEMS)
def test_multisine_fit_and_confidence_intervals(fn_hz, zeta, gain, delay, estimator):
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    rng = np.random.default_rng(5)
    period = 4096
    u = 0.2 * multisine(period, 33, 20e3, rng)
    y = signal.lfilter(num, den, u)[period:]  # one period for the transient to die out
    u = u[period:]
    clean = identify.frequency_response(
        u, y, TS, nperseg=period, window='boxcar', estimator=estimator
    )
    band = (0.2 * fn_hz, 3.0 * fn_hz)
    in_band = (clean.freq_hz > band[0]) & (clean.freq_hz <= band[1])
    assert clean.coherence[in_band].min() > 1 - 1e-9
    _, h_true = signal.freqz(num, den, worN=clean.freq_hz[in_band], fs=1 / TS)
    np.testing.assert_allclose(clean.response_m_per_v[in_band], h_true, rtol=1e-6)
    # H1 is unbiased under output noise, H2 under input noise (Bendat & Piersol): each gets
    # the noise it is meant for.
    if estimator == 'H1':
        y = y + 0.05 * np.std(y) * rng.standard_normal(y.size)
    else:
        u = u + 0.05 * np.std(u) * rng.standard_normal(u.size)
    resp = identify.frequency_response(
        u, y, TS, nperseg=period, window='boxcar', estimator=estimator
    )
    assert resp.window_enbw_bins == pytest.approx(1.0)
    fit = identify.fit_resonance(
        resp.freq_hz,
        resp.response_m_per_v,
        resp.coherence,
        TS,
        band_hz=band,
        window_enbw_bins=resp.window_enbw_bins,
    )
    print(fit)
    check_fit(fit, fn_hz, zeta, gain, delay)
    assert inside(fit.natural_frequency_ci_hz, fn_hz)
    assert inside(fit.damping_ratio_ci, zeta)
    assert inside(fit.static_gain_ci_m_per_v, gain)
    assert inside(fit.delay_ci_s, delay * TS)


def test_confidence_intervals_cover_the_truth_about_95_percent_of_the_time():
    fn_hz, zeta, gain, delay = SYSTEMS[0]
    num, den = discrete_truth(fn_hz, zeta, gain, delay)
    period = 2048
    u = 0.2 * multisine(period, 17, 20e3, np.random.default_rng(11))
    y = signal.lfilter(num, den, u)[period:]
    u = u[period:]
    truth = (fn_hz, zeta, gain, delay * TS)
    hits = np.zeros(4, int)
    runs = 20
    for seed in range(runs):
        noise = np.random.default_rng(100 + seed).standard_normal(y.size)
        resp = identify.frequency_response(
            u, y + 0.1 * np.std(y) * noise, TS, nperseg=period, window='boxcar'
        )
        fit = identify.fit_resonance(
            resp.freq_hz,
            resp.response_m_per_v,
            resp.coherence,
            TS,
            band_hz=(400.0, 6000.0),
            window_enbw_bins=1.0,
        )
        cis = (
            fit.natural_frequency_ci_hz,
            fit.damping_ratio_ci,
            fit.static_gain_ci_m_per_v,
            fit.delay_ci_s,
        )
        hits += [inside(ci, t) for ci, t in zip(cis, truth)]
    print('coverage of fn, zeta, K, tau in', runs, 'runs:', hits)
    # Binomial(20, 0.95): fewer than 15 hits has probability 3e-4; a too wide interval would
    # pass, so the widths are bounded too (a few per mille of the value at 10 % noise).
    assert hits.min() >= 15
    assert fit.natural_frequency_ci_hz[1] - fit.natural_frequency_ci_hz[0] < 0.01 * fn_hz


# ------------------------------------------------------------------ our simulated plant, open loop
def run_plant(params, u):
    """Feed commands u_k to our Plant stepper; y_k is the measurement read before u_k."""
    from ude_piezo_control.core.plant import Plant

    plant = Plant(params.model())
    y = np.empty(u.size)
    for k, x in enumerate(u.tolist()):
        y[k] = plant.measurement
        plant.step(x)
    return y


def plant_response(params, amplitude_v, operating_v=5.0, period=2048, periods=13):
    lead = np.concatenate([np.linspace(0.0, operating_v, 3000), np.full(1000, operating_v)])
    ms = multisine(period, periods, 20e3, np.random.default_rng(7))
    ms *= amplitude_v / np.max(np.abs(ms))
    u = np.concatenate([lead, operating_v + ms])
    y = run_plant(params, u)
    skip = lead.size + period  # the ramp and one period of transient
    return identify.frequency_response(u[skip:], y[skip:], TS, nperseg=period, window='boxcar')


def fit_plant(params, amplitude_v):
    resp = plant_response(params, amplitude_v)
    return identify.fit_resonance(
        resp.freq_hz,
        resp.response_m_per_v,
        resp.coherence,
        TS,
        band_hz=(500.0, 15e3),
        window_enbw_bins=1.0,
    )


def small_signal_gain(params):
    # By hand: a +-1 V piezo swing after the ramp moves only the threshold-0 operator (the
    # next one, r = 3 V, needs a 6 V reversal), so the small-signal gain is G (a0 + a_1).
    return params.amplifier_gain * (
        params.hysteresis_linear_gain_m_per_v + params.hysteresis_weights_m_per_v[0]
    )


def test_our_plant_rate_independent_small_signal_is_the_linear_stage():
    from ude_piezo_control.core.plant import preset

    params = preset('default', hysteresis_rate_coefficient_s=0.0)
    fit = fit_plant(params, 0.1)  # peak 0.1 V at the amplifier input: 1 V on the piezo
    print(fit)
    assert fit.natural_frequency_hz == pytest.approx(params.resonance_frequency_hz, rel=0.01)
    assert fit.damping_ratio == pytest.approx(params.damping_ratio, rel=0.10)
    assert fit.static_gain_m_per_v == pytest.approx(small_signal_gain(params), rel=0.02)
    assert abs(fit.delay_s - params.input_delay_samples * TS) < TS
    assert fit.points > 250


def test_our_default_plant_with_rate_dependent_hysteresis():
    from ude_piezo_control.core.plant import preset

    params = preset('default')
    fit = fit_plant(params, 0.1)
    print(fit)
    assert fit.natural_frequency_hz == pytest.approx(params.resonance_frequency_hz, rel=0.03)
    assert fit.damping_ratio == pytest.approx(params.damping_ratio, rel=0.25)
    assert abs(fit.delay_s - params.input_delay_samples * TS) < TS
    # beta |dv/dt| widens even the threshold-0 operator into a play of nonzero width at the
    # rates of a 20 kHz multisine: its swing, and so the gain, is smaller than G (a0 + a_1).
    assert fit.static_gain_m_per_v < 0.95 * small_signal_gain(params)


def test_our_plant_gain_grows_with_amplitude():
    from ude_piezo_control.core.plant import preset

    params = preset('default', hysteresis_rate_coefficient_s=0.0)
    gains = [fit_plant(params, amplitude_v).static_gain_m_per_v for amplitude_v in (0.1, 1.0)]
    print('gain m/V at 0.1 V and 1 V peak:', gains)
    # At a 10 V piezo swing the operators r = 3, 6, 9 V move part of the time: more gain.
    assert gains[1] > 1.1 * gains[0]


# ------------------------------------------------------------------ PI hysteresis
def our_hysteresis(v):
    from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii
    from ude_piezo_control.core.plant import preset

    p = preset('default')
    params = HysteresisParameters(
        p.hysteresis_thresholds_v,
        p.hysteresis_weights_m_per_v,
        p.hysteresis_linear_gain_m_per_v,
        0.0,
    )
    return PrandtlIshlinskii(params, TS).run(v), p


def slow_sine(amplitude_v, samples_per_period, periods, third_v=0.0):
    t = np.arange(samples_per_period * periods) / samples_per_period
    return amplitude_v * (1 - np.cos(2 * np.pi * t)) + third_v * np.sin(6 * np.pi * t)


def test_play_operator_by_hand():
    v = np.array([0.0, 2.0, 5.0, 3.0, 1.0, 4.0, -3.0])
    # r = 1: 0 (start inside the band), 1, 4, 4 (reversal, inside), 2, 3, -2.
    np.testing.assert_array_equal(identify.play_operator(v, 1.0), [0, 1, 4, 4, 2, 3, -2])
    np.testing.assert_array_equal(identify.play_operator(v, 0.0), v)


def test_pi_fit_predicts_another_record_of_our_hysteresis():
    v_fit = slow_sine(55.0, 4000, 2)  # 0 .. 110 V on the piezo
    y_fit, _ = our_hysteresis(v_fit)
    model = identify.fit_pi_hysteresis(v_fit, y_fit)
    v_val = slow_sine(30.0, 2500, 3, third_v=8.0)  # other amplitude, minor loops
    y_val, _ = our_hysteresis(v_val)
    check = identify.validate_pi(model, v_val, y_val)
    print(
        'fit error %',
        model.rms_error_percent,
        model.max_error_percent,
        'held-out %',
        check.rms_error_percent,
        check.max_error_percent,
        'thresholds',
        model.thresholds_v,
    )
    assert model.thresholds_v[1] == pytest.approx(5.5)
    assert len(model.thresholds_v) == 10
    assert check.rms_error_percent < 2.0
    assert model.rms_error_percent < 2.0


def test_pi_fit_with_the_true_thresholds_recovers_the_weights():
    v_fit = slow_sine(55.0, 4000, 2)
    y_fit, p = our_hysteresis(v_fit)
    model = identify.fit_pi_hysteresis(v_fit, y_fit, thresholds_v=p.hysteresis_thresholds_v)
    print('weights', model.weights_m_per_v, 'linear', model.linear_gain_m_per_v)
    # Threshold 0 is the identity: only a0 + a_1 is identifiable, reported as the linear term.
    assert model.weights_m_per_v[0] == 0.0
    assert model.linear_gain_m_per_v == pytest.approx(
        p.hysteresis_linear_gain_m_per_v + p.hysteresis_weights_m_per_v[0], rel=0.05
    )
    np.testing.assert_allclose(
        model.weights_m_per_v[1:], p.hysteresis_weights_m_per_v[1:], rtol=0.05
    )
    assert model.rms_error_percent < 0.01
    fields = model.plant_fields()
    assert fields['hysteresis_thresholds_v'] == list(p.hysteresis_thresholds_v[1:])


def test_pi_refuses_odd_input():
    with pytest.raises(ValueError, match='thresholds_v\\[1\\]'):
        identify.fit_pi_hysteresis([0.0, 1.0, 0.0], [0.0, 1.0, 0.5], thresholds_v=[1.0, 0.5])
    with pytest.raises(ValueError, match='y_m'):
        identify.fit_pi_hysteresis([0.0, 1.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match='equal length'):
        identify.validate_pi(None, [0.0, 1.0], [0.0])


# ------------------------------------------------------------------ issue 16: rate, modes, presets
@pytest.mark.parametrize('zeta', [0.05, 0.15, 1.0, 1.7])
@pytest.mark.parametrize('fn_hz', [300.0, 2900.0, 20000.0])
def test_zoh_response_is_scipys_zoh_discretisation(fn_hz, zeta):
    wn = 2 * math.pi * fn_hz
    num, den, _ = signal.cont2discrete(([wn * wn], [1.0, 2 * zeta * wn, wn * wn]), TS, 'zoh')
    f = np.geomspace(10.0, 0.49 / TS, 300)
    _, h = signal.freqz(np.ravel(num), den, worN=f, fs=1 / TS)
    got = identify.zoh_resonance_response(f, fn_hz, zeta, 1.0, 3 * TS, TS)
    np.testing.assert_allclose(got, h * np.exp(-2j * np.pi * f * 3 * TS), rtol=1e-6)


def test_rate_dependent_play_by_hand():
    # r = 0.5, beta / T = 0.25: thresholds 0.5 + 0.25 |dv| per sample
    v = [0.0, 1.0, 3.0, 2.0, 2.0, 4.0, 1.0]
    # k1: 1 - 0.75 = 0.25; k2: 3 - 1.0 = 2; k3: falls, 2 + 0.75 = 2.75 not below 2: stays;
    # k4: no motion; k5: 4 - 1.0 = 3; k6: 1 + 0.5 + 0.75 = 2.25 below 3
    w = identify.play_operators(v, [0.5], rate_coefficient_s=0.25e-5, sample_period_s=1e-5)
    np.testing.assert_allclose(w[:, 0], [0.0, 0.25, 2.0, 2.0, 2.0, 3.0, 2.25])


def our_rate_dependent_records(beta, frequencies=(20.0, 100.0)):
    """Loops of our plant's PI model (piezo volts, 0 .. 90 V) at two frequencies, from rest."""
    from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii
    from ude_piezo_control.core.plant import preset

    p = preset('default')
    params = HysteresisParameters(
        p.hysteresis_thresholds_v,
        p.hysteresis_weights_m_per_v,
        p.hysteresis_linear_gain_m_per_v,
        beta,
    )
    out = []
    for f in frequencies:
        v = slow_sine(45.0, round(1 / (f * TS)), 2)
        out.append((v, PrandtlIshlinskii(params, TS).run(v)))
    return out, p


@pytest.mark.parametrize('beta', [1.5e-5, 4.0e-5, 0.0])
def test_pi_fit_recovers_the_rate_coefficient_from_loops_at_two_frequencies(beta):
    recs, p = our_rate_dependent_records(beta)
    model = identify.fit_pi(
        recs, sample_period_s=TS, fit_rate=True, thresholds_v=p.hysteresis_thresholds_v
    )
    print(beta, model.rate_coefficient_s, model.rms_error_percent)
    assert model.rate_coefficient_s == pytest.approx(beta, rel=0.02, abs=1e-7)
    want = np.array(p.hysteresis_weights_m_per_v)
    got = np.array(model.weights_m_per_v)
    if beta == 0.0:  # threshold 0 is the identity: its weight is in the linear term
        want[0], got[0] = 0.0, 0.0
    np.testing.assert_allclose(got[1:], want[1:], rtol=0.02)
    assert model.small_signal_gain_m_per_v == pytest.approx(
        p.hysteresis_linear_gain_m_per_v + p.hysteresis_weights_m_per_v[0], rel=0.02
    )
    assert model.rms_error_percent < 0.05
    # the rate-independent fit of the same loops is measurably worse when beta > 0
    static = identify.fit_pi(recs, sample_period_s=TS, thresholds_v=p.hysteresis_thresholds_v)
    if beta > 0.0:
        assert static.rms_error_percent > 5 * model.rms_error_percent


def test_pi_fit_through_the_resonance_predicts_fast_loops():
    """Loops at 200 and 500 Hz are opened by the resonance's lag (scipy's ZOH resonance applied
    to the PI output); fitting through that resonance predicts a third record, quasi-static
    fitting does not."""
    recs, p = our_rate_dependent_records(1.5e-5, (200.0, 500.0, 300.0))
    b, a = discrete_truth(2900.0, 0.15, 1.0, 1)
    recs = [(v, signal.lfilter(b, a, h)) for v, h in recs]
    dyn = identify.resonance_filter(2900.0, 0.15, 1, TS)
    with_dyn = identify.fit_pi(recs[:2], sample_period_s=TS, fit_rate=True, dynamics=dyn)
    without = identify.fit_pi(recs[:2], sample_period_s=TS, fit_rate=True)
    v1 = identify.validate_pi(with_dyn, *recs[2], dynamics=dyn)
    v0 = identify.validate_pi(without, *recs[2])
    print(
        'held out %: through the resonance',
        v1.rms_error_percent,
        'quasi-static',
        v0.rms_error_percent,
    )
    assert v1.rms_error_percent < 0.1
    assert v0.rms_error_percent > 3 * v1.rms_error_percent


def two_mode_truth(fn1, z1, fn2, z2, rel, gain=1.0e-6):
    """(b, a) in z of K [G1 + rel G2], each G_i = wn_i^2 / (s^2 + 2 z_i wn_i s + wn_i^2), ZOH."""
    w1, w2 = 2 * math.pi * fn1, 2 * math.pi * fn2
    d1, d2 = [1.0, 2 * z1 * w1, w1 * w1], [1.0, 2 * z2 * w2, w2 * w2]
    num = np.polyadd(np.polymul([gain * w1 * w1], d2), np.polymul([rel * gain * w2 * w2], d1))
    b, a, _ = signal.cont2discrete((num, np.polymul(d1, d2)), TS, method='zoh')
    return np.ravel(b), np.ravel(a)


@pytest.mark.parametrize('rel', [0.0, 0.03])
def test_a_second_mode_is_found_only_when_there_is_one(rel):
    b, a = two_mode_truth(2000.0, 0.1, 7000.0, 0.03, rel)
    rng = np.random.default_rng(1)
    u = rng.standard_normal(2**17)
    y = signal.lfilter(b, a, u)
    y += 0.01 * np.std(y) * rng.standard_normal(y.size)
    resp = identify.frequency_response(u, y, TS, nperseg=4096)
    args = (resp.freq_hz, resp.response_m_per_v, resp.coherence)
    fit = identify.fit_resonance(*args, TS, band_hz=(100.0, 12000.0))
    check = identify.second_mode_check(*args, fit, window_enbw_bins=resp.window_enbw_bins)
    print(check)
    assert check.demanded is (rel > 0)
    if rel:
        assert check.natural_frequency_hz == pytest.approx(7000.0, rel=0.01)
        assert check.damping_ratio == pytest.approx(0.03, rel=0.1)
        assert check.relative_gain == pytest.approx(rel, rel=0.05)
        assert check.first_mode_hz == pytest.approx(2000.0, rel=0.01)
        assert check.first_damping_ratio == pytest.approx(0.1, rel=0.1)
        assert check.first_static_gain_m_per_v == pytest.approx(1e-6, rel=0.02)
    else:
        assert check.reasons


def test_bins_a_multisine_does_not_excite_are_left_out():
    rng = np.random.default_rng(2)
    period = 2000
    u = multisine(period, 4, 8000.0, rng)
    lines = np.zeros(period // 2 + 1, bool)
    lines[1 : int(8000.0 * period * TS) + 1] = True
    y = signal.lfilter(*discrete_truth(2900.0, 0.15, 2e-6, 1), u)
    y = y + 1e-9 * rng.standard_normal(y.size)
    resp = identify.frequency_response(u, y, TS, nperseg=period, window='boxcar')
    assert np.all(np.isfinite(resp.response_m_per_v[lines]))
    off = ~lines
    off[0] = False
    assert np.all(resp.coherence[off] == 0.0) and np.all(np.isnan(resp.response_m_per_v[off]))


def small_signal_truth(p):
    """By hand: after the ramp, a +-0.1 V swing at the amplifier input (+-1 V on the piezo) moves
    only the threshold-0 operator (the next, r = 3 V, needs a 6 V reversal): G (a0 + a_1)."""
    return p.amplifier_gain * (p.hysteresis_linear_gain_m_per_v + p.hysteresis_weights_m_per_v[0])


@pytest.mark.parametrize('name', ['default', 'low-damping', 'fn-low', 'fn-high'])
def test_presets_with_sensor_noise_meet_the_identification_targets(name):
    """Issue 16 item 3 offline (the samples ``ude-piezo excite`` records, test_excite): the
    standard runs of IDENTIFICATION_RUNS on each preset with 0.5 nm RMS sensor noise."""
    from ude_piezo_control.analysis.identify_runs import identify_records, make_record
    from ude_piezo_control.core.excitation import identification_runs, open_loop_run
    from ude_piezo_control.core.plant import preset

    p = preset(name, sensor_noise_std_m=0.5e-9)
    recs = [
        make_record(*open_loop_run(p, exc, duration), TS, exc, path=label)
        for label, exc, duration in identification_runs(TS)
    ]
    res = identify_records(recs)
    lin, hyst, val = res['linear'], res['hysteresis'], res['validation']
    print(
        name, {k: lin[k] for k in ('natural_frequency_hz', 'damping_ratio', 'static_gain_m_per_v')}
    )
    print(hyst['hysteresis_rate_coefficient_s'], hyst['small_signal_gain_m_per_v'], val)
    assert lin['natural_frequency_hz'] == pytest.approx(p.resonance_frequency_hz, rel=0.01)
    assert lin['damping_ratio'] == pytest.approx(p.damping_ratio, rel=0.10)
    assert lin['static_gain_m_per_v'] == pytest.approx(small_signal_truth(p), rel=0.02)
    assert abs(lin['delay_s'] - p.input_delay_samples * TS) < TS  # one DAC sample
    assert not lin['second_mode']['demanded']
    assert val['rms_error_percent'] <= 1.0
    assert val['bag'] == identification_runs(TS)[-1][0]
    # beta: the fitted value is not a target, but it is the plant's order of magnitude
    assert 0.5 < hyst['hysteresis_rate_coefficient_s'] / p.hysteresis_rate_coefficient_s < 2.0
