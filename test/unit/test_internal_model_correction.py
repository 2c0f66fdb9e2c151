"""The internal-model correction (``internal_model_correction``, core/ude.py).

Theory (the internal model principle): the controller has poles exactly at exp(+-j w T_s), so
in the periodic steady state the input of that mode has no component at w. Which relation
between y and the reference that enforces is set by the residues of the v-path: with the
correction it is y = y_m (the discrete reference model's output, which on the trajectory path
is r itself), so the error's Fourier component at w must vanish to numerical precision —
whatever the plant, hysteresis included. Without it the discrete model and the continuous target
differ by O((w T_s)^2), a fraction of a nanometre at 1100 Hz: the test shows both, so it fails if
the correction is off, mis-signed, or applied at the wrong pole.
"""

from __future__ import annotations

import numpy as np
import pytest

from ude_piezo_control.analysis.runs import build_reference
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import simulate

F_HZ = 1100.0
STEPS = 40000  # 0.4 s; the last 10000 samples are 110 whole periods (100 kHz / 1100 Hz * 11)
WINDOW = 10000


def component_at_f(x: np.ndarray, ts: float) -> float:
    """Amplitude (m) of the Fourier component at F_HZ of the last WINDOW samples."""
    tail = x[-WINDOW:]
    k = np.arange(WINDOW)
    return float(2.0 * abs(np.sum(tail * np.exp(-2j * np.pi * F_HZ * ts * k))) / WINDOW)


def error_at_f(
    path: str, corrected: bool, preset: str = 'default', files: tuple[str, ...] = ()
) -> dict[str, float]:
    cfg = build_config(
        preset,
        files=files,
        overrides=[
            f'controller.reference_path={path}',
            f'controller.internal_model_correction={str(corrected).lower()}',
            'plant.sensor_resolution_m=0.0',  # no quantiser: nothing but the loop
        ],
        frequency_hz=F_HZ,
    )
    res = simulate(cfg.plant, cfg.controller, build_reference(cfg), steps=STEPS)
    ts = res.sample_period_s
    return {
        'e_m': component_at_f(res.reference_model_m - res.measurement_m, ts),
        'e_r': component_at_f(res.reference_m - res.measurement_m, ts),
    }


@pytest.mark.parametrize('path', ['model', 'trajectory'])
def test_with_the_correction_the_error_has_no_component_at_the_internal_model_frequency(path):
    on = error_at_f(path, True)
    off = error_at_f(path, False)
    # y follows the discrete y_m at f exactly (hysteresis and all): femtometres remain
    assert on['e_m'] < 1e-13, on
    # without it, the O((w T_s)^2) mismatch of the discrete model: a fraction of a nanometre
    assert 5e-11 < off['e_m'] < 2e-9, off
    if path == 'trajectory':  # y_m = r there: the trajectory itself is tracked at f
        assert on['e_r'] < 1e-13, on


def test_the_correction_holds_on_a_plant_unlike_the_design():
    # The residues depend on the controller only: a resonance 20 % low changes nothing at f
    # (the shipped 1100 Hz design, stable there; the paper's gains are not).
    files = ('config/tuned_default_1100hz.yaml',)
    on = error_at_f('trajectory', True, preset='fn-low', files=files)
    off = error_at_f('trajectory', False, preset='fn-low', files=files)
    assert on['e_r'] < 1e-13 and off['e_r'] > 5e-11, (on, off)
