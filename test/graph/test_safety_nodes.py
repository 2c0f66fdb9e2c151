"""Safety under faults, against the executables, with clients written here (plain rclpy).

Every node under test runs as its own process (``plant_node``, ``reference_node``,
``controller_node``, ``recorder_node``), started with the shipped YAML files; this process
talks to them only through topics, services and parameter services, as an outside tool would.

The main lockstep scenario (one graph, used by several tests) runs the paper's 1100 Hz
experiment and, while it runs:

1. sends run-time parameter bombs to every node (1e308 noise, gain and amplitude, +-1e6 V
   limits, a 1e6 V safe voltage, 13 V against the amplifier's 12 V): each must be refused with
   the field named, and the loop must go on as before (checked sample for sample against the
   offline core up to the next change);
2. sets b = 1e-3 and a = 1e9 (valid, but the states explode within samples): the controller
   trips at the sample (``exploding``), holds the safe voltage, and a valid set re-arms it:
   control comes back and tracks;
3. multiplies k by 20: the watchdog must trip no later than its rules say (|e_r| = |r - y|
   beyond its bound for divergence_time_s, found here with numpy from the recorded r and y;
   the command slewing by more than command_slew_bound_v), then hold the safe voltage, the
   stage never more than 1 um outside its travel;
4. re-arms by ``~/rearm`` with the gain still x20: it trips again, where the rule says;
5. sets k back (a parameter change re-arms);
6. SIGINT to all four processes: exit 0, no traceback, final reports, a finished bag.

What the x20 gain shows: the 2 um divergence bound (above every shipped design's start-up
transient, 1.18 um) is reached ~26 samples after the change, when the 12 kHz oscillation has
already taken the stage micrometres below the travel; the command's slew (0.1 V a sample,
2.2x the largest normal change) trips within a few samples of the change, and the stage stays
within 1 um of its travel (checked).
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ude_test_domains as domains

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / 'config'
TS = 1.0e-5
TRAVEL_M = (0.0, 38.0e-6)
AMPLIFIER_V = (-2.0, 12.0)
PAPER_K = 200000.0
BOUND_M = 2.0e-6  # the controller's default divergence_bound_m
SLEW_V = 0.1  # and command_slew_bound_v
DIVERGENCE_TIME_S = 5.0e-5  # and divergence_time_s: 5 samples of 10 us
GRACE_S = 0.01  # and divergence_grace_s
RAMP = 500  # rearm_ramp_s = 5 ms: samples of the reference ramp after a re-arm


def exe(name):
    path = Path(sys.executable).parent / name
    assert path.exists(), f'{name} is not installed next to {sys.executable}'
    return str(path)


def loop_qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def fault_qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


class Outside:
    """A plain rclpy node of the test: subscribers, publishers, parameter and service clients."""

    def __init__(self, domain_id, name='outside_probe'):
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.node import Node

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node(name, context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.got = {}
        self.subs = {}
        self.clients = {}

    def listen(self, topic, msg_type=None, qos=None):
        from std_msgs.msg import Float64

        self.got[topic] = []
        self.subs[topic] = self.node.create_subscription(
            msg_type or Float64, topic, lambda m: self.got[topic].append(m.data), qos or loop_qos()
        )

    def spin_until(self, predicate, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def wait(self, future, timeout_s=20.0):
        assert self.spin_until(future.done, timeout_s), 'no answer from the node'
        return future.result()

    def call(self, send, tries=4, timeout_s=5.0):
        """``send()`` again until an answer comes (only for calls that may be repeated).

        A service seen by a new client may not yet see the client's response reader: the
        first answers can be lost (DDS discovery is not symmetric in time).
        """
        for _ in range(tries):
            future = send()
            if self.spin_until(future.done, timeout_s):
                return future.result()
        raise AssertionError(f'no answer after {tries} tries')

    def parameter_client(self, node):
        from rclpy.parameter import Parameter
        from rclpy.parameter_client import AsyncParameterClient

        if node not in self.clients:
            client = AsyncParameterClient(self.node, node)
            assert client.wait_for_services(timeout_sec=20.0)
            # Each service its own answer path: warm each up with calls that change nothing
            # (an undeclared parameter is refused).
            probe = [Parameter('undeclared_probe', value=1.0)]
            self.call(lambda: client.get_parameters(['mode']))
            assert not self.call(lambda: client.set_parameters(probe)).results[0].successful
            assert not self.call(lambda: client.set_parameters_atomically(probe)).result.successful
            self.clients[node] = client
        return self.clients[node]

    def set_parameters(self, node, atomic=False, **values):
        from rclpy.parameter import Parameter

        client = self.parameter_client(node)
        params = [Parameter(k, value=v) for k, v in values.items()]
        if atomic:
            return [self.wait(client.set_parameters_atomically(params)).result]
        return self.wait(client.set_parameters(params)).results

    def get_parameters(self, node, *names):
        client = self.parameter_client(node)
        return self.call(lambda: client.get_parameters(list(names))).values

    def trigger_client(self, service):
        """A Trigger client whose answer path works (warmed up by calls that must be safe)."""
        from std_srvs.srv import Trigger

        if service not in self.clients:
            client = self.node.create_client(Trigger, service)
            assert client.wait_for_service(timeout_sec=20.0)
            self.call(lambda: client.call_async(Trigger.Request()))
            self.clients[service] = client
        return self.clients[service]

    def trigger(self, service):
        from std_srvs.srv import Trigger

        return self.wait(self.trigger_client(service).call_async(Trigger.Request()))

    def close(self):
        # The executor first: a node still added to an EventsExecutor keeps its DDS endpoints
        # after destroy_node (found alive minutes later: this node's best-effort /reference
        # publisher met test_loopback's graph in the same domain).
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def start(args, domain_id, **kw):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    return subprocess.Popen(
        args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw
    )


def interrupt(procs, timeout_s=20.0):
    """SIGINT each (started by this test, by pid); return {name: (returncode, stderr)}."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    out = {}
    for name, p in procs.items():
        try:
            _, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
            err += '\n[killed: SIGINT ignored]'
        out[name] = (p.returncode, err)
    return out


