"""Offline closed loop: the truth that the ROS graph must reproduce sample for sample.

One sample k (DESIGN.md 5): the sensor reads y_k, the reference gives r_k = y_r(k T_s), the
controller computes u_k, and the plant takes u_k into its DAC queue and advances to k + 1.

:class:`ClosedLoop` advances the loop chunk by chunk, carrying its whole state, so a run of any
length can be computed in bounded memory (``ude-piezo simulate`` does, see
:mod:`ude_piezo_control.analysis.streaming`); :func:`simulate` runs it into full traces. Either
way the loop is computed in chunks of :data:`CHUNK` samples (the reference is evaluated chunk by
chunk, so it must be a function of t sample by sample, as every
:mod:`~ude_piezo_control.core.reference` is), and the chunking changes no result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Literal

import numpy as np
from numpy.typing import NDArray

from .controller import LinearController, LinearRealisation
from .controllers import feedforward_source
from .errors import ParameterError
from .plant import NoiseSource, Plant, PlantModel, PlantParameters
from .reference import Reference, sample_into
from .ude import ControllerParameters, DiscreteUDE, UDEController

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']
ReferenceLike = Reference | Callable[[FloatArray], FloatArray]
#: A controller for the loop: a UDE parameter set or design, any parameter set with a
#: ``realisation()`` (the baselines' :class:`~ude_piezo_control.baselines.pid.PIDParameters`),
#: or the realisation itself.
ControllerLike = ControllerParameters | DiscreteUDE | LinearRealisation | Any

#: Samples per kernel call. A call costs about 30 us besides its samples (numba types every
#: argument, the coefficient tuples element by element), 0.15 ms per 1e5 samples at 16384 a
#: call: 317x real time against 333x at 65536 (``simulate()``, best of 15, side by side); a
#: chunk still returns within milliseconds, so Ctrl-C and the streaming blocks stay prompt.
CHUNK = 65536
#: Arrays of ``steps`` float64 values that :func:`simulate` holds (eight signals).
TRACE_ARRAYS = 8


@dataclass(frozen=True)
class SimulationResult:
    """Every signal of a run, one element per sample k = 0 .. steps - 1 (SI units)."""

    sample_period_s: float
    reference_m: FloatArray
    measurement_m: FloatArray
    position_m: FloatArray
    command_v: FloatArray
    unsaturated_command_v: FloatArray
    reference_model_m: FloatArray
    tracking_error_m: FloatArray
    disturbance_estimate: FloatArray
    controller_state_max: FloatArray

    @property
    def steps(self) -> int:
        """Number of samples."""
        return int(self.reference_m.size)

    @property
    def time_s(self) -> FloatArray:
        """Sample times t_k = k T_s."""
        return np.arange(self.steps, dtype=np.float64) * self.sample_period_s


def signal_buffers(steps: int, sample_period_s: float, full: bool = True) -> SimulationResult:
    """Empty output arrays of ``steps`` samples for :meth:`ClosedLoop.advance`.

    ``full`` False: ``position_m``, ``unsaturated_command_v`` and ``disturbance_estimate`` are
    empty (not computed); the reference, measurement, command, y_m and e are.
    """
    # One block for all: numpy asks for huge pages for large allocations, so the first touch of
    # fresh output memory costs a few page faults instead of one per 4 kB (6x faster here).
    block = np.empty((TRACE_ARRAYS if full else 5, steps))
    r, y, u, ym, e = block[:5]
    yt, ur, dh = block[5:] if full else (np.empty(0), np.empty(0), np.empty(0))
    return SimulationResult(sample_period_s, r, y, yt, u, ur, ym, e, dh, np.zeros(0))


def realise(controller: ControllerLike) -> tuple[LinearRealisation, DiscreteUDE | None]:
    """The controller's :class:`LinearRealisation` (and its UDE design, if it is a UDE)."""
    if isinstance(controller, ControllerParameters):
        controller = controller.discretise()
    if isinstance(controller, DiscreteUDE):
        return controller.realisation(), controller
    if isinstance(controller, LinearRealisation):
        return controller, None
    make = getattr(controller, 'realisation', None)
    if make is None:
        raise ParameterError(
            'controller', type(controller).__name__, 'is not a controller of the contract'
        )
    z = make()
    if not isinstance(z, LinearRealisation):
        raise ParameterError('controller', type(controller).__name__, 'realisation() is not one')
    return z, None


