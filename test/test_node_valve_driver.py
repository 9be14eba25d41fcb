"""
valve_driver node on a python-can virtual bus, observed by an independent CAN listener.

The listener decodes the frames itself (docs/can_protocol.md: little-endian u16 counts,
0.2 MPa full scale, IDs 0x200 + k), so it checks the wire, not our codec. Every test uses
its own virtual channel; timing is measured on the bus with ``time.monotonic``.
"""

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid

from agonist_ros.devices.can_valves import BusHealth, RawLayout
from agonist_ros.devices.valve_safety import GateState
from agonist_ros.nodes.valve_driver import ValveDriverNode
from agonist_ros.sim.emulators import RegulatorEmulator
import can
from conftest import REPO
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State
from node_harness import diagnostics_of, Graph, values_of, wait_until
import pytest
import rclpy
from rclpy.exceptions import InvalidParameterValueException
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

FS = 0.2
COUNT = FS / 0xFFFF
N = 6   # actuators: two frames (0x200: 0-3, 0x201: 4-5)


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


class BusRecorder(can.Listener):
    """
    Independent listener: (time, frame index, pressures of its 4 slots) per command frame.

    The time is when the frame went on the bus (the bus's stamp: send time on ``virtual``,
    kernel receive time on ``udp_multicast``) on the ``time.monotonic()`` clock, not when this
    thread got to it: a loaded machine may run this thread late.
    """

    def __init__(self, bus):
        self.bus = bus
        self.frames = []
        self._lock = threading.Lock()
        self.notifier = can.Notifier(bus, [self], timeout=0.05)

    def on_message_received(self, msg):
        t = time.monotonic()
        if msg.timestamp:
            t -= time.time() - msg.timestamp
        if not 0x200 <= msg.arbitration_id < 0x210 or msg.is_extended_id:
            return
        counts = struct.unpack('<4H', bytes(msg.data))
        with self._lock:
            self.frames.append((t, msg.arbitration_id - 0x200, [c * COUNT for c in counts]))

    def snapshot(self, since=-math.inf):
        with self._lock:
            return [f for f in self.frames if f[0] >= since]

    def latest(self, n=N):
        """Pressures of the newest complete frame set (None until both frames were seen)."""
        out = [None] * n
        for _, k, values in reversed(self.snapshot()):
            for j, v in enumerate(values):
                i = 4 * k + j
                if i < n and out[i] is None:
                    out[i] = v
            if None not in out:
                return out
        return None

    def first_vent_after(self, t0):
        """Time of the first frame at or after ``t0`` whose channels are all 0."""
        for t, k, values in self.snapshot(t0):
            if k == 0 and all(v == 0.0 for v in values):
                return t
        return None

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()


