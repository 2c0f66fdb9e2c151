"""Simulated PI P-753 stage: amplifier, rate-dependent PI hysteresis, resonance, sensor.

Signal chain of one sample (timing convention of DESIGN.md section 5)::

    u_k --(DAC, d samples late)--> sat(u) --(gain G)--> v --(PI, eq. 32)--> h
        --(resonance wn^2/(s^2 + 2 zeta wn s + wn^2), ZOH)--> y --(quantiser q, noise)--> y_meas

At sample k the sensor value y_k is read, the controller computes u_k, and the DAC holds u_k over
[k + d, k + d + 1) (d = ``input_delay_samples``, 1 for the real-time system: one sample of
computation delay). The amplifier saturates its *input* to [input_voltage_min_v,
input_voltage_max_v]; these limits belong to the hardware and apply whatever the controller does.

Default parameters (an assumption: the paper gives no plant numbers) follow DESIGN.md section 5:
fn = 2900 Hz, zeta = 0.15, ten play operators with thresholds 3 (i - 1) V and weights
0.0655 * 0.7^(i-1) um/V on the piezo voltage (= 0.3 (i - 1) V and 0.655 * 0.7^(i-1) um/V
referred to the amplifier input), a0 = 0.1311 um/V, beta = 1.5e-5 s, amplifier gain 10, sensor
resolution 1.2 nm (one LSB of a 16-bit +-10 V ADC over 38 um).

Bounds (assumptions about the stage, enforced at start and at run time)
----------------------------------------------------------------------
Every value must describe a piezo nanopositioning stage: amplifier gain 0.1 .. 1000 V/V (E-505:
10); amplifier input limits within +-100 V (E-505: -2 .. 12 V); resonance 10 Hz .. 1 MHz
(P-753: 2.9 kHz); play-operator thresholds 0 .. 1000 V of piezo voltage; weights and linear
term at most 10 um/V (here 0.07 and 0.13 um/V); rate coefficient at most 10 ms (here 15 us);
sensor resolution 0 (none) or 1 fm .. 1 um; sensor noise at most 1 um standard deviation
(below the 38 um travel by far: a noisier sensor measures nothing). Outside these the model is
either not a stage or overflows (``sensor_noise_std_m = 1e308``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError
from .hysteresis import HysteresisParameters
from .params import ParameterSet, param

_N_OPERATORS = 10
DEFAULT_THRESHOLDS_V = tuple(3.0 * i for i in range(_N_OPERATORS))
DEFAULT_WEIGHTS_M_PER_V = tuple(0.0655e-6 * 0.7**i for i in range(_N_OPERATORS))

#: Noise is drawn in blocks of this many samples, identically by every stepper and kernel.
NOISE_BLOCK = 4096
#: Largest magnitude of an amplifier input limit, V (module notes: Bounds).
AMPLIFIER_INPUT_BOUND_V = 100.0
#: Smallest nonzero sensor resolution, m: a finer step makes y / step overflow.
MIN_RESOLUTION_M = 1.0e-15


@dataclass(frozen=True)
class PlantParameters(ParameterSet):
    """Parameters of the simulated P-753 stage (node ``piezo_plant``)."""

    sample_period_s: float = param(
        1.0e-5,
        'Sample period of the sensor and DAC in seconds',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e-2,
        read_only=True,
    )
    input_delay_samples: int = param(
        1,
        'Samples between computing a command and the DAC applying it (computation delay)',
        minimum=0,
        maximum=100,
        read_only=True,
    )
    amplifier_gain: float = param(
        10.0,
        'Voltage gain of the piezo amplifier (E-505), V/V',
        minimum=0.1,
        maximum=1000.0,
        read_only=True,
    )
    input_voltage_min_v: float = param(
        -2.0,
        'Lower saturation of the amplifier input in volts (hardware limit)',
        minimum=-AMPLIFIER_INPUT_BOUND_V,
        maximum=AMPLIFIER_INPUT_BOUND_V,
        read_only=True,
    )
    input_voltage_max_v: float = param(
        12.0,
        'Upper saturation of the amplifier input in volts (hardware limit)',
        minimum=-AMPLIFIER_INPUT_BOUND_V,
        maximum=AMPLIFIER_INPUT_BOUND_V,
        read_only=True,
    )
    resonance_frequency_hz: float = param(
        2900.0, 'First resonance fn of the stage in hertz', minimum=10.0, maximum=1.0e6
    )
    damping_ratio: float = param(
        0.15,
        'Damping ratio zeta of the first resonance',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=10.0,
    )
    hysteresis_thresholds_v: tuple[float, ...] = param(
        DEFAULT_THRESHOLDS_V,
        'Static play-operator thresholds alpha_i on the piezo voltage, V',
        minimum=0.0,
        maximum=1000.0,
    )
    hysteresis_weights_m_per_v: tuple[float, ...] = param(
        DEFAULT_WEIGHTS_M_PER_V,
        'Play-operator weights a_i in metres per piezo volt',
        minimum=0.0,
        exclusive_minimum=True,
        maximum=1.0e-5,
    )
    hysteresis_linear_gain_m_per_v: float = param(
        0.1311e-6,
        'Linear term a_0 of the PI model in metres per piezo volt',
        minimum=0.0,
        maximum=1.0e-5,
    )
    hysteresis_rate_coefficient_s: float = param(
        1.5e-5,
        'beta of the rate-dependent thresholds r_i = alpha_i + beta |dv/dt|, s',
        minimum=0.0,
        maximum=1.0e-2,
    )
    sensor_resolution_m: float = param(
        1.2e-9,
        'Quantisation step of the position sensor in metres (0: none; else >= 1e-15)',
        minimum=0.0,
        maximum=1.0e-6,
    )
    sensor_noise_std_m: float = param(
        0.0, 'Standard deviation of white sensor noise in metres', minimum=0.0, maximum=1.0e-6
    )
    noise_seed: int = param(0, 'Seed of the sensor-noise generator', minimum=0)

    def __post_init__(self) -> None:
        self._validate_specs()
        if self.input_voltage_min_v >= self.input_voltage_max_v:
            raise ParameterError(
                'input_voltage_min_v',
                self.input_voltage_min_v,
                f'must be < input_voltage_max_v = {self.input_voltage_max_v}',
            )
        if 0.0 < self.sensor_resolution_m < MIN_RESOLUTION_M:
            raise ParameterError(
                'sensor_resolution_m',
                self.sensor_resolution_m,
                f'must be 0 (no quantiser) or >= {MIN_RESOLUTION_M!r}',
            )
        self.hysteresis()

    def hysteresis(self) -> HysteresisParameters:
        """The PI model of the stage (validates thresholds and weights)."""
        return HysteresisParameters(
            self.hysteresis_thresholds_v,
            self.hysteresis_weights_m_per_v,
            self.hysteresis_linear_gain_m_per_v,
            self.hysteresis_rate_coefficient_s,
        )

    def model(self) -> 'PlantModel':
        """The discrete-time model this parameter set describes."""
        wn = 2.0 * math.pi * self.resonance_frequency_hz
        a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * self.damping_ratio * wn]])
        b = np.array([0.0, wn * wn])
        c = np.array([1.0, 0.0])
        return PlantModel.from_continuous(
            a,
            b,
            c,
            self.sample_period_s,
            self.hysteresis(),
            self.amplifier_gain,
            self.input_voltage_min_v,
            self.input_voltage_max_v,
            self.sensor_resolution_m,
            self.sensor_noise_std_m,
            self.noise_seed,
            self.input_delay_samples,
        )


#: Named plant presets: the default stage and the stress cases worth keeping (DESIGN.md 5).
PRESETS: dict[str, dict[str, float]] = {
    'default': {},
    'low-damping': {'damping_ratio': 0.05},
    'fn-low': {'resonance_frequency_hz': 0.8 * 2900.0},
    'fn-high': {'resonance_frequency_hz': 1.2 * 2900.0},
}


def preset(name: str, **overrides: object) -> PlantParameters:
    """Return the parameters of a named preset, optionally with fields overridden."""
    if name not in PRESETS:
        raise ParameterError('preset', name, 'must be one of ' + ', '.join(sorted(PRESETS)))
    values: dict[str, object] = dict(PRESETS[name])
    values.update(overrides)
    return PlantParameters.from_mapping(values)


def _zoh(
    a: NDArray[np.float64], b: NDArray[np.float64], ts: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact zero-order-hold discretisation of x' = A x + B u (augmented matrix exponential)."""
    from scipy.linalg import expm

    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * ts
    m[:n, n] = b * ts
    e = expm(m)
    return np.ascontiguousarray(e[:n, :n]), np.ascontiguousarray(e[:n, n])


