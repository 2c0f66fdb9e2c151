"""System identification of a piezo stage from a voltage record and a displacement record.

Two parts, each from a standard estimator:

* the linear dynamics: a non-parametric frequency response (Welch H1 or H2 with the coherence,
  :func:`frequency_response`), then a parametric fit of one resonance with an input delay by
  weighted nonlinear least squares (:func:`fit_resonance`);
* the hysteresis: rate-independent Prandtl-Ishlinskii weights on a grid of thresholds by
  non-negative least squares (:func:`fit_pi_hysteresis`), checked on a record not used for the
  fit (:func:`validate_pi`).

Pure numpy/scipy: no ROS, no plotting. Units are SI throughout: volts in, metres out, hertz and
seconds for frequencies and delays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    'FrequencyResponse',
    'PIModel',
    'PIValidation',
    'ResonanceFit',
    'SecondModeTest',
    'fit_pi',
    'fit_pi_hysteresis',
    'fit_resonance',
    'frequency_response',
    'play_operator',
    'play_operators',
    'resonance_filter',
    'second_mode_check',
    'validate_pi',
    'zoh_resonance_response',
]

#: 1 - gamma^2 is floored here when coherence becomes a weight: above gamma^2 = 0.9999 every
#: point counts the same (a noiseless record would otherwise give near-infinite weights).
_MIN_INCOHERENCE = 1.0e-4
#: Input power below this share of the largest marks a bin as not excited (H NaN, coherence 0).
_MIN_INPUT_SHARE = 1.0e-10
#: Two-sided 95 % quantile of the normal distribution.
_Z95 = 1.959963984540054


# --------------------------------------------------------------------------- frequency response
@dataclass(frozen=True)
class FrequencyResponse:
    """A non-parametric frequency response estimate.

    Attributes
    ----------
    freq_hz
        Frequencies in hertz (one-sided, 0 .. Nyquist).
    response_m_per_v
        Complex response H(f) from voltage to displacement, m/V.
    coherence
        Magnitude-squared coherence gamma^2(f), 0 .. 1.
    estimator
        ``'H1'`` or ``'H2'``.
    segments
        Number of (overlapping) segments averaged.
    window_enbw_bins
        Equivalent noise bandwidth of the window in frequency bins (1.5 for Hann): the number
        of neighbouring bins whose errors are correlated, used by :func:`fit_resonance`.
    """

    freq_hz: NDArray[np.float64]
    response_m_per_v: NDArray[np.complex128]
    coherence: NDArray[np.float64]
    estimator: str
    segments: int
    window_enbw_bins: float


def frequency_response(
    u_v: ArrayLike,
    y_m: ArrayLike,
    sample_period_s: float,
    *,
    nperseg: int | None = None,
    estimator: str = 'H1',
    window: str = 'hann',
) -> FrequencyResponse:
    """Estimate the frequency response from a voltage record to a displacement record.

    Parameters
    ----------
    u_v
        Input voltage samples u_k, V (the command as the stage receives it).
    y_m
        Displacement samples y_k, m, on the same sample instants as ``u_v``.
    sample_period_s
        Sample period, s.
    nperseg
        Samples per Welch segment (default: the largest power of two not above a quarter of
        the record, at most 8192). For a periodic multisine use its period: every segment then
        holds whole periods.
    estimator
        ``'H1'`` = S_uy / S_uu (unbiased under output noise, the usual case for a stage driven
        by a clean DAC) or ``'H2'`` = S_yy / S_yu (unbiased under input noise).
    window
        Window of the Welch segments (scipy.signal name), 50 % overlap.

    Returns
    -------
    FrequencyResponse
        Frequencies (Hz), complex H (m/V), coherence, and the averaging used. Bins where the
        input's power is below 1e-10 of its largest are not excited: H is NaN there and the
        coherence 0 (with few averages the coherence of such a bin can come out near 1 from
        rounding residue, and a fit would take it).

    Raises
    ------
    ValueError
        On records of different length, too short, not finite, or an unknown estimator.
    """
    from scipy import signal

    u = np.asarray(u_v, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    if u.ndim != 1 or y.ndim != 1 or u.size != y.size:
        raise ValueError(
            f'u_v and y_m: need two 1-D records of equal length, got {u.shape} and {y.shape}'
        )
    if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
        raise ValueError(f'sample_period_s = {sample_period_s!r}: must be finite and > 0')
    if estimator not in ('H1', 'H2'):
        raise ValueError(f"estimator = {estimator!r}: must be 'H1' or 'H2'")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError('u_v, y_m: records hold non-finite samples')
    if nperseg is None:
        nperseg = min(8192, 1 << max(4, int(math.floor(math.log2(max(u.size // 4, 16))))))
    if nperseg < 16 or nperseg > u.size:
        raise ValueError(f'nperseg = {nperseg}: must be 16 .. record length {u.size}')
    if np.ptp(u) == 0.0:
        raise ValueError('u_v: the input is constant, nothing excites the stage')
    fs = 1.0 / sample_period_s
    kw = {'fs': fs, 'nperseg': nperseg, 'noverlap': nperseg // 2, 'window': window}
    # Bins a multisine leaves unexcited are 0 / 0: NaN there, coherence 0, not a warning.
    with np.errstate(divide='ignore', invalid='ignore'):
        f, s_uu = signal.welch(u, **kw)
        # scipy's csd(x, y) averages conj(X) Y.
        _, s_uy = signal.csd(u, y, **kw)
        _, coh = signal.coherence(u, y, **kw)
        if estimator == 'H1':
            h = s_uy / s_uu
        else:
            _, s_yy = signal.welch(y, **kw)
            _, s_yu = signal.csd(y, u, **kw)
            h = s_yy / s_yu
    # A bin the input does not excite (between a multisine's lines, a PRBS's nulls) is 0 / 0:
    # with few averages its coherence can still come out near 1 from rounding residue.
    unexcited = ~(s_uu > _MIN_INPUT_SHARE * float(np.nanmax(s_uu)))
    h = np.where(unexcited, np.nan, h)
    coh = np.where(unexcited, 0.0, coh)
    w = signal.get_window(window, nperseg)
    enbw = float(nperseg * np.sum(w * w) / np.sum(w) ** 2)
    segments = 1 + (u.size - nperseg) // (nperseg - nperseg // 2)
    return FrequencyResponse(
        np.asarray(f, np.float64),
        np.asarray(h, np.complex128),
        np.asarray(np.nan_to_num(coh, nan=0.0), np.float64),
        estimator,
        int(segments),
        enbw,
    )


# --------------------------------------------------------------------------- resonance fit
def zoh_resonance_response(
    freq_hz: ArrayLike,
    natural_frequency_hz: float,
    damping_ratio: float,
    static_gain_m_per_v: float,
    delay_s: float,
    sample_period_s: float,
) -> NDArray[np.complex128]:
    """Frequency response of the sampled resonance model.

    Parameters
    ----------
    freq_hz
        Frequencies, Hz (below Nyquist).
    natural_frequency_hz, damping_ratio, static_gain_m_per_v
        fn, zeta and K of G(s) = K wn^2 / (s^2 + 2 zeta wn s + wn^2), wn = 2 pi fn.
    delay_s
        Input delay tau, s (a multiple of the sample period for a DAC delay of whole samples).
    sample_period_s
        Sample period T, s.

    Returns
    -------
    numpy.ndarray
        H(e^{j w T}) = e^{-j w tau} C (z I - Phi)^{-1} Gamma, m/V, with (Phi, Gamma) the exact
        zero-order-hold discretisation of G(s) in the states [y, dy/dt].

    Notes
    -----
    The DAC holds each command over one sample, so a stage sampled at T sees the ZOH
    equivalent of G(s), not G(s) itself; its own one-sample step (y_k depends on u_{k-1}) is
    part of the ZOH model, and tau is the delay on top of that (T for a controller whose DAC
    writes one sample late). At fn / fs = 3 % the difference to G(j w) e^{-j w (tau + T/2)}
    is small but not below the 1 % a resonance fit is asked for near Nyquist.
    """
    f = np.asarray(freq_hz, dtype=np.float64)
    wn = 2.0 * math.pi * natural_frequency_hz
    # Closed form (scipy's expm costs ~1 ms a call, the fits call this thousands of times):
    # the ZOH equivalent of wn^2 / (s^2 + 2 zeta wn s + wn^2) is (b1 z + b2) / (z^2 + a1 z + a2)
    # with, for x = zeta wn T and the damped wd = wn sqrt(1 - zeta^2) (imaginary when
    # overdamped), c = cos(wd T), q = zeta wn sin(wd T) / wd (wn T at critical damping):
    # a1 = -2 e^-x c, a2 = e^-2x, b1 = 1 - e^-x (c + q), b2 = e^-2x + e^-x (q - c).
    ts = sample_period_s
    x = damping_ratio * wn * ts
    wd_t = wn * ts * np.sqrt(complex(1.0 - damping_ratio * damping_ratio))
    c = np.cos(wd_t)
    q = x * np.sinc(wd_t / math.pi)  # zeta wn T sin(wd T) / (wd T)
    ex = math.exp(-x)
    a1, a2 = -2.0 * ex * c, ex * ex
    b1, b2 = 1.0 - ex * (c + q), ex * ex + ex * (q - c)
    z = np.exp(2j * math.pi * f * ts)
    g = (b1 * z + b2) / (z * z + a1 * z + a2)
    h: NDArray[np.complex128] = (
        static_gain_m_per_v * g * np.exp(-2j * math.pi * f * delay_s)
    ).astype(np.complex128)
    return h


@dataclass(frozen=True)
class ResonanceFit:
    """A second-order resonance with input delay fitted to a measured frequency response.

    Attributes
    ----------
    natural_frequency_hz, damping_ratio, static_gain_m_per_v, delay_s
        The fitted fn (Hz), zeta, K (m/V) and tau (s) of :func:`zoh_resonance_response`.
    natural_frequency_ci_hz, damping_ratio_ci, static_gain_ci_m_per_v, delay_ci_s
        Approximate 95 % confidence intervals (low, high) from the Jacobian at the optimum.
    rms_error_db, max_error_db
        RMS and largest |20 log10 |H_fit / H_measured|| over the fitted points, dB.
    rms_phase_error_deg, max_phase_error_deg
        The same for the phase difference, degrees.
    band_hz
        The band asked for, Hz.
    points
        Number of frequency points fitted (in the band and coherent enough).
    sample_period_s
        Sample period of the model, s.
    """

    natural_frequency_hz: float
    damping_ratio: float
    static_gain_m_per_v: float
    delay_s: float
    natural_frequency_ci_hz: tuple[float, float]
    damping_ratio_ci: tuple[float, float]
    static_gain_ci_m_per_v: tuple[float, float]
    delay_ci_s: tuple[float, float]
    rms_error_db: float
    max_error_db: float
    rms_phase_error_deg: float
    max_phase_error_deg: float
    band_hz: tuple[float, float]
    points: int
    sample_period_s: float

    def response(self, freq_hz: ArrayLike) -> NDArray[np.complex128]:
        """Frequency response of the fitted model at ``freq_hz`` (Hz), m/V."""
        return zoh_resonance_response(
            freq_hz,
            self.natural_frequency_hz,
            self.damping_ratio,
            self.static_gain_m_per_v,
            self.delay_s,
            self.sample_period_s,
        )


def _fit_points(
    f: NDArray[np.float64],
    h: NDArray[np.complex128],
    g: NDArray[np.float64],
    lo: float,
    hi: float,
    nyquist: float,
    min_coherence: float,
) -> NDArray[np.bool_]:
    """The points a resonance fit uses: in the band (lo, hi], below Nyquist, coherent enough,
    with a finite, nonzero response."""
    return (
        (f > lo)
        & (f <= hi)
        & (f > 0.0)
        & (f < nyquist)
        & (g >= min_coherence)
        & np.isfinite(h)
        & (np.abs(h) > 0.0)
    )


def fit_resonance(
    freq_hz: ArrayLike,
    H: ArrayLike,
    coherence: ArrayLike,
    sample_period_s: float,
    *,
    band_hz: tuple[float, float] | None = None,
    min_coherence: float = 0.9,
    window_enbw_bins: float = 1.5,
) -> ResonanceFit:
    """Fit fn, zeta, K and an input delay to a measured frequency response.

    Parameters
    ----------
    freq_hz
        Frequencies of the estimate, Hz.
    H
        Complex response, m/V (e.g. from :func:`frequency_response`).
    coherence
        Magnitude-squared coherence at the same frequencies.
    sample_period_s
        Sample period of the record, s: the model is the ZOH equivalent at this period.
    band_hz
        (low, high) band to fit, Hz; default every frequency above 0 and below Nyquist.
    min_coherence
        Points with coherence below this are left out.
    window_enbw_bins
        Neighbouring bins a window correlates (1.5 for Hann, 1 for a rectangular window over
        whole periods); the covariance is scaled by it so the intervals do not count
        correlated bins as independent.

    Returns
    -------
    ResonanceFit
        Parameters, ~95 % confidence intervals and the fit error over the band.

    Raises
    ------
    ValueError
        On an empty band, fewer than 8 coherent points, or inputs of different shape.

    Notes
    -----
    The model is the exact zero-order-hold discretisation of K wn^2 / (s^2 + 2 zeta wn s +
    wn^2) times e^{-s tau} (see :func:`zoh_resonance_response`): our simulated stage and any
    stage behind a DAC are sampled systems, and the ZOH model has no approximation to trade
    against the 1 % target on fn. The residual at each point is the complex relative error
    (H_fit - H) / |H|, weighted by 1 / sigma with sigma^2 = (1 - gamma^2) / gamma^2 (the
    variance of an H1 estimate relative to |H|^2, up to the number of averages; 1 - gamma^2
    floored at 1e-4). The intervals are +-1.96 standard errors from s^2 (J^T J)^{-1}, with s^2
    the weighted residual variance times ``window_enbw_bins``. The delay is searched over
    whole samples 0 .. 8 as starting points, then refined as a continuous parameter.
    """
    from scipy.optimize import least_squares

    f = np.asarray(freq_hz, dtype=np.float64)
    h = np.asarray(H, dtype=np.complex128)
    g = np.asarray(coherence, dtype=np.float64)
    if not (f.shape == h.shape == g.shape and f.ndim == 1):
        raise ValueError(
            f'freq_hz, H, coherence: need equal 1-D shapes, got {f.shape}, {h.shape}, {g.shape}'
        )
    if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
        raise ValueError(f'sample_period_s = {sample_period_s!r}: must be finite and > 0')
    nyquist = 0.5 / sample_period_s
    lo, hi = (0.0, nyquist) if band_hz is None else (float(band_hz[0]), float(band_hz[1]))
    if not (0.0 <= lo < hi):
        raise ValueError(f'band_hz = {band_hz!r}: need 0 <= low < high')
    keep = _fit_points(f, h, g, lo, hi, nyquist, min_coherence)
    n = int(np.count_nonzero(keep))
    if n < 8:
        raise ValueError(
            f'band_hz = ({lo:g}, {hi:g}): {n} points with coherence >= {min_coherence:g}, '
            'need at least 8'
        )
    f, h, g = f[keep], h[keep], g[keep]
    mag = np.abs(h)
    weight = np.sqrt(g / np.maximum(1.0 - g, _MIN_INCOHERENCE)) / mag
    ts = sample_period_s

    # Scaled parameters of order 1: fn / fn0, zeta, K / K0, tau / T.
    i_peak = int(np.argmax(mag))
    fn0 = float(f[i_peak])
    half = mag >= mag[i_peak] / math.sqrt(2.0)
    width = float(f[half].max() - f[half].min()) if np.count_nonzero(half) > 1 else 0.2 * fn0
    zeta0 = min(max(width / (2.0 * fn0), 0.01), 1.0)
    k0 = float(mag[i_peak] * 2.0 * zeta0)

    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        model = zoh_resonance_response(f, p[0] * fn0, p[1], p[2] * k0, p[3] * ts, ts)
        r = (model - h) * weight
        return np.concatenate([r.real, r.imag])

    lower = [0.05, 1e-4, 1e-3, 0.0]
    upper = [20.0, 10.0, 1e3, 1e3]
    best = None
    for d in range(9):
        sol = least_squares(
            residual,
            np.array([1.0, zeta0, 1.0, float(d)]),
            bounds=(lower, upper),
            x_scale='jac',
            xtol=1e-12,
            ftol=1e-12,
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    p = best.x
    jac = best.jac
    dof = max(2 * n - 4, 1)
    s2 = 2.0 * best.cost / dof * max(window_enbw_bins, 1.0)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(4, math.inf)
    scale = np.array([fn0, 1.0, k0, ts])
    value = p * scale
    half_width = _Z95 * se * scale

    def ci(i: int) -> tuple[float, float]:
        return (float(value[i] - half_width[i]), float(value[i] + half_width[i]))

    model = zoh_resonance_response(f, value[0], value[1], value[2], value[3], ts)
    err_db = 20.0 * np.log10(np.abs(model) / mag)
    err_deg = np.degrees(np.angle(model / h))
    return ResonanceFit(
        float(value[0]),
        float(value[1]),
        float(value[2]),
        float(value[3]),
        ci(0),
        ci(1),
        ci(2),
        ci(3),
        float(np.sqrt(np.mean(err_db**2))),
        float(np.max(np.abs(err_db))),
        float(np.sqrt(np.mean(err_deg**2))),
        float(np.max(np.abs(err_deg))),
        (lo, hi),
        n,
        ts,
    )


@dataclass(frozen=True)
class SecondModeTest:
    """Whether the data demand a second resonance (:func:`second_mode_check`).

    Attributes
    ----------
    demanded
        True when every criterion of :func:`second_mode_check` holds.
    natural_frequency_hz, damping_ratio, relative_gain
        The second mode of the two-mode fit: fn2 (Hz), zeta2 and its static gain relative to
        the first mode's (may be negative).
    first_mode_hz, first_damping_ratio, first_static_gain_m_per_v, delay_s
        The first (larger) mode and the delay of the two-mode fit.
    p_value
        Of the F-test of the two-mode fit against the one-mode fit (3 more parameters).
    one_mode_rms_error_db, one_mode_max_error_db, two_mode_rms_error_db
        Fit errors over the band, dB.
    reasons
        The criteria that failed (empty when demanded).
    """

    demanded: bool
    natural_frequency_hz: float
    damping_ratio: float
    relative_gain: float
    first_mode_hz: float
    first_damping_ratio: float
    first_static_gain_m_per_v: float
    delay_s: float
    p_value: float
    one_mode_rms_error_db: float
    one_mode_max_error_db: float
    two_mode_rms_error_db: float
    reasons: tuple[str, ...]


#: A second mode must lower the one-mode fit's error by this factor (RMS, dB) ...
SECOND_MODE_IMPROVEMENT = 2.0
#: ... where the one-mode fit misses somewhere in the band by more than this, dB ...
SECOND_MODE_MIN_MISFIT_DB = 1.0
#: ... and the F-test's p-value is below this.
SECOND_MODE_P_VALUE = 1.0e-6


def second_mode_check(
    freq_hz: ArrayLike,
    H: ArrayLike,
    coherence: ArrayLike,
    first: ResonanceFit,
    *,
    min_coherence: float = 0.9,
    window_enbw_bins: float = 1.5,
) -> SecondModeTest:
    """Fit a second resonance beside the first and decide whether the data demand it.

    Parameters
    ----------
    freq_hz, H, coherence
        The measured response, as for :func:`fit_resonance`.
    first
        The one-mode fit of the same data (its band and sample period are used).
    min_coherence, window_enbw_bins
        As for :func:`fit_resonance`.

    Returns
    -------
    SecondModeTest
        The two-mode fit and the decision.

    Notes
    -----
    Model: e^{-j w tau} [K G1(z) + r K G2(z)], the ZOH equivalents of two modes
    wn^2 / (s^2 + 2 zeta wn s + wn^2) in parallel (modal superposition), the same residuals and
    weights as :func:`fit_resonance`. Starting points: the one-mode fit, with the second mode
    at 12 log-spaced frequencies over the band (zeta2 = 0.05, r = +-0.1), the best kept. A
    second mode is demanded when all hold: (1) the F-test of the extra 3 parameters (degrees
    of freedom divided by the window's correlated bins) gives p < ``SECOND_MODE_P_VALUE``
    (it is real, not noise); (2) the one-mode fit misses by more than
    ``SECOND_MODE_MIN_MISFIT_DB`` somewhere in the band and (3) the two-mode fit lowers the
    RMS error in dB by ``SECOND_MODE_IMPROVEMENT`` or more (it matters: a well-measured but
    small misfit of the model structure, such as a rate-dependent hysteresis leaves, is not
    a mode); (4) fn2 lies inside the band, at least 10 % away from fn1.
    """
    from scipy.optimize import least_squares
    from scipy.stats import f as f_dist

    f = np.asarray(freq_hz, dtype=np.float64)
    h = np.asarray(H, dtype=np.complex128)
    g = np.asarray(coherence, dtype=np.float64)
    ts = first.sample_period_s
    lo, hi = first.band_hz
    nyquist = 0.5 / ts
    keep = _fit_points(f, h, g, lo, hi, nyquist, min_coherence)
    f, h, g = f[keep], h[keep], g[keep]
    n = f.size
    mag = np.abs(h)
    weight = np.sqrt(g / np.maximum(1.0 - g, _MIN_INCOHERENCE)) / mag
    fn1, k1 = first.natural_frequency_hz, first.static_gain_m_per_v

    def model(p: NDArray[np.float64]) -> NDArray[np.complex128]:
        m1 = zoh_resonance_response(f, p[0] * fn1, p[1], p[2] * k1, p[3] * ts, ts)
        m2 = zoh_resonance_response(f, p[4] * fn1, p[5], p[6] * p[2] * k1, p[3] * ts, ts)
        out: NDArray[np.complex128] = m1 + m2
        return out

    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        r = (model(p) - h) * weight
        return np.concatenate([r.real, r.imag])

    r1 = (zoh_resonance_response(f, fn1, first.damping_ratio, k1, first.delay_s, ts) - h) * weight
    rss1 = float(np.sum(r1.real**2 + r1.imag**2))
    lower = [0.05, 1e-4, 1e-3, 0.0, 0.05, 1e-4, -100.0]
    upper = [20.0, 10.0, 1e3, 1e3, 20.0, 10.0, 100.0]
    best = None
    f_lo = max(lo, float(f.min()))
    for fn2 in np.geomspace(f_lo, float(f.max()), 12):
        for r2 in (0.1, -0.1):
            x0 = [1.0, first.damping_ratio, 1.0, first.delay_s / ts, fn2 / fn1, 0.05, r2]
            x0 = [min(max(x, a), b) for x, a, b in zip(x0, lower, upper)]
            sol = least_squares(residual, np.array(x0), bounds=(lower, upper), x_scale='jac')
            if best is None or sol.cost < best.cost:
                best = sol
    assert best is not None
    p = best.x
    rss2 = 2.0 * float(best.cost)
    enbw = max(window_enbw_bins, 1.0)
    dof2 = max((2 * n - 7) / enbw, 1.0)
    stat = ((rss1 - rss2) / 3.0) / max(rss2 / dof2, 1e-300)
    p_value = float(f_dist.sf(max(stat, 0.0), 3.0, dof2))
    m2 = model(p)
    err2 = 20.0 * np.log10(np.abs(m2) / mag)
    rms2 = float(np.sqrt(np.mean(err2**2)))
    fn_a, fn_b = p[0] * fn1, p[4] * fn1
    z_a, z_b, rel, k_a = p[1], p[5], p[6], p[2] * k1
    if abs(rel) > 1.0:  # the larger mode is the first one
        fn_a, fn_b, z_a, z_b = fn_b, fn_a, z_b, z_a
        k_a, rel = k_a * rel, 1.0 / rel
    reasons = []
    if not p_value < SECOND_MODE_P_VALUE:
        reasons.append(f'F-test p = {p_value:.3g} >= {SECOND_MODE_P_VALUE:g}')
    if not first.max_error_db > SECOND_MODE_MIN_MISFIT_DB:
        reasons.append(
            f'one mode misses by at most {first.max_error_db:.3g} dB '
            f'(<= {SECOND_MODE_MIN_MISFIT_DB:g} dB)'
        )
    if not first.rms_error_db >= SECOND_MODE_IMPROVEMENT * rms2:
        reasons.append(
            f'two modes lower the RMS error only from {first.rms_error_db:.3g} to '
            f'{rms2:.3g} dB (need a factor {SECOND_MODE_IMPROVEMENT:g})'
        )
    near = min(abs(fn_b / fn_a - 1.0), 1e9)
    if not (f_lo <= fn_b <= float(f.max()) and f_lo <= fn_a and near >= 0.1):
        reasons.append(
            f'modes at {fn_a:.4g} and {fn_b:.4g} Hz: not both inside the band '
            f'{f_lo:g}..{float(f.max()):g} Hz and 10 % apart'
        )
    return SecondModeTest(
        not reasons,
        float(fn_b),
        float(z_b),
        float(rel),
        float(fn_a),
        float(z_a),
        float(k_a),
        float(p[3] * ts),
        p_value,
        first.rms_error_db,
        first.max_error_db,
        rms2,
        tuple(reasons),
    )


# --------------------------------------------------------------------------- PI hysteresis
def _play_columns_py(v: Any, thr: Any, beta: float, ts: float, out: Any) -> None:
    """Every play operator's output w_i,k of the rate-dependent PI model (module notes).

    Compiled by numba below; the branches are those of eq. (31) with thresholds
    r_i + beta |v_k - v_{k-1}| / T, operators set from rest at the first sample.
    """
    n, m = out.shape
    for i in range(m):
        r = thr[i]
        w = max(v[0] - r, min(v[0] + r, 0.0))
        out[0, i] = w
        for k in range(1, n):
            dv = v[k] - v[k - 1]
            if dv > 0.0:
                lower = v[k] - (r + beta * (dv / ts))
                if lower > w:
                    w = lower
            elif dv < 0.0:
                upper = v[k] + (r + beta * (-dv / ts))
                if upper < w:
                    w = upper
            out[k, i] = w


_play_columns: Any = None


def play_operators(
    v_v: ArrayLike,
    thresholds_v: ArrayLike,
    *,
    rate_coefficient_s: float = 0.0,
    sample_period_s: float = 1.0,
) -> NDArray[np.float64]:
    """Outputs of play operators with rate-dependent thresholds, starting at rest.

    Parameters
    ----------
    v_v
        Input samples v_k, V.
    thresholds_v
        Static thresholds r_i >= 0, V.
    rate_coefficient_s
        beta >= 0, s: the thresholds at sample k are r_i + beta |v_k - v_{k-1}| / T.
    sample_period_s
        T, s (only the rate uses it).

    Returns
    -------
    numpy.ndarray
        Shape (samples, operators): w_i,k = max(v_k - r_i,k, w_i,k-1) while v rises,
        min(v_k + r_i,k, w_i,k-1) while it falls, unchanged while it stays (eq. (31));
        w_i,0 = max(v_0 - r_i, min(v_0 + r_i, 0)).
    """
    global _play_columns
    if _play_columns is None:
        from numba import njit

        _play_columns = njit(cache=True, nogil=True)(_play_columns_py)
    v = np.ascontiguousarray(v_v, dtype=np.float64)
    r = np.ascontiguousarray(np.atleast_1d(thresholds_v), dtype=np.float64)
    out = np.empty((v.size, r.size))
    if v.size:
        _play_columns(v, r, float(rate_coefficient_s), float(sample_period_s), out)
    return out


def play_operator(v_v: ArrayLike, threshold_v: float) -> NDArray[np.float64]:
    """Output of one rate-independent play (backlash) operator, starting at 0.

    Parameters
    ----------
    v_v
        Input samples v_k, V.
    threshold_v
        Threshold r >= 0, V.

    Returns
    -------
    numpy.ndarray
        w_k = max(v_k - r, min(v_k + r, w_{k-1})) with w_{-1} = 0, V.
    """
    out: NDArray[np.float64] = play_operators(v_v, [float(threshold_v)])[:, 0]
    return out


def resonance_filter(
    natural_frequency_hz: float,
    damping_ratio: float,
    delay_samples: int,
    sample_period_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(b, a) in z^-1 of the unit-gain resonance behind a DAC, for ``scipy.signal.lfilter``.

    The exact ZOH equivalent (``scipy.signal.cont2discrete``) of wn^2 / (s^2 + 2 zeta wn s +
    wn^2), times z^-``delay_samples``: the linear stage of a plant section, with its DC gain
    1 (the gain is in the hysteresis weights).
    """
    from scipy import signal

    wn = 2.0 * math.pi * natural_frequency_hz
    num, den, _ = signal.cont2discrete(
        ([wn * wn], [1.0, 2.0 * damping_ratio * wn, wn * wn]), sample_period_s, method='zoh'
    )
    b = np.concatenate([np.zeros(int(delay_samples)), np.ravel(num)])
    a = np.concatenate([np.ravel(den), np.zeros(int(delay_samples))])
    return b, a


Dynamics = tuple[NDArray[np.float64], NDArray[np.float64]]


@dataclass(frozen=True)
class PIModel:
    """A Prandtl-Ishlinskii model h = a0 v + sum_i a_i F_{r_i + beta |dv/dt|}[v].

    Attributes
    ----------
    thresholds_v
        Static thresholds r_i of the play operators, V (ascending).
    weights_m_per_v
        Weights a_i >= 0, m/V (non-negative least squares may leave some at 0).
    linear_gain_m_per_v
        The linear term a0 >= 0, m/V.
    rms_error_percent, max_error_percent
        RMS and largest prediction error on the fitting records, % of their peak-to-peak.
    rate_coefficient_s
        beta, s (0: rate independent).
    sample_period_s
        T of the backward-difference rate, s.
    """

    thresholds_v: tuple[float, ...]
    weights_m_per_v: tuple[float, ...]
    linear_gain_m_per_v: float
    rms_error_percent: float
    max_error_percent: float
    rate_coefficient_s: float = 0.0
    sample_period_s: float = 1.0

    def predict(self, v_v: ArrayLike, dynamics: Dynamics | None = None) -> NDArray[np.float64]:
        """Model output for the input ``v_v`` (V) from operators at rest at 0, m.

        ``dynamics``: (b, a) of a unit-gain linear stage the output passes through
        (:func:`resonance_filter`), from rest; None: the hysteresis output itself.
        """
        v = np.asarray(v_v, dtype=np.float64)
        y = self.linear_gain_m_per_v * v
        keep = [i for i, a in enumerate(self.weights_m_per_v) if a != 0.0]
        if keep:
            w = play_operators(
                v,
                [self.thresholds_v[i] for i in keep],
                rate_coefficient_s=self.rate_coefficient_s,
                sample_period_s=self.sample_period_s,
            )
            y = y + w @ np.array([self.weights_m_per_v[i] for i in keep])
        if dynamics is not None:
            from scipy import signal

            y = signal.lfilter(dynamics[0], dynamics[1], y)
        out: NDArray[np.float64] = np.asarray(y, dtype=np.float64)
        return out

    @property
    def small_signal_gain_m_per_v(self) -> float:
        """dh/dv of a slow small motion after a reversal: a0 plus the threshold-0 operators."""
        return self.linear_gain_m_per_v + sum(
            a for r, a in zip(self.thresholds_v, self.weights_m_per_v) if r == 0.0
        )

    def plant_fields(self) -> dict[str, object]:
        """The model as the hysteresis fields of a plant section (zero weights dropped).

        Our plant requires every weight > 0, so operators NNLS set to 0 are left out.
        """
        keep = [i for i, a in enumerate(self.weights_m_per_v) if a > 0.0]
        return {
            'hysteresis_thresholds_v': [self.thresholds_v[i] for i in keep],
            'hysteresis_weights_m_per_v': [self.weights_m_per_v[i] for i in keep],
            'hysteresis_linear_gain_m_per_v': self.linear_gain_m_per_v,
            'hysteresis_rate_coefficient_s': self.rate_coefficient_s,
        }


@dataclass(frozen=True)
class PIValidation:
    """Prediction error of a PI model on a record.

    Attributes
    ----------
    rms_error_percent, max_error_percent
        RMS and largest |y_predicted - y|, % of the record's peak-to-peak.
    peak_to_peak_m
        Peak-to-peak of the measured record, m.
    """

    rms_error_percent: float
    max_error_percent: float
    peak_to_peak_m: float


def _check_record(v_v: ArrayLike, y_m: ArrayLike) -> tuple[NDArray[np.float64], ...]:
    v = np.asarray(v_v, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    if v.ndim != 1 or y.ndim != 1 or v.size != y.size or v.size < 2:
        raise ValueError(
            f'v_v and y_m: need two 1-D records of equal length >= 2, got {v.shape}, {y.shape}'
        )
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(y))):
        raise ValueError('v_v, y_m: records hold non-finite samples')
    if np.ptp(y) == 0.0:
        raise ValueError('y_m: the displacement is constant (peak-to-peak 0)')
    return v, y