def params_file(tmp_path, name, sections):
    import yaml

    path = tmp_path / name
    path.write_text(
        yaml.safe_dump({node: {'ros__parameters': values} for node, values in sections.items()})
    )
    return str(path)


def first_trip(r, y, start, bound, n, grace, ramp=0):
    """The sample where the watchdog, (re)started at ``start``, must trip (None: never).

    After a re-arm (``ramp`` > 0) the reference the controller tracks is
    y_start + (r_k - y_start) i / ramp for the i-th sample i < ramp. The watchdog arms at the
    first sample with |r - y| <= bound, or after ``grace`` samples; armed, it trips at the
    end of n consecutive samples with |r - y| > bound.
    """
    r, y = np.array(r, dtype=float), np.asarray(y, dtype=float)
    if ramp:
        i = np.arange(min(ramp, r.size - start))
        r[start : start + i.size] = y[start] + (r[start : start + i.size] - y[start]) * (i / ramp)
    beyond = np.abs(r - y) > bound
    within = np.flatnonzero(~beyond[start:])
    armed = start + min(int(within[0]) if within.size else grace, grace)
    run = 0
    for k in range(armed, beyond.size):
        run = run + 1 if beyond[k] else 0
        if run >= n:
            return k
    return None


def changed_at(stderr, text):
    """Samples at which the controller's log says it applied a change containing ``text``."""
    return applied_at(stderr, 'parameters applied', rest=text)


def applied_at(stderr, what, rest=''):
    """Sample numbers the controller's log lines give for ``what`` (its own account)."""
    found = []
    for line in stderr.splitlines():
        m = (
            re.search(r'\]: ' + what + r' at sample (\d+)', line)
            if line.startswith('[') and rest in line
            else None
        )
        if m:
            found.append(int(m.group(1)))
    return found


# -- the lockstep scenario ------------------------------------------------------------------

BOMBS = [  # (node, parameter, value, field the refusal must name)
    ('/piezo_plant', 'sensor_noise_std_m', 1e308, 'sensor_noise_std_m'),
    ('/ude_controller', 'error_gain_per_s', 1e308, 'error_gain_per_s'),
    ('/ude_controller', 'voltage_min_v', -1e6, 'voltage_min_v'),
    ('/ude_controller', 'voltage_max_v', 1e6, 'voltage_max_v'),
    ('/ude_controller', 'voltage_max_v', 13.0, 'voltage_max_v'),  # above the amplifier's 12 V
    ('/ude_controller', 'safe_voltage_v', 1e6, 'safe_voltage_v'),
    ('/piezo_plant', 'safe_voltage_v', 1e6, 'safe_voltage_v'),
    ('/reference_generator', 'amplitude_m', 1e308, 'amplitude_m'),
    ('/reference_generator', 'amplitude_m', 40e-6, 'amplitude_m'),  # more than the travel
]


