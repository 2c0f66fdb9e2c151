"""The output-feedback UDE controller of eq. (9), in discrete time.

Continuous-time form
--------------------
With the reference model (2), y_m' = -a_m y_m + b_m y_r, the bracket of eq. (9) is
-a_m y_m + b_m y_r + k e = s Y_m + k (Y_m - Y), so with 1 - G_f = N/D (eq. 10):

    b U = [a N - s (D - N) - k D] / N  Y  +  D / N  V,      V = (k - a_m) Y_m + b_m Y_r.

Both paths share the one denominator N(s) = s prod (s^2 + (n w)^2): the internal model
(integrator and resonators) appears once. Realising the y-path and the r-path separately would
leave a second, unstabilised copy of it whose state grows without bound (DESIGN.md 5).

Realisation
-----------
Partial fractions over the roots p of N (0 and +-j n w), with residues taken from the factors
(at a root of N the y-numerator is -(p + k) D(p)):

    b U = d_y Y + d_v V + sum_p [R_y(p) Y + R_v(p) V] / (s - p),
    R_y(p) = -(p + k) D(p) / N'(p),   R_v(p) = D(p) / N'(p),
    d_y = a - k - alpha - sum alpha_n,  d_v = 1.

Each mode is one block of a block-diagonal state space: an integrator, and for each harmonic a
rotation block [[0, -n w], [n w, 0]] (well scaled whatever the frequency).

Discretisation
--------------
Zero-order hold (exact matrix exponential) of every block, and of the reference model. ZOH maps
every pole exactly, z = exp(p T_s): the integrator to z = 1 and each resonator to
z = exp(+-j n w T_s) on the unit circle, for *all* harmonics at once. So the discrete loop has
its internal-model zeros exactly at n w and the notch of 1 - G_f is exact. Prewarped Tustin is
exact at one frequency only, and plain Tustin moves the notch (1100 Hz lands at 1099.56 Hz).

The reference model is discretised with a first-order hold (exact for r linear between
samples, error O(T_s^2) for a smooth r). The loop makes y follow the *continuous* reference
model at the internal-model frequency (the ratio of the discrete residues of the v- and y-paths
equals the continuous one), so a ZOH reference model, which lags a smooth r by half a sample,
would report a spurious error e = y_m - y of about w T_s / 2 of the amplitude (35 nm at
1100 Hz for 1 um) that is not a tracking error at all.

Difference equations, per sample k (``update``), with x the controller state:

    y_m,k = phi_m y_m,k-1 + gamma_0 r_k-1 + gamma_1 r_k                (FOH of eq. 2)
    v_k   = (k - a_m) y_m,k + b_m r_k
    u*_k  = (C x_k + d_y y_k + d_v v_k) / b,    u_k = sat(u*_k)
    x_k+1 = Phi x_k + Gamma_y y_k + Gamma_v v_k + L (u_k - u*_k)        (anti-windup)
    e_k   = y_m,k - y_k
    u_d^_k = -a_m y_m,k + b_m r_k + k e_k + a y_k - b u*_k          (eq. 7 with u_d -> u_d^)

The command u_k is computed from y_k and applied by the DAC one sample later (the plant's
``input_delay_samples``); the estimator uses the controller's own u*_k, not a previous sample:
feeding it "the previous u" would put an extra delay inside the UDE loop and move the
internal-model zeros off the unit circle.

Bounds (assumptions, enforced at start and at run time)
-------------------------------------------------------
Gains stay within some decades of the paper's (Section IV.B): every rate (a, a_m, b_m, k,
alpha, alpha_n) between 1 rad/s and 1e9 rad/s (three decades below the paper's smallest,
alpha = 1000 rad/s, to about 3.7 above its largest, k = 2e5 1/s); beta_n between 1 and 1e18
rad^2/s^2 (the squares of those rates); |b| between 1e-3 and 1e3 m/(V s) (the paper's 0.82
within three decades); internal-model frequency 1 Hz .. 1 MHz and below Nyquist (lower ones
make the residues singular). The command limits lie within the amplifier's input limits
(``input_voltage_min_v`` .. ``input_voltage_max_v``, the same hardware values the plant has,
within +-100 V), so ``voltage`` never carries a command no real amplifier would accept.

Within the bounds a loop can still be unstable (a gain x20) or blow up numerically (k = 1e9 at
10 us): :meth:`UDEController.fault` names a non-finite or exploding command or state at the
sample it happens (|u*| or a state beyond ``EXPLODING_V``), and :class:`DivergenceMonitor`
the tracking error e_r = r - y beyond a bound for a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np
from numpy.typing import NDArray

from .controller import (
    LinearController,
    LinearRealisation,
    amplifier_limit,
    check_command_limits,
    command_limit,
    reference_model_hold,
    reference_model_inverse,
    sample_period,
)
from .design_model import DesignModelFields, check_design_model
from .errors import ParameterError
from .filters import UDEFilter
from .params import ParameterSet, param
from .plant import AMPLIFIER_INPUT_BOUND_V
from .suppression import HarmonicSuppression, SuppressionFields, check_learning

PI = math.pi
#: Range of every rate gain (a, a_m, b_m, k, alpha, alpha_n), rad/s (module notes: Bounds).
RATE_MIN_RAD_S, RATE_MAX_RAD_S = 1.0, 1.0e9


def _rate(default: float, text: str) -> Any:
    return param(default, text, minimum=RATE_MIN_RAD_S, maximum=RATE_MAX_RAD_S)


@dataclass(frozen=True)
class ControllerParameters(SuppressionFields, DesignModelFields, ParameterSet):
    """Parameters of the UDE controller (node ``ude_controller``); defaults: Section IV.B.

    The model b / (s + a) is in SI units: y in metres, u in volts, so b is in m/(V s)
    (the paper's b = 260000 pi um/(V s) is 0.26 pi m/(V s)). It is part of the controller's
    design model (``design_model.*``, :mod:`~ude_piezo_control.core.design_model`), which
    carries the stage's hysteresis and resonance as well (for the tuner and the harmonic
    suppression, ``harmonic_suppression.*``, :mod:`~ude_piezo_control.core.suppression`).
    """

    RENAMED: ClassVar[Mapping[str, str]] = {
        'model_pole_rad_s': 'design_model.first_order_pole_rad_s',
        'model_gain_m_per_v_s': 'design_model.first_order_gain_m_per_v_s',
    }
    ADDED: ClassVar[Mapping[str, Any]] = {'internal_model_correction': False}

    sample_period_s: float = sample_period('Sample period of the controller in seconds')
    reference_model_pole_rad_s: float = _rate(
        50000.0 * PI, 'a_m of the reference model (2), rad/s'
    )
    reference_model_gain_rad_s: float = _rate(
        50000.0 * PI, 'b_m of the reference model (2), rad/s'
    )
    error_gain_per_s: float = _rate(200000.0, 'k of the error dynamics (3), 1/s')
    filter_alpha_rad_s: float = _rate(
        1000.0, 'alpha of the UDE filter (10): real pole of D(s), rad/s'
    )
    internal_model_frequency_hz: float = param(
        1100.0,
        'Base frequency f of the internal model, w = 2 pi f (the reference frequency), '
        'Hz; every harmonic below Nyquist',
        minimum=1.0,
        maximum=1.0e6,
    )
    internal_model_harmonics: tuple[int, ...] = param(
        (1,),
        'Harmonic multiples n of the internal model, eq. (10); empty: low-pass G_f',
        minimum=1,
        maximum=1000,
    )
    internal_model_alpha_rad_s: tuple[float, ...] = param(
        (1800.0 * PI,),
        'alpha_n of eq. (10), one per harmonic, rad/s',
        minimum=RATE_MIN_RAD_S,
        maximum=RATE_MAX_RAD_S,
    )
    internal_model_beta_rad2_s2: tuple[float, ...] = param(
        (810000.0 * PI**2,),
        'beta_n of eq. (10), one per harmonic, rad^2/s^2',
        minimum=RATE_MIN_RAD_S**2,
        maximum=RATE_MAX_RAD_S**2,
    )
    voltage_min_v: float = command_limit('min', -2.0)
    voltage_max_v: float = command_limit('max', 12.0)
    input_voltage_min_v: float = amplifier_limit('min', -2.0)
    input_voltage_max_v: float = amplifier_limit('max', 12.0)
    anti_windup: bool = param(
        True,
        'Feed the saturation excess back into the controller states (observer form); '
        'no effect while the command is inside its limits',
    )
    reference_path: str = param(
        'model',
        "What y follows: model (the paper: the reference model's output y_m of eq. 2, lagging "
        'r) or trajectory (a two-degree-of-freedom path: the reference model is fed the exact '
        'inverse of itself as discretised, so y_m = r and the loop tracks r itself)',
        choices=('model', 'trajectory'),
    )

    internal_model_correction: bool = param(
        True,
        'Make y follow the discrete reference model exactly at the internal-model frequencies '
        '(the v-path residues scaled by 1/F, see internal_model_correction); false: the '
        "paper's continuous target, which the discrete model misses by O((w T_s)^2)",
    )

    def __post_init__(self) -> None:
        self._validate_specs()
        check_design_model(self)
        check_command_limits(self)
        n = len(self.internal_model_harmonics)
        for name in ('internal_model_alpha_rad_s', 'internal_model_beta_rad2_s2'):
            if len(getattr(self, name)) != n:
                raise ParameterError(
                    name, list(getattr(self, name)), f'needs one value per harmonic ({n})'
                )
        nyquist = 0.5 / self.sample_period_s
        for h in self.internal_model_harmonics:
            if h * self.internal_model_frequency_hz >= nyquist:
                raise ParameterError(
                    'internal_model_frequency_hz',
                    self.internal_model_frequency_hz,
                    f'harmonic {h} at {h * self.internal_model_frequency_hz:g} Hz must be below '
                    f'the Nyquist frequency {nyquist:g} Hz of T_s = {self.sample_period_s:g} s',
                )
        self.filter()
        if self.reference_path == 'trajectory':
            reference_model_inverse(
                reference_model_hold(
                    self.reference_model_pole_rad_s,
                    self.reference_model_gain_rad_s,
                    self.sample_period_s,
                )
            )

        if self.learning:
            check_learning(self)

    def suppression(self, reference: Any = None) -> HarmonicSuppression | None:
        """A fresh harmonic suppression for ``reference`` (a function of time; None: no
        definition, learning only), or None when both of its parts are off."""
        if not (self.feedforward or self.learning):
            return None
        return HarmonicSuppression(self, reference)

    def filter(self) -> UDEFilter:
        """The UDE filter G_f these parameters describe."""
        return UDEFilter.internal_model(
            self.internal_model_frequency_hz,
            self.filter_alpha_rad_s,
            list(
                zip(
                    self.internal_model_harmonics,
                    self.internal_model_alpha_rad_s,
                    self.internal_model_beta_rad2_s2,
                )
            ),
        )

    def discretise(self) -> 'DiscreteUDE':
        """The discrete-time controller at ``sample_period_s`` (see the module notes)."""
        return DiscreteUDE.design(self)


def _modal_blocks(
    p: ControllerParameters, gf: UDEFilter
) -> tuple[list[float], list[tuple[float, complex, complex]]]:
    """Residues of the y- and v-paths at the roots of N: integrator and resonators."""
    k = p.error_gain_per_s
    oms = gf.internal_model_frequencies_rad_s
    # N'(0) = prod (n w)^2 ; D(0) = alpha prod beta_n.
    dn0 = math.prod(om * om for om in oms)
    d0 = complex(gf.d_of(0.0))
    integrator = [(-(0.0 + k) * d0 / dn0).real, (d0 / dn0).real]
    resonators = []
    for i, om in enumerate(oms):
        pole = 1j * om
        # N'(p) at p = j om_i: p * 2p * prod_{j != i} (p^2 + om_j^2).
        dn = pole * 2.0 * pole
        for j, other in enumerate(oms):
            if j != i:
                dn *= pole * pole + other * other
        dp = complex(gf.d_of(pole))
        resonators.append((om, -(pole + k) * dp / dn, dp / dn))
    return integrator, resonators


@dataclass(frozen=True)
class ContinuousUDE:
    """The block-diagonal continuous-time realisation of eq. (9), already divided by b.

    x' = a x + b_y y + b_v v,  u = c x + d_y y + d_v v  (see the module notes).
    """

    a: NDArray[np.float64]
    b_y: NDArray[np.float64]
    b_v: NDArray[np.float64]
    c: NDArray[np.float64]
    d_y: float
    d_v: float

    @staticmethod
    def realise(p: ControllerParameters) -> 'ContinuousUDE':
        """Integrator and rotation blocks with the residues of the y- and v-paths."""
        b = p.first_order_gain_m_per_v_s
        gf = p.filter()
        integrator, resonators = _modal_blocks(p, gf)
        n = gf.order
        a = np.zeros((n, n))
        by = np.zeros(n)
        bv = np.zeros(n)
        c = np.zeros(n)
        by[0], bv[0], c[0] = integrator[0] / b, integrator[1] / b, 1.0
        for i, (om, ry, rv) in enumerate(resonators):
            j = 1 + 2 * i
            # rho/(s - p) + conj = (beta1 s + beta0)/(s^2 + om^2), beta1 = 2 Re rho,
            # beta0 = -2 om Im rho: A = [[0, -om], [om, 0]], C = [0, 1], B = [beta0/om, beta1].
            a[j, j + 1], a[j + 1, j] = -om, om
            c[j + 1] = 1.0
            by[j], by[j + 1] = -2.0 * ry.imag / b, 2.0 * ry.real / b
            bv[j], bv[j + 1] = -2.0 * rv.imag / b, 2.0 * rv.real / b
        d_y = (p.first_order_pole_rad_s - p.error_gain_per_s - gf.d_leading_sum()) / b
        return ContinuousUDE(a, by, bv, c, d_y, 1.0 / b)

    def transfer(self, s: complex) -> tuple[complex, complex]:
        """(U/Y, U/V) at the complex frequency s."""
        m = s * np.eye(self.a.shape[0]) - self.a
        return (
            complex(self.c @ np.linalg.solve(m, self.b_y) + self.d_y),
            complex(self.c @ np.linalg.solve(m, self.b_v) + self.d_v),
        )


@dataclass(frozen=True)
class DiscreteUDE:
    """Matrices of the discrete controller (already divided by b) and of the reference model.

    State update x+ = phi x + gamma_y y + gamma_v v; command u* = c x + d_y y + d_v v.
    """

    params: ControllerParameters
    phi: NDArray[np.float64]
    gamma_y: NDArray[np.float64]
    gamma_v: NDArray[np.float64]
    c: NDArray[np.float64]
    d_y: float
    d_v: float
    ref_phi: float
    ref_gamma0: float
    ref_gamma1: float
    gamma_aw: NDArray[np.float64]

    @staticmethod
    def design(p: ControllerParameters) -> 'DiscreteUDE':
        """ZOH of :class:`ContinuousUDE`, block by block in closed form (module notes)."""
        ts = p.sample_period_s
        cont = ContinuousUDE.realise(p)
        n = cont.a.shape[0]
        phi = np.eye(n)
        gy = cont.b_y * ts
        gv = cont.b_v * ts
        for j in range(1, n, 2):
            om = cont.a[j + 1, j]
            th = om * ts
            cs, sn = math.cos(th), math.sin(th)
            phi[j : j + 2, j : j + 2] = [[cs, -sn], [sn, cs]]
            # Gamma = A^-1 (Phi - I) B with A^-1 = [[0, 1/om], [-1/om, 0]].
            for bc, g in ((cont.b_y, gy), (cont.b_v, gv)):
                q0 = (cs - 1.0) * bc[j] - sn * bc[j + 1]
                q1 = sn * bc[j] + (cs - 1.0) * bc[j + 1]
                g[j], g[j + 1] = q1 / om, -q0 / om
        # First-order hold (exact for r linear between samples), see the module notes.
        ref = reference_model_hold(p.reference_model_pole_rad_s, p.reference_model_gain_rad_s, ts)
        if p.internal_model_correction:
            for j in range(1, n, 2):
                corr = internal_model_correction(p, ref, float(cont.a[j + 1, j]))
                # [[Re, -Im], [Im, Re]] commutes with the rotation block and multiplies the
                # residue at z = exp(+j n w T_s) by corr (at the conjugate pole by conj(corr)).
                g0, g1 = gv[j], gv[j + 1]
                gv[j] = corr.real * g0 - corr.imag * g1
                gv[j + 1] = corr.imag * g0 + corr.real * g1
        c = cont.c.copy()
        aw = anti_windup_gain(phi, c, p) if p.anti_windup else np.zeros(n)
        return DiscreteUDE(p, phi, gy, gv, c, cont.d_y, cont.d_v, *ref, aw)

    @property
    def order(self) -> int:
        """Number of controller states (the reference model's y_m not counted)."""
        return int(self.phi.shape[0])

    def realisation(self) -> LinearRealisation:
        """The contract's coefficients: v = (k - a_m) y_m + b_m r, the estimate of eq. (7)."""
        p = self.params
        am, bm = p.reference_model_pole_rad_s, p.reference_model_gain_rad_s
        return LinearRealisation(
            p.sample_period_s,
            self.phi,
            self.gamma_y,
            self.gamma_v,
            self.c,
            self.gamma_aw,
            self.d_y,
            self.d_v,
            p.error_gain_per_s - am,
            bm,
            self.ref_phi,
            self.ref_gamma0,
            self.ref_gamma1,
            p.voltage_min_v,
            p.voltage_max_v,
            (-am, bm, p.error_gain_per_s, p.first_order_pole_rad_s, -p.first_order_gain_m_per_v_s),
            prefilter=(
                reference_model_inverse((self.ref_phi, self.ref_gamma0, self.ref_gamma1))
                if p.reference_path == 'trajectory'
                else (1.0, 0.0, 0.0)
            ),
            # The suppression's feedforward replaces the model feedforward (y_m' + a y_m)/b.
            feedforward_model=(
                (
                    (am - p.first_order_pole_rad_s) / p.first_order_gain_m_per_v_s,
                    -bm / p.first_order_gain_m_per_v_s,
                )
                if p.feedforward
                else (0.0, 0.0)
            ),
        )

    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of phi: 1 and exp(+-j n w T_s), all on the unit circle."""
        return np.asarray(np.linalg.eigvals(self.phi), dtype=np.complex128)

    def frequency_response(self, z: complex) -> tuple[complex, complex]:
        """Transfer functions (U*/Y, U*/V) of the controller block at z."""
        n = self.order
        m = z * np.eye(n) - self.phi
        ky = self.c @ np.linalg.solve(m, self.gamma_y) + self.d_y
        kv = self.c @ np.linalg.solve(m, self.gamma_v) + self.d_v
        return complex(ky), complex(kv)


def internal_model_correction(
    p: ControllerParameters, ref: tuple[float, float, float], om: float
) -> complex:
    """The factor on the v-path's residue at n w that makes y follow the *discrete* y_m there.

    At a root z_0 = exp(j n w T_s) of the internal model the loop forces the mode's input to
    zero: Y = V / (j n w + k) (the continuous residue ratio, kept by the ZOH). The controller's
    v = (k - a_m) y_m + b_m rt, and the FOH reference model gives y_m = H_d(z) rt, so
    Y = F Y_m with F = [(k - a_m) + b_m / H_d(z_0)] / (j n w + k): 1 for the continuous
    H = b_m / (s + a_m), but H_d differs from it by O((w T_s)^2), which leaves a small error at
    w (3.0e-10 m amplitude, 0.21 nm RMS, at 1100 Hz with the paper's gains). Scaling the
    residue by 1/F makes Y = Y_m exactly at every internal-model frequency (and y = r on the
    trajectory path).
    Only the v-path, which carries the reference, changes: the loop's stability does not.
    At DC (the integrator) F = 1 already: the FOH keeps the DC gain b_m / a_m.
    """
    phi, g0, g1 = ref
    z = complex(math.cos(om * p.sample_period_s), math.sin(om * p.sample_period_s))
    h_d = (g1 + g0 / z) / (1.0 - phi / z)
    k, am, bm = p.error_gain_per_s, p.reference_model_pole_rad_s, p.reference_model_gain_rad_s
    return (1j * om + k) / ((k - am) + bm / h_d)


def anti_windup_gain(
    phi: NDArray[np.float64], c: NDArray[np.float64], p: ControllerParameters
) -> NDArray[np.float64]:
    """Gain L of x+ = ... + L (sat(u*) - u*) that makes phi - L c Schur (Ackermann).

    While the command saturates, the controller states then evolve with the eigenvalues of
    phi - L c instead of the integrator and resonators on the unit circle: chosen as
    exp(p T_s) for the roots p of the filter denominator D(s), i.e. the UDE's estimator runs
    on the *applied* command, as eq. (8) reads with the saturated u. Inside the limits the
    correction is exactly zero and the controller is the one of eq. (9).
    """
    n = phi.shape[0]
    poles = np.exp(p.filter().denominator_roots() * p.sample_period_s)
    coeffs = np.real(np.poly(poles))
    obs = np.empty((n, n))
    row = c.astype(float).copy()
    for i in range(n):
        obs[i] = row
        row = row @ phi
    des = np.zeros((n, n))
    power = np.eye(n)
    for a_i in coeffs[::-1]:
        des += a_i * power
        power = power @ phi
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    return np.ascontiguousarray(des @ np.linalg.solve(obs, e_n))


class UDEController(LinearController):
    """Sample-by-sample stepper of :class:`DiscreteUDE` (the plain-Python loop the node runs).

    :class:`~ude_piezo_control.core.controller.LinearController` with the UDE's coefficients
    (:meth:`DiscreteUDE.realisation`); ``update(r_k, y_k)`` returns the saturated command
    u_k, the diagnostics of that sample (``reference_model``, ``tracking_error``,
    ``disturbance_estimate``, ``unsaturated_command``) are attributes afterwards.
    """

    def __init__(self, design: DiscreteUDE) -> None:
        self.design = design
        super().__init__(design.realisation())

    def retune(self, design: DiscreteUDE, keep: str = 'all') -> None:  # type: ignore[override]
        """Swap in a new design between samples.

        The state vector is kept when the order is unchanged (a change of gains is then
        applied without resetting the internal model); a different order keeps the integrator
        and resets the resonators. The reference model always keeps its state.
        """
        if design.params.sample_period_s != self.design.params.sample_period_s:
            raise ParameterError(
                'sample_period_s', design.params.sample_period_s, 'cannot change while running'
            )
        self.design = design
        super().retune(design.realisation(), keep)


@dataclass(frozen=True)
class ControllerWatchdog(ParameterSet):
    """The controller node's divergence watchdog and input-rate check (node ``ude_controller``).

    The default bound, 2 um (5 % of the 38 um travel), lies above the start-up transient of
    every shipped design on the default plant (largest |e_r|: 1.18 um, the tuned 1100 Hz design;
    the paper's 1100 Hz design undershoots to -0.76 um, |e_r| 0.97 um). It comes too late for a
    loop that goes unstable: with k x20 on the paper's 1100 Hz design |e_r| reaches 2 um ~26
    samples after the change, when the stage is already micrometres below its travel. The
    command's slew, ``command_slew_bound_v`` = 0.1 V a sample (2.2x the largest normal change,
    0.045 V), catches it 0-11 samples after the change: measured over 33 phases of the change,
    the stage then stays within -0.30 .. 2.00 um (the travel is 0 .. 38 um).
    """

    divergence_bound_m: float = param(
        2.0e-6,
        'Bound on the tracking error |e_r| = |reference - measurement|, m',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e-3,
    )
    divergence_time_s: float = param(
        5.0e-5,
        'Time |e_r| must stay beyond divergence_bound_m (counted in samples of '
        'sample_period_s, at least one) before the controller goes to safe_voltage_v and '
        'stays there until re-armed (~/rearm or a parameter change), s',
        minimum=0.0,
        maximum=10.0,
    )
    divergence_grace_s: float = param(
        0.01,
        'After the start and after a re-arm the watchdog arms once |e_r| is within '
        'divergence_bound_m, or after this time at the latest (a reference that starts away '
        'from the stage), s',
        minimum=0.0,
        maximum=10.0,
    )
    command_slew_bound_v: float = param(
        0.1,
        'Largest change of the command between two consecutive samples, V; beyond it the '
        'controller trips as for divergence (0: off). A loop gone unstable oscillates '
        'within samples, long before |e_r| reaches divergence_bound_m; normal commands of the '
        'shipped designs change by at most 0.045 V a sample (sines to 1450 Hz, triangles and '
        'multisines on the model path); with reference_path:=trajectory and references with '
        'corners (triangle, multisine) they reach 0.31 V: raise it to 0.5 V there',
        minimum=0.0,
        maximum=AMPLIFIER_INPUT_BOUND_V,
    )
    rearm_ramp_s: float = param(
        0.005,
        'After a re-arm the reference the controller tracks ramps linearly from the '
        'measurement (where the stage rests, e.g. offset by hysteresis) to the reference over '
        'this time, so that control comes back without a step, s (0: no ramp)',
        minimum=0.0,
        maximum=10.0,
    )
    sample_rate_tolerance: float = param(
        0.5,
        'Wall clock: relative mismatch between the measured arrival period of '
        'displacement and sample_period_s beyond which ~/fault reports it',
        minimum=0.01,
        maximum=100.0,
    )

    def __post_init__(self) -> None:
        self._validate_specs()


def _samples(time_s: float, sample_period_s: float) -> int:
    return max(1, math.ceil(time_s / sample_period_s - 1e-9))


class DivergenceMonitor:
    """Counts consecutive samples with |r - y| beyond a bound; trips after a time.

    :meth:`slew` is the second rule: a command that changes by more than
    ``command_slew_bound_v`` from one sample to the next.

    Armed (after construction and :meth:`reset`) at the first sample with |e_r| within
    ``divergence_bound_m``, or once ``grace_samples`` = max(1, ceil(divergence_grace_s / T_s))
    samples have gone by. Armed, ``update(r, y)`` returns True at the sample where e_r = r - y
    has been beyond the bound for ``samples_needed`` = max(1, ceil(divergence_time_s / T_s))
    consecutive samples: the trip comes no later than ``divergence_time_s`` after the first
    sample beyond the bound.
    """

    def __init__(self, watchdog: ControllerWatchdog, sample_period_s: float) -> None:
        self.configure(watchdog, sample_period_s)
        self.reset()

    def configure(self, watchdog: ControllerWatchdog, sample_period_s: float) -> None:
        """Take a new bound and times (the samples counted so far are kept)."""
        self.bound_m = watchdog.divergence_bound_m
        self.time_s = watchdog.divergence_time_s
        self.samples_needed = _samples(watchdog.divergence_time_s, sample_period_s)
        self.grace_samples = _samples(watchdog.divergence_grace_s, sample_period_s)
        self.slew_bound_v = watchdog.command_slew_bound_v

    def reset(self) -> None:
        """Disarm (see the class notes) and forget the samples counted so far."""
        self.count = 0
        self.armed = False
        self.unarmed_samples = 0
        self.previous_command_v: float | None = None
        self.slew_v = 0.0

    def slew(self, command_v: float) -> bool:
        """One command; True when it differs from the previous one by more than the slew
        bound (``slew_v`` holds the change). The first command after :meth:`reset` has none
        to differ from (after a re-arm the previous one was the safe voltage)."""
        prev, self.previous_command_v = self.previous_command_v, command_v
        if prev is None or self.slew_bound_v == 0.0:
            return False
        self.slew_v = command_v - prev
        return not -self.slew_bound_v <= self.slew_v <= self.slew_bound_v

    def update(self, reference_m: float, measurement_m: float) -> bool:
        """One sample; True when the watchdog trips (see the class notes)."""
        e = reference_m - measurement_m
        b = self.bound_m
        beyond = e > b or e < -b
        if not self.armed:
            self.unarmed_samples += 1
            if beyond and self.unarmed_samples <= self.grace_samples:
                return False
            self.armed = True
        if beyond:
            self.count += 1
            return self.count >= self.samples_needed
        self.count = 0
        return False
