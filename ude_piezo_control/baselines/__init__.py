"""Baselines on the UDE's plant and loop: PID, and inverse-PI feedforward + PI feedback.

The loop is the one of :func:`~ude_piezo_control.core.simulate.simulate` (DESIGN.md 5): at
sample k the sensor gives y_k (quantised), the controller computes u_k from r_k and y_k, the
plant's DAC applies sat(u_k) one sample later (``input_delay_samples``), the amplifier input
saturates to -2 .. 12 V. The controller saturates its own command to the same limits and
its integrator is protected by back-calculation anti-windup. The conventional UDE (first-order
G_f) needs no new loop: it is :class:`~ude_piezo_control.core.ude.ControllerParameters` without
harmonics, run by ``simulate``; :func:`conventional_ude` chooses its T_f.

Baselines have no reference model; their e_m = y_m - y is measured against the *same*
reference model y_m as the UDE's (FOH of eq. 2 with the paper's a_m = b_m = 50000 pi), so all
controllers are compared against one target; e_r = y_r - y is reported too.

PID (difference equations, per sample; e_k = r_k - y_k, error feedback only: no feedforward of
r or y_m; the derivative acts on e as in the textbook parallel form)::

    D_k   = a_d D_{k-1} + b_d (e_k - e_{k-1}),    a_d = T_d / (T_d + N T_s),
                                                 b_d = K_p T_d N / (T_d + N T_s)
    u*_k  = u_ff,k + K_p e_k + I_k + D_k,         u_k = sat(u*_k)
    I_k+1 = I_k + (K_p T_s / T_i) e_k + (T_s / T_t) (u_k - u*_k)

(backward Euler of K_p T_d s / (1 + T_d s / N); forward Euler of the integral;
back-calculation with tracking time T_t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from ..core.errors import ParameterError
from ..core.hysteresis import HysteresisParameters
from ..core.params import ParameterSet, param
from ..core.plant import NoiseSource, Plant, PlantModel, PlantParameters
from ..core.simulate import SimulationResult, step_count
from ..core.ude import ControllerParameters, DiscreteUDE

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']

#: Derivative filter N of the rule (the usual textbook value, Astrom & Hagglund).
DERIVATIVE_FILTER_N = 10.0


# --- linear model and the Ziegler-Nichols rule ----------------------------------------------


def linear_plant_response(
    plant: PlantParameters, frequency_hz: FloatArray, hysteresis_gain_m_per_v: float | None = None
) -> NDArray[np.complex128]:
    """P(e^{jwT}) from the amplifier input (V) to y (m): gain x slope x ZOH resonance x z^-d.

    The hysteresis is replaced by its largest small-signal slope a_0 + sum a_i (a monotone
    branch far from a reversal) unless a slope is given.
    """
    m = plant.model()
    h = m.hysteresis
    g = (
        h.linear_gain_m_per_v + sum(h.weights_m_per_v)
        if hysteresis_gain_m_per_v is None
        else hysteresis_gain_m_per_v
    )
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    z = np.exp(2j * np.pi * f * m.sample_period_s)
    eye = np.eye(m.order)
    out = np.array([m.c @ np.linalg.solve(zi * eye - m.phi, m.gamma) for zi in z])
    return np.asarray(out * z ** (-m.delay_samples) * m.amplifier_gain * g)


@dataclass(frozen=True)
class UltimatePoint:
    """The phase crossover of the linear model: the Ziegler-Nichols ultimate gain and period."""

    gain_v_per_m: float
    period_s: float
    frequency_hz: float
    plant_magnitude_m_per_v: float


def ultimate_point(plant: PlantParameters) -> UltimatePoint:
    """K_u = 1 / |P(jw_180)| and T_u = 2 pi / w_180 at the first -180 deg crossing of P.

    This is the "ultimate-sensitivity experiment" of Ziegler and Nichols done on the model
    (a proportional loop at K_u oscillates at T_u), on the linear model of
    :func:`linear_plant_response`, found on a grid and refined with Brent's method.
    """
    from scipy.optimize import brentq

    ts = plant.sample_period_s
    f = np.logspace(0.0, math.log10(0.4999 / ts), 20000)
    ph = np.unwrap(np.angle(linear_plant_response(plant, f)))
    idx = np.nonzero(ph < -math.pi)[0]
    if idx.size == 0:
        raise ParameterError(
            'plant',
            'linear model',
            'phase never reaches -180 deg below Nyquist: no ultimate point',
        )
    i = int(idx[0])

    def excess(fx: float) -> float:
        # angle(-P) is continuous (near 0) at the crossing.
        return float(np.angle(-linear_plant_response(plant, np.array([fx]))[0]))

    f180 = float(brentq(excess, f[i - 1], f[i], xtol=1e-9))
    mag = float(abs(linear_plant_response(plant, np.array([f180]))[0]))
    return UltimatePoint(1.0 / mag, 1.0 / f180, f180, mag)


@dataclass(frozen=True)
class PIDParameters(ParameterSet):
    """Parallel PID with derivative filter and back-calculation anti-windup (module notes)."""

    sample_period_s: float = param(
        1.0e-5, 'Sample period in seconds', minimum=0.0, exclusive_minimum=True, maximum=1.0e-2
    )
    proportional_gain_v_per_m: float = param(
        1.0e5, 'K_p, volts per metre of error', minimum=0.0, exclusive_minimum=True
    )
    integral_time_s: float = param(1.0e-4, 'T_i in seconds', minimum=0.0, exclusive_minimum=True)
    derivative_time_s: float = param(0.0, 'T_d in seconds (0: PI)', minimum=0.0)
    derivative_filter_n: float = param(
        DERIVATIVE_FILTER_N,
        'N of the derivative filter K_p T_d s / (1 + T_d s / N)',
        minimum=0.0,
        exclusive_minimum=True,
    )
    tracking_time_s: float = param(
        1.0e-4, 'T_t of the back-calculation anti-windup, s', minimum=0.0, exclusive_minimum=True
    )
    voltage_min_v: float = param(-2.0, 'Lower limit of the command in volts')
    voltage_max_v: float = param(12.0, 'Upper limit of the command in volts')

    def __post_init__(self) -> None:
        self._validate_specs()
        if self.voltage_min_v >= self.voltage_max_v:
            raise ParameterError(
                'voltage_min_v',
                self.voltage_min_v,
                f'must be < voltage_max_v = {self.voltage_max_v}',
            )

    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(K_p, K_p T_s / T_i, a_d, b_d, T_s / T_t) of the difference equations."""
        ts, kp, td, n = (
            self.sample_period_s,
            self.proportional_gain_v_per_m,
            self.derivative_time_s,
            self.derivative_filter_n,
        )
        ad = td / (td + n * ts)
        bd = kp * td * n / (td + n * ts)
        return kp, kp * ts / self.integral_time_s, ad, bd, ts / self.tracking_time_s


