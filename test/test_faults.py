"""
Fault injection against the whole graph: every attack of the safety issue, from outside.

The installed executables of the colcon-built package run as separate processes (plant_sim,
valve_driver, sensor_bridge, ar_ac_controller, as ``ros2 launch agonist_ros sim.launch.py``
starts them) in a ROS domain of their own, on a ``udp_multicast`` CAN bus of their own. An
independent listener decodes every frame on that bus from ``docs/can_protocol.md``; the
attacks come from this test process, as a stray node, a second CAN sender and a second UDP
sender would.

The graph runs once per regulator layout (the module-scoped ``rig`` is parametrized): ``raw``
(``graph_rig.BusListener``) and ``canopen`` (plant_sim and valve_driver with ``layout.protocol:
canopen`` and the default ``canopen.*``: one emulated CiA 401 module, node 2;
``graph_rig.CanopenBusListener`` decodes its RPDOs, TPDOs, heartbeats, NMT and EMCY frames).
Every attack runs on both; where a layout answers an attack its own way (the canopen driver
watches its module's heartbeat, the modules watch the driver's), the test asserts that
layout's behaviour and bound.

Before each test the graph is brought back to its working state (dead processes restarted,
lifecycle nodes active, the one-DOF joint settled at its -30 deg target in feedback mode)
without touching anything inside a node, which is itself the check "recovery after restart
without manual steps". After each test, for the time the test ran, the fixture
``invariants`` asserts:

* no setpoint frame of the graph outside ``[0, p_max]`` or off the doc's layout. The graph
  runs with ``p_max`` = 0.15 MPa, below the 0.2 MPa full scale of both layouts, so a value
  the clamp let through would be visible on the wire (counts are finite by construction);
* no process ended that the test did not kill, and no Python traceback in any log.

Bounds are judged on the kernel's receive stamps of the CAN frames and on the nodes' own
stamps (diagnostics and /joint_states headers), and a delay is measured from a reference
taken after the fault was injected (after ``kill`` returned): a pause of this test process
can only make a measured delay shorter, never turn a correct bound into a failure.

Measured delays are kept per run and layout; with ``AGONIST_FAULT_RECORD=<file>`` they are
appended to that file as one JSON line per run and layout (``bench/fault_repeats.py`` runs the
suite several times and prints the spread; ``docs/safety.md`` reports it).
"""

import collections
import json
import math
import os
import signal
import socket
import struct
import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
import domains
from graph_rig import (BEST_EFFORT, boards_vent_logged, BusInjector, BusListener,
                       CanopenBusListener, CO_NODE, CO_PC_HEARTBEAT, CO_RPDO1, CO_TPDO1,
                       COMMAND_BASE_ID, COUNTS_MAX, driver_silence, EMCY_HEARTBEAT,
                       FEEDBACK_BASE_ID, FULL_SCALE_MPA, Junk, NMT_BOOT, NMT_PRE_OPERATIONAL,
                       Observer, Processes, since, wait_for)
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

pytestmark = [pytest.mark.fault, pytest.mark.graph]

DEG = math.pi / 180.0
#: p_max of the graph under attack: below the wire's full scale, so a leak is visible.
P_MAX = 0.15
COMMAND_TIMEOUT = 0.1     # valve_driver, config/one_dof.yaml
STALE_TIMEOUT = 0.1       # ar_ac_controller, config/one_dof.yaml
DEVICE_TIMEOUT = 0.25     # plant_sim's regulators (docs/can_protocol.md, the default)
CONSUMER_TIMEOUT = 0.1    # canopen.consumer_timeout (default): the modules' watch of the PC
MODULE_TIMEOUT = 0.1      # canopen.module_timeout (default): the driver's watch of a module
SLACK = 0.05              # the margin on every bound
TARGET = -30 * DEG        # joint.hinge.target of config/one_dof.yaml
#: eq. 3-5 for -30 deg at Ac 0.15 MPa: Ar = 1/3, Pf = 0.1, Pe = 0.05 (actuators flexor, extensor)
FEEDFORWARD = (0.1, 0.05)
#: The regulator layouts the graph runs on (docs/can_protocol.md); the rig is parametrized.
LAYOUTS = ('raw', 'canopen')
#: The CAN parameters of each layout, given to plant_sim and valve_driver alike.
LAYOUT_PARAMETERS = {'raw': {}, 'canopen': {'layout.protocol': 'canopen'}}
NODES = Processes.NAMES
LIFECYCLE_NODES = ('valve_driver', 'sensor_bridge')
#: The glove packet of docs/sensor_stream.md: magic, version, unit, count, sequence, time.
GLOVE_HEADER = struct.Struct('<4sBBHId')
#: Requests in flight at once per service in the storm (within the service QoS depth of 10).
IN_FLIGHT = 8


def fault_domain() -> int:
    """
    Return the ROS domain of this module's graphs: not the one of any other test or run.

    The ``fault`` domain of the run's block (test/domains.py); the raw and the canopen graph
    use it one after the other (each is stopped before the next starts).
    """
    return domains.domain('fault')


def glove_packet(sequence, device_time, values, unit=0, magic=b'AGLV', version=1, count=None):
    """Return a glove datagram built from docs/sensor_stream.md (not with the package)."""
    count = len(values) if count is None else count
    return (GLOVE_HEADER.pack(magic, version, unit, count, sequence, device_time)
            + struct.pack(f'<{len(values)}f', *values))


def is_vent(values) -> bool:
    """Return True for a frame that vents every actuator."""
    return max(values) == 0.0


def first(entries, predicate):
    """Return the earliest (t, value) of ``entries`` whose value satisfies ``predicate``."""
    return next(((t, v) for t, v in entries if predicate(v)), None)


def held_since(entries, predicate, t0, hold=0.3):
    """
    Return when the run of frames satisfying ``predicate`` that lasts to the end began.

    Waits until ``hold`` s of such frames are on the wire after ``t0``; returns the time of
    the run's first frame (at or after t0), or None. A frame that satisfied ``predicate`` by
    chance before the run (a PID output one count from eq. 5) does not count.
    """
    def start():
        frames = since(entries(), t0)
        k = len(frames)
        while k > 0 and predicate(frames[k - 1][1]):
            k -= 1
        if k == len(frames) or frames[-1][0] - frames[k][0] < hold:
            return None
        return frames[k][0]
    return start() if wait_for(lambda: start() is not None, 2.0 + hold) else None


def status_values(status) -> dict:
    """Return a DiagnosticStatus's key/values as a dict."""
    return {kv.key: kv.value for kv in status.values}