@dataclass(frozen=True)
class PlantModel:
    """Discrete-time description of a plant, shared by the stepper and the compiled kernel.

    The linear stage is x_{k+1} = phi x_k + gamma h_k, y_k = c x_k, driven by the hysteresis
    output h_k (plus an optional additive input disturbance).
    """

    sample_period_s: float
    phi: NDArray[np.float64]
    gamma: NDArray[np.float64]
    c: NDArray[np.float64]
    hysteresis: HysteresisParameters
    amplifier_gain: float
    voltage_min_v: float
    voltage_max_v: float
    resolution_m: float
    noise_std_m: float
    noise_seed: int
    delay_samples: int

    @staticmethod
    def from_continuous(
        a: NDArray[np.float64],
        b: NDArray[np.float64],
        c: NDArray[np.float64],
        ts: float,
        hysteresis: HysteresisParameters,
        gain: float,
        vmin: float,
        vmax: float,
        resolution: float,
        noise_std: float,
        seed: int,
        delay: int,
    ) -> 'PlantModel':
        """Discretise a continuous linear stage exactly (ZOH) at sample period ``ts``."""
        phi, gamma = _zoh(
            np.atleast_2d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float)), ts
        )
        return PlantModel(
            ts,
            phi,
            gamma,
            np.atleast_1d(np.asarray(c, float)).copy(),
            hysteresis,
            float(gain),
            float(vmin),
            float(vmax),
            float(resolution),
            float(noise_std),
            int(seed),
            int(delay),
        )

    @staticmethod
    def first_order(a_rad_s: float, b: float, ts: float, delay_samples: int = 0) -> 'PlantModel':
        """The nominal plant b / (s + a) of eq. (4)-(5): no hysteresis, saturation or sensor.

        Used to check the closed loop against Theorem 3 and eq. (22)-(23).
        """
        return PlantModel.from_continuous(
            np.array([[-a_rad_s]]),
            np.array([b]),
            np.array([1.0]),
            ts,
            HysteresisParameters.identity(),
            1.0,
            -math.inf,
            math.inf,
            0.0,
            0.0,
            0,
            delay_samples,
        )

    @property
    def order(self) -> int:
        """Number of states of the linear stage."""
        return int(self.phi.shape[0])