def _as_models(
    plant: PlantParameters | PlantModel, controller: ControllerLike
) -> tuple[PlantModel, LinearRealisation, DiscreteUDE | None]:
    pm = plant.model() if isinstance(plant, PlantParameters) else plant
    z, cd = realise(controller)
    ts_p, ts_c = pm.sample_period_s, z.sample_period_s
    if not math.isclose(ts_p, ts_c, rel_tol=1e-12, abs_tol=0.0):
        raise ParameterError(
            'sample_period_s',
            ts_c,
            f'controller and plant must share one sample period (plant: {ts_p})',
        )
    return pm, z, cd


def step_count(duration_s: float, sample_period_s: float) -> int:
    """Samples in ``duration_s`` (rounded to the nearest whole sample, at least 1)."""
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ParameterError('duration_s', duration_s, 'must be > 0')
    return max(1, int(round(duration_s / sample_period_s)))


def run_steps(duration_s: float | None, steps: int | None, sample_period_s: float) -> int:
    """The samples of a run given as ``duration_s`` or as ``steps`` (ParameterError if neither,
    or fewer than one)."""
    if steps is None:
        if duration_s is None:
            raise ParameterError('duration_s', None, 'give duration_s or steps')
        steps = step_count(duration_s, sample_period_s)
    if steps < 1:
        raise ParameterError('steps', steps, 'must be >= 1')
    return int(steps)


def _floats(x: FloatArray | tuple[float, ...] | list[float]) -> tuple[float, ...]:
    # tolist: the same Python floats as float() of each element, without a generator
    return tuple(np.ravel(np.asarray(x, dtype=np.float64)).tolist())