@pytest.fixture(scope='module')
def lockstep_run(tmp_path_factory):
    """Run the scenario of the module notes once; return what the outside saw and the logs."""
    domain = domains.next_domain()
    tmp = tmp_path_factory.mktemp('safety')
    bag = tmp / 'bag'
    extra = params_file(
        tmp,
        'extra.yaml',
        {
            'piezo_plant': {
                'mode': 'lockstep',
                'min_subscribers': 3,
                'min_clock_subscribers': 4,
                'start_settle_s': 0.5,
            },
            'reference_generator': {'use_sim_time': True, 'min_subscribers': 3},
            'ude_controller': {
                'use_sim_time': True,
                'min_subscribers': 3,
                'min_diagnostics_subscribers': 1,
            },
        },
    )
    files = [
        '--params-file',
        str(CONFIG / 'plant_default.yaml'),
        '--params-file',
        str(CONFIG / 'paper_1100hz.yaml'),
        '--params-file',
        extra,
    ]
    out = Outside(domain)
    for topic in ('/reference', '/displacement', '/voltage'):
        out.listen(topic)
    from std_msgs.msg import String

    out.listen('/ude_controller/fault', String, fault_qos())
    procs = {
        'recorder_node': start(
            [exe('recorder_node'), '--ros-args', '-p', f'bag_directory:={bag}'], domain
        ),
        'reference_node': start([exe('reference_node'), '--ros-args', *files], domain),
        'controller_node': start([exe('controller_node'), '--ros-args', *files], domain),
        'plant_node': start([exe('plant_node'), '--ros-args', *files], domain),
    }
    events = {}
    y = out.got['/displacement']
    faults = out.got['/ude_controller/fault']

    def at_least(n, timeout_s=60.0):
        assert out.spin_until(lambda: len(y) >= n, timeout_s), (
            f'the loop stands at {len(y)} samples ({n} awaited)'
        )

    def wait_fault(words, timeout_s=60.0):
        words = (words,) if isinstance(words, str) else words
        assert out.spin_until(lambda: any(w in f for f in faults for w in words), timeout_s), (
            f'none of {words!r} on ~/fault: {faults}'
        )
        faults.clear()

    try:
        at_least(1000, 90.0)
        out.trigger_client('/ude_controller/rearm')  # not tripped: answered, nothing changes
        events['bombs'] = [
            (node, name, value, field, out.set_parameters(node, **{name: value})[0])
            for node, name, value, field in BOMBS
        ]
        events['k_type'] = out.set_parameters('/ude_controller', error_gain_per_s=200000)[0]
        events['k_after_int'] = out.get_parameters('/ude_controller', 'error_gain_per_s')[0]
        events['after_bombs'] = out.get_parameters(
            '/ude_controller',
            'voltage_min_v',
            'voltage_max_v',
            'safe_voltage_v',
            'error_gain_per_s',
        )
        at_least(len(y) + 1000)
        # 2. b = 1e-3 m/(V s), a = 1e9 rad/s: valid, but the states explode.
        events['explode'] = out.set_parameters(
            '/ude_controller',
            atomic=True,
            **{
                'design_model.first_order_gain_m_per_v_s': 1e-3,
                'design_model.first_order_pole_rad_s': 1e9,
            },
        )
        # A command jumping by volts trips the slew rule before the states reach 1e6 V.
        wait_fault(('exploding', 'command slew'))
        at_least(len(y) + 300)
        events['valid'] = out.set_parameters(
            '/ude_controller',
            atomic=True,
            **{
                'design_model.first_order_gain_m_per_v_s': 0.26 * math.pi,
                'design_model.first_order_pole_rad_s': 60000.0 * math.pi,
            },
        )
        at_least(len(y) + 3000)
        # 3. x20 gain: the divergence watchdog.
        events['x20'] = out.set_parameters('/ude_controller', error_gain_per_s=20 * PAPER_K)[0]
        wait_fault(('divergence', 'command slew'))
        at_least(len(y) + 300)  # stays safe
        # 4. re-armed by the service, the gain still x20: it trips again.
        events['rearm'] = out.trigger('/ude_controller/rearm')
        wait_fault(('divergence', 'command slew'))
        at_least(len(y) + 300)
        # 5. the paper's gain again: the parameter change re-arms the controller.
        events['k_back'] = out.set_parameters('/ude_controller', error_gain_per_s=PAPER_K)[0]
        at_least(len(y) + 2000)
    finally:
        results = interrupt(procs)
        out.spin_until(lambda: False, 0.3)  # what is still in flight
        out.close()
    n = min(len(out.got[t]) for t in ('/reference', '/displacement', '/voltage'))
    signals = {t: np.array(out.got[t][:n]) for t in ('/reference', '/displacement', '/voltage')}
    return {'signals': signals, 'events': events, 'results': results, 'bag': bag, 'faults': faults}