def _errors(pred: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[float, float, float]:
    ptp = float(np.ptp(y))
    e = pred - y
    return (
        100.0 * float(np.sqrt(np.mean(e * e))) / ptp,
        100.0 * float(np.max(np.abs(e))) / ptp,
        ptp,
    )


def _threshold_grid(
    inputs: list[NDArray[np.float64]], thresholds_v: ArrayLike | None, n_operators: int
) -> NDArray[np.float64]:
    if thresholds_v is None:
        if n_operators < 1:
            raise ValueError(f'n_operators = {n_operators}: must be >= 1')
        span = max(float(np.ptp(v)) for v in inputs)
        if span == 0.0:
            raise ValueError('v_v: the input is constant, no loop to fit')
        grid: NDArray[np.float64] = np.arange(n_operators, dtype=np.float64) * (
            span / (2.0 * n_operators)
        )
        return grid
    r = np.atleast_1d(np.asarray(thresholds_v, dtype=np.float64))
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f'thresholds_v: need a non-empty 1-D list, got shape {r.shape}')
    for i in range(r.size):
        if not (math.isfinite(r[i]) and r[i] >= 0.0):
            raise ValueError(f'thresholds_v[{i}] = {r[i]!r}: must be finite and >= 0')
        if i and r[i] <= r[i - 1]:
            raise ValueError(
                f'thresholds_v[{i}] = {r[i]!r}: must be > thresholds_v[{i - 1}] = {r[i - 1]!r}'
            )
    return r


