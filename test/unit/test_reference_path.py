"""The two-degree-of-freedom reference path (controller.reference_path = trajectory).

Against theory, not against our loop: the pre-filter is the exact inverse of the discretised
reference model, so their cascade is 1 (checked as polynomials with scipy.signal and sample
by sample in the stepper), and the reference model's lag then no longer limits e_r: with the
model path e_r has the floor |1 - H_m(jw)| A / sqrt(2) (31 nm at 1100 Hz for A = 1 um and the
paper's a_m = b_m = 50000 pi, computed here by hand); with the trajectory path it falls below it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from ude_piezo_control.config import build_config
from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters, UDEController

TS = 1e-5
CONFIG = Path(__file__).resolve().parents[2] / 'config'


def test_prefilter_times_reference_model_is_one_as_polynomials():
    d = ControllerParameters(reference_path='trajectory').discretise()
    z = d.realisation()
    p0, p1, q1 = z.prefilter
    # H_m(z) = (g1 + g0 z^-1) / (1 - phi z^-1); prefilter P(z) = (p0 + p1 z^-1) / (1 - q1 z^-1).
    num = np.polymul([d.ref_gamma1, d.ref_gamma0], [p0, p1])
    den = np.polymul([1.0, -d.ref_phi], [1.0, -q1])
    w, h = signal.freqz(num, den, worN=np.linspace(1.0, math.pi * 0.99, 50))
    np.testing.assert_allclose(h, 1.0, rtol=1e-12)
    assert abs(q1) < 1.0  # a stable inverse


def test_the_stepper_puts_y_m_on_r_whatever_r_and_y_do():
    ctrl = UDEController(ControllerParameters(reference_path='trajectory').discretise())
    rng = np.random.default_rng(1)
    r = np.cumsum(rng.normal(size=2000)) * 1e-8
    for k in range(r.size):
        ctrl.update(float(r[k]), float(rng.normal() * 1e-7))
        assert ctrl.reference_model == pytest.approx(r[k], rel=1e-9, abs=1e-18)
    model = UDEController(ControllerParameters().discretise())
    model.update(1e-6, 0.0)
    assert model.reference_model < 0.5e-6  # the paper's model lags a step


def test_trajectory_path_beats_the_floor_of_the_model_path_at_1100hz():
    """The tuned 1100 Hz design (its e_m, 21 nm, lies below the floor; the paper's, 35 nm, not)."""
    f, amp = 1100.0, 1e-6
    p = build_config(files=[CONFIG / 'tuned_default_1100hz.yaml'], frequency_hz=f).controller
    am, bm = p.reference_model_pole_rad_s, p.reference_model_gain_rad_s
    w = 2 * math.pi * f
    hm = bm / (1j * w + am)
    floor = abs(1 - hm) * amp / math.sqrt(2)
    assert floor == pytest.approx(31e-9, rel=0.05)  # the hand value
    window = slice(25000, 50000)
    rms = {}
    for path in ('model', 'trajectory'):
        res = simulate(preset('default'), p.replace(reference_path=path), Sine(f), 0.5)
        er = res.reference_m - res.measurement_m
        rms[path] = float(np.sqrt(np.mean(er[window] ** 2)))
    assert rms['model'] > floor  # the lag's floor holds for the paper's path
    assert rms['trajectory'] < floor  # and not for the trajectory path


def test_a_reference_model_too_slow_to_invert_is_refused():
    with pytest.raises(ValueError, match='reference_path'):
        ControllerParameters(
            reference_path='trajectory',
            reference_model_pole_rad_s=10.0,
            reference_model_gain_rad_s=10.0,
        )


def test_a_bag_without_recorded_y_m_computes_it_through_the_trajectory_path():
    """analyze fills in y_m from y_r when a bag lacks it: on the trajectory path that is the
    pre-filter then the model (scipy's lfilter), equal to the stepper's y_m; the model alone
    would be 44 nm off at 1100 Hz."""
    from ude_piezo_control.analysis.bagrun import _reference_model

    p = ControllerParameters(reference_path='trajectory')
    r = 1e-6 * np.sin(2 * math.pi * 1100.0 * np.arange(2000) * TS)
    ctrl = UDEController(p.discretise())
    ym = []
    for x in r:
        ctrl.update(float(x), 0.0)
        ym.append(ctrl.reference_model)
    np.testing.assert_allclose(_reference_model(p, r), ym, rtol=0, atol=1e-15)
    np.testing.assert_allclose(_reference_model(p, r), r, rtol=0, atol=1e-15)