def ziegler_nichols_pid(plant: PlantParameters) -> tuple[PIDParameters, UltimatePoint]:
    """The classic Ziegler-Nichols PID from the ultimate point of the linear model.

    Rule: K_p = 0.6 K_u, T_i = T_u / 2, T_d = T_u / 8, derivative filter N = 10, tracking
    time T_t = sqrt(T_i T_d) (Astrom and Hagglund's choice for back-calculation).

    Notes
    -----
    On the ``default`` plant (fn = 2900 Hz, zeta = 0.15, slope a_0 + sum a_i = 3.43 um/V at
    the amplifier input, one sample of DAC delay at T_s = 10 us) the phase of P crosses
    -180 deg at f_180 = 4143.4 Hz where |P| = 3.040 um/V, so K_u = 3.290e5 V/m and
    T_u = 241.3 us, giving K_p = 1.974e5 V/m (0.197 V/um), T_i = 120.7 us, T_d = 30.17 us,
    T_t = 60.3 us. The loop is stable on all four presets (largest closed-loop pole
    modulus 0.975 .. 0.993 over the hysteresis slope range): the derivative term acts as
    velocity feedback that damps the resonance.
    """
    up = ultimate_point(plant)
    ti, td = up.period_s / 2.0, up.period_s / 8.0
    return PIDParameters(
        sample_period_s=plant.sample_period_s,
        proportional_gain_v_per_m=0.6 * up.gain_v_per_m,
        integral_time_s=ti,
        derivative_time_s=td,
        tracking_time_s=math.sqrt(ti * td),
        voltage_min_v=plant.input_voltage_min_v,
        voltage_max_v=plant.input_voltage_max_v,
    ), up