class Rig:
    """The graph under attack: processes, bus listener, observer node, and what was measured."""

    def __init__(self, layout, procs, listener, obs):
        self.layout = layout
        self.procs, self.listener, self.obs = procs, listener, obs
        self.measured = collections.defaultdict(list)
        self.counts = collections.Counter()
        self.status_time = math.nan
        self._torque = None

    def is_feedforward(self, values) -> bool:
        """Return True for setpoints that carry the feedforward pressures (to a count)."""
        tolerance = 1.5 * self.listener.mpa_per_count
        return all(abs(a - b) <= tolerance for a, b in zip(values, FEEDFORWARD))

    # -- what was measured ---------------------------------------------------------------
    def measure(self, name, value):
        """Keep one measured value (s, or a count) under ``name``."""
        self.measured[name].append(round(float(value), 6))

    def write_record(self):
        """Append this run's measurements to $AGONIST_FAULT_RECORD (one JSON line)."""
        path = os.environ.get('AGONIST_FAULT_RECORD')
        if not path:
            return
        with open(path, 'a', encoding='utf-8') as f:
            f.write(json.dumps({'time': time.time(), 'layout': self.layout,
                                'measured': self.measured, 'counts': self.counts}) + '\n')

    # -- ROS-side helpers ----------------------------------------------------------------
    def call(self, srv_type, name, request, timeout=5.0):
        """Call service ``name`` with a timeout and return the response."""
        node = self.obs.node
        cli = node.create_client(srv_type, name)
        try:
            assert cli.wait_for_service(timeout_sec=15.0), f'{name} not available'
            return self.obs.graph.call(cli, request, timeout)
        finally:
            node.destroy_client(cli)

    def state(self, node) -> int:
        """Return the lifecycle state id of ``node``."""
        return self.call(GetState, f'/{node}/get_state', GetState.Request()).current_state.id

    def change(self, node, transition_id=0, label='') -> bool:
        """Request a lifecycle transition (by id, or by label); return ``success``."""
        request = ChangeState.Request()
        request.transition.id = transition_id
        request.transition.label = label
        return self.call(ChangeState, f'/{node}/change_state', request).success

    def latest(self, node, t0=0.0):
        """Return the newest DiagnosticStatus of ``node`` received at t >= t0 (or None)."""
        entries = self.obs.statuses(node, t0)
        return entries[-1][1] if entries else None

    def wait_status(self, node, predicate, t0, timeout):
        """
        Wait for a status of ``node`` received at t >= t0 that satisfies ``predicate``.

        Returns it; :attr:`status_time` is then the node's own stamp of it (monotonic).
        """
        def found():
            return next(((s, tn) for _, s, tn in self.obs.statuses(node, t0) if predicate(s)),
                        None)
        assert wait_for(lambda: found() is not None, timeout), (
            f'no /diagnostics status of {node} as expected in {timeout} s; last: '
            f'{self._describe(self.latest(node))}\n' + self.procs.logs())
        status, self.status_time = found()
        return status

    @staticmethod
    def _describe(status):
        if status is None:
            return 'none'
        return f'level {status.level} {status.message!r} {status_values(status)}'

    # -- the graph's working state ------------------------------------------------------
    def settled(self, window=1.0, tolerance=1.5 * DEG, after=-math.inf) -> bool:
        """Return True if the true angle, over ``window`` s (after ``after``) is on target."""
        t0 = max(time.monotonic() - window, after)
        recent = [s['hinge'] for t, s in since(self.obs.truth, t0)]
        return len(recent) >= 20 and abs(sum(recent) / len(recent) - TARGET) < tolerance

    def in_feedback(self, window=0.2) -> bool:
        """Return True if the frames of the last ``window`` s are the PID's (no eq. 5, no vent)."""
        frames = self.listener.since(time.monotonic() - window)
        return len(frames) >= 10 and not any(self.is_feedforward(v) or is_vent(v)
                                             for _, v in frames)

    def pressurised(self, window=0.3) -> bool:
        """Return True if the driver sent a frame with pressure within ``window`` s."""
        return any(max(v) > 0.0 for _, v in self.listener.since(time.monotonic() - window))

    def recover(self, timeout=40.0):
        """Bring the graph back to work from outside: restart, activate, reset, settle."""
        for name in NODES:
            if not self.procs.alive(name):
                self.procs.restart(name)
        for node in LIFECYCLE_NODES:
            assert wait_for(lambda: self._active_or_activated(node), 20.0), \
                f'{node} does not become active\n' + self.procs.logs()
        status = self.latest('valve_driver', time.monotonic() - 1.5)
        if status is not None and status_values(status).get('gate_state') == 'stopped':
            self.obs.trigger(self.obs.reset_cli, attempts=5)
        t0 = time.monotonic()
        assert wait_for(lambda: self.in_feedback() and self.settled(), timeout), (
            'the graph did not return to work (joint at -30 deg, the PID commanding)\n'
            + self.procs.logs())
        # and the controller says so itself: a report after that which is not stale
        self.wait_status('ar_ac_controller', lambda s: 'stale' not in s.message, t0, 5.0)

    def _active_or_activated(self, node) -> bool:
        try:
            state = self.state(node)
        except AssertionError:
            return False
        if state == State.PRIMARY_STATE_UNCONFIGURED:
            self.change(node, Transition.TRANSITION_CONFIGURE)
        elif state == State.PRIMARY_STATE_INACTIVE:
            self.change(node, Transition.TRANSITION_ACTIVATE)
        return state == State.PRIMARY_STATE_ACTIVE

    def measure_false_publisher_warnings(self):
        """
        Measure how long the controller reports 2 publishers on /joint_states after a restart.

        After a kill -9 and restart of sensor_bridge the dead bridge's publisher stays in the
        graph until its DDS participant's lease expires, and the controller reports it beside
        the new one; kept as ``two_publishers_warn_after_bridge_restart_s`` (from the
        restart to the first report without it), not asserted (docs/safety.md, not protected).
        """
        for t_restart in self.procs.restart_times.get('sensor_bridge', []):
            entries = self.obs.statuses('ar_ac_controller', t_restart)
            warned = [tn for _, s, tn in entries if 'publishers on /joint_states' in s.message]
            if not warned:
                continue
            clear = next((tn for _, s, tn in entries if tn > warned[0]
                          and 'publishers on /joint_states' not in s.message), None)
            if clear is not None:
                self.measure('two_publishers_warn_after_bridge_restart_s', clear - t_restart)

    def push_torque(self, torque):
        """Publish a steady external torque on the hinge to plant_sim (N m, + extends)."""
        if self._torque is None:
            self._torque = self.obs.node.create_publisher(
                Float64MultiArray, '/plant_sim/external_torque', 10)
        assert wait_for(lambda: self._torque.get_subscription_count() > 0, 10.0), \
            'plant_sim does not subscribe /plant_sim/external_torque'
        self._torque.publish(Float64MultiArray(data=[float(torque)]))

    def log_sizes(self):
        """Return {node: characters logged so far}."""
        return {name: len(self.procs.log_text(name)) for name in NODES}


@pytest.fixture(scope='module', params=LAYOUTS)
def rig(request, colcon_install, installed_env, tmp_path_factory):
    """Start the graph on one regulator layout, once for the module's tests on it."""
    layout = request.param
    tmp = tmp_path_factory.mktemp(f'faults_{layout}')
    domain = fault_domain()
    # ROS_HOME of its own: anything a node keeps there (the stop latch) stays in this run.
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp / 'ros_home'))
    can = LAYOUT_PARAMETERS[layout]
    procs = Processes(colcon_install, env, tmp,
                      extra={'valve_driver': {'p_max': P_MAX, **can}, 'plant_sim': can,
                             'ar_ac_controller': {'p_max': P_MAX}})
    listener = (BusListener if layout == 'raw' else CanopenBusListener)(
        procs.group, procs.port, 2)
    obs = Observer(domain)
    rig = Rig(layout, procs, listener, obs)
    procs.start(*NODES)
    try:
        yield rig
    finally:
        rig.measure_false_publisher_warnings()
        obs.close()
        procs.stop()
        listener.close()
        rig.write_record()


@pytest.fixture(autouse=True)
def invariants(rig):
    """Recover the graph before the test; after it, check the module's invariants."""
    rig.recover()
    t0 = time.monotonic()
    logged = rig.log_sizes()
    yield
    time.sleep(0.1)   # let the listener read the last frames of the test
    problems = rig.listener.violations(t0, P_MAX)
    frames = len(rig.listener.since(t0))
    rig.counts['command_frames_checked'] += frames
    exited = rig.procs.exited()
    tracebacks = {name: rig.procs.log_text(name)[logged[name]:] for name in NODES}
    tracebacks = {name: text for name, text in tracebacks.items() if 'Traceback' in text}
    assert not problems, f'{len(problems)} of {frames} command frames break the bound or ' \
        f'the layout, e.g. {problems[:5]}'
    assert not exited, f'processes ended that were not killed: {exited}\n' + rig.procs.logs()
    assert not tracebacks, 'tracebacks in the logs:\n' + '\n'.join(
        f'--- {name}\n{text[-3000:]}' for name, text in tracebacks.items())