def _nnls_pi(
    records: list[tuple[NDArray[np.float64], ...]],
    r: NDArray[np.float64],
    beta: float,
    ts: float,
    dynamics: Dynamics | None,
) -> tuple[NDArray[np.float64], float]:
    """NNLS coefficients [a0, a_1 .. a_m] (all thresholds kept) and the residual norm."""
    from scipy import signal
    from scipy.optimize import nnls

    # With beta = 0 a threshold-0 operator is v itself: the same column as a0, left out.
    ops = [i for i in range(r.size) if r[i] > 0.0 or beta > 0.0]
    blocks, rhs = [], []
    for v, y in records:
        cols = np.column_stack(
            [v, play_operators(v, r[ops], rate_coefficient_s=beta, sample_period_s=ts)]
        )
        if dynamics is not None:
            cols = signal.lfilter(dynamics[0], dynamics[1], cols, axis=0)
        blocks.append(cols)
        rhs.append(y)
    a = np.concatenate(blocks)
    b = np.concatenate(rhs)
    norms = np.linalg.norm(a, axis=0)
    norms[norms == 0.0] = 1.0
    # min |A x - b| = min |R x - R^-T A^T b| (+ the part of b outside A's range), R^T R = A^T A:
    # the same NNLS on a square system, instead of one with a row per sample (Cholesky of the
    # Gram matrix: 100 times faster than a QR of A here; a QR if it is not positive definite).
    an = a / norms
    try:
        rr = np.linalg.cholesky(an.T @ an).T
    except np.linalg.LinAlgError:
        rr = np.asarray(np.linalg.qr(an, mode='r'))
    qb = np.linalg.solve(rr.T, an.T @ b)
    coef, res = nnls(rr, qb, maxiter=50 * a.shape[1])
    res = math.sqrt(res * res + max(float(b @ b - qb @ qb), 0.0))
    coef = coef / norms
    out = np.zeros(r.size + 1)
    out[0] = coef[0]
    out[1 + np.array(ops, dtype=np.int64)] = coef[1:]
    return out, float(res)