def test_runtime_parameter_bombs_are_refused_with_the_field(lockstep_run):
    ev = lockstep_run['events']
    for node, name, value, field, result in ev['bombs']:
        assert not result.successful, f'{node} accepted {name} = {value}'
        assert field in result.reason and len(result.reason.splitlines()) == 1, result.reason
    mn, mx, safe, k = (v.double_value for v in ev['after_bombs'])
    assert (mn, mx, safe, k) == (-2.0, 12.0, 0.0, PAPER_K)  # nothing was changed


def test_an_integer_set_on_a_float_parameter_keeps_the_double_type(lockstep_run):
    from rcl_interfaces.msg import ParameterType

    ev = lockstep_run['events']
    assert ev['k_type'].successful
    assert ev['k_after_int'].type == ParameterType.PARAMETER_DOUBLE
    assert ev['k_after_int'].double_value == PAPER_K


def marks(run):
    """Sample numbers of the scenario's steps, from the controller's log."""
    err = run['results']['controller_node'][1]
    m = {
        'bad': changed_at(err, 'design_model.first_order_pole_rad_s=1000000000.0')[0],
        'good': changed_at(err, 'design_model.first_order_pole_rad_s=188495')[0],
        'x20': changed_at(err, 'error_gain_per_s=4000000.0')[0],
        'slewed': applied_at(err, 'command slew: .*'),
        'rearms': applied_at(err, 're-armed by .*?'),
    }
    trips = sorted(
        applied_at(err, '.*\\(exploding\\)') + applied_at(err, 'divergence: .*') + m['slewed']
    )
    m['exploded'] = [k for k in trips if m['bad'] <= k < m['good']]
    m['diverged'] = [k for k in trips if k >= m['x20']]  # the slew rule may trip at once
    m['back'] = [k for k in changed_at(err, 'error_gain_per_s=200000.0') if k > m['x20']][0]
    return m


def test_the_loop_is_the_offline_one_until_the_first_change(lockstep_run):
    # The refused bombs changed nothing: up to the exploding parameters the graph equals the
    # offline core (the paper's 1100 Hz experiment), sample for sample.
    from ude_piezo_control.config import build_config
    from ude_piezo_control.core.simulate import simulate

    k = marks(lockstep_run)['bad']
    s = lockstep_run['signals']
    cfg = build_config(files=[CONFIG / 'plant_default.yaml', CONFIG / 'paper_1100hz.yaml'])
    core = simulate(cfg.plant, cfg.controller, cfg.reference.build(), steps=k)
    assert k > 2000
    assert np.array_equal(s['/voltage'][:k], core.command_v)
    assert np.array_equal(s['/displacement'][:k], core.measurement_m)


def test_exploding_state_trips_at_the_sample_and_valid_parameters_bring_control_back(lockstep_run):
    s = lockstep_run['signals']
    r, y, u = s['/reference'], s['/displacement'], s['/voltage']
    ev = lockstep_run['events']
    assert all(res.successful for res in ev['explode'] + ev['valid'])
    m = marks(lockstep_run)
    (trip,) = m['exploded']
    assert m['bad'] <= trip < m['bad'] + 50
    assert np.all(u[trip : m['good']] == 0.0)  # the safe voltage from that very sample on
    assert m['rearms'][0] == m['good']  # the valid set re-armed it
    # Control is back: before the x20 gain, 1000 samples track the reference within 0.2 um
    # (the restart transient is over) and the command moves.
    tail = slice(m['x20'] - 1000, m['x20'])
    assert m['x20'] - m['good'] > 2500
    assert np.max(np.abs(r[tail] - y[tail])) < 0.2e-6 and np.ptp(u[tail]) > 0.1
    assert (
        first_trip(
            r[: m['x20']],
            y[: m['x20']],
            m['good'],
            BOUND_M,
            round(DIVERGENCE_TIME_S / TS),
            round(GRACE_S / TS),
            RAMP,
        )
        is None
    )