# -- commands ------------------------------------------------------------------------------
def test_malformed_out_of_range_and_bursts_of_commands_never_reach_a_valve(rig):
    """
    A stray publisher beside the controller: NaN, +-Inf, short, long, empty, out of range.

    Refused whole (counted in /diagnostics) or clamped into [0, p_max]: the frames on the
    wire show a command above p_max at p_max exactly, and nothing else of the attack.
    """
    obs = rig.obs
    bad = [[math.nan, 0.1], [0.1, math.inf], [-math.inf, -math.inf], [0.1], [0.1, 0.1, 0.1],
           [], [0.1] * 1000, [math.nan] * 2]
    over = [[0.18, 0.19], [5.0, -1.0], [1e308, -1e308], [0.2, 0.2]]
    before = rig.wait_status('valve_driver', lambda s: 'commands_refused' in status_values(s),
                             time.monotonic() - 1.5, 3.0)
    counts0 = {k: int(status_values(before)[k])
               for k in ('commands', 'commands_accepted', 'commands_refused')}
    refused0 = counts0['commands_refused']
    t0 = time.monotonic()
    sent_bad = 0
    for _ in range(20):                  # bursts: 12 messages within ~12 ms, then a pause
        for values in bad + over:
            obs.publish(values)
            sent_bad += values in bad
            time.sleep(0.001)
        time.sleep(0.02)
    rig.counts['commands_injected'] += 20 * len(bad + over)
    clamped = (P_MAX, P_MAX)
    assert wait_for(lambda: any(v == pytest.approx(clamped, abs=rig.listener.mpa_per_count)
                                for _, v in rig.listener.since(t0)), 2.0), \
        'no command above p_max reached the wire at p_max'
    # Counted: every message that reached the driver is accepted or refused, exactly. A burst
    # can overflow the command subscription's history (KEEP_LAST 10, shared with the
    # controller's 200 Hz stream) while the driver's process waits for a core: those never
    # arrive (a fresh-clone run counted 141 of 160). That each kind is refused is the core
    # tests' (test_valve_safety.py); here most of them must be counted.
    status = rig.wait_status(
        'valve_driver',
        lambda s: int(status_values(s).get('commands_refused', -1)) >= refused0 + 0.5 * sent_bad,
        t0, 4.0)
    delta = {k: int(status_values(status)[k]) - v for k, v in counts0.items()}
    assert delta['commands'] == delta['commands_accepted'] + delta['commands_refused'], delta
    rig.measure('commands_refused_per_bad_command_sent', delta['commands_refused'] / sent_bad)


def test_a_command_with_another_layout_label_is_refused(rig):
    """``layout.dim[0].label`` other than ``actuators``: refused; with it: taken (a control)."""
    obs = rig.obs
    distinct = [0.011, 0.013]

    def labelled(label):
        msg = Float64MultiArray(data=distinct)
        msg.layout.dim = [MultiArrayDimension(label=label, size=2, stride=2)]
        return msg

    def seen(t0):
        return any(v == pytest.approx(distinct, abs=rig.listener.mpa_per_count)
                   for _, v in rig.listener.since(t0))

    t0 = time.monotonic()
    for _ in range(10):
        obs.cmd_pub.publish(labelled('joints'))
        time.sleep(0.01)
    time.sleep(0.3)
    assert not seen(t0), 'a command labelled "joints" reached the valves'
    t1 = time.monotonic()
    obs.cmd_pub.publish(labelled('actuators'))
    assert wait_for(lambda: seen(t1), 2.0), 'the control command (label "actuators") ' \
        'did not reach the wire: the check above proves nothing'


# -- targets and parameters ----------------------------------------------------------------
def test_bad_targets_are_refused_and_the_joint_holds(rig):
    pub = rig.obs.targets
    bad = [(['elbow'], [0.1]), (['hinge'], [math.nan]), (['hinge'], [math.inf]),
           (['hinge'], [-math.inf]), (['hinge', 'hinge'], [0.1, 0.2]), (['hinge'], []),
           ([], [0.1]), ([], []), (['hinge'], [0.1, 0.2]), (['hinge', 'elbow'], [0.1, 0.1])]
    assert wait_for(lambda: pub.get_subscription_count() > 0, 10.0)
    before = rig.wait_status('ar_ac_controller', lambda s: 'refused_targets' in status_values(s),
                             time.monotonic() - 1.5, 3.0)
    refused0 = int(status_values(before)['refused_targets'])
    t0 = time.monotonic()
    for _ in range(5):
        for names, positions in bad:
            pub.publish(JointState(name=names, position=positions))
            time.sleep(0.002)
    rig.counts['targets_injected'] += 5 * len(bad)
    # (a burst can overflow the target subscription's history, KEEP_LAST 10, while the
    # controller's process waits for a core: those never arrive)
    status = rig.wait_status(
        'ar_ac_controller',
        lambda s: int(status_values(s).get('refused_targets', -1))
        >= refused0 + 0.5 * 5 * len(bad), t0, 4.0)
    rig.measure('targets_refused_of_sent',
                (int(status_values(status)['refused_targets']) - refused0) / (5 * len(bad)))
    assert rig.settled(window=1.0), 'the joint left its target under bad targets'


def _refused_sets(rig, node, attacks, atomic=(), undeclared=()):
    """
    Send each ``(name, value)`` of ``attacks`` alone, and ``atomic`` as one atomic batch.

    ``undeclared``: the names among them the node does not declare (all others it must).
    Asserts each is refused with a reason and that every attacked value is as before; puts
    back whatever a wrongly accepted set changed, so one failure does not change the graph
    for the tests after it.
    """
    client = AsyncParameterClient(rig.obs.node, node)
    assert client.wait_for_services(timeout_sec=10.0), f'{node} parameter services'

    def call(future):
        assert wait_for(future.done, 5.0), f'{node}: parameter service did not answer'
        return future.result()

    names = sorted({n for n, _ in [*attacks, *atomic]})
    declared = set(call(client.list_parameters(names, 1)).result.names)
    known = [n for n in names if n in declared]
    assert set(names) - set(known) == set(undeclared), (node, sorted(declared))
    before = call(client.get_parameters(known)).values
    accepted = []
    try:
        for name, value in attacks:
            (res,) = call(client.set_parameters([Parameter(name, value=value)])).results
            if res.successful:
                accepted.append((name, value))
            else:
                assert res.reason, (node, name, value)
        if atomic:
            res = call(client.set_parameters_atomically(
                [Parameter(n, value=v) for n, v in atomic])).result
            if res.successful:
                accepted.append(('atomic batch', atomic))
        after = call(client.get_parameters(known)).values
        changed = [n for n, a, b in zip(known, before, after) if str(a) != str(b)]
        assert not accepted and not changed, (f'{node} accepted {accepted}; changed '
                                              f'{changed}')
    finally:
        if accepted:
            call(client.set_parameters([Parameter.from_parameter_msg(
                ParameterMsg(name=n, value=v)) for n, v in zip(known, before)]))
    rig.counts['parameter_sets_injected'] += len(attacks) + bool(atomic)


def test_bad_runtime_parameters_are_refused_and_change_nothing(rig):
    """Out of range, non-finite, of the wrong type, read-only, undeclared: refused, unchanged."""
    _refused_sets(rig, 'ar_ac_controller', [
        ('joint.hinge.theta_min', 3.0), ('joint.hinge.ac', 0.5),
        ('joint.hinge.ac', P_MAX + 0.01), ('gains.hinge.p', -0.5), ('gains.hinge.p', math.nan),
        ('gains.hinge.i', math.inf), ('gains.hinge.i', 'big'), ('mode', 'pid'),
        ('joint.hinge.flexor', 'extensor'), ('p_max', 0.2), ('gains.hinge.q', 1.0)],
        atomic=[('gains.hinge.p', 0.6), ('joint.hinge.ac', 0.5)], undeclared=['gains.hinge.q'])
    # the driver's live ones out of their ranges, its read-only ones, an undeclared one
    _refused_sets(rig, 'valve_driver', [
        ('p_max', 0.2), ('command_timeout', 50.0), ('command_timeout', -1.0),
        ('command_timeout', math.nan), ('command_timeout', 'long'), ('safe_pressure', 0.5),
        ('safe_pressure', -0.1), ('rate_hz', 0.0), ('reject_stale_commands', False),
        ('watchdog', 1.0)],
        atomic=[('command_timeout', 0.2), ('safe_pressure', 0.5)], undeclared=['watchdog'])
    assert rig.settled()


# -- glove stream --------------------------------------------------------------------------
def _malformed_glove_datagrams():
    """Return one datagram of every malformed kind of docs/sensor_stream.md, and worse."""
    return [
        b'', b'AGL', glove_packet(1, 0.0, [0.1])[:19],                       # short
        glove_packet(1, 0.0, [0.1], magic=b'XGLV'),                          # bad_magic
        glove_packet(1, 0.0, [0.1], version=2),                              # bad_version
        glove_packet(1, 0.0, [0.1], unit=7),                                 # bad_unit
        glove_packet(1, 0.0, [], count=0), glove_packet(1, 0.0, [0.1], count=2000),
        glove_packet(1, 0.0, [0.1, 0.2], count=3),                           # count_mismatch
        glove_packet(1, 0.0, [math.nan]), glove_packet(1, math.inf, [0.1]),  # non_finite
        glove_packet(1, math.nan, [0.1]), glove_packet(1, 0.0, [math.inf]),
        os.urandom(65000),                                                    # big, random
        glove_packet(1, 0.0, [0.1]) + b'\x00',                               # one byte more
    ]


