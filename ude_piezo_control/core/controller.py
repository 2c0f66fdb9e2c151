"""The controller contract: one discrete linear controller with a reference model, any design.

Every controller of the package (the UDE of eq. 9/10 in its designs, PID and PI, the PI of the
inverse-PI baseline) is, per sample k, the same difference equations with different
coefficients — a :class:`LinearRealisation` that its parameter set builds:

    rt_k  = p_0 r_k + p_1 r_k-1 + q_1 rt_k-1                         (reference pre-filter)
    y_m,k = phi_m y_m,k-1 + gamma_0 rt_k-1 + gamma_1 rt_k            (FOH of eq. 2)
    v_k   = v_ym y_m,k + v_r rt_k
    u*_k  = C x_k + d_y y_k + d_v v_k [+ f_k + c_ym y_m,k + c_rt rt_k],  u_k = sat(u*_k)
    x_k+1 = Phi x_k + Gamma_y y_k + Gamma_v v_k + L (u_k - u*_k)       (anti-windup)
    e_k   = y_m,k - y_k
    u_d^_k = h_m y_m,k + h_r rt_k + h_e e_k + h_y y_k + h_u u*_k       (the UDE's estimate)

with f_k an optional feedforward (volts; zero unless a design has one), and c_ym, c_rt
nonzero only for a feedforward that replaces the design's own model feedforward.
The pre-filter is (p_0, p_1, q_1) = (1, 0, 0), rt = r, unless a design follows the trajectory
itself: then it is the exact inverse of the discretised reference model, (1, -phi_m, -gamma_0)
/ gamma_1, so y_m,k = r_k (a two-degree-of-freedom reference path: the reference model's lag
no longer stands between r and y; :mod:`ude_piezo_control.core.ude`, ``reference_path``).
The UDE has v_ym = k - a_m, v_r = b_m and (h_m, h_r, h_e, h_y, h_u) = (-a_m, b_m, k, a, -b)
(:mod:`ude_piezo_control.core.ude`); an error-feedback PID has v = r (v_ym = 0, v_r = 1) and
no estimate (:mod:`ude_piezo_control.baselines.pid`). Baselines have no reference model of
their own: their y_m is the paper's (a_m = b_m = 50000 pi), so every controller's e_m is
measured against one target; e_r = r - y is the same for all.

These equations are written twice, and only twice: in :class:`LinearController` (the
plain-Python stepper the controller node runs) and in the compiled loop
(:func:`ude_piezo_control.core.kernel.run_loop`), with the same operations in the same order so
that the two give the same numbers (the graph tests check it sample for sample). A controller
type adds a parameter set with a ``realisation()`` method, nothing else; the loop, the node
and the analysis run it unchanged.

The contract, in the spirit of ros2_control's ``update(time, period)``: a controller is built
from a frozen parameter set that carries its sample period; ``update(r, y) -> u`` once per
sample; ``reset()``; the last sample's diagnostics (``reference_model``, ``tracking_error``,
``disturbance_estimate``, ``unsaturated_command``) as attributes; ``fault()`` says why the last
command cannot be trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError
from .params import param
from .plant import AMPLIFIER_INPUT_BOUND_V

FloatArray = NDArray[np.float64]

#: A command u* or a controller state beyond this (volts; 4 decades beyond any amplifier
#: input) has exploded.
EXPLODING_V = 1.0e6


def reference_model_inverse(ref: tuple[float, float, float]) -> tuple[float, float, float]:
    """(p_0, p_1, q_1) of the pre-filter that makes the FOH reference model's output y_m = r.

    From y_m,k = phi y_m,k-1 + g_0 rt_k-1 + g_1 rt_k with y_m,k-1 = r_k-1: rt_k = (r_k -
    phi r_k-1 - g_0 rt_k-1) / g_1, a causal filter with its pole at -g_0 / g_1 (ParameterError
    when that is not well inside the unit circle: the model is then nearly a pure hold).
    """
    phi, g0, g1 = ref
    if not g1 > 0.0 or not abs(g0 / g1) <= PREFILTER_POLE_MAX:
        raise ParameterError(
            'reference_path',
            'trajectory',
            f'the reference model cannot be inverted here: its inverse has a pole at '
            f'{-g0 / g1 if g1 else float("inf"):.3g} (|pole| must be <= {PREFILTER_POLE_MAX}; '
            'raise reference_model_pole_rad_s)',
        )
    return 1.0 / g1, -phi / g1, -g0 / g1


#: Largest |pole| of the reference-model inverse accepted (it rings at Nyquist near 1).
PREFILTER_POLE_MAX = 0.9


def reference_model_hold(
    pole_rad_s: float, gain_rad_s: float, ts: float
) -> tuple[float, float, float]:
    """(phi_m, gamma_0, gamma_1) of eq. (2) discretised with a first-order hold.

    Exact for r linear between samples: y_m,k = phi_m y_m,k-1 + gamma_0 r_k-1 + gamma_1 r_k.
    """
    phi = math.exp(-pole_rad_s * ts)
    i0 = (1.0 - phi) / pole_rad_s
    i1 = i0 - (1.0 - phi * (1.0 + pole_rad_s * ts)) / (pole_rad_s * pole_rad_s * ts)
    return phi, gain_rad_s * (i0 - i1), gain_rad_s * i1


def sample_period(description: str) -> Any:
    """The read-only ``sample_period_s`` field of a controller (seconds, at most 10 ms)."""
    return param(
        1.0e-5, description, minimum=0.0, exclusive_minimum=True, maximum=1.0e-2, read_only=True
    )


def command_limit(side: str, default: float) -> Any:
    """The field of a command limit ``voltage_<side>_v`` (side ``min`` or ``max``), volts."""
    word, rel = ('Lower', '>=') if side == 'min' else ('Upper', '<=')
    return param(
        default,
        f'{word} limit of the command in volts ({rel} input_voltage_{side}_v)',
        minimum=-AMPLIFIER_INPUT_BOUND_V,
        maximum=AMPLIFIER_INPUT_BOUND_V,
    )


def amplifier_limit(side: str, default: float) -> Any:
    """The field of the amplifier's input limit ``input_voltage_<side>_v``, volts (read-only)."""
    word = 'Lower' if side == 'min' else 'Upper'
    return param(
        default,
        f"{word} input limit of the amplifier in volts (hardware, the plant's value: "
        'give it in the /** section of the YAML)',
        minimum=-AMPLIFIER_INPUT_BOUND_V,
        maximum=AMPLIFIER_INPUT_BOUND_V,
        read_only=True,
    )