def test_divergence_trips_within_the_configured_time_and_holds_safe(lockstep_run):
    """The x20 gain trips the watchdog no later than either of its rules says, then holds.

    From the recorded signals alone: the divergence rule (n consecutive samples with
    |r - y| > 2 um) gives the latest sample the trip may come; the slew rule (a command
    changing by more than 0.1 V) cannot be seen at its own sample (the safe voltage is
    published instead), so every published change before the trip must be within 0.1 V.
    """
    s = lockstep_run['signals']
    r, y, u = s['/reference'], s['/displacement'], s['/voltage']
    m = marks(lockstep_run)
    trips = m['diverged']
    rearms = m['rearms']
    n, grace = round(DIVERGENCE_TIME_S / TS), round(GRACE_S / TS)
    # None before the x20 gain (the start transient stays below both bounds).
    assert first_trip(r[: m['bad']], y[: m['bad']], 0, BOUND_M, n, grace) is None
    assert np.max(np.abs(np.diff(u[: m['bad']]))) <= SLEW_V
    assert trips[0] >= m['x20']
    latest = first_trip(r, y, m['good'], BOUND_M, n, grace, RAMP)
    assert latest is None or trips[0] <= latest
    assert np.all(np.abs(np.diff(u[m['x20'] - 1 : trips[0]])) <= SLEW_V)
    # Safe from the trip until ~/rearm; with x20 still it trips again; safe again until the
    # gain change re-arms it.
    assert lockstep_run['events']['rearm'].success
    assert rearms[1] > trips[0] and np.all(u[trips[0] : rearms[1]] == 0.0)
    assert rearms[1] < trips[1] < m['back']
    latest = first_trip(r, y, rearms[1], BOUND_M, n, grace, RAMP)
    assert latest is None or trips[1] <= latest
    assert rearms[2] == m['back'] and np.all(u[trips[1] : m['back']] == 0.0)
    print(
        f'\nx20 at sample {m["x20"]}: trip at {trips[0]} ({trips[0] - m["x20"]} samples '
        f'later, {"slew" if trips[0] in m["slewed"] else "divergence"}); re-armed at '
        f'{rearms[1]}, trip at {trips[1]}; gain back at {m["back"]}; displacement from the '
        f'x20 change on {y[m["x20"] :].min() * 1e6:.2f} .. {y[m["x20"] :].max() * 1e6:.2f} um'
    )


def test_displacement_never_leaves_the_travel_by_more_than_1_um(lockstep_run):
    """Issue criterion: with the x20 gain (and every other scenario step) the stage stays
    within 1 um of its 0 .. 38 um travel at every recorded sample."""
    y = lockstep_run['signals']['/displacement']
    assert y.min() >= TRAVEL_M[0] - 1e-6 and y.max() <= TRAVEL_M[1] + 1e-6, (y.min(), y.max())


def test_voltage_inside_the_amplifier_limits_at_every_sample(lockstep_run):
    u = lockstep_run['signals']['/voltage']
    # The recording covers the whole scenario: past the sample where the gain came back.
    assert u.size > marks(lockstep_run)['back']
    assert np.all(np.isfinite(u)) and u.min() >= AMPLIFIER_V[0] and u.max() <= AMPLIFIER_V[1]


def test_displacement_comes_to_rest_after_each_trip(lockstep_run):
    # A trip stops the drive: the stage rings down (zeta = 0.15) and comes to rest where its
    # hysteresis holds it at the safe voltage. The excursion the oscillation reached before
    # the trip, and that rest point, are printed: with the x20 gain the 2 um / 50 us rule
    # trips after the stage has left the travel by more than 1 um (see the module notes).
    y = lockstep_run['signals']['/displacement']
    m = marks(lockstep_run)
    for k in sorted(m['exploded'] + m['diverged']):
        back = min([b for b in m['rearms'] if b > k] + [y.size])
        # The last 1 ms before the re-arm, >= 2 ms after the trip: the free resonance decays as
        # exp(-zeta wn t) = exp(-0.15 * 2 pi 2900 Hz * 2 ms) = 0.4 %; 2 % (+20 nm) is allowed.
        rest = y[back - 100 : back]
        swing = np.ptp(y[k:back])
        assert back - k >= 300 and np.ptp(rest) < 0.02 * swing + 20e-9, (k, back, np.ptp(rest))
        assert TRAVEL_M[0] - 5e-6 < rest.min() and rest.max() < TRAVEL_M[1] + 5e-6
        print(
            f'trip at {k}: displacement {y[k:back].min() * 1e6:.2f} .. '
            f'{y[k:back].max() * 1e6:.2f} um while safe, at rest {rest.mean() * 1e6:.2f} um'
        )