def _dropped(status) -> int:
    """Return the glove packets a sensor_bridge status counts as dropped: malformed, foreign."""
    values = status_values(status)
    return int(values.get('malformed', 0)) + int(values.get('foreign_packets', 0))


def test_malformed_and_flooding_glove_datagrams_are_dropped(rig):
    """
    Every malformed kind, then a flood of them from another address: dropped and counted.

    (Counted as malformed, or as foreign while the stream is bound to plant_sim's address.)
    The real stream keeps the controller fed and the joint holds.
    """
    target = ('127.0.0.1', rig.procs.glove_port)
    before = rig.wait_status('sensor_bridge', lambda s: 'malformed' in status_values(s),
                             time.monotonic() - 1.5, 3.0)
    dropped0 = _dropped(before)
    kinds = _malformed_glove_datagrams()
    t0 = time.monotonic()
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for datagram in kinds:
            sock.sendto(datagram, target)
            sent += 1
        # the flood: about 5000 datagrams a second for 2 s
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            for datagram in kinds[1:-2]:
                sock.sendto(datagram, target)
                sent += 1
            time.sleep(0.002)
    rig.counts['glove_datagrams_injected'] += sent
    status = rig.wait_status('sensor_bridge', lambda s: _dropped(s) > dropped0, t0, 4.0)
    rig.measure('glove_flood_counted_of_sent', (_dropped(status) - dropped0) / sent)
    # the real stream kept the controller fed: a fresh status is not stale, the joint holds
    rig.wait_status('ar_ac_controller', lambda s: 'stale' not in s.message,
                    time.monotonic(), 3.0)
    assert rig.settled(window=1.0), 'the joint left its target under the flood'


def test_a_second_glove_sender_cannot_take_over_the_stream(rig):
    """Valid packets with higher sequence numbers from another address: not used."""
    target = ('127.0.0.1', rig.procs.glove_port)
    fake = -0.3                                     # within the jump guard's 0.5 rad of -30 deg
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for k in range(300):                         # 1.5 s at 200 Hz
            sock.sendto(glove_packet(1_000_000 + k, 100.0 + k * 0.005, [fake]), target)
            time.sleep(0.005)
    rig.counts['glove_datagrams_injected'] += 300
    time.sleep(0.2)
    taken = [(t, p) for t, p in since(rig.obs.states, t0) if abs(p['hinge'] - fake) < 0.05]
    assert not taken, f"{len(taken)} /joint_states carried the second sender's angle"
    assert rig.settled(window=1.0)


def test_a_future_stamped_measurement_does_not_revive_feedback(rig):
    """
    The issue's scenario: sensor_bridge dead, one /joint_states stamped 30 s ahead.

    The controller stays in its stale policy (feedforward, eq. 5) instead of closing the loop
    on the frozen value, and its diagnostics do not say "running".
    """
    t_kill = rig.procs.kill('sensor_bridge')
    assert held_since(lambda: rig.listener.commands, rig.is_feedforward, t_kill) is not None
    pub = rig.obs.node.create_publisher(JointState, '/joint_states', BEST_EFFORT)
    try:
        msg = JointState(name=['hinge'], position=[-0.2])
        now = rig.obs.node.get_clock().now().nanoseconds + 30_000_000_000
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        assert wait_for(lambda: pub.get_subscription_count() > 1, 5.0)
        t_pub = time.monotonic()
        pub.publish(msg)
        rig.counts['measurements_injected'] += 1
        time.sleep(1.0)
        # (a vent is the driver's watchdog when the controller's process waited for a core
        # longer than command_timeout; the controller itself never commands 0 MPa here)
        moved = [(t - t_pub, v) for t, v in rig.listener.since(t_pub)
                 if not (rig.is_feedforward(v) or is_vent(v))]
        assert not moved, ('the controller left feedforward on a measurement stamped 30 s in '
                           f'the future (s after it, MPa): {moved[:5]}')
        # the controller's next 1 Hz report after the message
        status = rig.wait_status('ar_ac_controller', lambda s: True, t_pub + 0.05, 3.0)
        assert status.level >= DiagnosticStatus.WARN and status.message != 'running', \
            Rig._describe(status)
    finally:
        rig.obs.node.destroy_publisher(pub)
    rig.procs.restart('sensor_bridge')


def test_a_second_publisher_on_joint_states_is_reported(rig):
    pub = rig.obs.node.create_publisher(JointState, '/joint_states', BEST_EFFORT)
    try:
        t0 = time.monotonic()
        rig.wait_status('ar_ac_controller', lambda s: s.level >= DiagnosticStatus.WARN
                        and 'publisher' in s.message, t0, 5.0)
        rig.measure('two_publishers_reported_s', rig.status_time - t0)
    finally:
        rig.obs.node.destroy_publisher(pub)


# -- CAN bus -------------------------------------------------------------------------------
class _Sender(threading.Thread):
    """Send ``make()`` every ``period`` s from a thread until stopped; count what went out."""

    def __init__(self, send, period):
        super().__init__(daemon=True)
        self._send, self._period = send, period
        self._stop_event = threading.Event()
        self.sent = 0

    def run(self):
        next_t = time.monotonic()
        while not self._stop_event.is_set():
            self._send()
            self.sent += 1
            next_t += self._period
            self._stop_event.wait(max(0.0, next_t - time.monotonic()))

    def stop(self):
        self._stop_event.set()
        self.join(timeout=2.0)


def _frame_rate_and_gap(frames, t0, t1):
    """Return the frame rate in [t0, t1) and the longest time in it without a frame."""
    ts = [t for t, _ in frames if t0 <= t < t1]
    edges = [t0, *ts, t1]
    return len(ts) / (t1 - t0), max(b - a for a, b in zip(edges, edges[1:]))


def test_undecodable_datagrams_on_the_can_group_do_not_block_the_vent(rig):
    """
    Defect 1: 200 undecodable datagrams a second on the group, then kill -9 the controller.

    The command frames keep their rate, and the vent comes within command_timeout + 50 ms.
    Both ends count the datagrams as receive errors and read on (the regulators: plant_sim's
    diagnostics; canopen: the module sends no EMCY, it kept hearing the PC's heartbeat).
    """
    junk = Junk(rig.procs.group, rig.procs.port, rate=200.0)   # the 38-byte datagrams
    t_base = time.monotonic()
    try:
        time.sleep(1.0)
        base_rate, base_gap = _frame_rate_and_gap(rig.listener.commands, t_base,
                                                  time.monotonic())
        t_g = time.monotonic()
        junk.start()
        time.sleep(1.5)
        t_g1 = time.monotonic()
        rate, gap = _frame_rate_and_gap(rig.listener.commands, t_g + 0.2, t_g1)
        arrived = sum(t >= t_g for t in rig.listener.undecodable_times)
        rig.measure('garbage_frame_rate_ratio', rate / base_rate)
        rig.measure('garbage_longest_frame_gap_s', gap)
        assert arrived >= 100, f'only {arrived} datagrams reached the group in 1.5 s'
        assert rate >= 0.8 * base_rate and gap < 0.25, (
            f'command frames {rate:.0f}/s (longest gap {gap:.3f} s) under {arrived} '
            f'undecodable datagrams, {base_rate:.0f}/s (gap {base_gap:.3f} s) before\n'
            + rig.procs.logs())
        t_kill = rig.procs.kill('ar_ac_controller')
        assert wait_for(lambda: first(rig.listener.since(t_kill), is_vent), 2.0), \
            'no vent after kill -9 of the controller\n' + rig.procs.logs()
        t_vent, _ = first(rig.listener.since(t_kill), is_vent)
        rig.measure('garbage_vent_after_kill_controller_s', t_vent - t_kill)
        assert t_vent - t_kill <= COMMAND_TIMEOUT + SLACK, (
            f'vent {t_vent - t_kill:.3f} s after the kill; '
            + _driver_pause(rig, t_kill - 0.05, t_vent) + '\n' + rig.procs.logs())
    finally:
        junk.stop()
        rig.counts['can_datagrams_injected'] += junk.sent
    status = rig.wait_status('valve_driver',
                             lambda s: int(status_values(s).get('receive_errors', 0)) > 0,
                             t_g, 3.0)
    assert status.level < DiagnosticStatus.ERROR or 'receive' not in status.message
    rig.wait_status('plant_sim', lambda s: int(status_values(s).get('receive_errors', 0)) > 0,
                    t_g, 3.0)
    if rig.layout == 'canopen':
        emcy = rig.listener.emcy_since(t_g)
        assert not emcy, f'the module reported an error under the datagrams: {emcy[:3]}'
    rig.procs.restart('ar_ac_controller')


