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


def _supervised_run(cfg, steps, trip_at, rearm_at, r_of_k, definition=None):
    """The node's per-sample path without ROS: Supervisor + the controller's stepper + the
    plant stepper, the suppression asked and told as the node does."""
    from ude_piezo_control.core.controllers import make_stepper
    from ude_piezo_control.core.plant import Plant
    from ude_piezo_control.core.safety import ControllerSafety
    from ude_piezo_control.core.supervision import Supervisor
    from ude_piezo_control.core.ude import ControllerWatchdog, DivergenceMonitor

    ts = cfg.plant.sample_period_s
    watchdog = ControllerWatchdog()
    sup = cfg.controller.suppression(cfg.reference.build())
    s = Supervisor(
        make_stepper(cfg.controller),
        DivergenceMonitor(watchdog, ts),
        ControllerSafety(),
        ts,
        watchdog.rearm_ramp_s,
        suppression=sup,
    )
    plant = Plant(cfg.plant.model())
    trips, u_all, e_all = [], [], []
    for k in range(steps):
        if k == trip_at:
            s.trip('a test trip')
        if k == rearm_at:
            s.rearm()
        r, y = r_of_k(k), plant.measurement
        if definition is not None and sup.feedforward_on and definition(k) != r:
            sup.drop_reference(k)  # as the node does when r_k leaves its definition
        u, _, reason = s.step(r, y, True, k)
        if reason is not None:
            trips.append((k, reason))
        u_all.append(u)
        e_all.append(r - y)
        plant.step(u)
    return trips, sup, e_all


def test_a_rearm_with_the_suppression_on_does_not_trip_again():
    """Trip, then re-arm: the feedforward stays off (it would drive the stage to the reference
    past the ramp, its operators from rest; the UDE keeps its own model feedforward), the
    ramp is not learned from, and the learning starts again after it (helper-20's review: the
    re-armed loop tripped again 45 samples later)."""
    import numpy as np

    cfg = build_config('default', ['config/suppressed_default_1100hz.yaml'])
    ref = cfg.reference.build()
    r_all = np.asarray(ref(np.arange(40000) * cfg.plant.sample_period_s)).tolist()
    trips, sup, e = _supervised_run(cfg, 40000, 15000, 16000, lambda k: r_all[k])
    assert trips == []
    assert sup.reference is None and sup.updates > 0  # feedforward off, learning again
    assert np.sqrt(np.mean(np.square(e[-5000:]))) < 5e-9


def test_a_reference_that_leaves_the_definition_fades_the_feedforward_out_without_a_trip():
    """The reference generator's amplitude changes x1.5 at a mean crossing; the controller's
    definition does not (the node's case of a foreign or changed reference): the feedforward
    and its subtraction fade out over 5 ms instead of stepping (helper-20's review: a 0.51 V
    step tripped the 0.1 V slew watchdog at once), and the loop goes on with the learning."""
    import numpy as np

    cfg = build_config('default', ['config/suppressed_default_1100hz.yaml'])
    ts = cfg.plant.sample_period_s
    t = np.arange(40000) * ts
    ref = cfg.reference.build()
    d = np.asarray(ref(t))
    change = int(round(0.20025 / ts))  # a mean crossing of the 1100 Hz sine (1 um offset)
    r = d.copy()
    r[change:] = 1e-6 + 1.5 * (d[change:] - 1e-6)
    r_l, d_l = r.tolist(), d.tolist()
    trips, sup, e = _supervised_run(
        cfg, 40000, -1, -1, lambda k: r_l[k], definition=lambda k: d_l[k]
    )
    assert trips == []
    assert sup.reference is None  # faded out and off
    assert np.max(np.abs(e[change:])) < 1e-6
