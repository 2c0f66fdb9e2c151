"""A recorded run read back from a bag: its signals, its configuration, its metrics.

A bag from ``ude-piezo experiment`` holds the loop topics and the run info (every node's
parameters, the preset); the `RunConfig` is rebuilt from those, and `analyze` gives the numbers
of ``ude-piezo simulate --json`` from the bag alone.

Samples are paired as `~ude_piezo_control.analysis.pairing` describes: in a lockstep bag of
ours message i of each loop topic is sample i (checked against the recorded ``/clock`` ticks),
and topics of unequal length (a killed node, a truncated file) pair over their common prefix
with a warning naming the dropped samples; every other bag pairs each ``/displacement`` sample
with the newest ``/reference`` at or before its log time.  Wall-clock bags of ours take y_m, e
and u from the controller's own per-command diagnostics and e_r from the log-time pairing.

The run info is checked against the data, and the data wins (with a warning): the reference
frequency of a sine or triangle against the one estimated from ``/reference``
(`FREQUENCY_TOLERANCE`), the sample period against the ``/clock`` ticks, and metadata.yaml's
message counts against the files.

Bags from other producers (no run info; e.g. written with rosbags' own ``Writer``) need only
``/reference`` and ``/displacement``; whatever is missing is assumed, and the result says so:

- sample period: given, else the median log-time spacing of ``/displacement``;
- y_m: ``/ude_controller/reference_model`` if recorded (and answering every sample), or the
  batched ``/ude_controller/diagnostics`` (our lockstep bags: each row names its sample), else
  computed from y_r with the reference model (2) of the default controller (first-order
  hold, as the controller does);
- frequency: given, else the FFT peak of y_r (Hann window, zero-padded, parabolic peak);
  the reference is then taken as periodic with that frequency for the whole-period window;
- voltage limits and sensor LSB: those of the default controller and plant.

Nothing here imports rclpy or matplotlib.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from ..bag.errors import BagError
from ..config import RunConfig
from ..core.controllers import parameters_class
from ..core.errors import ParameterError
from ..core.params import parameter_names
from ..core.plant import PlantParameters
from ..core.reference import ReferenceParameters
from ..core.simulate import SimulationResult
from ..core.ude import ControllerParameters
from ..topics import DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, PER_SAMPLE_DIAGNOSTICS, SIGNAL_TOPICS
from .metrics import StartupTracker, tracking_metrics
from .pairing import Pairing, PairingError, pair_by_log_time, pair_by_sample

__all__ = [
    'LOOP_TOPICS',
    'RecordedRun',
    'analyze',
    'estimate_frequency_hz',
    'load_run',
    'plant_voltage_limits',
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
        Messages per loop topic found in the bag; for the batched diagnostics
        (``/ude_controller/diagnostics``), the samples its messages hold.
    missing_topics : list of str
        Loop topics the bag does not have.
    package_version : str or None
        Version of ude_piezo_control that wrote the bag, if recorded.
    path : Path or None
        The bag read.
    pairing : Pairing or None
        How messages were paired into samples (None for a simulation).
    warnings : list of str
        Things the data contradicted or lacked (dropped samples, run info that disagrees with
        the data); each also goes to the user.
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
    pairing: Pairing | None = None
    warnings: list[str] = field(default_factory=list)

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
    def from_simulation(
        cls, result: SimulationResult, config: RunConfig, source: str = 'simulate'
    ) -> 'RecordedRun':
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
        return cls(
            source=source,
            sample_period_s=result.sample_period_s,
            signals=signals,
            controller=config.controller,
            config=config,
            frequency_hz=freq,
            period_s=period,
            sample_period_source='run info',
            frequency_source='run info',
            config_source='given',
            recorded={LOOP_TOPICS[k]: int(v.size) for k, v in signals.items()},
        )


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
            raise BagError(
                path,
                f'run info has no parameters of node {node!r} '
                f'(nodes: {", ".join(map(str, nodes)) or "none"})',
            )
        if comp == 'controller':
            try:
                cls = parameters_class(str(values.get('controller_type', 'ude')))
            except ParameterError as exc:
                raise BagError(path, f'run info: {node}: {exc}') from None
        names = set(parameter_names(cls)) | set(getattr(cls, 'RENAMED', {}))
        # A run recorded before a field existed ran as the field's ADDED value says.
        given = {**getattr(cls, 'ADDED', {}), **values}
        try:
            parts[comp] = cls.from_mapping({k: v for k, v in given.items() if k in names})
        except (ParameterError, TypeError) as exc:
            raise BagError(path, f'run info: {node}: {exc}') from None
    try:
        return RunConfig(
            parts['plant'],
            parts['controller'],
            parts['reference'],
            str(info.get('preset', 'default')),
        )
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
    a, b, c = (math.log(max(float(v), 1e-300)) for v in mag[i - 1 : i + 2])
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
    best = minimize_scalar(
        residual, bounds=(lo, hi), method='bounded', options={'xatol': 1e-10 * coarse_hz}
    )
    f = float(best.x)
    return f if residual(f) <= residual(coarse_hz) else coarse_hz


def _period_from_log_times(
    path: Path, topic: str, log_ns: NDArray[np.int64], notes: list[str]
) -> float:
    if log_ns.size < 2:
        raise BagError(
            path,
            f'{topic} has {log_ns.size} message(s): cannot derive the sample '
            'period from log times (give sample_period_s)',
        )
    steps = np.diff(log_ns)
    med = float(np.median(steps))
    if med <= 0.0:
        raise BagError(
            path,
            f'{topic}: log times do not advance (median spacing {med} ns); give sample_period_s',
        )
    spread = float(np.max(np.abs(steps - med)))
    if spread > 0.01 * med:
        notes.append(
            f'log-time spacing of {topic} is irregular ({int(steps.min())} .. '
            f'{int(steps.max())} ns); the median, {med:g} ns, is taken as T_s'
        )
    return med / 1e9


def _reference_model(ctrl: Any, r: FloatArray) -> FloatArray:
    """y_m from y_r through the controller's reference path, from rest.

    The pre-filter rt_k = p_0 r_k + p_1 r_k-1 + q_1 rt_k-1 (the identity on the paper's path,
    the reference model's exact inverse with ``reference_path = trajectory``), then the
    reference model (2) with its first-order hold, y_m,k = phi y_m,k-1 + gamma_0 rt_k-1 +
    gamma_1 rt_k, as `~ude_piezo_control.core.controller.LinearController.update` computes
    them (any type: a PID's is the paper's).
    """
    from scipy.signal import lfilter

    from ..core.simulate import realise

    d, _ = realise(ctrl)
    rt = np.asarray(r, np.float64)
    p0, p1, q1 = d.prefilter
    if (p0, p1, q1) != (1.0, 0.0, 0.0):
        rt = lfilter([p0, p1], [1.0, -q1], rt)
    out = lfilter([d.ref_gamma1, d.ref_gamma0], [1.0, -d.ref_phi], rt)
    return np.asarray(out, dtype=np.float64)


#: Relative difference between the run info's reference frequency and the one estimated from
#: ``/reference`` itself beyond which the data's value is used (with a warning).  The estimate
#: of a recorded sine or triangle is good to ~1e-8 over ten periods; 1e-4 is 0.11 Hz at 1100 Hz.
FREQUENCY_TOLERANCE = 1e-4
#: Wall-clock runs: the reference's messages at their mean log-time spacing, whose timer jitter
#: limits the estimate to ~1e-3.
WALLCLOCK_FREQUENCY_TOLERANCE = 0.01
#: The same for the sample period: run info against the spacing of the recorded /clock ticks.
SAMPLE_PERIOD_TOLERANCE = 1e-6
#: Wall-clock runs: the plant's timer against the median log-time spacing of /displacement.
WALLCLOCK_PERIOD_TOLERANCE = 0.05
#: At most this many of the last reference samples go into the frequency estimate: 0.5 s at
#: 100 kHz, 550 periods at 1100 Hz, is within 1e-6 Hz of a clean sine's frequency and takes
#: 0.1 s here; 200000 samples took 1.4 s (most of the analysis of a 1e6-sample bag).
_ESTIMATE_SAMPLES = 50_000


def _check_clock(
    root: Path, ticks: NDArray[np.int64] | None, ts: float, warnings: list[str]
) -> float:
    """The sample period the recorded /clock ticks show (``ts`` if they are too few)."""
    if ticks is None or ticks.size < 2:
        return ts
    steps = np.diff(ticks)
    if np.any(steps <= 0):
        raise BagError(root, '/clock ticks do not advance; the bag is not a lockstep run')
    data_ts = float(np.median(steps)) / 1e9
    if not math.isclose(data_ts, ts, rel_tol=SAMPLE_PERIOD_TOLERANCE):
        warnings.append(
            f'run info says T_s = {ts:g} s, the recorded /clock ticks are '
            f"{data_ts:g} s apart; the data's value is used"
        )
        return data_ts
    return ts


def _checked_frequency(
    cfg: RunConfig,
    reference_m: FloatArray,
    ts: float,
    warnings: list[str],
    tolerance: float = FREQUENCY_TOLERANCE,
) -> tuple[float | None, float | None]:
    """(frequency, period) of the run info, checked against /reference itself.

    ``reference_m`` is sampled every ``ts`` seconds: the paired samples of a lockstep run, or
    the reference's own messages at their median log-time spacing in a wall-clock run.
    """
    freq, period = _config_frequency(cfg)
    if freq is None or cfg.reference.waveform not in ('sine', 'triangle'):
        return freq, period
    est = estimate_frequency_hz(reference_m[-_ESTIMATE_SAMPLES:], ts)
    if est is None:
        warnings.append(
            f'run info says the reference is a {freq:g} Hz '
            f'{cfg.reference.waveform}, but /reference is constant; not confirmed'
        )
        return freq, period
    if abs(est / freq - 1.0) > tolerance:
        warnings.append(
            f'run info says the reference is {freq:.6g} Hz, /reference itself is '
            f'{est:.6g} Hz (tolerance {tolerance:g} relative); the '
            "data's value is used"
        )
        return est, 1.0 / est
    return freq, period


def _check_bag_counts(bag: Any, warnings: list[str]) -> None:
    """metadata.yaml's message counts against the messages actually read."""
    info = bag.bag_info
    if not info:
        return
    for entry in info.get('topics_with_message_count') or []:
        meta = entry.get('topic_metadata') if isinstance(entry, dict) else None
        if not isinstance(meta, dict):
            continue
        topic, listed = meta.get('name'), entry.get('message_count')
        if topic in bag.topics and isinstance(listed, int) and listed != bag.topics[topic].count:
            warnings.append(
                f'metadata.yaml lists {listed} messages on {topic}, the files hold '
                f'{bag.topics[topic].count}; the files are used'
            )


def _unbatched(
    root: Path, batched: Any, displacement: Any, cfg: RunConfig | None, warnings: list[str]
) -> dict[str, Any]:
    """The batched diagnostics as per-sample Float64 topics (row k stamped as sample k).

    Sample k's stamp is the log time of /displacement message k (message i is sample i in our
    lockstep bags, which the pairing then checks against /clock), extended by T_s past the
    last one; so the pairing treats the rows like the per-sample topics they replace.
    """
    from ..bag.reader import TopicData
    from ..diagnostics import decode_batches

    if batched.type_name != DIAGNOSTICS_TYPE or batched.payloads is None:
        raise BagError(
            root,
            f'{DIAGNOSTICS_TOPIC} has type {batched.type_name!r}, expected {DIAGNOSTICS_TYPE}',
        )
    try:
        diag = decode_batches(batched.payloads)
    except ValueError as exc:
        raise BagError(root, str(exc)) from None
    warnings.extend(diag.warnings)
    log = np.asarray(displacement.log_time_ns, dtype=np.int64)
    n = diag.samples
    if n > log.size:
        ts_ns = round((cfg.sample_period_s if cfg is not None else 1e-5) * 1e9)
        last = int(log[-1]) if log.size else 0
        log = np.concatenate((log, last + ts_ns * np.arange(1, n - log.size + 1)))
    stamps = log[:n]
    out = {}
    for (topic, type_name), name in zip(PER_SAMPLE_DIAGNOSTICS, _BATCH_FIELDS):
        out[topic] = TopicData(
            topic,
            type_name,
            batched.offered_qos_profiles,
            '',
            stamps,
            stamps,
            getattr(diag, name),
        )
    return out


_BATCH_FIELDS = ('reference_model_m', 'tracking_error_m', 'disturbance_estimate')


def load_run(
    path: str | Path,
    *,
    frequency_hz: float | None = None,
    sample_period_s: float | None = None,
    progress: ProgressCallback | None = None,
) -> RecordedRun:
    """Read a bag into a `RecordedRun` (module notes: what is read, paired and assumed).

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
        A one-line message naming the file: unreadable bag, missing topics, times that cannot
        be paired, unusable run info.
    """
    from ..bag.reader import CLOCK, FLOAT64, read_bag

    root = Path(path)
    for name, value in (('frequency_hz', frequency_hz), ('sample_period_s', sample_period_s)):
        if value is not None and not (math.isfinite(value) and value > 0.0):
            raise BagError(root, f'{name} = {value!r}: must be > 0')
    bag = read_bag(
        root, topics=[*LOOP_TOPICS.values(), '/clock', DIAGNOSTICS_TOPIC], progress=progress
    )
    notes: list[str] = []
    warnings: list[str] = []
    present = {t: bag.topics[t] for t in LOOP_TOPICS.values() if t in bag.topics}
    recorded = {t: d.count for t, d in present.items()}
    missing = [t for t in LOOP_TOPICS.values() if t not in bag.topics]
    for topic, data in present.items():
        if data.type_name != FLOAT64 or data.values is None:
            raise BagError(
                root, f'{topic} has type {data.type_name or "unknown"!r}, expected {FLOAT64}'
            )
    _check_bag_counts(bag, warnings)

    info = bag.parameters
    cfg = None
    mode = 'unknown'
    if info:
        cfg = _config_from_run_info(root, info)
        mode = _node_mode(info)
    producer = (
        f'ude_piezo_control {bag.package_version or "(version not recorded)"}, {mode}'
        if cfg is not None
        else 'no run info'
    )
    source = f'{root} ({producer})'

    absent = [t for t in ('/reference', '/displacement') if t not in present]
    if mode == 'wallclock':
        absent += [
            t
            for t in (
                '/ude_controller/reference_model',
                '/ude_controller/tracking_error',
                '/voltage',
            )
            if t not in present
        ]
    if absent:
        found = ', '.join(recorded) or 'none'
        raise BagError(root, f'missing topic(s) {", ".join(absent)} (loop topics found: {found})')
    if present['/displacement'].count == 0:
        raise BagError(root, '/displacement has no messages')
    clock = bag.topics.get('/clock')
    ticks = (
        np.asarray(clock.values, dtype=np.int64)
        if clock is not None
        and clock.type_name == CLOCK
        and clock.values is not None
        and clock.count
        else None
    )
    if ticks is not None:
        # A stalled lockstep plant re-sends its last tick: one sample, one tick.
        ticks = ticks[np.concatenate(([True], np.diff(ticks) != 0))]
    batched = bag.topics.get(DIAGNOSTICS_TOPIC)
    if batched is not None and not any(t in present for t, _ in PER_SAMPLE_DIAGNOSTICS):
        rows = _unbatched(root, batched, present['/displacement'], cfg, warnings)
        recorded[DIAGNOSTICS_TOPIC] = next(iter(rows.values())).count
        if recorded[DIAGNOSTICS_TOPIC]:
            present.update(rows)
            missing = [t for t in missing if t not in rows]
        else:
            warnings.append(
                f'{DIAGNOSTICS_TOPIC} holds no sample (the run ended before the controller '
                'sent its first block): y_m is computed from y_r below, as the controller does '
                'unless it was re-tuned or tripped during the run'
            )

    # Sample period.
    disp_log = present['/displacement'].log_time_ns
    if sample_period_s is not None:
        ts, ts_source = float(sample_period_s), 'given'
        if cfg is not None and not math.isclose(ts, cfg.sample_period_s, rel_tol=1e-12):
            notes.append(
                f'sample period {ts:g} s given; the run info says {cfg.sample_period_s:g} s'
            )
    elif cfg is not None:
        ts, ts_source = cfg.sample_period_s, 'run info'
        if mode == 'lockstep':
            ts = _check_clock(root, ticks, ts, warnings)
        elif disp_log.size >= 2:
            seen = float(np.median(np.diff(disp_log))) / 1e9
            if not math.isclose(seen, ts, rel_tol=WALLCLOCK_PERIOD_TOLERANCE):
                warnings.append(
                    f'run info says T_s = {ts:g} s, /displacement arrived every '
                    f'{seen:g} s (median); the run info is used'
                )
    else:
        ts = _period_from_log_times(root, '/displacement', disp_log, notes)
        ts_source = 'log times'
        notes.append(f'sample period {ts:g} s from the median log-time spacing of /displacement')

    # Pairing: message i = sample i in our lockstep bags, else by log time.
    try:
        if cfg is not None and mode == 'lockstep':
            tick_ns = (
                ticks
                if ticks is not None
                else int(disp_log[0])
                + np.round(np.arange(disp_log.size) * ts * 1e9).astype(np.int64)
            )
            pairing = pair_by_sample(
                {t: d.log_time_ns for t, d in present.items()}, tick_ns, ts * 1e9
            )
        else:
            answers = (
                {}
                if mode == 'wallclock'
                else {
                    t: d.log_time_ns
                    for t, d in present.items()
                    if t not in ('/reference', '/displacement')
                }
            )
            pairing = pair_by_log_time(
                disp_log, {'/reference': present['/reference'].log_time_ns}, answers
            )
    except PairingError as exc:
        raise BagError(root, f'cannot pair samples: {exc}') from None
    warnings.extend(pairing.warnings)
    notes.extend(pairing.notes)
    signals: dict[str, FloatArray] = {}
    for name, topic in LOOP_TOPICS.items():
        topic_data = present.get(topic)
        if topic_data is None:
            continue
        values = np.asarray(topic_data.values, dtype=np.float64)
        if topic in pairing.index:
            signals[name] = values[pairing.index[topic]]
        elif mode == 'wallclock':
            signals[name] = values  # the controller's own per-command diagnostics

    # Frequency and period of the reference.
    period: float | None
    if frequency_hz is not None:
        freq: float | None = float(frequency_hz)
        period, f_source = 1.0 / float(frequency_hz), 'given'
    elif cfg is not None:
        ref_values, ref_ts = signals['reference_m'], ts
        if mode != 'lockstep':
            ref_log = present['/reference'].log_time_ns
            if ref_log.size >= 2:
                ref_values = np.asarray(present['/reference'].values, dtype=np.float64)
                ref_ts = float(ref_log[-1] - ref_log[0]) / (ref_log.size - 1) / 1e9
        freq, period = _checked_frequency(
            cfg,
            ref_values,
            ref_ts,
            warnings,
            FREQUENCY_TOLERANCE if mode == 'lockstep' else WALLCLOCK_FREQUENCY_TOLERANCE,
        )
        f_source = 'run info' if freq == _config_frequency(cfg)[0] else 'estimated'
    else:
        freq = estimate_frequency_hz(signals['reference_m'][-_ESTIMATE_SAMPLES:], ts)
        period = None if freq is None else 1.0 / freq
        f_source = 'estimated' if freq is not None else 'none'
        notes.append(
            f'reference frequency estimated from the FFT peak of y_r: {freq:.6g} Hz'
            if freq is not None
            else 'no reference frequency (y_r constant): window not trimmed to periods'
        )

    # Controller design (for y_m, limits and the Bode plots).
    if cfg is not None:
        ctrl = cfg.controller
        cfg_source = 'run info'
        if ts != ctrl.sample_period_s:
            ctrl = ctrl.replace(sample_period_s=ts)
    else:
        cfg_source = 'default'
        try:
            ctrl = ControllerParameters(
                sample_period_s=ts,
                internal_model_frequency_hz=freq if freq is not None else 1100.0,
            )
        except ParameterError as exc:
            raise BagError(
                root, f'no run info, and the default controller does not fit: {exc}'
            ) from None
        notes.append(
            'no run info: default controller (Section IV.B gains, internal model at '
            f'{ctrl.internal_model_frequency_hz:g} Hz) and plant assumed for voltage '
            'limits, sensor LSB and the design plots'
        )

    # Reference model output y_m.
    if 'reference_model_m' in signals:
        ym_source = 'recorded'
    else:
        signals['reference_model_m'] = _reference_model(ctrl, signals['reference_m'])
        ym_source = 'computed'
        rm = ctrl if isinstance(ctrl, ControllerParameters) else ControllerParameters()
        notes.append(
            'y_m computed from y_r with the '
            + ('recorded' if cfg is not None else 'default')
            + f' reference model b_m/(s + a_m), a_m = '
            f'{rm.reference_model_pole_rad_s:.6g} rad/s, b_m = '
            f'{rm.reference_model_gain_rad_s:.6g} rad/s (first-order hold)'
            + (
                ', fed its exact inverse (reference_path = trajectory: y_m = y_r)'
                if rm.reference_path == 'trajectory'
                else ''
            )
        )
    if 'command_v' not in signals:
        notes.append(
            'no /voltage: saturation not checked; stable reflects finiteness and error growth only'
        )

    return RecordedRun(
        source=source,
        sample_period_s=ts,
        signals=signals,
        controller=ctrl,
        config=cfg,
        frequency_hz=freq,
        period_s=period,
        mode=mode,
        sample_period_source=ts_source,
        frequency_source=f_source,
        reference_model_source=ym_source,
        config_source=cfg_source,
        assumptions=notes,
        recorded=recorded,
        missing_topics=missing,
        package_version=bag.package_version,
        path=root,
        pairing=pairing,
        warnings=warnings,
    )


def _paired_ref_error(run: RecordedRun, window_s: float) -> dict[str, Any]:
    """e_r = y_r - y of a wall-clock run over the last ``window_s`` of its paired samples."""
    s = run.signals
    n = int(s['measurement_m'].size)
    length = min(n, max(1, int(round(window_s / run.sample_period_s))))
    e_r = s['reference_m'][n - length :] - s['measurement_m'][n - length :]
    if not np.all(np.isfinite(e_r)):
        return {
            'rms_ref_error_m': math.inf,
            'max_abs_ref_error_m': math.inf,
            'startup_max_abs_ref_error_m': math.inf,
            'settling_time_s': None,
            'run_rms_ref_error_m': math.inf,
        }
    rms = float(np.sqrt(np.mean(np.square(e_r))))
    startup = StartupTracker(run.sample_period_s, run.period_s)
    startup.update(s['reference_m'] - s['measurement_m'])  # from the first paired sample
    return {
        'rms_ref_error_m': rms,
        'max_abs_ref_error_m': float(np.max(np.abs(e_r))),
        **startup.result(rms),
    }


def plant_voltage_limits(run: RecordedRun) -> tuple[float, float]:
    """The amplifier's input limits: the run info's plant, else the default plant's."""
    plant = run.config.plant if run.config is not None else PlantParameters()
    return plant.input_voltage_min_v, plant.input_voltage_max_v


def run_metrics(run: RecordedRun) -> dict[str, Any]:
    """The metrics of ``ude-piezo simulate --json`` for a recorded run, plus provenance.

    Keys not recorded in a bag are None: ``controller_state_max`` (controller states are not
    published) and ``engine``; ``saturated_samples`` when ``/voltage`` is missing.  Pairing
    keys: ``pairing`` (``'sample'``/``'log_time'``), ``paired_samples``, ``unpaired_samples``
    (per topic), ``dropped_samples`` (at the end, without a partner), ``warnings``.
    """
    cfg = run.config
    lsb = (cfg.plant.sensor_resolution_m if cfg is not None else 0.0) or _DEFAULT_LSB_M
    s = run.signals
    limits = plant_voltage_limits(run)
    if run.mode == 'wallclock':
        from .runs import build_reference, wallclock_metrics

        assert cfg is not None  # a wall-clock mode comes from the run info
        m = wallclock_metrics(cfg, s, build_reference(cfg))
        m.update(_paired_ref_error(run, float(m['window_s'])))
        if run.frequency_source in ('given', 'estimated'):
            m['frequency_hz'] = run.frequency_hz
    else:
        from .runs import run_stability_inputs

        if cfg is not None and run.controller == cfg.controller:
            kw = run_stability_inputs(cfg, s['reference_m'])
        else:
            # No run info, or T_s overridden: the recorded design is not the one that ran, so
            # no linear verdict; the amplifier's limits still hold.
            kw = {'voltage_limits_v': limits, 'lsb_m': lsb, 'noise_std_m': 0.0, 'linear': None}
        m = tracking_metrics(
            s['reference_m'],
            s['reference_model_m'],
            s['measurement_m'],
            s.get('command_v'),
            run.sample_period_s,
            period_s=run.period_s,
            frequency_hz=run.frequency_hz,
            **kw,
        )
    m['preset'] = cfg.preset if cfg is not None else None
    m['controller_type'] = cfg.controller_type if cfg is not None else None
    m['waveform'] = cfg.reference.waveform if cfg is not None else None
    m['controller_state_max'] = None
    m['engine'] = None
    m['duration_s'] = run.steps * run.sample_period_s
    p = run.pairing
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
        pairing=p.method if p is not None else None,
        paired_samples=p.paired if p is not None else run.steps,
        unpaired_samples=dict(p.unpaired) if p is not None else {},
        dropped_samples=p.dropped_samples if p is not None else 0,
        warnings=list(run.warnings),
    )
    return m


def analyze(
    path: str | Path,
    *,
    frequency_hz: float | None = None,
    sample_period_s: float | None = None,
    progress: ProgressCallback | None = None,
) -> dict[str, Any]:
    """Metrics of a recorded run from its bag alone (`load_run`, then `run_metrics`).

    Returns
    -------
    dict
        The keys of ``ude-piezo simulate --json`` (``controller_state_max`` and ``engine`` are
        None: not recorded) plus ``source``, ``bag``, ``mode``, ``package_version``,
        ``recorded`` (messages per loop topic), ``missing_topics``, ``sample_period_source``,
        ``frequency_source``, ``reference_model_source``, ``config_source``,
        ``assumptions`` (sentences), the pairing keys of `run_metrics` and ``warnings``
        (sentences: what the data contradicted or lacked).
    """
    return run_metrics(
        load_run(
            path, frequency_hz=frequency_hz, sample_period_s=sample_period_s, progress=progress
        )
    )