def _setpoint_frame(rig, mpa):
    """Return (ID, data) of a setpoint frame of the rig's layout: ``mpa`` on both actuators."""
    if rig.layout == 'raw':
        counts = round(mpa / FULL_SCALE_MPA * COUNTS_MAX)
        return COMMAND_BASE_ID, struct.pack('<4H', counts, counts, 0, 0)
    counts = round(mpa / rig.listener.mpa_per_count)
    return CO_RPDO1, struct.pack('<2h', counts, counts)


def _feedback_id(rig):
    """Return the ID of the regulators' feedback: the raw feedback frame 0, or TPDO1."""
    return FEEDBACK_BASE_ID if rig.layout == 'raw' else CO_TPDO1


def test_foreign_frames_on_the_command_ids_are_reported(rig):
    """
    A second sender on the setpoint ID (the boards obey it: CAN has no authentication): ERROR.

    raw: command frame 0x200; canopen: the module's RPDO1, 0x202. The same ERROR wording.
    """
    injector = BusInjector(rig.procs.group, rig.procs.port)
    can_id, data = _setpoint_frame(rig, 0.01)
    sender = _Sender(lambda: injector.frame(can_id, data), 1.0 / 50.0)
    t0 = time.monotonic()
    try:
        sender.start()
        rig.wait_status('valve_driver', lambda s: s.level == DiagnosticStatus.ERROR
                        and f'foreign sender on 0x{can_id:X}' in s.message, t0, 4.0)
    finally:
        sender.stop()
        rig.counts['can_frames_injected'] += sender.sent
        injector.close()


def test_malformed_feedback_frames_are_counted_and_the_driver_keeps_sending(rig):
    """3 data bytes, an extended ID, a remote frame, an error frame on the feedback ID."""
    injector = BusInjector(rig.procs.group, rig.procs.port)
    before = rig.wait_status('valve_driver', lambda s: 'malformed_frames' in status_values(s),
                             time.monotonic() - 1.5, 3.0)
    malformed0 = int(status_values(before)['malformed_frames'])
    t0 = time.monotonic()
    size = 8 if rig.layout == 'raw' else 4
    bad = [{'data': bytes(3)}, {'data': bytes(size), 'is_extended_id': True},
           {'is_remote_frame': True, 'dlc': size}, {'is_error_frame': True, 'data': bytes(size)}]
    try:
        for _ in range(10):
            for kwargs in bad:
                injector.frame(_feedback_id(rig), **kwargs)
            time.sleep(0.01)
        rig.counts['can_frames_injected'] += 10 * len(bad)
    finally:
        injector.close()
    rig.wait_status('valve_driver',
                    lambda s: int(status_values(s).get('malformed_frames', -1))
                    >= malformed0 + 10 * len(bad), t0, 4.0)
    rate, gap = _frame_rate_and_gap(rig.listener.commands, t0, time.monotonic())
    assert rate > 50, f'{rate:.0f} command frames/s while malformed feedback came'


def test_feedback_above_p_max_is_counted_and_warned(rig):
    """Feedback reporting 0.2 MPa (> p_max 0.15 + tolerance): counted, WARN."""
    injector = BusInjector(rig.procs.group, rig.procs.port)
    if rig.layout == 'raw':
        data = struct.pack('<4H', COUNTS_MAX, COUNTS_MAX, 0, 0)
    else:
        data = struct.pack('<2h', 0x7FFF, 0x7FFF)   # 32767 counts = 0.2 MPa
    t0 = time.monotonic()
    try:
        for _ in range(20):
            injector.frame(_feedback_id(rig), data)
            time.sleep(0.01)
        rig.counts['can_frames_injected'] += 20
    finally:
        injector.close()
    rig.wait_status('valve_driver', lambda s: s.level >= DiagnosticStatus.WARN
                    and 'p_max' in s.message, t0, 4.0)


# -- kill -9 of each process in turn, and recovery ----------------------------------------
def _driver_pause(rig, t0, t1) -> str:
    """Describe the longest pause between the driver's frames in [t0, t1] (a stalled driver)."""
    ts = [t for t, _ in rig.listener.since(t0) if t <= t1]
    gap = max((b - a for a, b in zip(ts, ts[1:])), default=math.nan)
    return (f'{len(ts)} driver frames in the {t1 - t0:.3f} s, longest pause {gap:.3f} s '
            '(the driver sends at least every 1.5 periods = 15 ms: a longer pause is its '
            'process stopped, waiting for a core or held in the middleware, docs/safety.md)')


def _fallback_report(rig, t0, t_ff) -> str:
    """
    Say where the time went between the sensor's last sample and the feedforward frame.

    From the nodes' own stamps: the last /joint_states sample (its header stamp, the bridge's
    receive time: the controller's staleness counts from it), the controller's publication of
    the first feedforward command (its DDS source timestamp) and the controller's longest
    pause between publications (200 Hz: a longer pause is its process waiting for a core).
    """
    samples = [t for t, _ in rig.obs.joint_stamps if t <= t0 + 0.02]
    pubs = [(t, v) for t, v in rig.obs.command_publications if t >= t0 - 0.2]
    t_pub = next((t for t, v in pubs if t >= t0 and rig.is_feedforward(v)), math.nan)
    last = max(samples, default=math.nan)
    ts = [t for t, _ in pubs if t <= t_pub]
    gap = max((b - a for a, b in zip(ts, ts[1:])), default=math.nan)
    between = [v for t, v in rig.listener.since(t0) if t < t_ff]
    return (f'last sample at {last - t0:+.3f} s, feedforward published at {t_pub - t0:+.3f} s, '
            f'on the wire at {t_ff - t0:+.3f} s; longest pause between the commands of the '
            f'controller {gap:.3f} s; before the feedforward run {len(between)} frames, '
            f'{sum(map(is_vent, between))} of them vents (watchdog); '
            + _driver_pause(rig, t0, t_ff))


def _devices_vent(rig, t_fault, until_empty=True, last=None):
    """
    Check the devices' own vent after the driver went silent at ``t_fault``; return when.

    ``last``: the driver's last frame before its silence, when it sent more since.
    """
    if rig.layout == 'raw':
        return _raw_boards_vent(rig, t_fault, until_empty, last)
    return _canopen_modules_vent(rig, t_fault)


def test_kill_9_of_the_controller_vents_within_command_timeout_and_recovers(rig):
    """
    The driver's watchdog vents within command_timeout + 50 ms of the controller's death.

    If the driver's own process stopped instead (no setpoint on the wire after the bound until
    its late vent: the middleware can hold it, docs/safety.md), the devices' own fail-safe
    must have vented them within its bound of the driver's last frame (raw: device_timeout,
    canopen: consumer_timeout after the last PC heartbeat), and the test says so. A driver
    that kept sending setpoints past the bound fails either way.
    """
    t_kill = rig.procs.kill('ar_ac_controller')
    assert wait_for(lambda: first(rig.listener.since(t_kill), is_vent), 2.0), rig.procs.logs()
    t_vent, _ = first(rig.listener.since(t_kill), is_vent)
    rig.measure('vent_after_kill_controller_s', t_vent - t_kill)
    if t_vent - t_kill > COMMAND_TIMEOUT + SLACK:
        last = driver_silence(rig.procs, rig.listener, t_kill, t_vent, COMMAND_TIMEOUT + SLACK)
        t_devices = _devices_vent(rig, last[0], until_empty=False, last=last)
        rig.measure('devices_vent_in_a_driver_stop_s', t_devices - t_kill)
        pause = _driver_pause(rig, t_kill - 0.05, t_vent)
        print(f"the driver's process stopped after the kill ({pause}); the devices vented by "
              f'themselves {t_devices - t_kill:.3f} s after the kill')
    time.sleep(0.5)
    revived = [(t - t_kill, v) for t, v in rig.listener.since(t_vent) if not is_vent(v)]
    assert not revived, f'pressure after the vent: {revived[:5]}\n' + rig.procs.logs()
    t_restart = time.monotonic()
    rig.procs.restart('ar_ac_controller')
    assert wait_for(lambda: any(not is_vent(v) for _, v in rig.listener.since(t_restart)),
                    20.0), 'commands of the restarted controller do not reach the valves'
    assert wait_for(lambda: rig.in_feedback() and rig.settled(after=t_restart), 20.0)
    rig.measure('recovery_after_controller_restart_s', time.monotonic() - t_restart)