#: Rate coefficients tried before the refinement, s (0 and log-spaced 0.1 us .. 1 ms).
_BETA_GRID_S = np.concatenate([[0.0], np.geomspace(1.0e-7, 1.0e-3, 13)])


def fit_pi(
    records: list[tuple[ArrayLike, ArrayLike]],
    *,
    sample_period_s: float = 1.0,
    fit_rate: bool = False,
    dynamics: Dynamics | None = None,
    thresholds_v: ArrayLike | None = None,
    n_operators: int = 10,
) -> PIModel:
    """Fit Prandtl-Ishlinskii weights (and the rate coefficient) by non-negative least squares.

    Parameters
    ----------
    records
        (v, y) pairs: input voltage records (V), each starting from rest (operators at 0),
        and the displacement (m) measured at the same samples. Fitted together.
    sample_period_s
        T of the records, s (the rate dv/dt is the backward difference over T).
    fit_rate
        Also fit beta of the thresholds r_i + beta |dv/dt|: the weights are linear in the
        data for a given beta, so beta is a one-dimensional search (variable projection) over
        a grid 0, 0.1 us .. 1 ms (3 points a decade), refined by bounded Brent between the
        grid's neighbours of the best point. Needs loops at different rates (records at
        several frequencies).
    dynamics
        (b, a) of the unit-gain linear stage between the hysteresis and the sensor
        (:func:`resonance_filter` of the identified resonance and delay): each regressor is
        filtered by it, so loops fast enough for the resonance's phase lag to open them are
        not mistaken for hysteresis. None: the records are taken as quasi-static.
    thresholds_v
        Thresholds, V (>= 0, ascending); default ``n_operators`` thresholds r_i = i P / (2 n),
        i = 0 .. n - 1, with P the largest peak-to-peak of the inputs (an operator with
        r >= P / 2 only ever moves on the first rise, so the grid stops below it).
    n_operators
        Size of the default grid (threshold 0 included).

    Returns
    -------
    PIModel
        Thresholds, weights, linear gain, beta and the error on the fitting records in % of
        their (largest) peak-to-peak.

    Raises
    ------
    ValueError
        On records of different length, non-finite values, a constant record or bad
        thresholds.

    Notes
    -----
    Regressors: v itself (the linear term a0) and one play operator per threshold, solved by
    ``scipy.optimize.nnls`` with every coefficient >= 0 (a PI model with negative weights is
    not monotone). Without a rate term a play operator of threshold 0 is the identity, the
    same regressor as the linear term, so it gets weight 0 and its share is in
    ``linear_gain_m_per_v`` (only the sum is identifiable); with beta > 0 it is not the
    identity and keeps its own weight. Columns are scaled to unit norm before the solve.
    """
    from scipy.optimize import minimize_scalar

    if not records:
        raise ValueError('records: need at least one (v, y) record')
    recs = [_check_record(v, y) for v, y in records]
    if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
        raise ValueError(f'sample_period_s = {sample_period_s!r}: must be finite and > 0')
    r = _threshold_grid([v for v, _ in recs], thresholds_v, n_operators)
    ts = float(sample_period_s)
    beta = 0.0
    if fit_rate:
        costs = [_nnls_pi(recs, r, b, ts, dynamics)[1] for b in _BETA_GRID_S]
        i = int(np.argmin(costs))
        lo = _BETA_GRID_S[max(i - 1, 0)]
        hi = _BETA_GRID_S[min(i + 1, _BETA_GRID_S.size - 1)]
        sol = minimize_scalar(
            lambda b: _nnls_pi(recs, r, float(b), ts, dynamics)[1],
            bounds=(lo, hi),
            method='bounded',
            options={'xatol': 1e-3 * max(hi - lo, 1e-12)},
        )
        beta = float(sol.x) if sol.fun < costs[i] else float(_BETA_GRID_S[i])
    coef, _ = _nnls_pi(recs, r, beta, ts, dynamics)
    model = PIModel(
        tuple(float(x) for x in r),
        tuple(float(x) for x in coef[1:]),
        float(coef[0]),
        0.0,
        0.0,
        beta,
        ts,
    )
    pred = np.concatenate([model.predict(v, dynamics) for v, _ in recs])
    y_all = np.concatenate([y for _, y in recs])
    ptp = max(float(np.ptp(y)) for _, y in recs)
    e = pred - y_all
    rms = 100.0 * float(np.sqrt(np.mean(e * e))) / ptp
    peak = 100.0 * float(np.max(np.abs(e))) / ptp
    return PIModel(
        model.thresholds_v,
        model.weights_m_per_v,
        model.linear_gain_m_per_v,
        rms,
        peak,
        beta,
        ts,
    )