def test_sigint_ends_every_lockstep_executable_cleanly(lockstep_run):
    from ude_piezo_control.bag.reader import read_bag

    results = lockstep_run['results']
    for name, (code, err) in results.items():
        assert code == 0 and 'Traceback' not in err, f'{name} exited {code}: {err[-2000:]}'
    assert 'samples,' in results['plant_node'][1]
    assert 'commands computed' in results['controller_node'][1]
    assert re.search(r'tripped [34] time\(s\)', results['controller_node'][1])
    assert 'samples published' in results['reference_node'][1]
    assert 'bag closed' in results['recorder_node'][1]
    data = read_bag(str(lockstep_run['bag']))  # finished: readable without recovery
    # Stopped together, the recorder may close before the last samples in flight reach it: 6
    # in a clean-clone CI run on a loaded machine (5 ms of the loop's rate is ~50 samples).
    assert data.topics['/voltage'].count >= lockstep_run['signals']['/voltage'].size - 50


# -- executables on their own -----------------------------------------------------------------


def test_sigint_ends_every_wall_clock_executable_cleanly(tmp_path, domain_id):
    sections = {
        '/**': {'mode': 'wallclock', 'sample_period_s': 1.0e-3},
        'piezo_plant': {'min_subscribers': 1},
        'reference_generator': {'frequency_hz': 100.0},
        'ude_controller': {'internal_model_frequency_hz': 100.0, 'error_gain_per_s': 100.0},
    }
    files = ['--params-file', params_file(tmp_path, 'wall.yaml', sections)]
    from std_msgs.msg import UInt64

    out = Outside(domain_id)
    out.listen('/piezo_plant/deadline_misses', UInt64, None)
    out.listen('/voltage')
    procs = {
        name: start([exe(name), '--ros-args', *files], domain_id)
        for name in ('plant_node', 'reference_node', 'controller_node')
    }
    procs['recorder_node'] = start(
        [
            exe('recorder_node'),
            '--ros-args',
            '-p',
            'mode:=wallclock',
            '-p',
            f'bag_directory:={tmp_path / "b"}',
        ],
        domain_id,
    )
    try:
        # The plant's once-a-second report has come through: its publisher reaches us.
        assert out.spin_until(
            lambda: len(out.got['/voltage']) >= 500 and out.got['/piezo_plant/deadline_misses'],
            60.0,
        )
        reports = len(out.got['/piezo_plant/deadline_misses'])
    finally:
        results = interrupt(procs)
        out.spin_until(lambda: len(out.got['/piezo_plant/deadline_misses']) > reports, 2.0)
        final = list(out.got['/piezo_plant/deadline_misses'])
        out.close()
    for name, (code, err) in results.items():
        assert code == 0 and 'Traceback' not in err, f'{name} exited {code}: {err[-2000:]}'
    # The plant's final deadline-miss count was sent before it shut down.
    misses = int(re.search(r'(\d+) deadline misses', results['plant_node'][1]).group(1))
    assert len(final) > reports and final[-1] == misses
    assert (tmp_path / 'b' / 'metadata.yaml').is_file()


def test_controller_names_each_missing_input_and_refuses_best_effort(domain_id):
    # A lockstep controller alone. Nothing arrives: "plant silent" after measurement_timeout_s
    # counted from the start. One measurement arrives (reliable, from us): the plant is back,
    # and the missing input is the reference. Then a best-effort publisher (the sensor-data
    # profile) on `reference`: the incompatible QoS is reported with both policies, and the
    # node exits with status 1 since no reference ever arrived.
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import Float64, String

    out = Outside(domain_id)
    out.listen('/ude_controller/fault', String, fault_qos())
    faults = out.got['/ude_controller/fault']
    proc = start(
        [
            exe('controller_node'),
            '--ros-args',
            '-p',
            'use_sim_time:=true',
            '-p',
            'measurement_timeout_s:=0.5',
        ],
        domain_id,
    )
    try:
        assert out.spin_until(lambda: any('plant silent' in f for f in faults), 30.0), faults
        assert 'since the start' in faults[0] and '/displacement' in faults[0]
        assert float(re.search(r'for ([0-9.]+) s since', faults[0]).group(1)) >= 0.5
        y_pub = out.node.create_publisher(Float64, '/displacement', loop_qos())
        assert out.spin_until(lambda: y_pub.get_subscription_count() > 0, 20.0)
        y_pub.publish(Float64(data=1e-6))
        assert out.spin_until(lambda: any('reference missing' in f for f in faults), 10.0)
        missing = [f for f in faults if 'reference missing' in f][0]
        assert '/reference' in missing and '1 measurement(s) wait' in missing
        assert '' in faults  # the plant-silent report was cleared when y arrived
        r_pub = out.node.create_publisher(Float64, '/reference', qos_profile_sensor_data)
        assert out.spin_until(lambda: any('incompatible QoS' in f for f in faults), 10.0)
        qos = [f for f in faults if 'incompatible QoS' in f][0]
        assert '/reference' in qos and 'RELIABLE' in qos and 'BEST_EFFORT' in qos
        for _ in range(5):
            r_pub.publish(Float64(data=1e-6))
        code = proc.wait(timeout=20)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            interrupt({'controller_node': proc})
        out.close()
    assert code == 1 and 'Traceback' not in err
    assert 'no message on reference' in err and 'incompatible QoS' in err