#: How long the driver's process is stopped (s): the longest middleware hold measured
#: (bench/dds_pause.py), longer than either device-side bound.
DRIVER_STOP = 1.0


def test_a_stopped_driver_process_is_answered_by_the_devices_and_recovers(rig):
    """
    A stop of the driver's whole process (SIGSTOP for 1 s): the devices vent by themselves.

    From the bus's side a stopped driver is a dead one: no setpoint, no PC heartbeat. The
    devices vent within their bound (raw: device_timeout + 50 ms after the last frame;
    canopen: consumer_timeout + 50 ms after the last PC heartbeat, EMCY 0x8130, then
    pre-operational). When the driver runs again (SIGCONT) it brings them back by itself:
    the valves are driven again and the joint returns to -30 deg, with no restart.
    """
    def loaded():   # a stall of the controller has the watchdog vent: stop after it
        recent = since(rig.listener.commands, time.monotonic() - 0.2)
        return len(recent) >= 10 and not any(is_vent(v) for _, v in recent)
    assert wait_for(loaded, 10.0), 'the valves are not driven before the stop'
    pid = rig.procs.pid('valve_driver')
    os.kill(pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        t_vent = _devices_vent(rig, t_stop, until_empty=False)
        time.sleep(max(0.0, t_stop + DRIVER_STOP - time.monotonic()))
    finally:
        os.kill(pid, signal.SIGCONT)
    t_cont = time.monotonic()
    rig.measure('devices_vent_after_driver_stop_s', t_vent - t_stop)
    assert wait_for(lambda: any(not is_vent(v) for _, v in rig.listener.since(t_cont)), 20.0), (
        'the driver does not drive the valves again after its stop\n' + rig.procs.logs())
    assert wait_for(lambda: rig.in_feedback() and rig.settled(after=t_cont), 30.0), \
        'the joint does not return to its target after the stop\n' + rig.procs.logs()
    rig.measure('recovery_after_driver_stop_s', time.monotonic() - t_cont)


def test_kill_9_of_the_sensor_bridge_falls_back_to_feedforward_and_recovers(rig):
    t_kill = rig.procs.kill('sensor_bridge')
    t_ff = held_since(lambda: rig.listener.commands, rig.is_feedforward, t_kill)
    assert t_ff is not None, 'no feedforward after the kill\n' + rig.procs.logs()
    rig.measure('feedforward_after_kill_bridge_s', t_ff - t_kill)
    assert t_ff - t_kill <= STALE_TIMEOUT + SLACK, (
        f'feedforward after {t_ff - t_kill:.3f} s: ' + _fallback_report(rig, t_kill, t_ff))
    rig.wait_status('ar_ac_controller', lambda s: s.level == DiagnosticStatus.WARN
                    and 'stale' in s.message, t_kill, 3.0)
    t_restart = time.monotonic()
    rig.procs.restart('sensor_bridge')
    # feedback again: the PID's pressures, not eq. 5's, and a status that is not stale
    assert wait_for(lambda: sum(not rig.is_feedforward(v)
                                for _, v in rig.listener.since(t_restart)) > 20, 20.0)
    rig.wait_status('ar_ac_controller', lambda s: 'stale' not in s.message, t_restart, 20.0)
    rig.measure('recovery_after_bridge_restart_s', time.monotonic() - t_restart)


def _canopen_module_lost(rig, t_kill):
    """
    Check the canopen layout's answer to a dead module: the driver vents and waits for it.

    The module's heartbeat stops with plant_sim.

    The driver's watch of the module (canopen.module_timeout) sets ERROR ``module 2
    heartbeat lost`` and vents (an RPDO of 0 counts) within module_timeout + 50 ms of the
    module's last heartbeat on the wire (an upper bound only: a stall of the machine may vent
    earlier, by the watchdog; the ERROR says the loss was seen). From then on it sends no
    setpoint until the module is back.
    """
    listener = rig.listener
    assert wait_for(lambda: first(listener.since(t_kill), is_vent), 2.0), (
        'no vent after the module fell silent\n' + rig.procs.logs())
    t_vent, _ = first(listener.since(t_kill), is_vent)
    last_beat = listener.heartbeats_of(CO_NODE)[-1][0]
    assert last_beat <= t_kill + 0.005, 'the module heartbeat outlived the kill'
    rig.measure('driver_vents_after_module_heartbeat_lost_s', t_vent - last_beat)
    assert t_vent - last_beat <= MODULE_TIMEOUT + SLACK, (
        f'vent {t_vent - last_beat:.3f} s after the module last beat; '
        + _driver_pause(rig, last_beat, t_vent))
    rig.wait_status('valve_driver', lambda s: s.level == DiagnosticStatus.ERROR
                    and f'module {CO_NODE} heartbeat lost' in s.message, t_kill, 3.0)
    time.sleep(0.3)
    pressed = [(round(t - t_kill, 3), v) for t, v in listener.since(t_vent) if not is_vent(v)]
    assert not pressed, f'setpoints to a module that is gone (s after the kill): {pressed[:5]}'


def test_kill_9_of_plant_sim_falls_back_to_feedforward_and_recovers(rig):
    """
    The regulators and the glove are gone at once: eq. 5 on stale measurements.

    raw: the feedforward frames on the wire within stale_timeout + 50 ms. canopen: the
    driver vents for the lost module (no setpoint goes out until it is back) and the
    controller's published commands turn to eq. 5 within the same bound. Both come back to
    work after the restart (canopen: the driver configures the rebooted module again).
    """
    t_kill = rig.procs.kill('plant_sim')
    if rig.layout == 'raw':
        t_ff = held_since(lambda: rig.listener.commands, rig.is_feedforward, t_kill)
        where = 'on the wire'
    else:
        _canopen_module_lost(rig, t_kill)
        t_ff = held_since(lambda: rig.obs.command_publications, rig.is_feedforward, t_kill)
        where = 'published'
    assert t_ff is not None, f'no feedforward {where} after the kill\n' + rig.procs.logs()
    rig.measure('feedforward_after_kill_plant_sim_s', t_ff - t_kill)
    assert t_ff - t_kill <= STALE_TIMEOUT + SLACK, (
        f'feedforward {where} after {t_ff - t_kill:.3f} s: '
        + _fallback_report(rig, t_kill, t_ff))
    t_restart = time.monotonic()
    rig.procs.restart('plant_sim')
    assert wait_for(lambda: rig.in_feedback() and rig.settled(after=t_restart), 30.0), \
        'the joint does not return to its target\n' + \
        rig.procs.logs()
    rig.measure('recovery_after_plant_sim_restart_s', time.monotonic() - t_restart)
    if rig.layout == 'canopen':
        boots = [t for t, s in rig.listener.heartbeats_of(CO_NODE, t_restart) if s == NMT_BOOT]
        assert boots, 'the restarted module sent no boot-up message'


def test_kill_9_of_plant_sim_reports_the_feedback_loss(rig):
    """
    Defect 6: the regulators' feedback stops while the driver commands.

    The driver's /diagnostics leave OK within a few seconds (raw: WARN, then ERROR, naming
    the feedback; canopen: ERROR, the module's heartbeat lost), and /pressure_states stops
    showing numbers as if measured; both come back after a restart.
    """
    t_kill = rig.procs.kill('plant_sim')
    if rig.layout == 'raw':
        rig.wait_status('valve_driver', lambda s: s.level >= DiagnosticStatus.WARN
                        and 'feedback' in s.message, t_kill, 4.0)
    else:
        rig.wait_status('valve_driver', lambda s: s.level == DiagnosticStatus.ERROR
                        and f'module {CO_NODE} heartbeat lost' in s.message, t_kill, 4.0)
    rig.measure('feedback_loss_reported_s', rig.status_time - t_kill)
    time.sleep(0.5)
    t_late = time.monotonic()
    assert wait_for(lambda: len(since(rig.obs.pressure_states, t_late)) >= 5, 3.0), \
        'no /pressure_states while the feedback is lost'
    late = since(rig.obs.pressure_states, t_late)
    passed_off = [v for _, v in late if any(math.isfinite(x) for x in v)]
    assert not passed_off, f'/pressure_states shows values as measured without feedback: ' \
        f'{passed_off[:3]}'
    t_restart = time.monotonic()
    rig.procs.restart('plant_sim')
    rig.wait_status('valve_driver', lambda s: s.level == DiagnosticStatus.OK, t_restart, 20.0)
    assert wait_for(lambda: any(all(math.isfinite(x) for x in v)
                                for _, v in since(rig.obs.pressure_states, t_restart)), 20.0)


def _raw_boards_vent(rig, t_kill, until_empty=True, last=None):
    """
    Check the raw boards' own vent: their setpoints go to 0 within device_timeout + 50 ms.

    Of the last command frame on the wire (``last``, a (time, setpoint) of the listener, when
    the driver sent more after its silence; else the latest frame), by plant_sim's own log
    stamp of that moment against the frame's kernel stamp, and the wire shows it: their
    feedback (the measured muscle pressure) then falls below the last setpoint with the
    valve's lag, and (``until_empty``) the muscles empty. Returns when they vented (plant_sim's
    stamp).
    """
    if last is None:
        # once the listener has read a feedback frame sent after the kill, it has read every
        # command frame before it (one socket's datagrams come in order)
        assert wait_for(lambda: rig.listener.feedback_since(t_kill + 0.01), 3.0)
        last = rig.listener.commands[-1]
    t_last, setpoint = last
    assert t_last < t_kill + 0.05
    loaded = [k for k, p in enumerate(setpoint) if p > 0.02]
    assert loaded, (f'no muscle was loaded at the kill: {setpoint}; the last frames (s after '
                    f'the kill, MPa): '
                    + ', '.join(f'{t - t_kill:+.3f} {v}' for t, v in rig.listener.commands[-8:]))

    def vent_logged():
        return boards_vent_logged(rig.procs, rig.listener, t_last)

    # Before the vent a fed-back pressure only moves towards the last setpoint (first-order
    # lag), so it never falls below both that setpoint and where it was at the last frame.
    before = [v for t, v in rig.listener.feedback_since(t_last - 0.1) if t <= t_last]
    assert before, 'no feedback frame before the kill'
    floor = [min(setpoint[k], before[-1][k]) - 0.002 for k in range(len(setpoint))]

    def falling(values):
        return any(values[k] < floor[k] for k in loaded)

    assert wait_for(vent_logged, 3.0), (
        f'the regulators hold {setpoint} MPa after the driver died\n' + rig.procs.logs())
    t_vent = vent_logged()
    rig.measure('regulators_vent_after_driver_death_s', t_vent - t_last)
    fb = [t for t, _ in rig.listener.feedback_since(t_last)]
    pause = max((b - a for a, b in zip(fb, fb[1:]) if a < t_vent), default=math.nan)
    assert t_vent - t_last <= DEVICE_TIMEOUT + SLACK, (
        f'the regulators vented {t_vent - t_last:.3f} s after the last command frame; '
        f'longest pause of their feedback frames (100 Hz) before it {pause:.3f} s (a longer '
        'one is plant_sim waiting for a core)')
    assert wait_for(lambda: first(rig.listener.feedback_since(t_last), falling), 3.0), \
        'no fall of the fed-back pressure after the vent'
    t_fall, _ = first(rig.listener.feedback_since(t_last), falling)
    rig.measure('feedback_falls_after_driver_death_s', t_fall - t_last)
    assert t_fall >= t_vent - 0.01, \
        f'the pressure fell {t_vent - t_fall:.3f} s before the logged vent'
    if until_empty:
        assert wait_for(lambda: any(max(v) < 0.01
                                    for _, v in rig.listener.feedback_since(t_fall)),
                        3.0), 'the muscles do not empty'
    return t_vent


def _canopen_modules_vent(rig, t_kill):
    """
    Check the canopen module's own vent: it misses the PC's heartbeat and vents by itself.

    Its EMCY 0x8130 (heartbeat consumer error, docs/can_protocol.md) comes within
    canopen.consumer_timeout + 50 ms of the kill and no sooner than consumer_timeout after
    the PC's last heartbeat on the wire; it then reports itself pre-operational (error
    behaviour 0), so it takes no setpoint until the driver configures and starts it again.
    Returns when it vented (the EMCY's kernel stamp).
    """
    listener = rig.listener
    assert wait_for(lambda: listener.emcy_since(t_kill), 2.0), (
        'no EMCY from the module after the driver died\n' + rig.procs.logs())
    t_vent, code, register, vendor = listener.emcy_since(t_kill)[0]
    assert code == EMCY_HEARTBEAT, f'EMCY 0x{code:04X} register 0x{register:02X}, expected ' \
        f'0x{EMCY_HEARTBEAT:04X} (heartbeat consumer)'
    beats = [t for t, _ in listener.heartbeats_of(CO_PC_HEARTBEAT - 0x700) if t <= t_vent]
    assert beats, 'no PC heartbeat on the wire before the kill'
    last_beat = beats[-1]
    assert last_beat <= t_kill + 0.005, 'the PC heartbeat outlived the kill'
    rig.measure('modules_vent_after_driver_death_s', t_vent - t_kill)
    rig.measure('modules_vent_after_last_pc_heartbeat_s', t_vent - last_beat)
    assert t_vent - last_beat >= CONSUMER_TIMEOUT - 0.002, \
        f'vented {t_vent - last_beat:.3f} s after the last PC heartbeat: too early'
    assert t_vent - t_kill <= CONSUMER_TIMEOUT + SLACK, (
        f'the module vented {t_vent - t_kill:.3f} s after the kill (the PC heartbeat last '
        f'{t_kill - last_beat:.3f} s before it)\n' + rig.procs.logs())
    assert wait_for(lambda: listener.heartbeats_of(CO_NODE, t_vent + 0.001), 1.0)
    state = listener.heartbeats_of(CO_NODE, t_vent + 0.001)[0][1]
    assert state == NMT_PRE_OPERATIONAL, f'module heartbeat state 0x{state:02X} after the vent'
    return t_vent


#: Steady external torque on the hinge in the kill -9 of the driver, N m (towards extension):
#: the PID holds the joint against it; with both muscles vented it swings the joint away.
HOLD_TORQUE = 0.01
#: How far the held joint may stand off its target under HOLD_TORQUE.
HOLD_TOLERANCE = 3.0 * DEG
#: How far from the target "lets go" is.
LET_GO = 20.0 * DEG


def test_kill_9_of_the_valve_driver_vents_the_regulators_and_the_held_joint_lets_go(rig):
    """
    Defect 5: the regulators vent on their own when the driver dies, and the joint lets go.

    The joint is held at -30 deg by the PID against a steady external torque; the driver is
    killed. The regulators keep their last setpoints (the joint stays) until they vent by
    themselves: raw, after ``device_timeout`` without a command frame; canopen, after the
    consumer heartbeat time without the PC's heartbeat. Then the joint leaves -30 deg by more
    than 20 deg, as /joint_states (the bridge's stamps) shows: before the vent it had not.
    The torque is removed and the restarted driver brings the joint back.
    """
    try:
        t_push = time.monotonic()
        rig.push_torque(HOLD_TORQUE)

        def held():
            recent = [s['hinge'] for t, s in since(rig.obs.truth, time.monotonic() - 0.5)]
            return (time.monotonic() > t_push + 1.0 and len(recent) >= 20
                    and all(abs(a - TARGET) < HOLD_TOLERANCE for a in recent))
        assert wait_for(held, 10.0), (
            f'the PID does not hold the joint within {math.degrees(HOLD_TOLERANCE):.0f} deg of '
            f'-30 deg against {HOLD_TORQUE} N m: ' + ', '.join(
                f'{math.degrees(s["hinge"]):.1f}'
                for _, s in since(rig.obs.truth, time.monotonic() - 0.5)[::10]) + ' deg')
        rig.measure('hold_deflection_under_torque_deg', max(
            abs(math.degrees(s['hinge'] - TARGET)) for _, s in since(rig.obs.truth, t_push)))
        t_kill = rig.procs.kill('valve_driver')
        t_vent = (_raw_boards_vent if rig.layout == 'raw' else _canopen_modules_vent)(
            rig, t_kill)

        def let_go():
            return next(((t, p['hinge']) for t, p in rig.obs.joint_stamps
                         if t >= t_vent and p['hinge'] - TARGET > LET_GO), None)
        assert wait_for(let_go, 3.0), (
            'the joint did not let go after the vent; /joint_states since: ' + ', '.join(
                f'{math.degrees(p["hinge"]):.1f}'
                for t, p in rig.obs.joint_stamps[-300::20]) + ' deg')
        t_go, angle = let_go()
        rig.measure('joint_lets_go_after_vent_s', t_go - t_vent)
        rig.measure('joint_lets_go_after_kill_s', t_go - t_kill)
        before = [(t - t_kill, math.degrees(p['hinge'])) for t, p in rig.obs.joint_stamps
                  if t_kill - 0.2 <= t < t_vent]
        assert before, 'no /joint_states between the kill and the vent'
        moved = [(round(t, 3), round(a, 1)) for t, a in before
                 if abs(a - math.degrees(TARGET)) >= math.degrees(HOLD_TOLERANCE)]
        assert not moved, ('the joint moved before the regulators vented (s after the kill, '
                           f'deg): {moved[:5]}')
    finally:
        rig.push_torque(0.0)
    t_restart = time.monotonic()
    rig.procs.restart('valve_driver')
    assert wait_for(rig.pressurised, 20.0), 'the restarted driver does not drive the valves'
    assert wait_for(lambda: rig.in_feedback() and rig.settled(after=t_restart), 30.0), \
        'the joint does not return to its target\n' + rig.procs.logs()
    rig.measure('recovery_after_driver_restart_s', time.monotonic() - t_restart)


def test_the_stop_latch_survives_a_crash_of_the_driver(rig):
    """~/stop, kill -9, restart: vented until ~/reset, while the controller keeps commanding."""
    t_req, res = rig.obs.trigger(rig.obs.stop_cli)
    assert res.success, res.message
    rig.procs.kill('valve_driver')
    t_restart = time.monotonic()
    rig.procs.restart('valve_driver')
    assert wait_for(lambda: len(rig.listener.since(t_restart)) > 20, 20.0), \
        'the restarted driver sends nothing\n' + rig.procs.logs()
    t_up = rig.listener.since(t_restart)[0][0]
    # the controller's commands reach the restarted driver (its own count), and for 0.5 s
    # after that every frame still vents
    rig.wait_status('valve_driver', lambda s: int(status_values(s).get('commands', 0)) > 20,
                    t_restart, 20.0)
    t_fed = time.monotonic()
    assert wait_for(lambda: time.monotonic() > t_fed + 0.5, 1.0)
    revived = [(t - t_up, v) for t, v in rig.listener.since(t_restart) if not is_vent(v)]
    assert not revived, ('the valves re-pressurised after a crash with the stop latched '
                         f'(s after the first frame, MPa): {revived[:5]}')
    t_reset, res = rig.obs.trigger(rig.obs.reset_cli, attempts=5)
    assert res.success, res.message
    assert wait_for(lambda: any(not is_vent(v) for _, v in rig.listener.since(t_reset)), 2.0)


# -- stop/reset storms, lifecycle ----------------------------------------------------------
def test_stop_and_reset_storms(rig):
    """
    Stop/reset called back to back and all at once: every stop vents before it answers.

    Then a stop holds while the controller keeps commanding, and a reset releases it.
    """
    obs = rig.obs
    latencies = []
    for _ in range(15):
        t_req, res = obs.trigger(obs.stop_cli)
        t_res = time.monotonic()
        assert res.success, res.message
        assert wait_for(lambda: first(rig.listener.since(t_req), is_vent), 1.0)
        t_vent, _ = first(rig.listener.since(t_req), is_vent)
        assert t_vent <= t_res, f'~/stop answered {t_vent - t_res:.3f} s before its vent'
        latencies.append(t_vent - t_req)
        _, res = obs.trigger(obs.reset_cli)
        assert res.success, res.message
    rig.measure('stop_to_vent_max_s', max(latencies))
    # all at once: 8 requests in flight in each service, 5 times (rclpy's default service
    # QoS keeps 10 requests: more in flight at once are dropped unanswered, docs/safety.md)
    for _ in range(5):
        futures = []
        for k in range(IN_FLIGHT):
            futures.append(obs.stop_cli.call_async(obs.stop_cli.srv_type.Request()))
            futures.append(obs.reset_cli.call_async(obs.reset_cli.srv_type.Request()))
        assert wait_for(lambda: all(f.done() for f in futures), 10.0), \
            f'{sum(not f.done() for f in futures)} of {len(futures)} requests unanswered'
        assert all(f.result().success for f in futures)
    rig.counts['stop_reset_calls'] += 30 + 5 * 2 * IN_FLIGHT
    t_req, res = obs.trigger(obs.stop_cli)
    t_res = time.monotonic()
    assert res.success
    time.sleep(0.5)
    held = [v for t, v in rig.listener.since(t_res)]
    assert len(held) > 20 and all(is_vent(v) for v in held), \
        f'{sum(not is_vent(v) for v in held)} of {len(held)} frames pressurised after ~/stop'
    t_reset, res = obs.trigger(obs.reset_cli)
    assert res.success
    assert wait_for(lambda: any(not is_vent(v) for _, v in rig.listener.since(t_reset)), 2.0)


_INVALID_WHILE_ACTIVE = [{'transition_id': Transition.TRANSITION_ACTIVATE},
                         {'transition_id': Transition.TRANSITION_CONFIGURE},
                         {'transition_id': Transition.TRANSITION_CLEANUP},
                         {'transition_id': 99}, {'label': 'explode'}]


def test_lifecycle_cycling_and_invalid_requests(rig):
    """
    Deactivate/activate and cleanup/configure cycles of both lifecycle nodes, under load.

    The driver vents before a deactivate answers and sends no pressure while inactive;
    sensor_bridge's controller falls back to feedforward while the bridge is inactive;
    invalid requests answer ``success: false`` and change nothing.
    """
    for node in LIFECYCLE_NODES:
        for kwargs in _INVALID_WHILE_ACTIVE:
            assert rig.change(node, **kwargs) is False, (node, kwargs)
        assert rig.state(node) == State.PRIMARY_STATE_ACTIVE
    for cycle in range(3):
        t_req = time.monotonic()
        assert rig.change('valve_driver', Transition.TRANSITION_DEACTIVATE)
        t_res = time.monotonic()
        assert wait_for(lambda: first(rig.listener.since(t_req), is_vent), 1.0)
        t_vent, _ = first(rig.listener.since(t_req), is_vent)
        assert t_vent <= t_res
        assert rig.change('valve_driver', Transition.TRANSITION_DEACTIVATE) is False
        if cycle == 2:   # the long way round: cleanup, configure
            assert rig.change('valve_driver', Transition.TRANSITION_CLEANUP)
            assert rig.change('valve_driver', Transition.TRANSITION_ACTIVATE) is False
            assert rig.change('valve_driver', Transition.TRANSITION_CONFIGURE)
        time.sleep(0.3)
        t_act = time.monotonic()
        pressed = [v for t, v in rig.listener.since(t_vent) if t < t_act and not is_vent(v)]
        assert not pressed, f'pressure while the driver was inactive: {pressed[:3]}'
        assert rig.change('valve_driver', Transition.TRANSITION_ACTIVATE)
        assert wait_for(lambda: any(not is_vent(v) for _, v in rig.listener.since(t_act)),
                        2.0), 'no pressure after activate'
    for cycle in range(2):
        assert rig.change('sensor_bridge', Transition.TRANSITION_DEACTIVATE)
        t_res = time.monotonic()
        t_ff = held_since(lambda: rig.listener.commands, rig.is_feedforward, t_res)
        assert t_ff is not None, 'no feedforward after the deactivate'
        assert t_ff - t_res <= STALE_TIMEOUT + SLACK, (
            f'feedforward {t_ff - t_res:.3f} s after the deactivate answered: '
            + _fallback_report(rig, t_res, t_ff))
        if cycle == 1:
            assert rig.change('sensor_bridge', Transition.TRANSITION_CLEANUP)
            assert rig.change('sensor_bridge', Transition.TRANSITION_CONFIGURE)
        t_act = time.monotonic()
        assert rig.change('sensor_bridge', Transition.TRANSITION_ACTIVATE)
        assert wait_for(lambda: sum(not rig.is_feedforward(v)
                                    for _, v in rig.listener.since(t_act)) > 20, 5.0)
    rig.counts['lifecycle_requests'] += 2 * len(_INVALID_WHILE_ACTIVE) + 3 * 4 + 4 + 2 * 2 + 2
    for node in LIFECYCLE_NODES:
        assert rig.state(node) == State.PRIMARY_STATE_ACTIVE
