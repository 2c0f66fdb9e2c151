"""A recorded run read back from a bag: its signals, its configuration, its metrics.

A bag from ``ude-piezo experiment`` holds the loop topics and the run info (every node's
parameters, the preset); the `RunConfig` is rebuilt from those, and `analyze` gives the numbers
of ``ude-piezo simulate --json`` from the bag alone. In lockstep the k-th message of each loop
topic is sample k, so the topics must hold the same number of messages.

Bags from other producers (no run info; e.g. written with rosbags' own ``Writer``) need only
``/reference`` and ``/displacement``; whatever is missing is assumed, and the result says so:

- sample period: given, else the median log-time spacing of ``/displacement``;
- y_m: ``/ude_controller/reference_model`` if recorded, else computed from y_r with the
  reference model (2) of the default controller (first-order hold, as the controller does);
- frequency: given, else the FFT peak of y_r (Hann window, zero-padded, parabolic peak);
  the reference is then taken as periodic with that frequency for the whole-period window;
- voltage limits and sensor LSB: those of the default controller and plant.

Nothing here imports rclpy or matplotlib.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from ..bag.errors import BagError
from ..config import RunConfig
from ..core.errors import ParameterError
from ..core.plant import PlantParameters
from ..core.reference import ReferenceParameters
from ..core.simulate import SimulationResult
from ..core.ude import ControllerParameters
from ..topics import SIGNAL_TOPICS
from .metrics import tracking_metrics

__all__ = [
    'LOOP_TOPICS',
    'RecordedRun',
    'analyze',
    'estimate_frequency_hz',
    'load_run',
    'run_metrics',
]

FloatArray = NDArray[np.float64]
ProgressCallback = Callable[[int, int], None]

#: Signal name -> topic, as the recorder writes them.
LOOP_TOPICS: dict[str, str] = SIGNAL_TOPICS
_NODE_COMPONENTS: dict[str, tuple[str, type[Any]]] = {
    'piezo_plant': ('plant', PlantParameters),
    'ude_controller': ('controller', ControllerParameters),
    'reference_generator': ('reference', ReferenceParameters),
}
_DEFAULT_LSB_M = 1.2e-9
_PERIODIC = ('sine', 'triangle', 'multisine')


@dataclass(frozen=True)
class RecordedRun:
    """The signals of one run (SI units, one element per sample) and what is known about it.

    Attributes
    ----------
    source : str
        What the run came from (bag path and producer, or ``'simulate'``).
    sample_period_s : float
        T_s of the loop.
    signals : dict of str to ndarray
        By signal name (keys of `LOOP_TOPICS`): at least ``reference_m``, ``measurement_m`` and
        ``reference_model_m`` (recorded or computed, see `reference_model_source`).
    controller : ControllerParameters
        The controller design: the recorded one, or the default one at `frequency_hz`.
    config : RunConfig or None
        The configuration rebuilt from the bag's run info; None if the bag has none.
    frequency_hz : float or None
        Reference frequency (sine/triangle), given, recorded or estimated.
    period_s : float or None
        Reference period used for the whole-period window; None if not periodic.
    mode : str
        ``'lockstep'``, ``'wallclock'`` (from the run info) or ``'unknown'`` (taken as lockstep).
    sample_period_source, frequency_source, reference_model_source, config_source : str
        Where each came from: ``'run info'``, ``'given'``, ``'log times'``, ``'estimated'``,
        ``'recorded'``, ``'computed'``, ``'default'``, ``'none'``.
    assumptions : list of str
        One sentence per thing that was assumed rather than read.
    recorded : dict of str to int
        Messages per loop topic found in the bag.
    missing_topics : list of str
        Loop topics the bag does not have.
    package_version : str or None
        Version of ude_piezo_control that wrote the bag, if recorded.
    """

    source: str
    sample_period_s: float
    signals: dict[str, FloatArray]
    controller: ControllerParameters
    config: RunConfig | None = None
    frequency_hz: float | None = None
    period_s: float | None = None
    mode: str = 'lockstep'
    sample_period_source: str = 'given'
    frequency_source: str = 'given'
    reference_model_source: str = 'recorded'
    config_source: str = 'none'
    assumptions: list[str] = field(default_factory=list)
    recorded: dict[str, int] = field(default_factory=dict)
    missing_topics: list[str] = field(default_factory=list)
    package_version: str | None = None
    path: Path | None = None

    @property
    def steps(self) -> int:
        """Number of loop samples (messages of ``/displacement``)."""
        return int(self.signals['measurement_m'].size)

    def aligned(self) -> tuple[FloatArray | None, FloatArray, FloatArray]:
        """(y_r, y_m, y) with one element per sample, for plots.

        In wall-clock runs the controller's y_m and e are paired per command and y = y_m - e;
        y_r is not paired with them and comes back as None.
        """
        s = self.signals
        if self.mode == 'wallclock':
            ym, e = s['reference_model_m'], s['tracking_error_m']
            n = min(ym.size, e.size)
            return None, ym[:n], ym[:n] - e[:n]
        return s['reference_m'], s['reference_model_m'], s['measurement_m']

    @classmethod
    def from_simulation(cls, result: SimulationResult, config: RunConfig,
                        source: str = 'simulate') -> 'RecordedRun':
        """A run from an offline :func:`~ude_piezo_control.core.simulate.simulate` result.

        Parameters
        ----------
        result : SimulationResult
            The simulated signals.
        config : RunConfig
            The configuration that was simulated.
        """
        signals = {
            'reference_m': result.reference_m,
            'measurement_m': result.measurement_m,
            'command_v': result.command_v,
            'reference_model_m': result.reference_model_m,
            'tracking_error_m': result.tracking_error_m,
            'disturbance_estimate': result.disturbance_estimate,
        }
        freq, period = _config_frequency(config)
        return cls(source=source, sample_period_s=result.sample_period_s, signals=signals,
                   controller=config.controller, config=config, frequency_hz=freq,
                   period_s=period, sample_period_source='run info',
                   frequency_source='run info', config_source='given',
                   recorded={LOOP_TOPICS[k]: int(v.size) for k, v in signals.items()})


def _config_frequency(cfg: RunConfig) -> tuple[float | None, float | None]:
    """(frequency_hz for the metrics, period_s for the window) of a configuration."""
    r = cfg.reference
    freq = r.frequency_hz if r.waveform in ('sine', 'triangle') else None
    period = None
    if r.waveform in _PERIODIC:
        period = r.build(None).period_s
    return freq, period


def _config_from_run_info(path: Path, info: Mapping[str, Any]) -> RunConfig:
    """Rebuild the RunConfig from ``{'nodes': {node: {param: value}}, 'preset': name}``."""
    nodes = info.get('nodes')
    if not isinstance(nodes, dict):
        raise BagError(path, "run info has no 'nodes' mapping of node parameters")
    parts: dict[str, Any] = {}
    for node, (comp, cls) in _NODE_COMPONENTS.items():
        values = nodes.get(node)
        if not isinstance(values, dict):
            raise BagError(path, f'run info has no parameters of node {node!r} '
                           f'(nodes: {", ".join(map(str, nodes)) or "none"})')
        names = {f.name for f in dataclasses.fields(cls)}
        try:
            parts[comp] = cls.from_mapping({k: v for k, v in values.items() if k in names})
        except (ParameterError, TypeError) as exc:
            raise BagError(path, f'run info: {node}: {exc}') from None
    try:
        return RunConfig(parts['plant'], parts['controller'], parts['reference'],
                         str(info.get('preset', 'default')))
    except ParameterError as exc:
        raise BagError(path, f'run info: {exc}') from None


def _node_mode(info: Mapping[str, Any]) -> str:
    nodes = info.get('nodes')
    if isinstance(nodes, dict):
        for node in ('piezo_plant', 'ude_controller', 'reference_generator'):
            body = nodes.get(node)
            if isinstance(body, dict) and isinstance(body.get('mode'), str):
                return str(body['mode'])
    return 'lockstep'


def estimate_frequency_hz(values: FloatArray, sample_period_s: float) -> float | None:
    """The dominant frequency of ``values``: FFT peak, refined by a least-squares sine fit.

    The mean is removed, a Hann window applied and the record zero-padded to at least 16x its
    length; the peak (parabolic interpolation) is then refined within one FFT bin,
    1 / (N T_s), to the frequency whose best-fitting offset + sine leaves the least residual
    (exact for a pure sine, whatever the number of periods). None if the signal is constant
    or too short.
    """
    x = np.asarray(values, dtype=np.float64)
    n = x.size
    if n < 8 or not np.all(np.isfinite(x)) or float(np.ptp(x)) == 0.0:
        return None
    x = (x - np.mean(x)) * np.hanning(n)
    nfft = 1 << int(math.ceil(math.log2(16 * n)))
    mag = np.abs(np.fft.rfft(x, nfft))
    # Skip the bins of the window's main lobe around DC (the mean's leftovers).
    lo = max(1, int(math.ceil(2 * nfft / n)))
    if lo >= mag.size - 1:
        return None
    i = lo + int(np.argmax(mag[lo:-1]))
    a, b, c = (math.log(max(float(v), 1e-300)) for v in mag[i - 1:i + 2])
    den = a - 2.0 * b + c
    delta = 0.5 * (a - c) / den if den != 0.0 else 0.0
    coarse = float((i + delta) / (nfft * sample_period_s))
    return _refine_frequency(np.asarray(values, dtype=np.float64), sample_period_s, coarse)


def _refine_frequency(x: FloatArray, sample_period_s: float, coarse_hz: float) -> float:
    from scipy.optimize import minimize_scalar

    t = np.arange(x.size) * sample_period_s
    x = x - np.mean(x)

    def residual(f: float) -> float:
        ph = 2.0 * math.pi * f * t
        basis = np.column_stack((np.sin(ph), np.cos(ph), np.ones_like(t)))
        coef = np.linalg.lstsq(basis, x, rcond=None)[0]
        return float(np.sum(np.square(x - basis @ coef)))

    half_bin = 0.5 / (x.size * sample_period_s)
    lo, hi = max(coarse_hz - half_bin, 0.5 * coarse_hz), coarse_hz + half_bin
    best = minimize_scalar(residual, bounds=(lo, hi), method='bounded',
                           options={'xatol': 1e-10 * coarse_hz})
    f = float(best.x)
    return f if residual(f) <= residual(coarse_hz) else coarse_hz


def _period_from_log_times(path: Path, topic: str, log_ns: NDArray[np.int64],
                           notes: list[str]) -> float:
    if log_ns.size < 2:
        raise BagError(path, f'{topic} has {log_ns.size} message(s): cannot derive the sample '
                       'period from log times (give sample_period_s)')
    steps = np.diff(log_ns)
    med = float(np.median(steps))
    if med <= 0.0:
        raise BagError(path, f'{topic}: log times do not advance (median spacing {med} ns); '
                       'give sample_period_s')
    spread = float(np.max(np.abs(steps - med)))
    if spread > 0.01 * med:
        notes.append(f'log-time spacing of {topic} is irregular ({int(steps.min())} .. '
                     f'{int(steps.max())} ns); the median, {med:g} ns, is taken as T_s')
    return med / 1e9


def _reference_model(ctrl: ControllerParameters, r: FloatArray) -> FloatArray:
    """y_m from y_r with the controller's reference model (2), first-order hold.

    y_m,k = phi y_m,k-1 + gamma_0 r_k-1 + gamma_1 r_k from rest, as
    `~ude_piezo_control.core.ude.UDEController.update` computes it.
    """
    from scipy.signal import lfilter

    d = ctrl.discretise()
    out = lfilter([d.ref_gamma1, d.ref_gamma0], [1.0, -d.ref_phi], np.asarray(r, np.float64))
    return np.asarray(out, dtype=np.float64)


def load_run(path: str | Path, *, frequency_hz: float | None = None,
             sample_period_s: float | None = None,
             progress: ProgressCallback | None = None) -> RecordedRun:
    """Read a bag into a `RecordedRun` (module notes: what is read, what is assumed).

    Parameters
    ----------
    path : str or Path
        Bag directory or ``.mcap`` file.
    frequency_hz : float, optional
        Reference frequency; overrides the run info or the estimate from y_r.
    sample_period_s : float, optional
        T_s; overrides the run info or the log-time spacing.
    progress : callable, optional
        ``progress(messages_read, messages_total)`` while reading (see `read_bag`).

    Raises
    ------
    BagError
        A one-line message naming the file: unreadable bag, missing or inconsistent topics,
        unusable run info.
    """
    from ..bag.reader import FLOAT64, read_bag

    root = Path(path)
    for name, value in (('frequency_hz', frequency_hz), ('sample_period_s', sample_period_s)):
        if value is not None and not (math.isfinite(value) and value > 0.0):
            raise BagError(root, f'{name} = {value!r}: must be > 0')
    bag = read_bag(root, topics=LOOP_TOPICS.values(), progress=progress)
    notes: list[str] = []
    recorded = {t: bag.topics[t].count for t in LOOP_TOPICS.values() if t in bag.topics}
    missing = [t for t in LOOP_TOPICS.values() if t not in bag.topics]
    signals: dict[str, FloatArray] = {}
    for name, topic in LOOP_TOPICS.items():
        data = bag.topics.get(topic)
        if data is None:
            continue
        if data.type_name != FLOAT64 or data.values is None:
            raise BagError(root, f'{topic} has type {data.type_name or "unknown"!r}, '
                           f'expected {FLOAT64}')
        signals[name] = np.asarray(data.values, dtype=np.float64)

    info = bag.parameters
    cfg = None
    mode = 'unknown'
    if info:
        cfg = _config_from_run_info(root, info)
        mode = _node_mode(info)
    producer = (f'ude_piezo_control {bag.package_version or "(version not recorded)"}, '
                f'{mode}' if cfg is not None else 'no run info')
    source = f'{root} ({producer})'

    need = ['/displacement', '/ude_controller/reference_model', '/ude_controller/tracking_error',
            '/voltage'] if mode == 'wallclock' else ['/reference', '/displacement']
    absent = [t for t in need if t not in bag.topics]
    if absent:
        found = ', '.join(recorded) or 'none'
        raise BagError(root, f'missing topic(s) {", ".join(absent)} (loop topics found: '
                       f'{found})')
    if mode != 'wallclock' and len(set(recorded.values())) > 1:
        counts = ', '.join(f'{t} {n}' for t, n in recorded.items())
        raise BagError(root, f'loop topics disagree in message count ({counts}); a lockstep '
                       'run has one message per topic per sample')
    if signals['measurement_m'].size == 0:
        raise BagError(root, '/displacement has no messages')

    # Sample period.
    if sample_period_s is not None:
        ts, ts_source = float(sample_period_s), 'given'
        if cfg is not None and not math.isclose(ts, cfg.sample_period_s, rel_tol=1e-12):
            notes.append(f'sample period {ts:g} s given; the run info says '
                         f'{cfg.sample_period_s:g} s')
    elif cfg is not None:
        ts, ts_source = cfg.sample_period_s, 'run info'
    else:
        ts = _period_from_log_times(root, '/displacement',
                                    bag.topics['/displacement'].log_time_ns, notes)
        ts_source = 'log times'
        notes.append(f'sample period {ts:g} s from the median log-time spacing of '
                     '/displacement')

    # Frequency and period of the reference.
    period: float | None
    if frequency_hz is not None:
        freq: float | None = float(frequency_hz)
        period, f_source = 1.0 / float(frequency_hz), 'given'
    elif cfg is not None:
        freq, period = _config_frequency(cfg)
        f_source = 'run info'
    else:
        freq = estimate_frequency_hz(signals['reference_m'], ts)
        period = None if freq is None else 1.0 / freq
        f_source = 'estimated' if freq is not None else 'none'
        notes.append(f'reference frequency estimated from the FFT peak of y_r: {freq:.6g} Hz'
                     if freq is not None else
                     'no reference frequency (y_r constant): window not trimmed to periods')

    # Controller design (for y_m, limits and the Bode plots).
    if cfg is not None:
        ctrl = cfg.controller
        cfg_source = 'run info'
        if ts_source == 'given' and ts != ctrl.sample_period_s:
            ctrl = ctrl.replace(sample_period_s=ts)
    else:
        cfg_source = 'default'
        try:
            ctrl = ControllerParameters(
                sample_period_s=ts,
                internal_model_frequency_hz=freq if freq is not None else 1100.0)
        except ParameterError as exc:
            raise BagError(root, f'no run info, and the default controller does not fit: '
                           f'{exc}') from None
        notes.append('no run info: default controller (Section IV.B gains, internal model at '
                     f'{ctrl.internal_model_frequency_hz:g} Hz) and plant assumed for voltage '
                     'limits, sensor LSB and the design plots')

    # Reference model output y_m.
    if 'reference_model_m' in signals:
        ym_source = 'recorded'
    elif mode == 'wallclock':
        raise BagError(root, 'missing /ude_controller/reference_model')
    else:
        signals['reference_model_m'] = _reference_model(ctrl, signals['reference_m'])
        ym_source = 'computed'
        notes.append('y_m computed from y_r with the '
                     + ('recorded' if cfg is not None else 'default')
                     + f' reference model b_m/(s + a_m), a_m = '
                     f'{ctrl.reference_model_pole_rad_s:.6g} rad/s, b_m = '
                     f'{ctrl.reference_model_gain_rad_s:.6g} rad/s (first-order hold)')
    if 'command_v' not in signals:
        notes.append('no /voltage: saturation not checked; stable reflects finiteness and '
                     'error growth only')

    return RecordedRun(source=source, sample_period_s=ts, signals=signals, controller=ctrl,
                       config=cfg, frequency_hz=freq, period_s=period, mode=mode,
                       sample_period_source=ts_source, frequency_source=f_source,
                       reference_model_source=ym_source, config_source=cfg_source,
                       assumptions=notes, recorded=recorded, missing_topics=missing,
                       package_version=bag.package_version, path=root)


def run_metrics(run: RecordedRun) -> dict[str, Any]:
    """The metrics of ``ude-piezo simulate --json`` for a recorded run, plus provenance.

    Keys not recorded in a bag are None: ``controller_state_max`` (controller states are not
    published) and ``engine``; ``saturated_samples`` when ``/voltage`` is missing.
    """
    ctrl = run.controller
    cfg = run.config
    lsb = (cfg.plant.sensor_resolution_m if cfg is not None else 0.0) or _DEFAULT_LSB_M
    s = run.signals
    if run.mode == 'wallclock':
        from ..runs import build_reference, wallclock_metrics

        m = wallclock_metrics(cfg, s, build_reference(cfg))
        if run.frequency_source == 'given':
            m['frequency_hz'] = run.frequency_hz
    else:
        u = s.get('command_v')
        neutral = u is None
        if u is None:
            u = np.full(run.steps, 0.5 * (ctrl.voltage_min_v + ctrl.voltage_max_v))
        m = tracking_metrics(s['reference_m'], s['reference_model_m'], s['measurement_m'], u,
                             run.sample_period_s, (ctrl.voltage_min_v, ctrl.voltage_max_v),
                             run.period_s, run.frequency_hz, lsb_m=lsb)
        if neutral:
            m['saturated_samples'] = None
    m['preset'] = cfg.preset if cfg is not None else None
    m['waveform'] = cfg.reference.waveform if cfg is not None else None
    m['controller_state_max'] = None
    m['engine'] = None
    m['duration_s'] = run.steps * run.sample_period_s
    m.update(
        source=run.source,
        bag=str(run.path) if run.path is not None else None,
        mode=run.mode,
        package_version=run.package_version,
        recorded=dict(run.recorded),
        missing_topics=list(run.missing_topics),
        sample_period_source=run.sample_period_source,
        frequency_source=run.frequency_source,
        reference_model_source=run.reference_model_source,
        config_source=run.config_source,
        assumptions=list(run.assumptions),
    )
    return m


def analyze(path: str | Path, *, frequency_hz: float | None = None,
            sample_period_s: float | None = None,
            progress: ProgressCallback | None = None) -> dict[str, Any]:
    """Metrics of a recorded run from its bag alone (`load_run`, then `run_metrics`).

    Returns
    -------
    dict
        The keys of ``ude-piezo simulate --json`` (``controller_state_max`` and ``engine`` are
        None: not recorded) plus ``source``, ``bag``, ``mode``, ``package_version``,
        ``recorded`` (messages per loop topic), ``missing_topics``, ``sample_period_source``,
        ``frequency_source``, ``reference_model_source``, ``config_source`` and
        ``assumptions`` (sentences).
    """
    return run_metrics(load_run(path, frequency_hz=frequency_hz,
                                sample_period_s=sample_period_s, progress=progress))
