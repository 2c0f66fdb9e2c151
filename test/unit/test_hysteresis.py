"""Play operator and rate-dependent Prandtl-Ishlinskii model, eq. (31)-(32)."""

import numpy as np
import pytest

from ude_piezo_control.core.errors import ParameterError
from ude_piezo_control.core.hysteresis import HysteresisParameters, PrandtlIshlinskii

# The published example (DESIGN.md 5): 7 operators, thresholds 0, 0.45, ..., 2.7, these
# weights, input 4 sin(2 pi t), operators starting at 0.
EXAMPLE = HysteresisParameters(
    tuple(0.45 * i for i in range(7)), (0.72, 0.6, 0.48, 0.36, 0.24, 0.12, 0.012), 0.0, 0.0
)


def run(params, v, ts=1e-3):
    return PrandtlIshlinskii(params, ts).run(v)


def test_published_example_peaks_and_zero_crossings():
    ts = 1e-4
    t = np.arange(0, 3.0 + ts / 2, ts)
    v = 4.0 * np.sin(2 * np.pi * t)
    y = run(EXAMPLE, v, ts)
    last = t >= 1.0  # after the initial loading curve
    # By hand: at v = 4 every operator is at 4 - r_i: sum a_i (4 - r_i) = 8.2056.
    assert y[last].max() == pytest.approx(8.2056, abs=1e-9)
    assert y[last].min() == pytest.approx(-8.2056, abs=1e-9)
    # Zero input: decreasing through 0 gives +1.8456, increasing gives -1.8456.
    i_down = np.argmin(np.abs(t - 2.5))  # sin(5 pi) = 0, falling
    i_up = np.argmin(np.abs(t - 2.0))  # sin(4 pi) = 0, rising
    assert y[i_down] == pytest.approx(1.8456, abs=1e-9)
    assert y[i_up] == pytest.approx(-1.8456, abs=1e-9)


def test_first_sample_follows_initial_condition():
    # F[v](0) = f(v(0), 0): max(v0 - r, min(v0 + r, 0)).
    pi = PrandtlIshlinskii(EXAMPLE, 1e-3)
    pi.step(1.0)
    assert pi.operator_outputs == pytest.approx([1.0, 0.55, 0.1, 0, 0, 0, 0])


def test_beta_zero_is_rate_independent_and_beta_positive_is_not():
    base = HysteresisParameters((0.0, 0.5, 1.0), (1.0, 0.5, 0.25), 0.3, 0.0)
    v = 3.0 * np.sin(np.linspace(0, 6 * np.pi, 3001))
    slow = run(base, v, ts=1e-2)
    fast = run(base, v, ts=1e-6)
    np.testing.assert_array_equal(slow, fast)
    rate = HysteresisParameters(base.thresholds_v, base.weights_m_per_v, 0.3, 1e-4)
    slow_r = run(rate, v, ts=1e-2)
    fast_r = run(rate, v, ts=1e-6)
    # Wider thresholds at high rate: the loop opens at v = 0 (the paper's Fig. 5).
    mid = np.abs(v) < 0.05
    assert np.ptp(fast_r[1000:][mid[1000:]]) > np.ptp(slow_r[1000:][mid[1000:]]) + 0.1


def test_wiping_out_property():
    # After the input exceeds the previous maximum, the inner history is forgotten.
    params = HysteresisParameters((0.0, 0.3, 0.6, 0.9), (1.0, 0.7, 0.5, 0.3), 0.2, 0.0)
    path_a = np.concatenate(
        [
            np.linspace(0, 2, 50),
            np.linspace(2, 1, 30),
            np.linspace(1, 1.8, 30),
            np.linspace(1.8, 1.2, 30),
            np.linspace(1.2, 3, 60),
            np.linspace(3, -1, 80),
        ]
    )
    path_b = np.concatenate(
        [
            np.linspace(0, 2.5, 80),
            np.linspace(2.5, 0.4, 40),
            np.linspace(0.4, 3, 70),
            np.linspace(3, -1, 80),
        ]
    )
    ya = run(params, path_a)
    yb = run(params, path_b)
    # Both reach the global maximum 3 and then descend along the same branch.
    assert ya[-80:] == pytest.approx(yb[-80:], abs=1e-12)
    # Before the dominant maximum they differ (the check can fail).
    assert not np.allclose(ya[:140], yb[:140])


def test_congruency_of_minor_loops():
    # Minor loops between the same two input values have the same shape whatever the history.
    params = HysteresisParameters((0.0, 0.3, 0.6, 0.9), (1.0, 0.7, 0.5, 0.3), 0.2, 0.0)
    loop = np.concatenate([np.linspace(1.0, 1.6, 40), np.linspace(1.6, 1.0, 40)] * 3)
    hist_a = np.concatenate([np.linspace(0, 3, 60), np.linspace(3, 1.0, 60)])
    hist_b = np.concatenate([np.linspace(0, -2, 60), np.linspace(-2, 1.0, 60)])
    ya = run(params, np.concatenate([hist_a, loop]))[-loop.size :]
    yb = run(params, np.concatenate([hist_b, loop]))[-loop.size :]
    # Compare the second and third cycles (the first closes the loop).
    sa = ya[80:] - ya[80]
    sb = yb[80:] - yb[80]
    assert sa == pytest.approx(sb, abs=1e-12)
    assert abs(ya[80] - yb[80]) > 0.1  # vertically shifted, not identical


@pytest.mark.parametrize(
    'kwargs, field',
    [
        (
            dict(thresholds_v=(0.0, -0.1), weights_m_per_v=(1.0, 1.0), linear_gain_m_per_v=0.0),
            'thresholds_v[1]',
        ),
        (
            dict(
                thresholds_v=(0.0, 0.5, 0.2),
                weights_m_per_v=(1.0, 1.0, 1.0),
                linear_gain_m_per_v=0.0,
            ),
            'thresholds_v[2]',
        ),
        (
            dict(thresholds_v=(0.0, 0.5), weights_m_per_v=(1.0, 0.0), linear_gain_m_per_v=0.0),
            'weights_m_per_v[1]',
        ),
        (
            dict(thresholds_v=(0.0,), weights_m_per_v=(1.0, 2.0), linear_gain_m_per_v=0.0),
            'weights_m_per_v',
        ),
        (
            dict(thresholds_v=(0.0,), weights_m_per_v=(1.0,), linear_gain_m_per_v=-1.0),
            'linear_gain_m_per_v',
        ),
        (
            dict(
                thresholds_v=(0.0,),
                weights_m_per_v=(1.0,),
                linear_gain_m_per_v=1.0,
                rate_coefficient_s=-1e-5,
            ),
            'rate_coefficient_s',
        ),
    ],
)
def test_bad_parameters_name_the_field(kwargs, field):
    with pytest.raises(ParameterError) as err:
        HysteresisParameters(**kwargs)
    assert err.value.field == field
    assert str(err.value).startswith(field)


def test_identity_model():
    assert run(HysteresisParameters.identity(), [0.0, 1.5, -2.0]) == pytest.approx(
        [0.0, 1.5, -2.0]
    )
    assert EXAMPLE.operators == 7