class NoiseSource:
    """Seeded white noise drawn in fixed blocks, so every consumer sees the same sequence."""

    def __init__(self, std: float, seed: int) -> None:
        self.std = std
        self._seed = seed
        self._rng: np.random.Generator | None = None  # seeded by the first block drawn
        self._block: NDArray[np.float64] = np.zeros(0)
        self._i = 0

    def next(self) -> float:
        """Return the next sample (0.0 when the standard deviation is zero)."""
        if self.std == 0.0:
            return 0.0
        if self._i >= self._block.size:
            self._refill()
        x = float(self._block[self._i])
        self._i += 1
        return x

    def take(self, n: int) -> NDArray[np.float64]:
        """Return the next ``n`` samples as an array."""
        if self.std == 0.0:
            return np.zeros(n)
        # The same values as n calls of `next`, copied block by block (a Python loop per
        # sample dominated long noisy runs).
        out = np.empty(n)
        i = 0
        while i < n:
            if self._i >= self._block.size:
                self._refill()
            k = min(n - i, self._block.size - self._i)
            out[i : i + k] = self._block[self._i : self._i + k]
            self._i += k
            i += k
        return out

    def _refill(self) -> None:
        # The generator is made here, not in __init__: a noise-free loop (the default) never
        # draws, and seeding one costs ~7 us of every simulate() call.
        if self._rng is None:
            self._rng = np.random.default_rng(self._seed)
        self._block = self._rng.standard_normal(NOISE_BLOCK) * self.std
        self._i = 0