def ziegler_nichols_pi(plant: PlantParameters) -> tuple[PIDParameters, UltimatePoint]:
    """The Ziegler-Nichols PI: K_p = 0.45 K_u, T_i = T_u / 1.2, T_t = T_i (feedback of FF+PI).

    On the ``default`` plant: K_p = 1.480e5 V/m, T_i = 201.1 us (K_u, T_u as in
    :func:`ziegler_nichols_pid`).
    """
    up = ultimate_point(plant)
    ti = up.period_s / 1.2
    return PIDParameters(
        sample_period_s=plant.sample_period_s,
        proportional_gain_v_per_m=0.45 * up.gain_v_per_m,
        integral_time_s=ti,
        derivative_time_s=0.0,
        tracking_time_s=ti,
        voltage_min_v=plant.input_voltage_min_v,
        voltage_max_v=plant.input_voltage_max_v,
    ), up


# --- inverse Prandtl-Ishlinskii ---------------------------------------------------------------


@dataclass(frozen=True)
class InversePIModel:
    """The inverse of a rate-independent PI model: again a PI model, from metres to volts.

    v = a'_0 y + sum_i a'_i F_{r'_i}[y], with thresholds in metres and weights in volts per
    metre (a'_i < 0 for i >= 1).
    """

    thresholds_m: tuple[float, ...]
    weights_v_per_m: tuple[float, ...]
    linear_gain_v_per_m: float

    @staticmethod
    def of(h: HysteresisParameters) -> 'InversePIModel':
        """Closed-form inverse of a_0 v + sum a_i F_{r_i}[v] (a_0 > 0, thresholds sorted).

        Notes
        -----
        With the cumulative slopes s_0 = a_0, s_i = a_0 + a_1 + ... + a_i (slope of the
        initial loading curve phi(v) = a_0 v + sum a_j max(0, v - r_j) between r_i and
        r_{i+1}), the inverse (Krejci and Kuhnen) is the PI model with

            r'_i = phi(r_i) = a_0 r_i + sum_{j < i} a_j (r_i - r_j),
            a'_0 = 1 / a_0,     a'_i = -a_i / (s_i s_{i-1}),

        and both models start with their operators at 0, so H^-1 inverts H from rest
        exactly. The thresholds' rate dependence (beta) is ignored: the inverse is that of
        the rate-independent model (beta = 0), and what the rate dependence adds
        (about beta |dv/dt| of extra play) is left to the feedback.
        """
        a0 = h.linear_gain_m_per_v
        if not a0 > 0.0:
            raise ParameterError(
                'linear_gain_m_per_v', a0, 'must be > 0 for the PI model to have an inverse'
            )
        r, a = h.thresholds_v, h.weights_m_per_v
        thresholds, weights = [], []
        s_prev = a0
        for i in range(len(r)):
            thresholds.append(a0 * r[i] + sum(a[j] * (r[i] - r[j]) for j in range(i)))
            s_i = s_prev + a[i]
            weights.append(-a[i] / (s_i * s_prev))
            s_prev = s_i
        return InversePIModel(tuple(thresholds), tuple(weights), 1.0 / a0)