def test_stalled_lockstep_plant_reports_and_says_so_at_the_end(domain_id):
    # A lockstep plant alone, answered by us for 50 samples, then never again.
    from std_msgs.msg import Float64, String

    out = Outside(domain_id)
    out.listen('/displacement')
    out.listen('/piezo_plant/fault', String, fault_qos())
    faults = out.got['/piezo_plant/fault']
    proc = start(
        [
            exe('plant_node'),
            '--ros-args',
            '-p',
            'min_clock_subscribers:=0',
            '-p',
            'start_settle_s:=0.2',
        ],
        domain_id,
    )
    try:
        u_pub = out.node.create_publisher(Float64, '/voltage', loop_qos())
        for k in range(50):
            assert out.spin_until(lambda k=k: len(out.got['/displacement']) > k, 30.0)
            u_pub.publish(Float64(data=1.0))
        t_stop = time.monotonic()
        assert out.spin_until(lambda: any('stall' in f for f in faults), 10.0)
        waited = time.monotonic() - t_stop
        assert 'sample 50' in faults[0] and '/voltage' in faults[0]
        assert 1.0 <= waited < 3.0  # STALL_REPORT_S = 1 s, checked every 0.5 s
    finally:
        ((code, err),) = interrupt({'plant_node': proc}).values()
        out.close()
    assert code == 0 and 'Traceback' not in err
    assert '50 samples' in err and 'stalled 1 time(s)' in err and 'ended stalled' in err


def test_wall_clock_controller_reports_a_sample_rate_mismatch_and_counts_messages(domain_id):
    # sample_period_s = 10 us (the default) against displacement arriving at about 200 Hz.
    # The one reference is NaN: ~/bad_inputs counts that message once, however many
    # measurements are answered with the replacement (the lower end of the travel).
    from std_msgs.msg import Float64, String, UInt64

    out = Outside(domain_id)
    out.listen('/ude_controller/fault', String, fault_qos())
    out.listen('/ude_controller/bad_inputs', UInt64)
    out.listen('/voltage')
    faults, bad = out.got['/ude_controller/fault'], out.got['/ude_controller/bad_inputs']
    proc = start([exe('controller_node'), '--ros-args', '-p', 'mode:=wallclock'], domain_id)
    try:
        y_pub = out.node.create_publisher(Float64, '/displacement', loop_qos())
        r_pub = out.node.create_publisher(Float64, '/reference', loop_qos())
        assert out.spin_until(
            lambda: (
                y_pub.get_subscription_count() > 0
                and r_pub.get_subscription_count() > 0
                and out.subs['/ude_controller/bad_inputs'].get_publisher_count()
            ),
            30.0,
        )
        r_pub.publish(Float64(data=math.nan))
        assert out.spin_until(lambda: bad, 10.0)
        out.node.create_timer(0.005, lambda: y_pub.publish(Float64(data=1e-6)))
        assert out.spin_until(lambda: any('sample rate mismatch' in f for f in faults), 10.0)
        text = [f for f in faults if 'sample rate mismatch' in f][0]
        period = float(re.search(r'arrives every ([0-9.e+-]+) s', text).group(1))
        assert 0.004 < period < 0.02 and 'sample_period_s = 1e-05 s' in text
        assert len(out.got['/voltage']) >= 20 and bad == [1]
    finally:
        ((code, err),) = interrupt({'controller_node': proc}).values()
        out.close()
    assert code == 0 and 'Traceback' not in err


