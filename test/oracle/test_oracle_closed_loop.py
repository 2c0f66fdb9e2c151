"""Closed-loop responses y/y_r and y/u_d measured from time series, against the paper.

The loop is our discrete UDE on the nominal plant b / (s + a) of eq. (4)-(5), run by
``simulate`` (compiled kernel and plain-Python steppers) with a sine on the reference or on the
disturbance input; the response is measured sine in / sine out by least squares over the
steady state (`oracle_helpers.nominal_responses`). Nothing of our own linear analysis
(``analysis.linear``) is used. The README's figures for these responses are checked in
test_oracle_published.py.

Oracles, all built here with python-control from the paper's formulas (`paper_loop`):

1. The discrete loop exactly: eq. (9) over its common denominator, discretised by
   python-control (``c2d``, zero-order hold), the reference model (2) by first-order hold, the
   plant b / (s + a) by zero-order hold with d samples of DAC delay, closed by hand at
   z = exp(j w T). This is the discretisation the design states (ude.py module notes), built
   without our realisation; the loop is linear, so the measured ratio equals it up to rounding:
   |measured / expected - 1| <= 1e-9 (floating point; the transient has decayed to exp(-40)).
2. The continuous expressions eq. (22) H_m = b_m / (s + a_m) and eq. (23)
   H_d = (1 - G_f) / (s + k): a sampled-data loop with zero-order holds departs from its
   continuous design by O(w T) (each hold is w T / 2 of phase), so the deviation
   |measured / H - 1| halves when T halves, and vanishes as T -> 0 with the delay d T. The
   test measures it at T = 10, 5 and 2.5 us and requires each halving of T to shrink it by a
   factor 0.35 .. 0.65 (first order, with O(T^2) terms) at every frequency where it exceeds
   1e-6 (below that the ratio is rounding).
3. The notch: eq. (23) is exactly zero at the internal-model frequency w. The discrete loop
   keeps the zero exactly (ZOH maps the internal-model poles onto exp(+-j w T)), so the
   measured |y/u_d| at w is rounding noise: required below -200 dB, 80 dB deeper than
   condition (25)'s -120 dB. Measured for an internal model 1e-3 off the disturbance's
   frequency: -192 dB (100 Hz) and -161 dB (1100 Hz); 1e-4 off: -212 and -181 dB.
"""

import functools
import itertools
import math

import numpy as np
import pytest
from oracle_helpers import FREQS_HZ, nominal_responses, paper_loop_of

from ude_piezo_control.core.ude import ControllerParameters


@functools.cache
def params(f_im, ts=1.0e-5):
    # The paper's loop as the oracle discretises it: without the internal-model correction
    # (which changes the v-path residues only; test/unit/test_internal_model_correction.py).
    return ControllerParameters(
        internal_model_frequency_hz=f_im, sample_period_s=ts, internal_model_correction=False
    )


def measure(p, delay, fr, engine='compiled'):
    """(y/y_r, y/u_d) at fr Hz measured from the time series of the nominal loop."""
    return nominal_responses(p.internal_model_frequency_hz, p.sample_period_s, delay, fr, engine)


@functools.cache
def paper_loop_cached(p):
    return paper_loop_of(p)


@functools.cache
def discrete_blocks(p):
    """Plant, U/Y, U/V and reference model discretised by python-control."""
    import control as ct

    ts = p.sample_period_s
    loop = paper_loop_cached(p)
    s = ct.tf('s')
    return (
        ct.c2d(ct.ss(p.first_order_gain_m_per_v_s / (s + p.first_order_pole_rad_s)), ts, 'zoh'),
        ct.c2d(ct.ss(loop.ky), ts, 'zoh'),
        ct.c2d(ct.ss(loop.kv), ts, 'zoh'),
        ct.c2d(ct.ss(loop.hm), ts, 'foh'),
    )


def discrete_oracle(p, delay, fr):
    """y/y_r and y/u_d of the discrete loop assembled with python-control (oracle 1)."""
    plant, ky, kv, hm = discrete_blocks(p)
    z = complex(np.exp(2j * math.pi * fr * p.sample_period_s))
    pz = complex(plant(z))
    loop_gain = pz * z ** (-delay) * complex(ky(z))
    v = (p.error_gain_per_s - p.reference_model_pole_rad_s) * complex(
        hm(z)
    ) + p.reference_model_gain_rad_s
    y_r = pz * z ** (-delay) * complex(kv(z)) * v / (1.0 - loop_gain)
    y_ud = pz / (1.0 - loop_gain) / p.first_order_gain_m_per_v_s
    return y_r, y_ud


def continuous(p, fr):
    """Eq. (22) and eq. (23) at fr Hz."""
    loop = paper_loop_cached(p)
    s = 2j * math.pi * fr
    return complex(loop.hm(s)), complex(loop.hd(s))


@pytest.mark.parametrize('engine, delay', [('compiled', 0), ('compiled', 1), ('python', 1)])
@pytest.mark.parametrize('f_im', [100.0, 1100.0])
def test_measured_responses_equal_the_discretised_paper_loop(f_im, delay, engine):
    p = params(f_im)
    freqs = FREQS_HZ if engine == 'compiled' else FREQS_HZ[2::3]
    for fr in freqs:
        if fr == f_im:
            continue  # y/u_d is 0/0 at the notch; see test_notch_depth
        got = measure(p, delay, fr, engine)
        want = discrete_oracle(p, delay, fr)
        for name, g, x in zip(('y/y_r', 'y/u_d'), got, want, strict=True):
            assert abs(g / x - 1.0) < 1e-9, (
                f'{name} at {fr:g} Hz (d = {delay}): measured {g:.6g}, expected {x:.6g}'
            )


def db(x):
    return 20.0 * math.log10(abs(x))


@pytest.mark.parametrize('delay', [0, 1])
@pytest.mark.parametrize('f_im', [100.0, 1100.0])
def test_responses_converge_to_eq22_eq23_at_first_order(f_im, delay):
    devs = []
    for ts in (1.0e-5, 5.0e-6, 2.5e-6):
        p = params(f_im, ts)
        row = []
        for fr in FREQS_HZ:
            if fr == f_im:
                continue
            got = measure(p, delay, fr)
            hm, hd = continuous(p, fr)
            row.append((abs(got[0] / hm - 1.0), abs(got[1] / hd - 1.0)))
        devs.append(np.array(row))
    floor = 1e-6
    for coarse, fine in itertools.pairwise(devs):
        big = coarse > floor
        ratio = fine[big] / coarse[big]
        assert np.all((ratio > 0.35) & (ratio < 0.65)), (
            f'deviation from eq. (22)/(23) not first order in T: ratios {np.round(ratio, 3)}'
        )


@pytest.mark.parametrize('delay', [0, 1])
@pytest.mark.parametrize('f_im', [100.0, 1100.0])
def test_notch_depth_at_the_internal_model_frequency(f_im, delay):
    p = params(f_im)
    _, at_notch = measure(p, delay, f_im)
    _, beside = measure(p, delay, 1.01 * f_im)
    hd_beside = continuous(p, 1.01 * f_im)[1]
    assert db(at_notch) < -200.0, f'notch only {db(at_notch):.1f} dB'
    # Beside the notch the loop does respond, as eq. (23) says (the notch is not a dead loop).
    assert abs(db(beside) - db(hd_beside)) < 1.0