@dataclass
class InversePrandtlIshlinskii:
    """Stepper of :class:`InversePIModel`: the play operators of eq. (31) with beta = 0."""

    model: InversePIModel
    _w: list[float] = field(init=False, repr=False)
    _y_prev: float = field(init=False, repr=False, default=0.0)
    _started: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Every operator at 0, no previous input."""
        self._w = [0.0] * len(self.model.thresholds_m)
        self._y_prev = 0.0
        self._started = False

    def step(self, y: float) -> float:
        """Feed the desired displacement y_k (m), return the voltage v_k that produces it."""
        m = self.model
        thr, wgt = m.thresholds_m, m.weights_v_per_m
        w = self._w
        v = m.linear_gain_v_per_m * y
        if not self._started:
            for i in range(len(w)):
                x = min(y + thr[i], 0.0)
                x = max(y - thr[i], x)
                w[i] = x
                v += wgt[i] * x
            self._started = True
        elif y > self._y_prev:
            for i in range(len(w)):
                lower = y - thr[i]
                if lower > w[i]:
                    w[i] = lower
                v += wgt[i] * w[i]
        elif y < self._y_prev:
            for i in range(len(w)):
                upper = y + thr[i]
                if upper < w[i]:
                    w[i] = upper
                v += wgt[i] * w[i]
        else:
            for i in range(len(w)):
                v += wgt[i] * w[i]
        self._y_prev = y
        return v

    def run(self, y: Sequence[float] | FloatArray) -> FloatArray:
        """Apply the inverse to a whole sequence from the current state."""
        return np.array([self.step(float(x)) for x in y], dtype=np.float64)


# --- controllers ------------------------------------------------------------------------------


@dataclass(frozen=True)
class BaselineDesign:
    """A PID (or PI) feedback, optionally with inverse-PI feedforward.

    ``feedforward`` is the inverse PI model (None: none); the feedforward command is
    u_ff,k = H^-1[r](k + d) / G, the inverse applied to the reference ``lookahead_samples``
    (= the DAC delay d) ahead, divided by the amplifier gain G. The reference is a known
    function of time, so looking d samples ahead is causal and cancels the DAC delay.
    """

    name: str
    pid: PIDParameters
    feedforward: InversePIModel | None = None
    amplifier_gain: float = 10.0
    lookahead_samples: int = 1
    rule: str = ''


@dataclass
class PIDController:
    """Sample-by-sample stepper of :class:`PIDParameters` (the module's difference equations)."""

    params: PIDParameters
    unsaturated_command: float = field(init=False, default=0.0)
    _i: float = field(init=False, repr=False, default=0.0)
    _d: float = field(init=False, repr=False, default=0.0)
    _e_prev: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        self._k = self.params.coefficients()
        self.reset()

    def reset(self) -> None:
        """Integrator, derivative filter and previous error at 0."""
        self._i = self._d = self._e_prev = 0.0
        self.unsaturated_command = 0.0

    def update(
        self, reference_m: float, measurement_m: float, feedforward_v: float = 0.0
    ) -> float:
        """One sample: e_k = r_k - y_k, return the saturated u_k (volts)."""
        kp, ki, ad, bd, kt = self._k
        p = self.params
        e = reference_m - measurement_m
        d = ad * self._d + bd * (e - self._e_prev)
        u = feedforward_v + kp * e + self._i + d
        cmd = min(max(u, p.voltage_min_v), p.voltage_max_v)
        self._i = self._i + ki * e + kt * (cmd - u)
        self._d = d
        self._e_prev = e
        self.unsaturated_command = u
        return cmd


def pid_baseline(plant: PlantParameters) -> BaselineDesign:
    """The PID baseline: :func:`ziegler_nichols_pid` on ``plant``, error feedback only."""
    pid, up = ziegler_nichols_pid(plant)
    return BaselineDesign(
        'pid',
        pid,
        None,
        plant.amplifier_gain,
        plant.input_delay_samples,
        f'Ziegler-Nichols PID on the linear model: K_u = {up.gain_v_per_m:.4g}'
        f' V/m, T_u = {up.period_s * 1e6:.4g} us',
    )


def inverse_pi_baseline(plant: PlantParameters) -> BaselineDesign:
    """Inverse-PI feedforward (rate-independent inverse of the stage's model) + ZN PI."""
    pi, up = ziegler_nichols_pi(plant)
    h = plant.hysteresis()
    inv = InversePIModel.of(
        HysteresisParameters(h.thresholds_v, h.weights_m_per_v, h.linear_gain_m_per_v, 0.0)
    )
    return BaselineDesign(
        'inverse-pi+pi',
        pi,
        inv,
        plant.amplifier_gain,
        plant.input_delay_samples,
        'closed-form inverse of the rate-independent PI model (beta = 0), '
        f'd = {plant.input_delay_samples} sample(s) ahead, + Ziegler-Nichols '
        f'PI: K_u = {up.gain_v_per_m:.4g} V/m, T_u = {up.period_s * 1e6:.4g} us',
    )


def conventional_ude(
    plant: PlantParameters,
    base: ControllerParameters,
    gain_margin_db: float | None = None,
    phase_margin_deg: float | None = None,
) -> tuple[ControllerParameters, dict[str, float]]:
    """The conventional UDE (G_f = 1 / (T_f s + 1)) with T_f chosen by a margin rule.

    Rule: keep a, b, a_m, b_m and k of ``base`` (the paper's), drop the internal model, and
    take the smallest T_f (widest filter, best disturbance rejection) for which the linear
    loop on ``plant`` keeps the tuner's margins (6 dB gain, 30 deg phase, stable) at every
    slope of the large-signal hysteresis range; found by bisection on log alpha over
    alpha = 1 / T_f in [1e2, 1e5] rad/s. On the ``default`` plant with k = 2e5: alpha =
    3153 rad/s, T_f = 317 us (alpha = 5000 already leaves only 2 dB of gain margin).
    """
    from ..design.report import GAIN_MARGIN_DB, PHASE_MARGIN_DEG
    from ..design.tune import _Loops, large_signal_gains

    gm = GAIN_MARGIN_DB if gain_margin_db is None else gain_margin_db
    pm = PHASE_MARGIN_DEG if phase_margin_deg is None else phase_margin_deg
    loops = _Loops([plant], large_signal_gains(plant))

    def make(alpha: float) -> ControllerParameters:
        return base.replace(
            internal_model_harmonics=(),
            internal_model_alpha_rad_s=(),
            internal_model_beta_rad2_s2=(),
            filter_alpha_rad_s=alpha,
        )

    def ok(alpha: float) -> bool:
        r = loops.check(make(alpha).discretise())
        return (
            r['max_abs_pole'] < 1.0
            and r['gain_margin_db'] >= gm
            and r['gain_reduction_margin_db'] <= -gm
            and r['phase_margin_deg'] >= pm
        )

    lo, hi = math.log(1.0e2), math.log(1.0e5)
    if not ok(math.exp(lo)):
        raise ParameterError(
            'filter_alpha_rad_s', 1.0e2, 'no first-order G_f keeps the margins on this plant'
        )
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if ok(math.exp(mid)):
            lo = mid
        else:
            hi = mid
    alpha = math.exp(lo)
    return make(alpha), {'filter_alpha_rad_s': alpha, 'filter_time_constant_s': 1.0 / alpha}


# --- the loop ---------------------------------------------------------------------------------


def reference_model(params: ControllerParameters, r: FloatArray) -> FloatArray:
    """y_m of the UDE's reference model (FOH of eq. 2), exactly as the UDE computes it."""
    cd = DiscreteUDE.design(params)
    out = np.empty(r.size)
    ym, r_prev = 0.0, 0.0
    phi, g0, g1 = cd.ref_phi, cd.ref_gamma0, cd.ref_gamma1
    for i in range(r.size):
        rk = float(r[i])
        ym = phi * ym + g0 * r_prev + g1 * rk
        out[i] = ym
        r_prev = rk
    return out


def feedforward_command(
    design: BaselineDesign, r_ahead: FloatArray, engine: Engine = 'compiled'
) -> FloatArray:
    """u_ff,k = H^-1[r](k + d) / G for every sample (zeros without feedforward)."""
    if design.feedforward is None:
        return np.zeros(r_ahead.size)
    inv = design.feedforward
    if engine == 'python':
        return InversePrandtlIshlinskii(inv).run(r_ahead) / design.amplifier_gain
    from .kernel import inverse_pi_run

    out = np.empty(r_ahead.size)
    inverse_pi_run(
        np.ascontiguousarray(r_ahead, float),
        np.asarray(inv.thresholds_m, float),
        np.asarray(inv.weights_v_per_m, float),
        inv.linear_gain_v_per_m,
        out,
    )
    return out / design.amplifier_gain


def simulate_baseline(
    plant: PlantParameters | PlantModel,
    design: BaselineDesign,
    reference: Callable[[FloatArray], FloatArray],
    duration_s: float | None = None,
    *,
    steps: int | None = None,
    engine: Engine = 'compiled',
    reference_params: ControllerParameters | None = None,
) -> SimulationResult:
    """Run a baseline in the closed loop from rest (same timing and saturation as the UDE).

    ``reference_params`` gives the reference model for e_m (default: the paper's a_m, b_m at
    the plant's sample period). ``disturbance_estimate`` is zero (no estimator);
    ``controller_state_max`` holds max |I|, max |D|.
    """
    pm = plant.model() if isinstance(plant, PlantParameters) else plant
    ts = pm.sample_period_s
    if not math.isclose(design.pid.sample_period_s, ts, rel_tol=1e-12):
        raise ParameterError(
            'sample_period_s',
            design.pid.sample_period_s,
            f'controller and plant must share one sample period (plant: {ts})',
        )
    if steps is None:
        if duration_s is None:
            raise ParameterError('duration_s', None, 'give duration_s or steps')
        steps = step_count(duration_s, ts)
    if steps < 1:
        raise ParameterError('steps', steps, 'must be >= 1')
    t = np.arange(steps, dtype=np.float64) * ts
    r = np.ascontiguousarray(reference(t), dtype=np.float64)
    r_ahead = np.ascontiguousarray(reference(t + design.lookahead_samples * ts), np.float64)
    ff = feedforward_command(design, r_ahead, engine)
    rp = reference_params or ControllerParameters(sample_period_s=ts)
    ym = reference_model(rp, r)
    if engine == 'python':
        y, yt, u, ur, smax = _run_python(pm, design.pid, r, ff)
    elif engine == 'compiled':
        y, yt, u, ur, smax = _run_compiled(pm, design.pid, r, ff)
    else:
        raise ParameterError('engine', engine, "must be 'compiled' or 'python'")
    return SimulationResult(ts, r, y, yt, u, ur, ym, ym - y, np.zeros(steps), smax)


def _run_python(
    pm: PlantModel, pid: PIDParameters, r: FloatArray, ff: FloatArray
) -> tuple[FloatArray, ...]:
    plant = Plant(pm)
    ctrl = PIDController(pid)
    n = r.size
    y_o, yt_o, u_o, ur_o = (np.empty(n) for _ in range(4))
    smax = np.zeros(2)
    for s in range(n):
        y = plant.measurement
        yt_o[s] = plant.position_m
        u = ctrl.update(float(r[s]), y, float(ff[s]))
        y_o[s], u_o[s], ur_o[s] = y, u, ctrl.unsaturated_command
        smax[0] = max(smax[0], abs(ctrl._i))
        smax[1] = max(smax[1], abs(ctrl._d))
        plant.step(u)
    return y_o, yt_o, u_o, ur_o, smax


def _run_compiled(
    pm: PlantModel, pid: PIDParameters, r: FloatArray, ff: FloatArray
) -> tuple[FloatArray, ...]:
    from .kernel import pid_loop

    n = r.size
    hp = pm.hysteresis
    noise = NoiseSource(pm.noise_std_m, pm.noise_seed).take(n)
    kp, ki, ad, bd, kt = pid.coefficients()
    y_o, yt_o, u_o, ur_o = (np.empty(n) for _ in range(4))
    smax = np.zeros(2)
    pid_loop(
        r,
        np.ascontiguousarray(ff, float),
        noise,
        pm.phi,
        pm.gamma,
        pm.c,
        np.asarray(hp.thresholds_v, float),
        np.asarray(hp.weights_m_per_v, float),
        hp.linear_gain_m_per_v,
        hp.rate_coefficient_s,
        pm.amplifier_gain,
        pm.voltage_min_v,
        pm.voltage_max_v,
        pm.resolution_m,
        pm.sample_period_s,
        kp,
        ki,
        ad,
        bd,
        kt,
        pid.voltage_min_v,
        pid.voltage_max_v,
        np.zeros(pm.delay_samples),
        y_o,
        yt_o,
        u_o,
        ur_o,
        smax,
    )
    return y_o, yt_o, u_o, ur_o, smax


__all__ = [
    'BaselineDesign',
    'InversePIModel',
    'InversePrandtlIshlinskii',
    'PIDController',
    'PIDParameters',
    'UltimatePoint',
    'conventional_ude',
    'feedforward_command',
    'inverse_pi_baseline',
    'linear_plant_response',
    'pid_baseline',
    'reference_model',
    'simulate_baseline',
    'ultimate_point',
    'ziegler_nichols_pi',
    'ziegler_nichols_pid',
]