def test_help_of_every_executable_lists_its_parameters_with_defaults(tmp_path, domain_id):
    # Every parameter a running node declares is in its --help with a default; the physical
    # ones carry their unit. The running nodes are asked through their parameter services.
    from rcl_interfaces.srv import ListParameters

    names = {
        'plant_node': 'piezo_plant',
        'reference_node': 'reference_generator',
        'controller_node': 'ude_controller',
        'recorder_node': 'loop_recorder',
    }
    helps = {
        exe_name: subprocess.run(
            [exe(exe_name), '--help'], capture_output=True, text=True, timeout=60
        )
        for exe_name in names
    }
    extra = {
        'plant_node': ['-p', 'autostart:=false'],
        'recorder_node': ['-p', f'bag_directory:={tmp_path / "b"}'],
    }
    procs = {
        exe_name: start([exe(exe_name), '--ros-args', *extra.get(exe_name, [])], domain_id)
        for exe_name in names
    }
    out = Outside(domain_id)
    declared = {}
    try:
        for exe_name, node in names.items():
            client = out.node.create_client(ListParameters, f'/{node}/list_parameters')
            assert client.wait_for_service(timeout_sec=30.0), node
            declared[exe_name] = out.call(
                lambda client=client: client.call_async(ListParameters.Request())
            ).result.names
    finally:
        results = interrupt(procs)
        out.close()
    for exe_name, h in helps.items():
        assert h.returncode == 0 and 'Traceback' not in h.stderr
        listed = dict(re.findall(r'^  ([\w.]+) = (\S+)', h.stdout, re.M))
        own = [
            n
            for n in declared[exe_name]
            if n not in ('use_sim_time', 'start_type_description_service')
        ]
        assert set(own) <= set(listed), (exe_name, set(own) - set(listed))
    ctrl = helps['controller_node'].stdout
    assert re.search(r'error_gain_per_s = 200000\.0\n\s+k of the error dynamics .*1/s', ctrl)
    assert re.search(r'divergence_bound_m = 2e-06\n\s+.*, m', ctrl)
    assert re.search(r'sensor_noise_std_m = 0\.0\n\s+.*metres', helps['plant_node'].stdout)
    for name, (code, err) in results.items():
        assert code == 0 and 'Traceback' not in err, (name, err[-1500:])


@pytest.mark.parametrize(
    'args, field',
    [
        (['-p', 'error_gain_per_s:=1.0e308'], 'error_gain_per_s'),
        (['-p', 'voltage_max_v:=13.0'], 'voltage_max_v'),
        (['-p', 'safe_voltage_v:=1.0e6'], 'safe_voltage_v'),
    ],
)
def test_bombs_at_start_are_one_line_refusals(args, field, domain_id):
    r = subprocess.run(
        [exe('controller_node'), '--ros-args', *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, ROS_DOMAIN_ID=str(domain_id)),
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and field in lines[0], r.stderr


def test_controller_refuses_amplifier_limits_other_than_the_plants(tmp_path, domain_id):
    # The plant's section of a params file gives 10 V; the controller keeps 12 V: refused.
    f = params_file(tmp_path, 'amp.yaml', {'piezo_plant': {'input_voltage_max_v': 10.0}})
    r = subprocess.run(
        [exe('controller_node'), '--ros-args', '--params-file', f],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, ROS_DOMAIN_ID=str(domain_id)),
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert 'input_voltage_max_v' in lines[0] and '/**' in lines[0]


def test_a_held_first_reference_goes_out_once_its_subscribers_match(domain_id):
    # Lockstep with use_sim_time: the reference for tick 0 is held until `min_subscribers`
    # subscriptions match. If the second one comes after the tick, the held message must still
    # go out (a retry on simulated time would wait for /clock, which waits for this message).
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    out = Outside(domain_id)
    out.listen('/reference')
    clock = out.node.create_publisher(Clock, '/clock', loop_qos())
    proc = start(
        [
            exe('reference_node'),
            '--ros-args',
            '-p',
            'use_sim_time:=true',
            '-p',
            'min_subscribers:=2',
        ],
        domain_id,
    )
    try:
        assert out.spin_until(lambda: clock.get_subscription_count() >= 2, 30.0)
        clock.publish(Clock())  # t = 0: sample 0
        assert not out.spin_until(lambda: out.got['/reference'], 1.0)  # held: one subscriber
        late = []
        out.node.create_subscription(
            Float64, '/reference', lambda m: late.append(m.data), loop_qos()
        )
        assert out.spin_until(lambda: late and out.got['/reference'], 10.0)
        assert late == out.got['/reference'] == [0.0]  # y_r(0) = 1 + sin(-pi/2) um = 0
    finally:
        ((code, err),) = interrupt({'reference_node': proc}).values()
        out.close()
    assert code == 0 and 'Traceback' not in err