@dataclass
class Plant:
    """Sample-by-sample stepper of a :class:`PlantModel`, from Python (what the plant node runs).

    ``measurement`` is y_k as the sensor reads it; ``step(u_k)`` hands the DAC the command
    computed at sample k and advances to k + 1. Each sample is
    :func:`~ude_piezo_control.core.kernel.plant_step` and
    :func:`~ude_piezo_control.core.kernel.sense` (one call,
    :func:`~ude_piezo_control.core.kernel.plant_sample`), the compiled loop's own functions.
    """

    model: PlantModel
    _x: tuple[float, ...] = field(init=False, repr=False)
    _w: tuple[float, ...] = field(init=False, repr=False)
    _dq: tuple[float, ...] = field(init=False, repr=False)
    _noise: NoiseSource = field(init=False, repr=False)
    step_index: int = field(init=False, default=0)
    measurement: float = field(init=False, default=0.0)
    applied_voltage_v: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self._load(self.model)
        self.reset()

    def _load(self, m: PlantModel) -> None:
        h = m.hysteresis
        placeholder = [0.0] if h.operators == 0 else []

        def floats(x: Any) -> NDArray[np.float64]:
            return np.ascontiguousarray(np.ravel(np.asarray(x, dtype=np.float64)))

        self._nthr = h.operators + len(placeholder)
        self._c = floats(m.c)
        self._params = (
            (
                floats(m.phi),
                floats(m.gamma),
                floats(list(h.thresholds_v) + placeholder),
                floats(list(h.weights_m_per_v) + placeholder),
                h.operators,
                float(h.linear_gain_m_per_v),
                float(h.rate_coefficient_s),
                float(m.amplifier_gain),
                float(m.voltage_min_v),
                float(m.voltage_max_v),
                float(m.sample_period_s),
            ),
            self._c,
            float(m.resolution_m),
        )
        # Load (or compile) the compiled step now, not at the first sample of a live loop; a
        # pure function: nothing of the state changes.
        from .kernel import plant_sample

        self._sample = plant_sample  # held: no import statement per sample
        plant_sample(
            (0.0,) * m.order,
            (0.0,) * self._nthr,
            0.0,
            False,
            0,
            (0.0,) * max(1, m.delay_samples),
            m.delay_samples,
            0.0,
            0.0,
            0.0,
            *self._params,
        )

    def reset(self) -> None:
        """Stage at rest at zero volts, sensor re-seeded, sample index 0."""
        m = self.model
        self._x = (0.0,) * m.order
        self._w = (0.0,) * self._nthr
        self._v_prev = 0.0
        self._started = False
        self._dq = (0.0,) * max(1, m.delay_samples)
        self._q = 0
        self._noise = NoiseSource(m.noise_std_m, m.noise_seed)
        self.step_index = 0
        self.applied_voltage_v = 0.0
        from .kernel import sense

        noise = self._noise.next()
        ytrue, y = sense(self._x, self._c, noise, noise != 0.0, self._params[-1])
        self._position = float(ytrue)
        self.measurement = float(y)

    def retune(self, model: PlantModel) -> None:
        """Swap in new parameters between samples, keeping the physical state.

        The linear stage's states ([y, dy/dt] for the resonance) and the play operators keep
        their values; the DAC queue keeps its commands. The sample period, the DAC delay and
        the number of play operators must not change.
        """
        old = self.model
        if (
            model.sample_period_s != old.sample_period_s
            or model.order != old.order
            or model.delay_samples != old.delay_samples
            or model.hysteresis.operators != old.hysteresis.operators
        ):
            raise ParameterError(
                'plant', 'retune', 'sample period, order, DAC delay and operator count are fixed'
            )
        self.model = model
        self._load(model)
        if (model.noise_std_m, model.noise_seed) != (old.noise_std_m, old.noise_seed):
            self._noise = NoiseSource(model.noise_std_m, model.noise_seed)

    @property
    def position_m(self) -> float:
        """True (unquantised, noise-free) position y_k in metres."""
        return self._position

    def step(self, command_v: float, input_disturbance: float = 0.0) -> float:
        """Take the command u_k, advance one sample and return the measurement y_{k+1}.

        ``input_disturbance`` is added to the input of the linear stage (after hysteresis).
        """
        self._x, self._w, self._v_prev, self._q, self._dq, applied, ytrue, y = self._sample(
            self._x,
            self._w,
            self._v_prev,
            self._started,
            self._q,
            self._dq,
            self.model.delay_samples,
            float(command_v),
            float(input_disturbance),
            self._noise.next(),
            *self._params,
        )
        self._started = True
        self.applied_voltage_v = float(applied)
        self.step_index += 1
        self._position = float(ytrue)
        self.measurement = float(y)
        return self.measurement