class ClosedLoop:
    """The closed loop from rest, advanced chunk by chunk; each chunk continues exactly.

    Parameters
    ----------
    plant, controller
        Parameter sets or already discretised models (same sample period); the controller
        any of the contract (:mod:`~ude_piezo_control.core.controller`).
    reference
        y_r(t), evaluated at t_k = k T_s for the samples of each chunk.
    engine
        ``'compiled'`` (numba kernel) or ``'python'`` (the reference steppers the nodes use).
    """

    def __init__(
        self,
        plant: PlantParameters | PlantModel,
        controller: ControllerLike,
        reference: ReferenceLike,
        *,
        engine: Engine = 'compiled',
    ) -> None:
        if engine not in ('compiled', 'python'):
            raise ParameterError('engine', engine, "must be 'compiled' or 'python'")
        pm, z, cd = _as_models(plant, controller)
        #: The controller's own feedforward (``inverse-pi+pi``): f_k from the reference
        #: ``lookahead_samples`` ahead, computed chunk by chunk (None: none).
        self.feedforward = feedforward_source(controller)
        #: The UDE's harmonic suppression (:mod:`~ude_piezo_control.core.suppression`): its
        #: blocks are run and learned from here (None: off).
        self.suppression = None if cd is None else cd.params.suppression(reference)
        #: The realisation's model-feedforward term acts: only while the suppression's
        #: feedforward takes its place (a bare realisation carrying it runs without it).
        self.model_feedforward = (
            self.suppression is not None and self.suppression.reference is not None
        )
        self.plant_model = pm
        self.realisation = z
        #: The UDE design (None for other controllers).
        self.design = cd
        self.reference = reference
        self.engine: Engine = engine
        self.sample_period_s = pm.sample_period_s
        #: Samples computed so far (the next sample's index k).
        self.step_index = 0
        self.state_max = np.zeros(z.order + 1)
        if engine == 'python':
            self._plant = Plant(pm)
            self._ctrl = UDEController(cd) if cd is not None else LinearController(z)
            return
        hp = pm.hysteresis
        nop = hp.operators
        placeholder = (0.0,) if nop == 0 else ()
        self._noise = NoiseSource(pm.noise_std_m, pm.noise_seed)
        plant_params = (
            _floats(pm.phi),
            _floats(pm.gamma),
            _floats(hp.thresholds_v) + placeholder,
            _floats(hp.weights_m_per_v) + placeholder,
            nop,
            hp.linear_gain_m_per_v,
            hp.rate_coefficient_s,
            pm.amplifier_gain,
            pm.voltage_min_v,
            pm.voltage_max_v,
            pm.sample_period_s,
        )
        controller_coefficients = (
            _floats(z.phi),
            _floats(z.gamma_y),
            _floats(z.gamma_v),
            _floats(z.c),
            _floats(z.gamma_aw),
            z.d_y,
            z.d_v,
            z.ref_phi,
            z.ref_gamma0,
            z.ref_gamma1,
            *z.prefilter,
            z.v_ym,
            z.v_r,
            z.voltage_min_v,
            z.voltage_max_v,
            *z.feedforward_model,
        )
        if not self.model_feedforward:  # the feedforward that would replace it is not there
            controller_coefficients = controller_coefficients[:-2] + (0.0, 0.0)
        self._params = (
            plant_params,
            _floats(pm.c),
            pm.resolution_m,
            (0.0,) * pm.delay_samples,  # the shape of the DAC queue's tuple (empty: none)
            controller_coefficients,
            tuple(float(h) for h in z.estimate),
        )
        self._state = (
            np.zeros(pm.order),
            np.zeros(nop),
            np.zeros(1),
            np.zeros(2, dtype=np.int64),
            np.zeros(pm.delay_samples),
            np.zeros(z.order),
            np.zeros(3),
            self.state_max,
        )

    def advance(
        self,
        out: SimulationResult,
        start: int = 0,
        stop: int | None = None,
        disturbance: FloatArray | None = None,
        feedforward: FloatArray | None = None,
    ) -> None:
        """Compute the next ``stop - start`` samples into ``out``'s arrays at [start, stop).

        ``out`` comes from :func:`signal_buffers` (or is any result of that shape); its empty
        arrays are not written. ``disturbance``: the additive input of the linear stage for
        these samples (None: zero); ``feedforward``: the controller's f_k for these samples,
        volts (None: zero).
        """
        stop = out.reference_m.size if stop is None else stop
        n = stop - start
        if n <= 0:
            return
        k0 = self.step_index
        ts = self.sample_period_s
        r = out.reference_m[start:stop]
        sample_into(self.reference, k0, ts, r)  # r_k = y_r(k T_s), straight into the output
        dist = np.zeros(0) if disturbance is None else np.ascontiguousarray(disturbance, float)
        if dist.size not in (0, n):
            raise ParameterError('disturbance', f'{dist.size} samples', f'needs {n} samples')
        ff = np.zeros(0) if feedforward is None else np.ascontiguousarray(feedforward, float)
        if ff.size not in (0, n):
            raise ParameterError('feedforward', f'{ff.size} samples', f'needs {n} samples')
        if self.feedforward is not None:
            src = self.feedforward
            x = self.reference(
                np.arange(k0 + src.lookahead_samples, k0 + src.lookahead_samples + n) * ts
            )
            x = np.ascontiguousarray(x, dtype=np.float64)
            if self.engine == 'compiled':
                own = src.run(x)
            else:  # sample by sample, as the controller node computes it
                own = np.array([src.step(v) for v in x.tolist()], dtype=np.float64)
            ff = own if ff.size == 0 else ff + own

        sup = self.suppression
        if sup is None:
            self._segment(out, start, stop, r, dist, ff)
            self.step_index = k0 + n
            return
        # The suppression's blocks: a segment ends at a block boundary (or at stop), and the
        # block's errors reach the learning before the next block's command is made.
        a = start
        while a < stop:
            k = k0 + a - start
            kb = k - k % sup.block
            b = min(stop, a + kb + sup.block - k)
            i, j = a - start, b - start
            f = sup.values(kb)[k - kb : k - kb + j - i]
            self._segment(
                out,
                a,
                b,
                r[i:j],
                dist[i:j] if dist.size else dist,
                f if ff.size == 0 else ff[i:j] + f,
            )
            sup.observe_block(k, r[i:j], out.measurement_m[a:b])
            a = b
        self.step_index = k0 + n

    def _segment(
        self,
        out: SimulationResult,
        start: int,
        stop: int,
        r: FloatArray,
        dist: FloatArray,
        ff: FloatArray,
    ) -> None:
        """Run the engine over samples [start, stop) of ``out`` (``r``: those samples')."""

        def part(x: FloatArray) -> FloatArray:
            return x[start:stop] if x.size else x

        outs = (
            out.measurement_m[start:stop],
            out.command_v[start:stop],
            out.reference_model_m[start:stop],
            out.tracking_error_m[start:stop],
            part(out.position_m),
            part(out.disturbance_estimate),
            part(out.unsaturated_command_v),
        )
        if self.engine == 'compiled':
            n = stop - start
            noise = self._noise.take(n) if self._noise.std != 0.0 else np.zeros(0)
            _run_compiled(self, r, noise, dist, ff, outs)
        else:
            _run_python(self, r, dist, ff, outs)

    @property
    def controller_state_max(self) -> FloatArray:
        """max |state| so far of the controller states and of y_m (a copy)."""
        return self.state_max.copy()


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation now (Linux ``MemAvailable``), None if unknown."""
    try:  # one search, not a dict of the ~50 lines: simulate() asks on every call
        with open('/proc/meminfo', 'rb') as f:
            text = f.read()
        start = text.index(b'MemAvailable:') + len(b'MemAvailable:')
        return int(text[start : text.index(b'kB', start)]) * 1024
    except (OSError, ValueError):
        return None


def _trace_memory_check(steps: int) -> None:
    """Refuse full traces that would not fit in the memory available now."""
    need = steps * TRACE_ARRAYS * 8
    avail = available_memory_bytes()
    if avail is not None and need > avail:
        raise ParameterError(
            'steps',
            steps,
            f'full traces need {need / 1e9:.3g} GB of memory ({TRACE_ARRAYS} signals x 8 bytes '
            f'x {steps} samples), {avail / 1e9:.3g} GB available; compute the metrics streaming '
            '(ude-piezo simulate) or run fewer samples',
        )


def simulate(
    plant: PlantParameters | PlantModel,
    controller: ControllerLike,
    reference: ReferenceLike,
    duration_s: float | None = None,
    *,
    steps: int | None = None,
    engine: Engine = 'compiled',
    disturbance: FloatArray | None = None,
    feedforward: FloatArray | None = None,
) -> SimulationResult:
    """Run the closed loop from rest for ``duration_s`` (or ``steps`` samples).

    Parameters
    ----------
    plant, controller
        Parameter sets or already discretised models (same sample period).
    reference
        y_r(t), evaluated at t_k = k T_s (chunk by chunk: a function of t sample by sample).
    engine
        ``'compiled'`` (numba kernel) or ``'python'`` (the reference steppers the nodes use).
    disturbance
        Optional additive input of the linear stage, one value per sample.
    feedforward
        Optional f_k of the controller (volts), one value per sample.

    Raises
    ------
    ParameterError
        Also when the full traces would not fit in the memory available (with the estimate).
    """
    loop = ClosedLoop(plant, controller, reference, engine=engine)
    ts = loop.sample_period_s
    steps = run_steps(duration_s, steps, ts)
    extra = {}
    for name, x in (('disturbance', disturbance), ('feedforward', feedforward)):
        a = np.zeros(0) if x is None else np.ascontiguousarray(x, float)
        if a.size not in (0, steps):
            raise ParameterError(name, f'{a.size} samples', f'needs {steps} samples')
        extra[name] = a
    _trace_memory_check(steps)
    out = signal_buffers(steps, ts)
    for start in range(0, steps, CHUNK):
        stop = min(steps, start + CHUNK)
        loop.advance(
            out,
            start,
            stop,
            **{k: a[start:stop] if a.size else None for k, a in extra.items()},
        )
    return SimulationResult(
        ts,
        out.reference_m,
        out.measurement_m,
        out.position_m,
        out.command_v,
        out.unsaturated_command_v,
        out.reference_model_m,
        out.tracking_error_m,
        out.disturbance_estimate,
        loop.controller_state_max,
    )


def _run_python(
    loop: ClosedLoop,
    r: FloatArray,
    dist: FloatArray,
    ff: FloatArray,
    outs: tuple[FloatArray, ...],
) -> None:
    plant, ctrl, smax = loop._plant, loop._ctrl, loop.state_max
    y_o, u_o, ym_o, e_o, yt_o, d_o, ur_o = outs
    full = yt_o.size > 0
    for s in range(r.size):
        y = plant.measurement
        if full:
            yt_o[s] = plant.position_m
        u = ctrl.update(float(r[s]), y, float(ff[s]) if ff.size else 0.0, loop.model_feedforward)
        y_o[s] = y
        u_o[s] = u
        ym_o[s] = ctrl.reference_model
        e_o[s] = ctrl.tracking_error
        if full:
            ur_o[s] = ctrl.unsaturated_command
            d_o[s] = ctrl.disturbance_estimate
        np.maximum(smax, np.abs(ctrl.state), out=smax)
        plant.step(u, float(dist[s]) if dist.size else 0.0)


def _run_compiled(
    loop: ClosedLoop,
    r: FloatArray,
    noise: FloatArray,
    dist: FloatArray,
    ff: FloatArray,
    outs: tuple[FloatArray, ...],
) -> None:
    from .kernel import run_loop

    run_loop(r, noise, dist, ff, *loop._params, *loop._state, *outs)