def check_command_limits(params: Any) -> None:
    """The command limits of a controller's parameter set within the amplifier's (ParameterError).

    ``voltage_min_v < voltage_max_v``, ``input_voltage_min_v < input_voltage_max_v`` and the
    first pair within the second: ``voltage`` never carries a command no real amplifier would
    accept.
    """
    p = params
    if p.voltage_min_v >= p.voltage_max_v:
        raise ParameterError(
            'voltage_min_v', p.voltage_min_v, f'must be < voltage_max_v = {p.voltage_max_v}'
        )
    if p.input_voltage_min_v >= p.input_voltage_max_v:
        raise ParameterError(
            'input_voltage_min_v',
            p.input_voltage_min_v,
            f'must be < input_voltage_max_v = {p.input_voltage_max_v}',
        )
    if p.voltage_min_v < p.input_voltage_min_v:
        raise ParameterError(
            'voltage_min_v',
            p.voltage_min_v,
            f"must be >= the amplifier's input_voltage_min_v = {p.input_voltage_min_v}",
        )
    if p.voltage_max_v > p.input_voltage_max_v:
        raise ParameterError(
            'voltage_max_v',
            p.voltage_max_v,
            f"must be <= the amplifier's input_voltage_max_v = {p.input_voltage_max_v}",
        )


