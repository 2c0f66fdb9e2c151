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

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    'FrequencyResponse',
    'PIModel',
    'PIValidation',
    'ResonanceFit',
    'fit_pi_hysteresis',
    'fit_resonance',
    'frequency_response',
    'play_operator',
    'validate_pi',
    'zoh_resonance_response',
]

#: 1 - gamma^2 is floored here when coherence becomes a weight: above gamma^2 = 0.9999 every
#: point counts the same (a noiseless record would otherwise give near-infinite weights).
_MIN_INCOHERENCE = 1.0e-4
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
        Frequencies (Hz), complex H (m/V), coherence, and the averaging used.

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
    from scipy.linalg import expm

    f = np.asarray(freq_hz, dtype=np.float64)
    wn = 2.0 * math.pi * natural_frequency_hz
    a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * damping_ratio * wn]])
    b = np.array([0.0, static_gain_m_per_v * wn * wn])
    m = np.zeros((3, 3))
    m[:2, :2] = a * sample_period_s
    m[:2, 2] = b * sample_period_s
    e = expm(m)
    phi, gamma = e[:2, :2], e[:2, 2]
    z = np.exp(2j * math.pi * f * sample_period_s)
    # C (zI - Phi)^{-1} Gamma with C = [1, 0], written out for a 2 x 2 Phi.
    det = (z - phi[0, 0]) * (z - phi[1, 1]) - phi[0, 1] * phi[1, 0]
    num = (z - phi[1, 1]) * gamma[0] + phi[0, 1] * gamma[1]
    h: NDArray[np.complex128] = (num / det) * np.exp(-2j * math.pi * f * delay_s)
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
    keep = (
        (f > lo)
        & (f <= hi)
        & (f > 0.0)
        & (f < nyquist)
        & (g >= min_coherence)
        & np.isfinite(h)
        & (np.abs(h) > 0.0)
    )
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


# --------------------------------------------------------------------------- PI hysteresis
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
    v = np.asarray(v_v, dtype=np.float64)
    r = float(threshold_v)
    out = np.empty(v.size)
    w = 0.0
    for k, x in enumerate(v.tolist()):
        w = max(x - r, min(x + r, w))
        out[k] = w
    return out


@dataclass(frozen=True)
class PIModel:
    """A rate-independent Prandtl-Ishlinskii model y = a0 v + sum_i a_i F_{r_i}[v].

    Attributes
    ----------
    thresholds_v
        Thresholds r_i of the play operators, V (ascending).
    weights_m_per_v
        Weights a_i >= 0, m/V (non-negative least squares may leave some at 0).
    linear_gain_m_per_v
        The linear term a0 >= 0, m/V.
    rms_error_percent, max_error_percent
        RMS and largest prediction error on the fitting record, % of its peak-to-peak.
    """

    thresholds_v: tuple[float, ...]
    weights_m_per_v: tuple[float, ...]
    linear_gain_m_per_v: float
    rms_error_percent: float
    max_error_percent: float

    def predict(self, v_v: ArrayLike) -> NDArray[np.float64]:
        """Model output for the input ``v_v`` (V) from operators at rest at 0, m."""
        v = np.asarray(v_v, dtype=np.float64)
        y = self.linear_gain_m_per_v * v
        for r, a in zip(self.thresholds_v, self.weights_m_per_v):
            if a != 0.0:
                y = y + a * play_operator(v, r)
        out: NDArray[np.float64] = y
        return out

    def plant_fields(self) -> dict[str, object]:
        """The model as the hysteresis fields of a plant section (zero weights dropped).

        Our plant requires every weight > 0, so operators NNLS set to 0 are left out.
        """
        keep = [i for i, a in enumerate(self.weights_m_per_v) if a > 0.0]
        return {
            'hysteresis_thresholds_v': [self.thresholds_v[i] for i in keep],
            'hysteresis_weights_m_per_v': [self.weights_m_per_v[i] for i in keep],
            'hysteresis_linear_gain_m_per_v': self.linear_gain_m_per_v,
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


def fit_pi_hysteresis(
    v_v: ArrayLike,
    y_m: ArrayLike,
    *,
    thresholds_v: ArrayLike | None = None,
    n_operators: int = 10,
) -> PIModel:
    """Fit rate-independent Prandtl-Ishlinskii weights by non-negative least squares.

    Parameters
    ----------
    v_v
        Input voltage record, V, starting from rest (operators at 0): the voltage the model is
        referred to (the piezo voltage, or the amplifier input with its gain in the weights).
    y_m
        Displacement record, m, slow enough that the dynamics do not shape the loop.
    thresholds_v
        Thresholds to use, V (>= 0, ascending); default ``n_operators`` thresholds
        r_i = i P / (2 n), i = 0 .. n - 1, with P the input's peak-to-peak (an operator with
        r >= P / 2 only ever moves on the first rise, so the grid stops below it).
    n_operators
        Size of the default grid (threshold 0 included).

    Returns
    -------
    PIModel
        Thresholds, weights, linear gain and the error on the fitting record in % of its
        peak-to-peak.

    Raises
    ------
    ValueError
        On records of different length, non-finite values, a constant record or bad thresholds.

    Notes
    -----
    Regressors: v itself (the linear term a0) and one play operator per positive threshold,
    solved by ``scipy.optimize.nnls`` with every coefficient >= 0 (a PI model with negative
    weights is not monotone). A play operator of threshold 0 is the identity, the same
    regressor as the linear term, so a zero threshold gets weight 0 and its share is in
    ``linear_gain_m_per_v`` (only the sum a0 + a_(r=0) is identifiable from any data).
    Columns are scaled to unit norm before the solve so volts and metres do not matter.
    """
    from scipy.optimize import nnls

    v, y = _check_record(v_v, y_m)
    if thresholds_v is None:
        if n_operators < 1:
            raise ValueError(f'n_operators = {n_operators}: must be >= 1')
        span = float(np.ptp(v))
        if span == 0.0:
            raise ValueError('v_v: the input is constant, no loop to fit')
        r = np.arange(n_operators) * span / (2.0 * n_operators)
    else:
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
    positive = [i for i in range(r.size) if r[i] > 0.0]
    columns = [v] + [play_operator(v, r[i]) for i in positive]
    a = np.column_stack(columns)
    norms = np.linalg.norm(a, axis=0)
    norms[norms == 0.0] = 1.0
    coef, _ = nnls(a / norms, y)
    coef = coef / norms
    weights = np.zeros(r.size)
    weights[positive] = coef[1:]
    model = PIModel(
        tuple(float(x) for x in r), tuple(float(x) for x in weights), float(coef[0]), 0.0, 0.0
    )
    rms, peak, _ = _errors(model.predict(v), y)
    return PIModel(model.thresholds_v, model.weights_m_per_v, model.linear_gain_m_per_v, rms, peak)


def validate_pi(model: PIModel, v_v: ArrayLike, y_m: ArrayLike) -> PIValidation:
    """Prediction error of a PI model on a record not used to fit it.

    Parameters
    ----------
    model
        A model from :func:`fit_pi_hysteresis`.
    v_v
        Input voltage record, V, starting from rest (operators at 0).
    y_m
        Measured displacement, m.

    Returns
    -------
    PIValidation
        RMS and largest error in % of this record's peak-to-peak, and the peak-to-peak (m).
    """
    v, y = _check_record(v_v, y_m)
    rms, peak, ptp = _errors(model.predict(v), y)
    return PIValidation(rms, peak, ptp)
