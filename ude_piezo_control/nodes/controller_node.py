"""``ude_controller``: the output-feedback UDE of eq. (9), or any controller type, as a ROS 2 node.

The read-only ``controller_type`` picks the controller of the contract
(:mod:`ude_piezo_control.core.controllers`): ``ude`` (default; wraps ``core.ude``) or ``pid``
(``core.pid``: the PID baseline, e.g. the Ziegler-Nichols design ``ude-piezo experiment
--controller pid`` gives it); the node declares that type's parameters, and everything below
(topics, diagnostics, input checks, tripping, re-arming) is the same for every type. A PID has
no estimator: its disturbance estimate is 0, and its y_m is the paper's reference model, so
its e_m is measured against the UDE's target. ``inverse-pi+pi`` (``core.inverse_pi``) adds the
inverse-PI feedforward of the reference ``lookahead_samples`` ahead: with
``reference_ahead_source = definition`` (how the graph runs it, lockstep only) the node
evaluates the reference definition of its ``reference_ahead.*`` parameters (those of the
reference generator) at t_(k+d), and uses it only for a sample whose received r_k equals the
definition's r_k; otherwise (``causal``, wall-clock mode, a foreign or changed reference, a
clipped or ramped sample) the feedforward takes r_k itself, d samples late; the first such
sample is reported on ``~/fault``. The UDE's harmonic suppression
(``harmonic_suppression.*``, :mod:`ude_piezo_control.core.suppression`) reads the same
definition for its feedforward (from the first sample whose r_k differs from it, its
feedforward is off and the learning goes on alone; in wall-clock mode only the learning
acts); it computes each learning block's command as the offline loop does, sample for sample,
and any parameter change, trip or re-arm starts its learning again.

Topics (relative names; SI units):

- subscribes ``displacement`` (std_msgs/Float64, m) and ``reference`` (std_msgs/Float64, m);
- publishes ``voltage`` (std_msgs/Float64, V): the saturated command u_k;
- publishes its diagnostics y_m (m), e = y_m - y (m) and the UDE's estimate of u_d (m/s), NaN
  while the controller is tripped (see below), as ``diagnostics`` says: ``per_sample`` on
  ``~/reference_model``, ``~/tracking_error`` and ``~/disturbance_estimate`` (std_msgs/Float64,
  one each per sample), ``batched`` on ``~/diagnostics`` (std_msgs/Float64MultiArray, one per
  ``diagnostics_batch_samples`` samples, each row the sample index and the three values; see
  ``ude_piezo_control.diagnostics``; the last block goes out when the loop has been idle for
  50 ms and at shutdown), or ``off``; ``auto`` (default) is batched in lockstep (three more
  publications per sample would cost the loop as much as its own four) and per sample in
  wall-clock mode;
- publishes ``~/bad_inputs`` (std_msgs/UInt64, messages refused so far) and ``~/fault``
  (std_msgs/String, transient local; an empty string when a fault is over);
- serves ``~/rearm`` (std_srvs/Trigger): leave the tripped state.

Lockstep: measurements and references are paired in arrival order (the k-th of each), and u_k
is computed as soon as both are there. With ``use_sim_time`` the node also checks /clock
against its own sample count (one more /clock delivery per sample); without it (how the graph
runs it) the reference generator checks every tick against the sample period. Wall-clock:
every measurement is answered at once with the newest reference (none is computed before the
first reference arrives); the arrival period of ``displacement`` is measured over windows of
about a second and a mismatch with ``sample_period_s`` beyond ``sample_rate_tolerance`` is
reported on ``~/fault``.

Bad input never reaches the controller states (``core.safety``): a non-finite or out-of-range
measurement makes the node hold its previous command; references are clipped to the travel,
non-finite ones replaced by the last valid one. ``~/bad_inputs`` counts refused messages (a
reference is checked once, when it arrives, however often it is used).

Tripping: a command or state that is not finite or explodes (``LinearController.fault``), or the
tracking error e_r = r - y beyond ``divergence_bound_m`` for ``divergence_time_s``, is caught
at the sample it happens: that sample's command is ``safe_voltage_v``, the states are reset,
the reason (with the sample number) goes to ``~/fault`` and the log, and every later sample is
answered with ``safe_voltage_v`` until the controller is re-armed by ``~/rearm`` or by any
accepted parameter change (e.g. a valid gain again). Control then restarts from zero states
with the reference model at the measurement, and the reference it tracks ramps from the
measurement to the actual reference over ``rearm_ramp_s`` (the stage may rest micrometres
away, held by its hysteresis: a step back would ring the stage). After the start and after a
re-arm the divergence watchdog arms once |e_r| is within its bound (or after
``divergence_grace_s``).

Silence: no measurement for ``measurement_timeout_s`` (counted from the start as well) is
reported (wall clock: once commands have been sent, ``safe_voltage_v`` is published too; in
lockstep simulated time does not advance without the plant); measurements waiting for a
reference that does not come are reported as a missing reference. An incompatible QoS on our
subscriptions is reported on ``~/fault``; in lockstep the node then exits with status 1 if no
measurement arrives within ``measurement_timeout_s``.

Limits: the command limits ``voltage_min_v``/``voltage_max_v`` must lie within the amplifier's
input limits ``input_voltage_min_v``/``input_voltage_max_v`` (read-only, the plant's hardware
values: put them in the ``/**`` section of the YAML the plant reads), and ``safe_voltage_v``
within the command limits. A params file that gives the plant other amplifier limits than the
controller's is refused at start.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Sequence

from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, UInt64
from std_srvs.srv import Trigger

from ..config import load_samples_csv
from ..core.controllers import (
    CONTROLLER_TYPES,
    SUMMARIES,
    feedforward_source,
    make_stepper,
    parameters_class,
    retune,
)
from ..core.design_model import DesignModel
from ..core.errors import ParameterError
from ..core.inverse_pi import InversePIPIParameters
from ..core.params import parameter_names
from ..core.pid import PIDParameters
from ..core.reference import ReferenceParameters, SignalSamples
from ..core.safety import ControllerSafety
from ..core.supervision import InputGuard, SamplePairer, Supervisor
from ..core.suppression import FADE_S
from ..core.ude import ControllerParameters, ControllerWatchdog, DivergenceMonitor
from ..diagnostics import DEFAULT_BATCH_SAMPLES, DiagnosticsBatcher
from ..topics import diagnostics_mode
from .common import (
    FaultReporter,
    GatedPublisher,
    NodeParameter,
    check_overrides,
    declare_common,
    declare_component,
    float64_data,
    loop_qos,
    min_subscribers_parameter,
    parameters_help,
    period_ns,
    run_node,
    set_parameters_result,
    validated_change,
)

NODE_NAME = 'ude_controller'
#: The clock check runs at sample CHECK_AT and every CHECK_MASK + 1 samples after it.
CHECK_AT = 64
CHECK_MASK = 0xFFFF
#: Samples of slack between /clock (best effort, depth 1) and our own count.
CLOCK_TOLERANCE = 4
#: Wall clock: the arrival period of displacement is measured over windows this long (s) ...
RATE_WINDOW_S = 1.0
#: ... holding at least this many samples.
RATE_MIN_SAMPLES = 20
#: Bound on references and measurement limits, m (no nanopositioner travels 1 mm).
LENGTH_BOUND_M = 1.0e-3
#: Longest timeout accepted, s.
TIMEOUT_MAX_S = 3600.0
#: Period of the input watchdog, s (wall time).
WATCHDOG_PERIOD_S = 0.05

CONTROLLER_TYPE = NodeParameter(
    'controller_type',
    'ude',
    'The controller this node runs, one of '
    + '; '.join(f'{k}: {v}' for k, v in SUMMARIES.items())
    + ". Its parameters are those of the type (the list below is the UDE's; the PID's follows)",
)

REFERENCE_AHEAD = NodeParameter(
    'reference_ahead_source',
    'causal',
    'Types with a feedforward of the reference ahead (inverse-pi+pi): definition (evaluate '
    'the reference_ahead.* definition at t_(k+d), lockstep) or causal (use r_k, d samples '
    'late)',
)
#: Prefix of the reference definition a look-ahead feedforward evaluates.
AHEAD_PREFIX = 'reference_ahead.'

PARAMETERS = (
    NodeParameter(
        'diagnostics',
        'auto',
        'How y_m, e and the disturbance estimate are published: per_sample (three Float64 '
        'topics), batched (~/diagnostics, Float64MultiArray), off, or auto (batched in '
        'lockstep, per_sample in wall-clock mode)',
    ),
    min_subscribers_parameter(what='voltage'),
    min_subscribers_parameter('min_diagnostics_subscribers', 0, 'each diagnostics topic'),
    NodeParameter(
        'diagnostics_batch_samples',
        DEFAULT_BATCH_SAMPLES,
        'Samples per ~/diagnostics message when batched',
    ),
)


def check_limits(params: Any, safety: ControllerSafety) -> None:
    """Cross-checks of the safety values against the controller's limits (ParameterError).

    ``safe_voltage_v`` within the command limits (which lie within the amplifier's), the
    measurement and reference ranges within +-1 mm, the timeout at most an hour.
    """
    lo, hi = params.voltage_min_v, params.voltage_max_v
    if not lo <= safety.safe_voltage_v <= hi:
        raise ParameterError(
            'safe_voltage_v',
            safety.safe_voltage_v,
            f'must lie within the command limits voltage_min_v .. voltage_max_v = {lo} .. {hi} V',
        )
    for name in ('measurement_min_m', 'measurement_max_m', 'reference_min_m', 'reference_max_m'):
        value = getattr(safety, name)
        if not -LENGTH_BOUND_M <= value <= LENGTH_BOUND_M:
            raise ParameterError(
                name, value, f'must be >= {-LENGTH_BOUND_M} and <= {LENGTH_BOUND_M}'
            )
    if safety.measurement_timeout_s > TIMEOUT_MAX_S:
        raise ParameterError(
            'measurement_timeout_s', safety.measurement_timeout_s, f'must be <= {TIMEOUT_MAX_S}'
        )


def params_file_amplifier(argv: Sequence[str]) -> dict[str, tuple[str, float]]:
    """Amplifier limits a ``--params-file`` gives the plant: {name: (file, value)}.

    Sections ``piezo_plant`` (any namespace) and ``/**``; later files and sections win, as for
    the plant itself.
    """
    import yaml

    found: dict[str, tuple[str, float]] = {}
    args = list(argv)
    for i, a in enumerate(args[:-1]):
        if a != '--params-file':
            continue
        try:
            with open(args[i + 1]) as fh:
                doc = yaml.safe_load(fh) or {}
        except (OSError, yaml.YAMLError):
            continue  # the node's own loading reports it
        for section, body in doc.items() if isinstance(doc, dict) else ():
            name = str(section).lstrip('/')
            if name not in ('**', '*') and name.split('/')[-1] != 'piezo_plant':
                continue
            values = body.get('ros__parameters') if isinstance(body, dict) else None
            for key in ('input_voltage_min_v', 'input_voltage_max_v'):
                if isinstance(values, dict) and isinstance(values.get(key), (int, float)):
                    found[key] = (args[i + 1], float(values[key]))
    return found


def _wall_clock() -> Any:
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


class ControllerNode(Node):
    """The controller; see the module docstring."""

    def __init__(
        self, node_name: str = NODE_NAME, argv: Sequence[str] = (), **node_kwargs: Any
    ) -> None:
        super().__init__(node_name, **node_kwargs)
        self.started_ns = time.monotonic_ns()
        self.options = declare_common(self)
        self.controller_type = CONTROLLER_TYPE.declare(self)
        if self.controller_type not in CONTROLLER_TYPES:
            raise ParameterError(
                'controller_type',
                self.controller_type,
                'must be one of ' + ', '.join(CONTROLLER_TYPES),
            )
        self.params: Any = declare_component(self, parameters_class(self.controller_type))
        self.safety: ControllerSafety = declare_component(self, ControllerSafety)
        self.watchdog: ControllerWatchdog = declare_component(self, ControllerWatchdog)
        check_limits(self.params, self.safety)
        for key, (path, value) in params_file_amplifier(argv).items():
            if value != getattr(self.params, key):
                raise ParameterError(
                    key,
                    getattr(self.params, key),
                    (
                        f'the plant gets {key} = {value} from {path}: the amplifier limits '
                        'must be the same for plant and controller (put them in the /** '
                        'section)'
                    ),
                )
        requested = PARAMETERS[0].declare(self)
        try:
            self.diagnostics_mode = diagnostics_mode(requested, self.options.mode)
        except ValueError as exc:
            reason = str(exc).split(': ', 1)[1]
            raise ParameterError('diagnostics', requested, reason) from None
        self.diagnostics = self.diagnostics_mode == 'per_sample'
        self.controller = make_stepper(self.params)
        self.feedforward = feedforward_source(self.params)
        self.ahead: SignalSamples | None = None
        self._ahead_reference: Any = None  # the definition as a function of time
        self.ahead_misses = 0  # samples whose r_k was not the definition's (causal path)
        if self.feedforward is not None or getattr(self.params, 'feedforward', False):
            self._declare_ahead()
        self.suppression = self._make_suppression(self.params)
        self.divergence = DivergenceMonitor(self.watchdog, self.params.sample_period_s)
        self.fault_reporter = FaultReporter(self)
        self.faults = self.fault_reporter.faults
        self.pub_fault = self.fault_reporter.publisher
        self._pending: Any = None
        self.changes_applied: list[tuple[int, dict[str, Any]]] = []
        self.samples = 0
        self.errors: list[str] = []
        self._warned_no_sim_time = False
        self._period_ns = period_ns(self.params.sample_period_s)
        self.finished = False
        self.exit_code = 0
        self.pairer = SamplePairer()
        self.guard = InputGuard(self.safety)
        self.supervisor = Supervisor(
            self.controller,
            self.divergence,
            self.safety,
            self.params.sample_period_s,
            self.watchdog.rearm_ramp_s,
            self.feedforward,
            self._feedforward_input,
            self.suppression,
        )
        self._latest_r: float | None = None
        self.trips: list[tuple[int, str]] = []
        self._rearm: str | None = None
        qos = loop_qos(self.options.qos_reliability)
        self._u = Float64()
        self._ym = Float64()
        self._e = Float64()
        self._d = Float64()
        fr = self.fault_reporter
        # Lockstep: the voltage publisher exists once both inputs have found their publishers
        # (GatedPublisher notes): the plant does not tick before this node can hear sample 0.
        self.pub_u = GatedPublisher(
            self,
            Float64,
            'voltage',
            qos,
            PARAMETERS[1].declare(self),
            fr,
            create_when=self._inputs_found if self.options.mode == 'lockstep' else None,
        )
        n_diag = PARAMETERS[2].declare(self)
        for name in ('min_subscribers', 'min_diagnostics_subscribers'):
            value = self.get_parameter(name).value
            if not isinstance(value, int) or value < 0:
                raise ParameterError(name, value, 'must be an integer >= 0')
        if self.diagnostics:
            self.pub_ym = GatedPublisher(self, Float64, '~/reference_model', qos, n_diag)
            self.pub_e = GatedPublisher(self, Float64, '~/tracking_error', qos, n_diag)
            self.pub_d = GatedPublisher(self, Float64, '~/disturbance_estimate', qos, n_diag)
        batch = PARAMETERS[3].declare(self)
        self.batcher: DiagnosticsBatcher | None = None
        if self.diagnostics_mode == 'batched':
            if not isinstance(batch, int) or not 1 <= batch <= 1_000_000:
                raise ParameterError(
                    'diagnostics_batch_samples', batch, 'must be an integer in 1..1000000'
                )
            self.pub_diag = GatedPublisher(self, Float64MultiArray, '~/diagnostics', qos, n_diag)
            self.batcher = DiagnosticsBatcher(
                lambda m: self.pub_diag.publish(m),
                Float64MultiArray,
                MultiArrayDimension,
                batch,
            )
        self._samples_seen = 0
        self.lockstep = self.options.mode == 'lockstep'
        on_y, on_r = (
            (self._on_y, self._on_r) if self.lockstep else (self._on_y_wall, self._on_r_wall)
        )
        self.sub_y = self.create_subscription(
            Float64,
            'displacement',
            on_y,
            qos,
            event_callbacks=fr.subscription_events('displacement', qos),
            raw=True,
        )
        self.sub_r = self.create_subscription(
            Float64,
            'reference',
            on_r,
            qos,
            event_callbacks=fr.subscription_events('reference', qos),
            raw=True,
        )
        self.pub_bad = self.create_publisher(UInt64, '~/bad_inputs', 10)
        self._bad_msg = UInt64()
        self.commands_sent = 0
        self._silent = False
        self._reference_missing = False
        self._last_y_ns: int = self.started_ns
        self._last_r_ns: int = self.started_ns
        self._y_count = 0
        self._y_count_seen = 0
        self._r_count = 0
        self._r_count_seen = 0
        self._rate_window: tuple[int, int] | None = None
        self._rate_mismatch = False
        self.measured_period_s: float | None = None
        self._watchdog_timer = self.create_timer(
            WATCHDOG_PERIOD_S, self._check_inputs, clock=_wall_clock()
        )
        self.rearm_service = self.create_service(Trigger, '~/rearm', self._on_rearm)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self, renamed=type(self.params).RENAMED)

    def _inputs_found(self) -> bool:
        subs = [getattr(self, name, None) for name in ('sub_r', 'sub_y')]
        return all(s is not None and s.get_publisher_count() >= 1 for s in subs)

    # -- input validation (core.supervision.InputGuard decides; the node logs) -------
    @property
    def tripped(self) -> str | None:
        """The reason of the trip in force (None: running)."""
        return self.supervisor.tripped

    @property
    def bad_measurements(self) -> int:
        return self.guard.bad_measurements

    @property
    def bad_references(self) -> int:
        return self.guard.bad_references

    @property
    def clipped_references(self) -> int:
        return self.guard.clipped_references

    def _valid_y(self, y: float) -> bool:
        if self.guard.measurement_ok(y):
            return True
        s = self.safety
        self.get_logger().warning(
            f'invalid measurement {y!r} m (valid: {s.measurement_min_m}..'
            f'{s.measurement_max_m}); holding {self.supervisor.held} V '
            f'[{self.bad_measurements} so far]',
            throttle_duration_sec=1.0,
        )
        self._publish_bad()
        return False

    def _clean_r(self, r: float) -> float:
        # Called once per arriving reference message (so ~/bad_inputs counts messages).
        value, event = self.guard.reference(r)
        if event == 'nonfinite':
            self.get_logger().warning(
                f'non-finite reference {r!r} ignored', throttle_duration_sec=1.0
            )
            self._publish_bad()
        elif event == 'clipped':
            s = self.safety
            self.get_logger().warning(
                f'reference {r!r} m outside the travel {s.reference_min_m}..'
                f'{s.reference_max_m} m: clipped [{self.clipped_references} so far]',
                throttle_duration_sec=1.0,
            )
        return value

    def _publish_bad(self) -> None:
        self._bad_msg.data = self.guard.refused
        self.pub_bad.publish(self._bad_msg)

    # -- watchdog of the inputs (wall time) -------------------------------------------
    def _check_inputs(self) -> None:
        # Counts, not time stamps, per sample: the watchdog notes when a count moved.
        now = time.monotonic_ns()
        timeout = self.safety.measurement_timeout_s
        if self.batcher is not None:
            # No sample for a watchdog period: the loop is idle (a lockstep run ended or
            # stalled): the last block goes out now rather than at shutdown.
            if self.samples == self._samples_seen and self.batcher.pending:
                self.batcher.flush()
            self._samples_seen = self.samples
        if self._r_count != self._r_count_seen:
            self._r_count_seen = self._r_count
            self._last_r_ns = now
            if self._reference_missing:
                self._reference_missing = False
                self.fault_reporter.clear('reference is back: control resumed')
        if self._y_count != self._y_count_seen:
            self._y_count_seen = self._y_count
            self._last_y_ns = now
            if self._silent:
                self._silent = False
                self.fault_reporter.clear('plant is back: control resumed')
            if not self.lockstep:
                self._check_rate(now)
        else:
            self._rate_window = None  # a gap: start measuring the rate afresh
        self._check_reference(now, timeout)
        self._check_qos(now, timeout)
        silent_s = (now - self._last_y_ns) * 1e-9
        waiting = bool(self.pairer.waiting_measurements) or (
            not self.lockstep and self._latest_r is None and self._y_count > 0
        )
        if silent_s <= timeout or self._silent or waiting:
            return
        self._silent = True
        since = 'since the start' if self._y_count == 0 else 'since the last one'
        reason = (
            f'plant silent: no measurement on {self.sub_y.topic_name} for '
            f'{silent_s:.3f} s {since} (timeout {timeout} s)'
        )
        if not self.lockstep and self.commands_sent:
            self._u.data = self.safety.safe_voltage_v
            self.pub_u.publish(self._u)
            reason += f': published the safe voltage {self.safety.safe_voltage_v} V'
        self.fault_reporter.report(reason)

    def _check_reference(self, now: int, timeout: float) -> None:
        if self._reference_missing:
            return
        quiet_s = (now - self._last_r_ns) * 1e-9
        if quiet_s <= timeout:
            return
        if self.lockstep and self.pairer.waiting_measurements:
            what = (
                f'{self.pairer.waiting_measurements} measurement(s) wait for their reference: '
                'the loop stands still'
            )
        elif not self.lockstep and self._latest_r is None and self._y_count > 0:
            what = f'{self._y_count} measurement(s) arrived and were not answered'
        else:
            return
        self._reference_missing = True
        since = 'since the start' if self._r_count == 0 else 'since the last one'
        self.fault_reporter.report(
            f'reference missing: no message on {self.sub_r.topic_name} for {quiet_s:.3f} '
            f's {since} (timeout {timeout} s); {what}'
        )

    def _check_qos(self, now: int, timeout: float) -> None:
        # Lockstep: a loop input that meets only incompatible publishers never arrives.
        if not self.lockstep or self.errors:
            return
        counts = {'displacement': self._y_count, 'reference': self._r_count}
        for topic, since in self.fault_reporter.starved.items():
            if counts.get(topic) == 0 and (now - since) * 1e-9 > timeout:
                self._fail(
                    f'no message on {topic} within measurement_timeout_s = '
                    f'{timeout} s of an incompatible QoS: stopping; '
                    + '; '.join(self.fault_reporter.incompatible.values())
                )
                return

    def _check_rate(self, now: int) -> None:
        if self._rate_window is None:
            self._rate_window = (now, self._y_count)
            return
        t0, n0 = self._rate_window
        dt, dn = (now - t0) * 1e-9, self._y_count - n0
        if dt < RATE_WINDOW_S or dn < RATE_MIN_SAMPLES:
            return
        self._rate_window = (now, self._y_count)
        period = dt / dn
        self.measured_period_s = period
        ts, tol = self.params.sample_period_s, self.watchdog.sample_rate_tolerance
        ratio = period / ts
        off = not 1.0 / (1.0 + tol) <= ratio <= 1.0 + tol
        if off and not self._rate_mismatch:
            self._rate_mismatch = True
            self.fault_reporter.report(
                f'sample rate mismatch: {self.sub_y.topic_name} arrives every '
                f'{period:.4g} s on average ({dn} samples in {dt:.2f} s), but '
                f'sample_period_s = {ts:g} s (ratio {ratio:.3g}, tolerance '
                f'{1.0 / (1.0 + tol):.3g} .. {1.0 + tol:.3g}): the discrete controller does '
                'not match the plant'
            )
        elif not off and self._rate_mismatch:
            self._rate_mismatch = False
            self.fault_reporter.clear(f'sample rate matches again ({period:.4g} s)')

    # -- samples ----------------------------------------------------------------------
    # The loop's subscriptions are raw: each callback gets the serialized message.
    def _on_y(self, msg: bytes) -> None:
        self._y_count += 1
        pair = self.pairer.measurement(float64_data(msg))
        if pair is not None:
            self._compute(*pair)

    def _on_r(self, msg: bytes) -> None:
        self._r_count += 1
        r = float64_data(msg)
        s = self.safety
        if not s.reference_min_m <= r <= s.reference_max_m:  # NaN fails too
            r = self._clean_r(r)
        pair = self.pairer.reference(r)
        if pair is not None:
            self._compute(*pair)

    def _on_y_wall(self, msg: bytes) -> None:
        self._y_count += 1
        if self._latest_r is not None:
            self._compute(self._latest_r, float64_data(msg))

    def _on_r_wall(self, msg: bytes) -> None:
        self._r_count += 1
        self._latest_r = self._clean_r(float64_data(msg))

    def _compute(self, r: float, y: float) -> None:
        if self.errors:
            return
        if self._pending is not None:
            self._apply_pending()
        s = self.safety
        sup = self.supervisor
        if self._rearm is not None:
            if s.measurement_min_m <= y <= s.measurement_max_m:
                sup.last_y = y  # where the stage is now: the restart starts there
            self._do_rearm()
        if self.lockstep and (self.samples & CHECK_MASK) == CHECK_AT:
            self._check_clock()
        valid = s.measurement_min_m <= y <= s.measurement_max_m
        if not valid and sup.tripped is None:
            valid = self._valid_y(y)  # counts, logs and publishes the refusal
        if self.ahead is not None and self.suppression is not None:
            self._check_suppression_reference(r)
        u, what, reason = sup.step(r, y, valid, self.samples)
        if reason is not None:
            self._tripped_now(reason)
        self._u.data = u
        self.pub_u.publish(self._u)
        self.commands_sent += 1
        c = self.controller
        if what == 'safe':
            # nothing computed: the diagnostics are NaN
            ym = e = d = math.nan
        else:
            ym, e, d = c.reference_model, c.tracking_error, c.disturbance_estimate
        if self.batcher is not None:
            self.batcher.add(self.samples, ym, e, d)
        elif self.diagnostics:
            self._ym.data, self._e.data, self._d.data = ym, e, d
            self.pub_ym.publish(self._ym)
            self.pub_e.publish(self._e)
            self.pub_d.publish(self._d)
        self.samples += 1

    def _declare_ahead(self) -> None:
        source = REFERENCE_AHEAD.declare(self)
        if source not in ('causal', 'definition'):
            raise ParameterError(
                'reference_ahead_source', source, "must be 'causal' or 'definition'"
            )
        if source == 'causal':
            return
        rp = declare_component(self, ReferenceParameters, prefix=AHEAD_PREFIX)
        if rp.sample_period_s != self.params.sample_period_s:
            raise ParameterError(
                AHEAD_PREFIX + 'sample_period_s',
                rp.sample_period_s,
                f'must equal the controller sample_period_s = {self.params.sample_period_s}',
            )
        if self.options.mode != 'lockstep':
            self.get_logger().warning(
                'reference_ahead_source = definition needs lockstep (sample k is t_k = k T_s); '
                'in wall-clock mode the feedforward takes r_k (causal path)'
            )
            return
        self._ahead_reference = rp.build(load_samples_csv)
        self.ahead = SignalSamples(self._ahead_reference, rp.sample_period_s)

    def _make_suppression(self, params: Any) -> Any:
        make = getattr(params, 'suppression', None)
        return None if make is None else make(self._ahead_reference)

    def _check_suppression_reference(self, r: float) -> None:
        # The suppression's feedforward holds while r_k is the definition's (module notes).
        ahead, k, sup = self.ahead, self.samples, self.suppression
        if ahead is None or not sup.feedforward_on or ahead.value_at(k) == r:
            return
        self.ahead_misses += 1
        sup.drop_reference(k)
        self.fault_reporter.report(
            f'reference at sample {k} is {r!r} m, its definition ({AHEAD_PREFIX}*) gives '
            f"{ahead.value_at(k)!r} m: the harmonic suppression's feedforward fades out over "
            f"{FADE_S * 1e3:g} ms from here, the UDE's own model feedforward back in (the "
            'learning goes on)'
        )

    def _feedforward_input(self, r: float) -> float:
        # x_k of the feedforward: r_(k+d) from the definition while it is the reference the
        # node receives, else r_k (module notes).
        ahead, k = self.ahead, self.samples
        if ahead is not None and ahead.value_at(k) == r:
            return ahead.value_at(k + self.feedforward.lookahead_samples)
        if ahead is not None:
            self.ahead_misses += 1
            if self.ahead_misses == 1:
                self.fault_reporter.report(
                    f'reference at sample {k} is {r!r} m, its definition '
                    f'({AHEAD_PREFIX}*) gives {ahead.value_at(k)!r} m: the feedforward uses '
                    'r_k (causal path, d samples late) while they differ'
                )
        return r

    def _tripped_now(self, reason: str) -> None:
        k = self.samples
        self.trips.append((k, reason))
        self.fault_reporter.report(
            f'{reason} at sample {k}: states reset, publishing the safe voltage '
            f'{self.safety.safe_voltage_v} V until re-armed (~/rearm or a parameter change)'
        )

    def _do_rearm(self) -> None:
        why, self._rearm = self._rearm, None
        ramp = self.supervisor.rearm()
        if ramp is None:
            return
        self.fault_reporter.clear(
            f're-armed by {why} at sample {self.samples}: control restarts from zero '
            f'states, the reference ramped from the measurement {self.supervisor.last_y:.4g} m '
            f'over {ramp} samples'
        )

    def _on_rearm(self, request: Any, response: Any) -> Any:
        if self.tripped is None:
            response.success = True
            response.message = 'not tripped: nothing to re-arm'
            return response
        self._rearm = '~/rearm'
        response.success = True
        response.message = (
            f're-armed: control restarts at the next sample (it was tripped by: {self.tripped})'
        )
        return response

    def _check_clock(self) -> None:
        # The plant's /clock says t_k; our own count says k T_s: they disagree when the
        # plant samples with another period (the discretisation would then be wrong).
        clock = self.get_clock()
        if not getattr(clock, 'ros_time_is_active', False):
            if not self._warned_no_sim_time:
                self._warned_no_sim_time = True
                self.get_logger().debug(
                    'lockstep without use_sim_time: this node does not check /clock '
                    'against its sample count (our reference generator checks every tick '
                    'against the sample period; -p use_sim_time:=true checks here too)'
                )
            return
        now = clock.now().nanoseconds
        k = self.samples
        if now == 0:
            return  # no /clock (a plant that does not publish one): nothing to compare
        if abs(now - k * self._period_ns) > CLOCK_TOLERANCE * self._period_ns:
            self._fail(
                f'/clock is at {now} ns at sample {k}, but {k} samples of our '
                f'T_s = {self._period_ns} ns are {k * self._period_ns} ns: the '
                'plant runs with another sample period; stopping'
            )

    def _fail(self, reason: str) -> None:
        self.errors.append(reason)
        self.fault_reporter.report(reason)
        self.exit_code = 1
        on_finished = getattr(self, 'on_finished', None)
        if on_finished is not None:
            on_finished()  # the executable ends with status 1 and the reason

    # -- parameters -------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Any]) -> Any:
        names = {p.name for p in params}
        try:
            new = validated_change(self._pending or self.params, params)
            if new is not self.params:
                make_stepper(new)  # the realisation exists (e.g. no singular design)
            safety = validated_change(self.safety, params)
            watchdog = validated_change(self.watchdog, params)
            check_limits(new, safety)
        except (ParameterError, ValueError) as exc:  # LinAlgError is a ValueError
            return set_parameters_result(False, str(exc))
        self.safety = self.guard.safety = self.supervisor.safety = safety
        if watchdog is not self.watchdog:
            self.watchdog = watchdog
            self.divergence.configure(watchdog, self.params.sample_period_s)
            self.supervisor.rearm_ramp_s = watchdog.rearm_ramp_s
        if new is not self.params:
            self._pending = new
        ours = names & (
            set(parameter_names(type(self.params)))
            | set(parameter_names(ControllerSafety))
            | set(parameter_names(ControllerWatchdog))
        )
        if ours and self.tripped is not None:
            self._rearm = 'a parameter change (' + ', '.join(sorted(ours)) + ')'
        return set_parameters_result(True)

    def _apply_pending(self) -> None:
        new, self._pending = self._pending, None
        assert new is not None
        old = self.params.as_dict()
        changed = {k: v for k, v in new.as_dict().items() if v != old[k]}
        retune(self.controller, new)
        self.params = new
        self.suppression = self._make_suppression(new)  # it learns again
        self.supervisor.suppression = self.suppression
        self.changes_applied.append((self.samples, changed))
        self.get_logger().info(
            f'parameters applied at sample {self.samples}: '
            + ', '.join(f'{k}={v}' for k, v in changed.items())
        )

    def flush_diagnostics(self) -> None:
        """Publish the diagnostics collected so far (batched mode; else nothing)."""
        if self.batcher is not None:
            self.batcher.flush()

    def final_report(self) -> None:
        self.flush_diagnostics()
        parts = [f'{self.samples} commands computed']
        if self.trips:
            parts.append(
                f'tripped {len(self.trips)} time(s), first at sample '
                f'{self.trips[0][0]}: {self.trips[0][1]}'
            )
        if self.tripped is not None:
            parts.append('ended tripped (safe voltage)')
        bad = self.bad_measurements + self.bad_references
        if bad:
            parts.append(f'{bad} bad input message(s)')
        if self.faults:
            parts.append(f'{len(self.faults)} fault report(s), last: {self.faults[-1]}')
        sys.stderr.write(f'{self.get_name()}: ' + '; '.join(parts) + '\n')


def make_node(
    node_name: str = NODE_NAME, argv: Sequence[str] = (), **node_kwargs: Any
) -> ControllerNode:
    """Create the controller node (``argv``: the command line, for its ``--params-file``)."""
    return ControllerNode(node_name, argv=argv, **node_kwargs)


HELP_PARAMETERS = (
    parameters_help(
        (ControllerParameters, ControllerSafety, ControllerWatchdog),
        (CONTROLLER_TYPE, *PARAMETERS),
    )
    + "\n\nwith controller_type:=pid, these instead of the UDE's (safety, watchdog and the "
    'others as above):\n'
    + parameters_help((PIDParameters,)).split('\n', 1)[1]
    + '\n\nwith controller_type:=inverse-pi+pi, the above and:\n'
    + parameters_help(
        (InversePIPIParameters,),
        (REFERENCE_AHEAD,),
        skip=(PIDParameters, DesignModel),
        common=False,
    ).split('\n', 1)[1]
    + '\n  and with reference_ahead_source:=definition every parameter of the reference\n'
    f'  generator (reference_node --help) prefixed {AHEAD_PREFIX!r}'
)


def main(argv: list[str] | None = None) -> int:
    """Executable ``controller_node``."""
    args = list(sys.argv if argv is None else argv)
    return run_node(lambda: make_node(argv=args), argv, __doc__ or '', HELP_PARAMETERS)


if __name__ == '__main__':
    sys.exit(main())