@dataclass(frozen=True)
class LinearRealisation:
    """Coefficients of the module's difference equations (SI units; commands in volts)."""

    sample_period_s: float
    phi: FloatArray
    gamma_y: FloatArray
    gamma_v: FloatArray
    c: FloatArray
    gamma_aw: FloatArray
    d_y: float
    d_v: float
    v_ym: float
    v_r: float
    ref_phi: float
    ref_gamma0: float
    ref_gamma1: float
    voltage_min_v: float
    voltage_max_v: float
    #: (h_m, h_r, h_e, h_y, h_u) of the disturbance estimate; zeros: the design has none.
    estimate: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    #: Samples ahead of r_k that the feedforward f_k reads (0: no feedforward).
    feedforward_lookahead_samples: int = 0
    #: (p_0, p_1, q_1) of the reference pre-filter rt_k = p_0 r_k + p_1 r_k-1 + q_1 rt_k-1
    #: that feeds the reference model; (1, 0, 0): none, rt = r.
    prefilter: tuple[float, float, float] = (1.0, 0.0, 0.0)
    #: (c_ym, c_rt): with a feedforward the command is u* + f_k + c_ym y_m,k + c_rt rt_k, the
    #: feedforward taking the place of the design's own model feedforward (the UDE's
    #: harmonic suppression, :mod:`~ude_piezo_control.core.suppression`); (0, 0): f_k alone.
    feedforward_model: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        m = self.c.size
        shapes = (self.gamma_y.size, self.gamma_v.size, self.gamma_aw.size)
        if self.phi.shape != (m, m) or shapes != (m, m, m):
            raise ParameterError(
                'realisation', self.phi.shape, f'inconsistent sizes for {m} states'
            )
        if not self.voltage_min_v < self.voltage_max_v:
            raise ParameterError('voltage_min_v', self.voltage_min_v, 'must be < voltage_max_v')

    @property
    def order(self) -> int:
        """Number of controller states (y_m not counted)."""
        return int(self.c.size)


@runtime_checkable
class Controller(Protocol):
    """What the loop, the node and the analysis need of a controller."""

    sample_period_s: float
    reference_model: float
    tracking_error: float
    disturbance_estimate: float
    unsaturated_command: float

    def update(
        self, reference_m: float, measurement_m: float, feedforward_v: float = 0.0
    ) -> float:
        """One sample: r_k, y_k (and f_k) in, the saturated command u_k out."""

    def reset(self, reference_m: float = 0.0) -> None:
        """States to zero, the reference model at rest at ``reference_m``."""

    def fault(self) -> str | None:
        """Why the last command or the states cannot be trusted, or None."""


