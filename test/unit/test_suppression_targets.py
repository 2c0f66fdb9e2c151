"""The harmonic suppression's targets (issue 15) on the default plant, shipped configs.

Every bound here is the issue's target, not a measured value with a margin: 0.5 s runs, metrics
as ``ude-piezo simulate`` computes them (quantised sensor, steady-state window). The design
model is nominal or deliberately wrong while the plant stays the default P-753: hysteresis
weights +20 % with thresholds -20 %, and the resonance -10 % / +10 %.
"""

from __future__ import annotations

import pytest

from ude_piezo_control.analysis.runs import simulate_run
from ude_piezo_control.config import build_config
from ude_piezo_control.core.plant import DEFAULT_THRESHOLDS_V, DEFAULT_WEIGHTS_M_PER_V

WRONG = {
    'nominal': [],
    'hysteresis': [
        'design_model.hysteresis_thresholds_v=' + str([0.8 * x for x in DEFAULT_THRESHOLDS_V]),
        'design_model.hysteresis_weights_m_per_v='
        + str([1.2 * x for x in DEFAULT_WEIGHTS_M_PER_V]),
    ],
    'resonance-10%': ['design_model.resonance_frequency_hz=2610'],
    'resonance+10%': ['design_model.resonance_frequency_hz=3190'],
}
#: RMS e_r targets, m.
RMS_TARGET = {100: 0.5e-9, 1100: 1.0e-9}


def run(f: int, *overrides: str, duration_s: float = 0.5, preset: str = 'default') -> dict:
    cfg = build_config(preset, [f'config/suppressed_default_{f}hz.yaml'], list(overrides))
    return simulate_run(cfg, duration_s)


@pytest.mark.parametrize('model', sorted(WRONG))
@pytest.mark.parametrize('f', sorted(RMS_TARGET))
def test_rms_ref_error_meets_the_target_with_a_right_or_wrong_model(f, model):
    m = run(f, *WRONG[model])
    assert m['stable'] is True, m['stable_reason']
    assert m['rms_ref_error_m'] <= RMS_TARGET[f]
    # start-up (first 10 ms): <= 100 nm nominal, <= 350 nm with the wrong hysteresis model
    assert m['startup_max_abs_ref_error_m'] <= (100e-9 if model == 'nominal' else 350e-9)
    # learning: within 2x of its final RMS in <= 50 reference periods
    assert m['settling_time_s'] is not None and m['settling_time_s'] * f <= 50
    # and far below the tuned UDE alone (21.9 nm at 1100 Hz, 3.1 nm at 100 Hz)
    alone = simulate_run(build_config('default', [f'config/tuned_default_{f}hz.yaml']), 0.5)
    assert m['rms_ref_error_m'] < 0.25 * alone['rms_ref_error_m']


@pytest.mark.parametrize(('f', 'target'), [(100, 0.001), (500, 0.005)])
def test_triangle_ramps_meet_the_target_with_the_wrong_hysteresis_model(f, target):
    m = run(f, 'reference.waveform=triangle', *WRONG['hysteresis'])
    assert m['stable'] is True, m['stable_reason']
    assert m['ramp_max_ref_error_fraction'] <= target


@pytest.mark.parametrize('preset', ['low-damping', 'fn-low', 'fn-high'])
def test_presets_the_design_was_not_made_for_stay_stable_and_accurate(preset):
    nominal = run(1100)['rms_ref_error_m']
    m = run(1100, preset=preset, duration_s=1.0)
    assert m['stable'] is True, m['stable_reason']
    assert m['rms_ref_error_m'] <= max(3 * nominal, 0.0025 * 2e-6)


def test_the_suppression_is_what_makes_the_difference():
    """Both parts off: the shipped config is the tuned UDE again, number for number."""
    off = run(
        1100, 'harmonic_suppression.feedforward=false', 'harmonic_suppression.learning=false'
    )
    alone = simulate_run(build_config('default', ['config/tuned_default_1100hz.yaml']), 0.5)
    assert off['rms_ref_error_m'] == alone['rms_ref_error_m']


def test_a_changed_waveform_resets_the_learning_and_it_learns_again():
    """The reference turns from the 1100 Hz sine into a triangle of the same period halfway
    (the controller is not told): the guard sees the error jump against the reference's
    spread, forgets what it learned for the sine and learns the triangle, to where a run of
    that triangle from the start gets (13 nm RMS: an 1100 Hz triangle's corners hold
    harmonics far beyond the learning's 15 kHz)."""
    import numpy as np

    from ude_piezo_control.core.reference import Triangle
    from ude_piezo_control.core.simulate import ClosedLoop, signal_buffers

    cfg = build_config('default', ['config/suppressed_default_1100hz.yaml'])
    sine = cfg.reference.build()
    tri = Triangle(1100.0, 1.0e-6, 0.0)  # 0 .. 2 um, as the sine
    switch_s = 0.25

    def reference(t):
        return np.where(t < switch_s, sine(t), tri(t))

    loop = ClosedLoop(cfg.plant, cfg.controller, reference)
    steps = 60000
    out = signal_buffers(steps, cfg.plant.sample_period_s)
    loop.advance(out)
    sup = loop.suppression
    switch = int(switch_s / cfg.plant.sample_period_s)
    assert len(sup.resets) >= 1 and all(switch <= k <= switch + 3 * sup.block for k in sup.resets)
    e = out.reference_m - out.measurement_m
    before = np.sqrt(np.mean(e[switch - 5000 : switch - 1000] ** 2))
    after = np.sqrt(np.mean(e[-5000:] ** 2))
    assert before < 1.0e-9  # the sine was learned
    fresh = ClosedLoop(cfg.plant, cfg.controller, tri)
    out2 = signal_buffers(steps - switch, cfg.plant.sample_period_s)
    fresh.advance(out2)
    e2 = out2.reference_m - out2.measurement_m
    assert after <= 1.1 * np.sqrt(np.mean(e2[-5000:] ** 2))