class Rig:
    """A valve_driver on its own virtual channel, a recorder, a command publisher."""

    def __init__(self, context, **params):
        self.channel = f'vd-{uuid.uuid4().hex}'
        self.recorder = BusRecorder(can.Bus(interface='virtual', channel=self.channel))
        overrides = {'can.channel': self.channel, 'actuators': [f'a{i}' for i in range(N)],
                     'p_max': 0.2, 'command_timeout': 0.1, 'rate_hz': 100.0}
        overrides.update(params)
        self.graph = Graph(context)
        self.node = self.graph.add(ValveDriverNode(
            context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        h = self.graph.helper
        self.pub = h.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        self.diagnostics = []
        self.states = []
        h.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        h.create_subscription(Float64MultiArray, '/pressure_states', self.states.append,
                              QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.stop = h.create_client(Trigger, '/valve_driver/stop')
        self.reset = h.create_client(Trigger, '/valve_driver/reset')
        self.hardware_id = f'virtual:{self.channel}'
        assert wait_until(lambda: self.pub.get_subscription_count() > 0, 5.0)

    def send(self, values):
        msg = Float64MultiArray()
        msg.data = [float(v) for v in values]
        self.pub.publish(msg)

    def wait_for(self, values, timeout=1.0):
        return wait_until(lambda: self.recorder.latest() is not None and all(
            abs(a - b) <= COUNT for a, b in zip(self.recorder.latest(), values)), timeout)

    def diag(self):
        return diagnostics_of(self.diagnostics, self.hardware_id)

    def close(self):
        self.graph.close()
        self.node.vent_and_close()
        self.recorder.close()


@pytest.fixture
def rig(context):
    rigs = []

    def make(**params):
        r = Rig(context, **params)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


class Commander(threading.Thread):
    """Publish one command at ``rate`` Hz until stopped (the controller, stand-in)."""

    def __init__(self, rig, values, rate=100.0):
        super().__init__(daemon=True)
        self.rig, self.values, self.period = rig, values, 1.0 / rate
        self.halt = threading.Event()
        self.last_publish = None
        self.count = 0

    def run(self):
        while not self.halt.is_set():
            self.last_publish = time.monotonic()
            self.rig.send(self.values)
            self.count += 1
            self.halt.wait(self.period)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.halt.set()
        self.join(timeout=2.0)


def _all_within(frames, p_max):
    return all(0.0 <= v <= p_max + COUNT for _, _, values in frames for v in values)


# -- commands -------------------------------------------------------------------------------
def test_valid_command_reaches_the_bus_with_the_right_values(rig):
    r = rig(**{'command_timeout': 5.0})
    target = [0.0, 0.05, 0.1, 0.15, 0.2, 0.01234]
    r.send(target)
    assert r.wait_for(target)
    ids = {k for _, k, _ in r.recorder.snapshot()}
    assert ids == {0, 1}
    _, _, last1 = [f for f in r.recorder.snapshot() if f[1] == 1][-1]
    assert last1[2:] == [0.0, 0.0]   # unused slots of the last frame are 0 (vent)


def test_a_command_is_sent_at_once_not_at_the_next_tick(rig):
    r = rig(**{'rate_hz': 1.0, 'command_timeout': 5.0})   # the timer alone: 1 s late
    delays = []
    for i in range(10):
        value = 0.01 * (i + 1)
        t0 = time.monotonic()
        r.send([value] * N)
        assert r.wait_for([value] * N, timeout=0.5)
        t = next(t for t, k, v in r.recorder.snapshot(t0) if abs(v[0] - value) <= COUNT)
        delays.append(t - t0)
    delays.sort()
    assert delays[len(delays) // 2] < 0.01, delays   # median publish -> frame
    assert delays[-1] < 0.1, delays


def test_resends_only_when_commands_do_not_feed_the_regulators(rig):
    """
    Commands faster than rate_hz: one frame set per command; then resends at rate_hz.

    /pressure_states keeps coming at rate_hz either way (while commands arrive, from the
    command callback once per period; after them, from the timer).
    """
    period = 0.05
    r = rig(**{'rate_hz': 1.0 / period, 'command_timeout': 5.0})
    values = [0.1] * N
    t0 = time.monotonic()
    states_before = len(r.states)
    for _ in range(200):                       # 200 Hz for about 1 s
        r.send(values)
        time.sleep(0.005)
    t1 = time.monotonic()
    states_during = len(r.states) - states_before
    assert r.wait_for(values)
    time.sleep(0.6)                            # no commands: the timer alone
    t2 = time.monotonic()
    frames = [t for t, k, v in r.recorder.snapshot(t0) if k == 0]
    during = [t for t in frames if t < t1 + 0.01]
    # 200 commands, plus a resend wherever this thread paused for 1.5 periods (a few at most
    # on a loaded machine); an unconditional resend would add one per period (20 here).
    assert len(during) <= 205, len(during)
    after = [t for t in frames if t1 + 0.1 <= t < t2]
    gaps = [b - a for a, b in zip(after, after[1:])]
    assert 8 <= len(after) <= 12, after        # 0.5 s at 20 Hz
    assert max(gaps) < period + 0.03, gaps     # then a frame set every period
    rate = states_during / (t1 - t0)
    assert 0.7 / period <= rate <= 1.3 / period, (states_during, t1 - t0)


def test_commands_at_rate_hz_are_not_doubled_by_resends(rig):
    """
    Commands at rate_hz (with a thread's jitter): one frame set each, no resend between.

    A timer at the command rate would fire just before or between commands and add frame sets
    (and wake-ups) the regulators do not need.
    """
    rate = 50.0
    r = rig(**{'rate_hz': rate, 'command_timeout': 5.0})
    values = [0.1] * N
    with Commander(r, values, rate=rate) as c:
        assert r.wait_for(values)
        t0, n0 = time.monotonic(), c.count
        time.sleep(1.0)
        t1, n1 = time.monotonic(), c.count
    frames = [t for t, k, v in r.recorder.snapshot(t0) if k == 0 and t < t1]
    commands = n1 - n0
    assert commands >= 0.8 * rate, commands
    assert len(frames) <= commands + 3, (len(frames), commands)


@pytest.mark.parametrize('bad', [
    [math.nan] + [0.1] * (N - 1),
    [0.1] * (N - 1) + [math.inf],
    [-math.inf] + [0.1] * (N - 1),
    [0.1] * (N - 1),            # short
    [0.1] * (N + 1),            # long
    [],
])
def test_malformed_command_is_refused_whole_and_previous_output_stays(rig, bad):
    r = rig(**{'command_timeout': 5.0})
    good = [0.02, 0.04, 0.06, 0.08, 0.1, 0.12]
    r.send(good)
    assert r.wait_for(good)
    t0 = time.monotonic()
    for _ in range(3):
        r.send(bad)
    assert wait_until(lambda: r.node._gate.counters.refused == 3)
    assert wait_until(lambda: len(r.recorder.snapshot(t0)) >= 6)   # resent frames since
    frames = r.recorder.snapshot()
    assert _all_within(frames, 0.2)
    assert r.wait_for(good)
    later = r.recorder.snapshot(t0)
    for _, k, values in later:
        expected = (good + [0.0, 0.0])[4 * k:4 * k + 4]
        assert all(abs(a - b) <= COUNT for a, b in zip(values, expected))
    status = wait_until(lambda: [s for s in r.diag()
                                 if values_of(s)['commands_refused'] == '3'], 3.0)
    assert status, [values_of(s) for s in r.diag()]


def test_values_above_p_max_are_clamped(rig):
    r = rig(**{'p_max': 0.15, 'command_timeout': 5.0})
    r.send([0.19, -0.05, 0.1, 0.3, 0.15, 1e9])
    expected = [0.15, 0.0, 0.1, 0.15, 0.15, 0.15]
    assert r.wait_for(expected)
    assert _all_within(r.recorder.snapshot(), 0.15)
    assert r.node._gate.counters.clamped_channels == 4
    status = wait_until(lambda: [s for s in r.diag()
                                 if values_of(s)['channels_clamped'] == '4'], 3.0)
    assert status


def test_layout_parameters_reach_the_wire(context):
    """Big-endian, other IDs, swapped wiring: a change of parameters only."""
    channel = f'vd-{uuid.uuid4().hex}'
    with can.Bus(interface='virtual', channel=channel) as regulators:
        node = ValveDriverNode(context=context, parameter_overrides=[
            Parameter('can.channel', value=channel), Parameter('actuators', value=['a', 'b']),
            Parameter('layout.command_base_id', value=0x300),
            Parameter('layout.byte_order', value='big'),
            Parameter('layout.channel_map', value=[1, 0]),
            Parameter('rate_hz', value=1.0), Parameter('autostart', value=False)])
        try:
            assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
            assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
            node._gate.submit(node._now(), [0.2, 0.1])
            node._send()
            frames = []
            while (msg := regulators.recv(0.5)) is not None:
                frames.append(msg)
            assert frames and frames[-1].arbitration_id == 0x300
            assert bytes(frames[-1].data) == bytes([0x80, 0x00, 0xFF, 0xFF, 0, 0, 0, 0])
        finally:
            node.vent_and_close()
            node.destroy_node()


# -- watchdog, stop/reset, deactivate -------------------------------------------------------
def test_watchdog_vents_within_command_timeout_plus_50ms(rig):
    r = rig()
    values = [0.1] * N
    for _ in range(3):
        with Commander(r, values) as c:
            assert r.wait_for(values)
            t_flowing = time.monotonic()
            time.sleep(0.2)   # commands flowing; the watchdog must not trip meanwhile
        t_last = c.last_publish
        assert r.recorder.first_vent_after(t_flowing) is None
        t_vent = wait_until(lambda: r.recorder.first_vent_after(t_last), 1.0)
        assert t_vent, 'no vent frame'
        assert t_vent - t_last <= 0.1 + 0.05, f'vent after {t_vent - t_last:.3f} s'
        assert t_vent - t_last >= 0.1 - 0.005   # not before the timeout either
    assert r.node._gate.counters.watchdog_trips == 3
    warn = wait_until(lambda: [s for s in r.diag() if s.level == DiagnosticStatus.WARN
                               and 'watchdog' in s.message], 3.0)
    assert warn


@pytest.mark.parametrize('reject', [True, False])
def test_a_command_delivered_late_cannot_end_a_watchdog_vent(rig, reject):
    """
    A command that waited in the driver's queue longer than command_timeout is refused.

    The late delivery is real: a callback of the driver's own executor publishes a command
    and then holds the executor for 0.3 s (a stalled process), so the command sits in the
    subscription's queue while the watchdog's time runs out. With ``reject_stale_commands``
    off, the same command re-pressurises the valves after the vent: the check is what stops it.
    """
    r = rig(reject_stale_commands=reject)
    late = [0.15] * N
    with Commander(r, [0.1] * N):
        assert r.wait_for([0.1] * N)
    stalled = threading.Event()

    def stall():
        timer.cancel()
        r.send(late)
        time.sleep(0.3)
        stalled.set()

    timer = r.graph.helper.create_timer(0.001, stall)
    assert stalled.wait(2.0)
    t_stall_end = time.monotonic()
    assert wait_until(lambda: r.recorder.first_vent_after(t_stall_end - 0.05), 1.0)
    time.sleep(0.2)
    late_frames = [f for f in r.recorder.snapshot(t_stall_end - 0.05)
                   if f[1] == 0 and f[2] == pytest.approx([0.15] * 4, abs=COUNT)]
    gate = r.node._gate
    if reject:
        assert not late_frames, 'the late command reached the valves'
        assert r.recorder.latest() == [0.0] * N
        assert gate.state is GateState.WATCHDOG and gate.counters.refused == 1
        assert r.node._counts['stale_commands'] == 1
        d = wait_until(lambda: [values_of(s) for s in r.diag()
                                if float(values_of(s)['oldest_command_age_s']) >= 0.25], 2.0)
        assert d and d[-1]['stale_commands'] == '1', d
    else:
        assert late_frames, 'without the check the late command is applied (test premise)'
        assert r.node._counts['stale_commands'] == 0


def test_stop_vents_within_one_cycle_and_holds_until_reset(rig):
    r = rig()
    values = [0.12] * N
    with Commander(r, values):
        assert r.wait_for(values)
        t_req = time.monotonic()
        response = r.graph.call(r.stop, Trigger.Request())
        t_resp = time.monotonic()
        assert response.success and 'latched' in response.message
        t_vent = wait_until(lambda: r.recorder.first_vent_after(t_req), 1.0)
        assert t_vent is not None and t_vent <= t_resp, 'not vented before the answer'
        assert t_vent - t_req <= 0.01 + 0.05, f'vent {t_vent - t_req:.3f} s after the request'
        time.sleep(0.3)   # commands keep coming: the latch must hold
        held = r.recorder.snapshot(t_vent)
        assert len(held) >= 10, f'only {len(held)} frames in 0.3 s'
        assert all(v == [0.0] * 4 for _, _, v in held), 'a command got through the latch'
        response = r.graph.call(r.reset, Trigger.Request())
        assert response.success and 'released' in response.message
        assert r.wait_for(values)   # commands take effect again after ~/reset
    assert r.node._gate.counters.stops == 1


def test_deactivate_vents_and_stops_sending(rig):
    r = rig()
    values = [0.1] * N
    with Commander(r, values):
        assert r.wait_for(values)
        t0 = time.monotonic()
        assert r.graph.change_state('valve_driver', 'deactivate')
        assert r.wait_for([0.0] * N)
        assert r.recorder.first_vent_after(t0) is not None
        n = len(r.recorder.snapshot())
        time.sleep(0.2)   # commands still published, node inactive: no frames
        assert len(r.recorder.snapshot()) == n
    assert r.graph.change_state('valve_driver', 'activate')
    t1 = time.monotonic()
    assert wait_until(lambda: len(r.recorder.snapshot(t1)) >= 4)
    assert all(v == [0.0] * 4 for _, _, v in r.recorder.snapshot(t1))  # safe, not old command
    with Commander(r, [0.05] * N):
        assert r.wait_for([0.05] * N)


# -- bus health, feedback -------------------------------------------------------------------
def test_bus_failure_reports_error_then_recovers(rig):
    r = rig(**{'command_timeout': 5.0})
    values = [0.07] * N
    r.send(values)
    assert r.wait_for(values)
    r.node.valve_bus.bus.shutdown()   # the interface goes away under the driver
    err = wait_until(lambda: [s for s in r.diag() if s.level == DiagnosticStatus.ERROR], 2.0)
    assert err, [s.message for s in r.diag()]
    assert 'CAN bus' in err[0].message and values_of(err[0])['bus_health'] == 'error'
    assert wait_until(lambda: r.node.valve_bus.health is BusHealth.OK, 3.0)
    t0 = time.monotonic()
    assert wait_until(lambda: len(r.recorder.snapshot(t0)) >= 4, 2.0)   # frames flow again
    assert r.wait_for(values)
    ok = wait_until(lambda: [s for s in r.diag()[r.diag().index(err[0]):]
                             if s.level == DiagnosticStatus.OK], 3.0)
    assert ok and int(values_of(ok[-1])['reconnects']) >= 1
    assert values_of(ok[-1])['bus_last_error'] != ''


def test_pressure_states_report_feedback_else_applied(rig):
    r = rig(**{'command_timeout': 5.0})
    values = [0.1, 0.1, 0.05, 0.05, 0.02, 0.02]
    r.send(values)
    assert r.wait_for(values)
    assert wait_until(lambda: r.states and all(
        abs(a - b) <= COUNT for a, b in zip(r.states[-1].data, values)))
    assert r.states[-1].layout.dim[0].label == 'actuators'
    actual = [0.09, 0.11, 0.04, 0.06, 0.01, 0.03]
    with RegulatorEmulator({'interface': 'virtual', 'channel': r.channel}, RawLayout(),
                           N) as emulator:
        def reported():
            emulator.send_feedback(actual)
            return r.states and all(abs(a - b) <= COUNT
                                    for a, b in zip(r.states[-1].data, actual))
        assert wait_until(reported, 2.0, period=0.01)


# -- configuration --------------------------------------------------------------------------
@pytest.mark.parametrize('params, words', [
    ({'can.interface': 'no_such_interface'}, ['no_such_interface']),
    ({'actuators': [f'a{i}' for i in range(N)], 'layout.byte_order': 'middle'},
     ['byte_order']),
    ({'p_max': 0.15, 'safe_pressure': 0.15, 'layout.full_scale_mpa': 0.1}, ['p_max']),
])
def test_configure_failure_leaves_the_node_unconfigured(context, params, words, capfd):
    overrides = {'actuators': ['a', 'b'], 'can.channel': f'vd-{uuid.uuid4().hex}',
                 'autostart': False}
    overrides.update(params)
    node = ValveDriverNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    try:
        capfd.readouterr()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        logged = capfd.readouterr().err
        assert 'configure failed' in logged and all(w in logged for w in words), logged
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
        assert node.valve_bus is None
    finally:
        node.destroy_node()


def test_p_max_above_the_muscles_rating_is_refused(context):
    """The rating bounds p_max (its descriptor range); the layout's full scale bounds it too."""
    overrides = [Parameter('actuators', value=['a', 'b']), Parameter('autostart', value=False),
                 Parameter('can.channel', value=f'vd-{uuid.uuid4().hex}'),
                 Parameter('layout.full_scale_mpa', value=0.5), Parameter('p_max', value=0.25)]
    with pytest.raises(InvalidParameterValueException,
                       match=r'p_max out of range Min: 0\.0, Max: 0\.2, value: 0\.25'):
        ValveDriverNode(context=context, parameter_overrides=overrides)


def test_udp_multicast_never_leaves_the_host(context):
    port = 40000 + os.getpid() % 20000
    node = ValveDriverNode(context=context, parameter_overrides=[
        Parameter('can.interface', value='udp_multicast'), Parameter('can.port', value=port),
        Parameter('actuators', value=['a', 'b']), Parameter('rate_hz', value=50.0)])
    try:
        sock = node.valve_bus.bus._multicast._socket
        if sock.family == socket.AF_INET6:
            hops = sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
        else:
            hops = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)
        assert hops == 0
    finally:
        node.vent_and_close()
        node.destroy_node()


def test_process_exit_vents(context, tmp_path):
    """Run the node as `ros2 run` would (separate process, udp_multicast) and SIGINT it."""
    port = 40000 + (os.getpid() + 7) % 20000
    group = '239.74.163.2'
    listener = can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0)
    recorder = BusRecorder(listener)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(REPO), os.environ.get('PYTHONPATH')])))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'agonist_ros.nodes.valve_driver', '--ros-args',
         '-p', 'can.interface:=udp_multicast', '-p', f'can.port:={port}',
         '-p', 'actuators:=[a, b]', '-p', 'command_timeout:=5.0',
         '-r', '__node:=valve_driver_exit_test'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    graph = Graph(context)
    try:
        pub = graph.helper.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        assert wait_until(lambda: pub.get_subscription_count() > 0, 20.0), 'node not up'

        def commanded():
            pub.publish(Float64MultiArray(data=[0.1, 0.1]))
            last = recorder.snapshot()
            return last and abs(last[-1][2][0] - 0.1) <= COUNT
        assert wait_until(commanded, 5.0, period=0.05)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10.0) == 0, proc.stdout.read()
        assert recorder.first_vent_after(t0) is not None
        assert recorder.snapshot()[-1][2] == [0.0] * 4   # the last word is: vent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        graph.close()
        recorder.close()