@dataclass
class LinearController:
    """Sample-by-sample stepper of a :class:`LinearRealisation` (the module's equations)."""

    realisation: LinearRealisation
    reference_model: float = field(init=False, default=0.0)
    tracking_error: float = field(init=False, default=0.0)
    disturbance_estimate: float = field(init=False, default=0.0)
    unsaturated_command: float = field(init=False, default=0.0)
    _x: tuple[float, ...] = field(init=False, repr=False)
    _ym: float = field(init=False, repr=False, default=0.0)
    _r_prev: float = field(init=False, repr=False, default=0.0)
    _rt_prev: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        self._load(self.realisation)
        self.reset()

    def _load(self, z: LinearRealisation) -> None:
        def floats(a: FloatArray) -> FloatArray:
            return np.ascontiguousarray(np.ravel(np.asarray(a, dtype=np.float64)))

        self._coefficients = (
            floats(z.phi),
            floats(z.gamma_y),
            floats(z.gamma_v),
            floats(z.c),
            floats(z.gamma_aw),
            float(z.d_y),
            float(z.d_v),
            float(z.ref_phi),
            float(z.ref_gamma0),
            float(z.ref_gamma1),
            *(float(x) for x in z.prefilter),
            float(z.v_ym),
            float(z.v_r),
            float(z.voltage_min_v),
            float(z.voltage_max_v),
            *(float(x) for x in z.feedforward_model),
        )
        # The model term acts only while the caller's feedforward replaces it (``update``'s
        # ``model``); the same coefficients without it otherwise.
        self._has_model = any(x != 0.0 for x in z.feedforward_model)
        self._plain = self._coefficients[:-2] + (0.0, 0.0)
        self._estimate = tuple(float(h) for h in z.estimate)
        # Load (or compile) the compiled step now, not at the first sample of a live loop;
        # pure functions: nothing of the state changes.
        from .kernel import controller_step, estimate

        self._step, self._estimate_fn = controller_step, estimate  # held: no import per sample
        controller_step((0.0,) * z.order, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, self._coefficients)
        estimate(0.0, 0.0, 0.0, 0.0, 0.0, self._estimate)
        self.sample_period_s = z.sample_period_s

    @property
    def order(self) -> int:
        return self.realisation.order

    def reset(self, reference_m: float = 0.0) -> None:
        """Zero the controller states; the reference model at rest at ``reference_m``.

        ``reference_m`` = 0 (the default) is the start from rest; a restart with the stage
        elsewhere starts the reference model where the stage is (the previous reference is
        taken as that value too), so that the first sample sees no jump of y_m.
        """
        self._x = (0.0,) * self.realisation.order
        self._ym = reference_m
        self._r_prev = reference_m
        self._rt_prev = reference_m
        self.reference_model = 0.0
        self.tracking_error = 0.0
        self.disturbance_estimate = 0.0
        self.unsaturated_command = 0.0

    def retune(self, realisation: LinearRealisation, keep: str = 'all') -> None:
        """Swap in new coefficients between samples; the reference model keeps its state.

        ``keep``: ``'all'`` keeps the state vector (same order), ``'first'`` keeps only the
        first state (the integrator every UDE design has) and zeros the others, ``'none'``
        zeros them all.
        """
        if realisation.sample_period_s != self.realisation.sample_period_s:
            raise ParameterError(
                'sample_period_s', realisation.sample_period_s, 'cannot change while running'
            )
        x = self._x
        same = realisation.order == self.realisation.order
        self.realisation = realisation
        self._load(realisation)
        if keep == 'all' and same:
            self._x = x
        elif keep in ('all', 'first') and x and realisation.order:
            self._x = (x[0],) + (0.0,) * (realisation.order - 1)
        else:
            self._x = (0.0,) * realisation.order

    @property
    def state(self) -> tuple[float, ...]:
        """Controller states followed by the last y_m (for boundedness checks)."""
        return tuple(self._x) + (self._ym,)

    def fault(self) -> str | None:
        """Why the last sample's command or states cannot be trusted, or None.

        The unsaturated command u* or a controller state that is not finite or beyond
        ``EXPLODING_V``: the loop has blown up. Cheap enough for every sample.
        """
        u = self.unsaturated_command
        x = self._x
        if (
            -EXPLODING_V < u < EXPLODING_V
            and math.isfinite(sum(x))
            and (not x or (max(x) < EXPLODING_V and min(x) > -EXPLODING_V))
        ):
            return None
        if not math.isfinite(u):
            return f'the command u* = {u!r} V is not finite'
        if not -EXPLODING_V < u < EXPLODING_V:
            return f'the command u* = {u:.3g} V is beyond +-{EXPLODING_V:g} V (exploding)'
        for i, v in enumerate(x):
            if not math.isfinite(v):
                return f'controller state x[{i}] = {v!r} is not finite'
            if not -EXPLODING_V < v < EXPLODING_V:
                return (
                    f'controller state x[{i}] = {v:.3g} V is beyond +-{EXPLODING_V:g} V '
                    '(exploding)'
                )
        return 'the controller states do not sum to a finite value'

    def _scaled(self, model: float) -> tuple[Any, ...]:
        if model == 1.0:
            return self._coefficients
        if model == 0.0:
            return self._plain
        c = self._coefficients
        return c[:-2] + (model * float(c[-2]), model * float(c[-1]))  # type: ignore[arg-type]

    def update(
        self,
        reference_m: float,
        measurement_m: float,
        feedforward_v: float = 0.0,
        model: float = 0.0,
    ) -> float:
        """One sample: read r_k, y_k (and f_k), return u_k (volts); the module's equations.

        ``model``: how much of the realisation's model term c_ym y_m + c_rt rt is added with
        f_k this sample (1 or True: f_k takes the place of the design's model feedforward; 0 or
        False: f_k alone; in between while a feedforward fades out).

        The sample is :func:`~ude_piezo_control.core.kernel.controller_step` and
        :func:`~ude_piezo_control.core.kernel.estimate`, the compiled loop's own functions.
        """
        r, y = float(reference_m), float(measurement_m)
        cmd, u, ym, e, rt, self._x = self._step(
            self._x,
            self._ym,
            self._r_prev,
            self._rt_prev,
            r,
            y,
            float(feedforward_v),
            (model != 0.0 and self._has_model) or feedforward_v != 0.0,
            self._scaled(float(model)),
        )
        dhat = self._estimate_fn(ym, rt, e, y, u, self._estimate)
        self._ym = ym
        self._r_prev = r
        self._rt_prev = rt
        self.reference_model = ym
        self.tracking_error = e
        self.unsaturated_command = u
        self.disturbance_estimate = dhat
        return float(cmd)