def fit_pi_hysteresis(
    v_v: ArrayLike,
    y_m: ArrayLike,
    *,
    thresholds_v: ArrayLike | None = None,
    n_operators: int = 10,
) -> PIModel:
    """Rate-independent PI weights from one quasi-static record (:func:`fit_pi`, beta = 0).

    Parameters
    ----------
    v_v
        Input voltage record, V, starting from rest (operators at 0): the voltage the model is
        referred to (the piezo voltage, or the amplifier input with its gain in the weights).
    y_m
        Displacement record, m, slow enough that the dynamics do not shape the loop.
    thresholds_v, n_operators
        As for :func:`fit_pi`.

    Returns
    -------
    PIModel
        Thresholds, weights, linear gain and the error on the record in % of its
        peak-to-peak.
    """
    return fit_pi([(v_v, y_m)], thresholds_v=thresholds_v, n_operators=n_operators)


def validate_pi(
    model: PIModel, v_v: ArrayLike, y_m: ArrayLike, dynamics: Dynamics | None = None
) -> PIValidation:
    """Prediction error of a PI model on a record not used to fit it.

    Parameters
    ----------
    model
        A model from :func:`fit_pi`.
    v_v
        Input voltage record, V, starting from rest (operators at 0).
    y_m
        Measured displacement, m.
    dynamics
        The unit-gain linear stage the fit used (``fit_pi(..., dynamics=...)``), or None.

    Returns
    -------
    PIValidation
        RMS and largest error in % of this record's peak-to-peak, and the peak-to-peak (m).
    """
    v, y = _check_record(v_v, y_m)
    rms, peak, ptp = _errors(model.predict(v, dynamics), y)
    return PIValidation(rms, peak, ptp)
