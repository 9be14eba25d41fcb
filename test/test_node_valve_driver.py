"""
valve_driver node, wired: topics, services, /diagnostics and the CAN bus, never its insides.

An independent listener (node_harness.CanRecorder) decodes the frames from the documented
layout itself. Every test uses its own virtual channel (or udp_multicast group and port) and
its own stop latch file; timing is measured on the bus with ``time.monotonic``. The rules
themselves (the watchdog's exact bound, the resend schedule, the latch) are tested on a fake
clock in test_valve_driver_core.py; here the wiring is.
"""

import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

from agonist_ros.devices.can_codec import RawLayout
from agonist_ros.nodes.common import ConfigError
from agonist_ros.nodes.valve_driver import ValveDriverNode
from agonist_ros.sim.emulators import RegulatorEmulator
import can
from conftest import REPO
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State
from lifecycle_msgs.srv import GetState
from node_harness import (CanRecorder, Commander, diagnostics_of, Graph, StallProbe, values_of,
                          wait_until)
import pytest
import rclpy
from rclpy.exceptions import InvalidParameterValueException
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

FS = 0.2
COUNT = FS / 0xFFFF
N = 6   # actuators: two frames (0x200: 0-3, 0x201: 4-5)
BEST_EFFORT = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def command(values, label=None):
    msg = Float64MultiArray()
    msg.data = [float(v) for v in values]
    if label is not None:
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    return msg


class Rig:
    """A valve_driver on its own virtual channel, a CAN recorder, a client node."""

    def __init__(self, context, tmp_path, interface='virtual', record=True, **params):
        self.channel = params.pop('channel', f'vd-{uuid.uuid4().hex}')
        self.bus_args = {'interface': interface, 'channel': self.channel}
        if interface == 'udp_multicast':
            self.bus_args.update(port=params['can.port'], hop_limit=0)
        self.recorder = CanRecorder(can.Bus(**self.bus_args)) if record else None
        self.latch = str(tmp_path / f'latch-{uuid.uuid4().hex}')
        overrides = {'can.interface': interface, 'can.channel': self.channel,
                     'actuators': [f'a{i}' for i in range(N)], 'p_max': 0.2,
                     'command_timeout': 0.1, 'rate_hz': 100.0, 'stop_latch_file': self.latch}
        overrides.update(params)
        self.graph = Graph(context)
        self.node = self.graph.add(ValveDriverNode(
            context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        h = self.graph.helper
        self.pub = h.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        self.diagnostics, self.states, self.applied = [], [], []
        h.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        h.create_subscription(Float64MultiArray, '/pressure_states',
                              lambda m: self.states.append((time.monotonic(), list(m.data),
                                                            m.layout.dim[0].label)),
                              BEST_EFFORT)
        h.create_subscription(Float64MultiArray, '/valve_driver/applied_pressures',
                              lambda m: self.applied.append(list(m.data)), BEST_EFFORT)
        self.stop = h.create_client(Trigger, '/valve_driver/stop')
        self.reset = h.create_client(Trigger, '/valve_driver/reset')
        self.hardware_id = f'{interface}:{self.channel}'
        if self.node_state() == State.PRIMARY_STATE_ACTIVE:
            assert wait_until(lambda: self.pub.get_subscription_count() > 0, 5.0)

    def send(self, values, label=None):
        self.pub.publish(command(values, label))

    def wait_for(self, values, timeout=1.0):
        return wait_until(lambda: self.recorder.latest(N) is not None and all(
            abs(a - b) <= COUNT for a, b in zip(self.recorder.latest(N), values)), timeout)

    def diag(self):
        return diagnostics_of(self.diagnostics, self.hardware_id)

    def diag_where(self, predicate, timeout=3.0):
        """Wait for a diagnostics status that satisfies ``predicate``; return it (or None)."""
        found = wait_until(lambda: [s for s in self.diag() if predicate(s)], timeout)
        return found[-1] if found else None

    def node_state(self):
        cli = self.graph.helper.create_client(GetState, '/valve_driver/get_state')
        try:
            return self.graph.call(cli, GetState.Request()).current_state.id
        finally:
            self.graph.helper.destroy_client(cli)

    def start_recorder(self):
        self.recorder = CanRecorder(can.Bus(**self.bus_args))

    def close(self):
        self.graph.close()
        if self.recorder is not None:
            self.recorder.close()


@pytest.fixture
def rig(context, tmp_path):
    rigs = []

    def make(**params):
        r = Rig(context, tmp_path, **params)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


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
    assert wait_until(lambda: r.applied and all(
        abs(a - b) <= 1e-9 for a, b in zip(r.applied[-1], target)))


def test_a_command_is_sent_at_once_not_at_the_next_tick(rig):
    """
    With rate_hz 1 a sender that waits for its tick puts a command on the bus 0-1 s late.

    Sent on arrival, the median of 10 commands is milliseconds; the bound of 0.1 s leaves
    room for a loaded machine and still fails a tick-driven sender (its median under 0.1 s
    needs 6 of 10 uniform delays in the first tenth of the period: p < 2e-4).
    (What the delay is on a quiet machine is the latency bench's business, bench/latency.py.)
    """
    r = rig(**{'rate_hz': 1.0, 'command_timeout': 5.0})
    delays = []
    for i in range(10):
        value = 0.01 * (i + 1)
        t0 = time.monotonic()
        r.send([value] * N)
        assert r.wait_for([value] * N, timeout=2.0)
        t = next(t for t, k, v in r.recorder.snapshot(t0) if abs(v[0] - value) <= COUNT)
        delays.append(t - t0)
    delays.sort()
    assert delays[len(delays) // 2] < 0.1, delays   # median publish -> frame


def test_resends_only_when_commands_do_not_feed_the_regulators(rig):
    """
    Commands faster than rate_hz: one frame set per command; then resends at rate_hz.

    /pressure_states keeps coming at rate_hz either way (while commands arrive, from the
    command callback once per period; after them, from the timer). A round in which this
    process (the driver's) stalled for 30 ms or more is void: the timer cannot be on time
    then.
    """
    period = 0.05
    r = rig(**{'rate_hz': 1.0 / period, 'command_timeout': 5.0})
    values = [0.1] * N
    notes = []
    with StallProbe() as probe:
        for _ in range(4):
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
            stall = probe.max_stall(t0, t2)
            frames = [t for t, k, v in r.recorder.snapshot(t0) if k == 0 and t < t2]
            during = [t for t in frames if t < t1 + 0.01]
            after = [t for t in frames if t1 + 0.1 <= t < t2]
            gaps = [b - a for a, b in zip(after, after[1:])]
            rate = states_during / (t1 - t0)
            on_time = (8 <= len(after) <= 12 and max(gaps) < period + 0.03
                       and 0.7 / period <= rate <= 1.3 / period)
            if not on_time and stall >= 0.03:
                notes.append(f'{len(after)} resends, gaps up to {max(gaps, default=0):.3f} s, '
                             f'states {rate:.1f}/s during a {stall:.3f} s stall: void')
                continue
            # 200 commands, plus a resend wherever this thread paused for 1.5 periods (a few
            # at most on a loaded machine); an unconditional resend would add 20 here.
            assert len(during) <= 205, len(during)
            assert 8 <= len(after) <= 12, (after, stall)   # 0.5 s at 20 Hz
            assert max(gaps) < period + 0.03, (gaps, stall)   # a frame set every period
            assert 0.7 / period <= rate <= 1.3 / period, (states_during, t1 - t0, stall)
            break
        else:
            raise AssertionError(f'every round void: {notes}')


def test_commands_at_rate_hz_are_not_doubled_by_resends(rig):
    """Commands at rate_hz (with a thread's jitter): one frame set each, no resend between."""
    rate = 50.0
    r = rig(**{'rate_hz': rate, 'command_timeout': 5.0})
    values = [0.1] * N
    with Commander(r.send, values, rate=rate) as c:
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
    assert r.diag_where(lambda s: values_of(s)['commands_refused'] == '3'), \
        [values_of(s) for s in r.diag()]
    assert wait_until(lambda: len(r.recorder.snapshot(t0)) >= 6)   # resent frames since
    assert _all_within(r.recorder.snapshot(), 0.2)
    for _, k, values in r.recorder.snapshot(t0):
        expected = (good + [0.0, 0.0])[4 * k:4 * k + 4]
        assert all(abs(a - b) <= COUNT for a, b in zip(values, expected))


def test_a_command_labelled_for_another_topic_is_refused(rig):
    r = rig(**{'command_timeout': 5.0})
    good = [0.05] * N
    r.send(good, label='actuators')
    assert r.wait_for(good)
    t0 = time.monotonic()
    r.send([0.15] * N, label='joints')   # e.g. a state message published here by mistake
    status = r.diag_where(lambda s: values_of(s)['label_refused'] == '1')
    assert status and values_of(status)['commands_refused'] == '1'
    assert all(v == pytest.approx(good[:len(v)], abs=COUNT)
               for _, k, v in r.recorder.snapshot(t0) if k == 0)


def test_values_above_p_max_are_clamped(rig):
    r = rig(**{'p_max': 0.15, 'command_timeout': 5.0})
    r.send([0.19, -0.05, 0.1, 0.3, 0.15, 1e9])
    expected = [0.15, 0.0, 0.1, 0.15, 0.15, 0.15]
    assert r.wait_for(expected)
    assert _all_within(r.recorder.snapshot(), 0.15)
    assert r.diag_where(lambda s: values_of(s)['channels_clamped'] == '4')


def test_layout_parameters_reach_the_wire(context, tmp_path):
    """Big-endian, other IDs, swapped wiring: a change of parameters only."""
    channel = f'vd-{uuid.uuid4().hex}'
    with can.Bus(interface='virtual', channel=channel) as regulators:
        graph = Graph(context)
        graph.add(ValveDriverNode(context=context, parameter_overrides=[
            Parameter('can.interface', value='virtual'), Parameter('can.channel', value=channel),
            Parameter('actuators', value=['a', 'b']),
            Parameter('layout.command_base_id', value=0x300),
            Parameter('layout.byte_order', value='big'),
            Parameter('layout.channel_map', value=[1, 0]),
            Parameter('command_timeout', value=5.0),
            Parameter('stop_latch_file', value=str(tmp_path / 'latch'))]))
        pub = graph.helper.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        try:
            assert wait_until(lambda: pub.get_subscription_count() > 0, 5.0)
            want = bytes([0x80, 0x00, 0xFF, 0xFF, 0, 0, 0, 0])

            def frame_seen():
                pub.publish(command([0.2, 0.1]))
                while (msg := regulators.recv(0.05)) is not None:
                    if msg.arbitration_id == 0x300 and bytes(msg.data) == want:
                        return True
                return False
            assert wait_until(frame_seen, 3.0, period=0.05)
        finally:
            graph.close()


# -- watchdog, stop/reset, deactivate -------------------------------------------------------
def test_watchdog_vents_within_command_timeout_plus_50ms(rig):
    """
    No command for command_timeout -> vent frames; never while commands flow.

    A round counts only when the test's own commander kept publishing (its longest pause
    below the timeout) and this process did not stall while the driver's vent was due:
    otherwise a trip is right, or a late vent is the machine's, not the driver's.
    """
    r = rig()
    values = [0.1] * N
    conclusive, notes = 0, []
    with StallProbe() as probe:
        for _ in range(8):
            with Commander(r.send, values) as c:
                assert r.wait_for(values)
                t_flowing = time.monotonic()
                time.sleep(0.2)   # commands flowing; the watchdog must not trip meanwhile
            t_last = c.last_publish
            gap = c.max_gap(t_flowing - 0.1)
            t_vent = wait_until(lambda: r.recorder.first_vent_after(t_last), 1.0)
            assert t_vent, 'no vent frame'
            early = r.recorder.first_vent_after(t_flowing)
            if gap >= 0.08:
                notes.append(f'commander paused {gap:.3f} s: round void')
                continue
            assert early is None or early >= t_last, \
                f'vented {t_last - early:.3f} s before the last command (commander gap {gap})'
            late = t_vent - t_last - 0.15
            stall = probe.max_stall(t_last, t_vent)
            if late > 0 and stall >= 0.02:
                notes.append(f'vent {t_vent - t_last:.3f} s after, during a {stall:.3f} s '
                             'stall of this process: round void')
                continue
            assert t_vent - t_last <= 0.1 + 0.05, \
                f'vent after {t_vent - t_last:.3f} s (longest stall {stall:.3f} s)'
            assert t_vent - t_last >= 0.1 - 0.005   # not before the timeout either
            conclusive += 1
            if conclusive == 3:
                break
    assert conclusive >= 3, f'only {conclusive} conclusive rounds: {notes}'
    status = r.diag_where(lambda s: s.level == DiagnosticStatus.WARN and 'watchdog' in
                          s.message and int(values_of(s)['watchdog_trips']) >= 3)
    assert status, [(s.message, values_of(s)['watchdog_trips']) for s in r.diag()[-3:]]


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
    with Commander(r.send, [0.1] * N):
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
    if reject:
        assert not late_frames, 'the late command reached the valves'
        assert r.recorder.latest(N) == [0.0] * N
        d = r.diag_where(lambda s: float(values_of(s)['oldest_command_age_s']) >= 0.25)
        assert d, [values_of(s) for s in r.diag()[-2:]]
        v = values_of(d)
        assert v['stale_commands'] == '1' and v['gate_state'] == 'watchdog'
    else:
        assert late_frames, 'without the check the late command is applied (test premise)'
        seen = len(r.diag())
        assert wait_until(lambda: len(r.diag()) > seen, 3.0)
        assert values_of(r.diag()[-1])['stale_commands'] == '0'


def test_stop_vents_within_one_cycle_and_holds_until_reset(rig, capfd):
    """
    ~/stop: the vent frames go out before the answer, within a cycle (+ 50 ms) of the request.

    A round whose vent is late while this process stalled (the driver runs in it) is void and
    repeated: the bound is the driver's, not the machine's.
    """
    r = rig()
    values = [0.12] * N
    notes = []
    with Commander(r.send, values), StallProbe() as probe:
        for _ in range(5):
            assert r.wait_for(values)
            t_req = time.monotonic()
            response = r.graph.call(r.stop, Trigger.Request())
            t_resp = time.monotonic()
            assert response.success and 'latched until ~/reset' in response.message
            t_vent = wait_until(lambda: r.recorder.first_vent_after(t_req), 1.0)
            assert t_vent is not None and t_vent <= t_resp, 'not vented before the answer'
            stall = probe.max_stall(t_req, t_vent)
            if t_vent - t_req > 0.01 + 0.05 and stall >= 0.02:
                notes.append(f'vent {t_vent - t_req:.3f} s after, stall {stall:.3f} s')
                assert r.graph.call(r.reset, Trigger.Request()).success
                continue
            assert t_vent - t_req <= 0.01 + 0.05, \
                f'vent {t_vent - t_req:.3f} s after the request (longest stall {stall:.3f} s)'
            break
        else:
            raise AssertionError(f'every round void: {notes}')
        time.sleep(0.3)   # commands keep coming: the latch must hold
        held = r.recorder.snapshot(t_vent)
        assert len(held) >= 10, f'only {len(held)} frames in 0.3 s'
        assert all(v == [0.0] * 4 for _, _, v in held), 'a command got through the latch'
        logged = capfd.readouterr().err
        # the refusal says what the valves do: vented, and how to release them
        assert 'valves vented (0 MPa), latched until ~/reset' in logged, logged
        assert 'previous output kept' not in logged and 'reset()' not in logged
        response = r.graph.call(r.reset, Trigger.Request())
        assert response.success and 'released' in response.message
        assert r.wait_for(values)   # commands take effect again after ~/reset
    assert r.diag_where(lambda s: values_of(s)['stops'] == str(len(notes) + 1))


def test_the_stop_latch_is_kept_in_its_file_and_honoured_by_a_new_driver(rig, context):
    r = rig()
    assert r.graph.call(r.stop, Trigger.Request()).success
    assert os.path.exists(r.latch)
    r.close()
    # another driver (a restart) with the same latch file starts latched
    again = rig(stop_latch_file=r.latch)
    with Commander(again.send, [0.1] * N):
        status = again.diag_where(lambda s: values_of(s)['gate_state'] == 'stopped'
                                  and values_of(s)['commands_refused'] != '0')
        assert status and status.level == DiagnosticStatus.WARN
        assert 'stop requested on ~/stop' in status.message and r.latch in status.message
        assert all(v == [0.0] * 4 for _, _, v in again.recorder.snapshot())
        assert again.graph.call(again.reset, Trigger.Request()).success
        assert not os.path.exists(r.latch)
        assert again.wait_for([0.1] * N)


def test_deactivate_vents_stops_sending_and_keeps_reporting(rig):
    r = rig()
    values = [0.1] * N
    with Commander(r.send, values):
        assert r.wait_for(values)
        t0 = time.monotonic()
        assert r.graph.change_state('valve_driver', 'deactivate')
        assert r.wait_for([0.0] * N)
        assert r.recorder.first_vent_after(t0) is not None
        n = len(r.recorder.snapshot())
        time.sleep(0.3)   # commands still published, node inactive: no frames
        assert len(r.recorder.snapshot()) == n
        # what the driver knows keeps coming: the vent it sent, and its state
        t1 = time.monotonic()
        assert wait_until(lambda: len([s for s in r.states if s[0] > t1]) >= 10, 1.0)
        assert r.applied[-1] == [0.0] * N
        inactive = r.diag_where(lambda s: values_of(s)['active'] == 'False')
        assert inactive and inactive.message.startswith('inactive')
    assert r.graph.change_state('valve_driver', 'activate')
    t1 = time.monotonic()
    assert wait_until(lambda: len(r.recorder.snapshot(t1)) >= 4)
    assert all(v == [0.0] * 4 for _, _, v in r.recorder.snapshot(t1))  # safe, not old command
    with Commander(r.send, [0.05] * N):
        assert r.wait_for([0.05] * N)


# -- feedback, foreign senders --------------------------------------------------------------
def test_pressure_states_carry_measured_feedback_only(rig):
    r = rig(**{'command_timeout': 5.0})
    values = [0.1, 0.1, 0.05, 0.05, 0.02, 0.02]
    r.send(values)
    assert r.wait_for(values)
    # no regulator reports: no measurement, NaN (the setpoints are on applied_pressures)
    assert wait_until(lambda: r.states and all(math.isnan(v) for v in r.states[-1][1]))
    assert r.states[-1][2] == 'actuators'
    assert wait_until(lambda: r.applied and r.applied[-1] == pytest.approx(values, abs=1e-9))
    actual = [0.09, 0.11, 0.04, 0.06, 0.01, 0.03]
    with RegulatorEmulator({'interface': 'virtual', 'channel': r.channel}, RawLayout(),
                           N) as emulator:
        def reported():
            emulator.send_feedback(actual)
            return r.states and all(abs(a - b) <= COUNT
                                    for a, b in zip(r.states[-1][1], actual))
        assert wait_until(reported, 2.0, period=0.01)


def test_feedback_lost_while_commanding_is_warn_then_error(rig):
    r = rig(**{'feedback_timeout': 0.1})
    values = [0.1] * N
    with RegulatorEmulator({'interface': 'virtual', 'channel': r.channel}, RawLayout(),
                           N) as emulator, Commander(r.send, values):
        with Commander(emulator.send_feedback, values):
            assert r.diag_where(lambda s: s.level == DiagnosticStatus.OK
                                and values_of(s)['feedback_state'] == 'ok'
                                and values_of(s)['gate_state'] == 'active')
        t_lost = time.monotonic()   # the regulators stop reporting (plant_sim killed)
        warn = r.diag_where(lambda s: s.level == DiagnosticStatus.WARN
                            and 'feedback lost' in s.message, 3.0)
        assert warn, [(s.level, s.message) for s in r.diag()[-3:]]
        assert wait_until(lambda: [s for s in r.states if s[0] > t_lost + 0.15
                                   and all(math.isnan(v) for v in s[1])])
        error = r.diag_where(lambda s: s.level == DiagnosticStatus.ERROR
                             and 'feedback lost' in s.message, 3.0)
        assert error and values_of(error)['feedback_state'] == 'error'


def test_a_foreign_sender_on_the_command_ids_is_an_error(rig):
    r = rig(**{'command_timeout': 5.0})
    r.send([0.05] * N)
    assert r.wait_for([0.05] * N)
    with can.Bus(interface='virtual', channel=r.channel) as intruder:
        intruder.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
        status = r.diag_where(lambda s: s.level == DiagnosticStatus.ERROR, 3.0)
    assert status and 'foreign sender on 0x200' in status.message
    assert values_of(status)['foreign_sender_frames'] == '1'


# -- configuration --------------------------------------------------------------------------
@pytest.mark.parametrize('params, words', [
    ({'actuators': None}, ["'actuators' is not set"]),
    ({'can.interface': 'no_such_interface'}, ["'can.interface' = 'no_such_interface'"]),
    ({'layout.byte_order': 'middle'}, ["'layout.byte_order' = 'middle'"]),
    ({'layout.full_scale_mpa': 0.1}, ["'p_max' = 0.2 exceeds 'layout.full_scale_mpa' = 0.1"]),
    ({'actuators': ['a', 'a']}, ["'actuators' = ['a', 'a'] names ['a'] more than once"]),
])
@pytest.mark.parametrize('autostart', [True, False])
def test_a_configuration_error_names_parameter_value_and_rule(context, tmp_path, capfd,
                                                              params, words, autostart):
    overrides = {'actuators': ['a', 'b'], 'can.channel': f'vd-{uuid.uuid4().hex}',
                 'autostart': autostart, 'stop_latch_file': str(tmp_path / 'latch')}
    overrides.update(params)
    parameters = [Parameter(k, value=v) for k, v in overrides.items() if v is not None]
    if autostart:   # what `ros2 run` meets: the constructor raises (main: one line, exit 2)
        with pytest.raises(ConfigError) as err:
            ValveDriverNode(context=context, parameter_overrides=parameters)
        assert all(w in str(err.value) for w in words), err.value
        return
    node = ValveDriverNode(context=context, parameter_overrides=parameters)
    try:
        capfd.readouterr()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        logged = capfd.readouterr().err
        assert 'configure failed' in logged and all(w in logged for w in words), logged
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE   # still not
    finally:
        node.destroy_node()


def test_p_max_above_the_muscles_rating_is_refused(context, tmp_path):
    """The rating bounds p_max (its descriptor range); the layout's full scale bounds it too."""
    overrides = [Parameter('actuators', value=['a', 'b']), Parameter('autostart', value=False),
                 Parameter('can.channel', value=f'vd-{uuid.uuid4().hex}'),
                 Parameter('stop_latch_file', value=str(tmp_path / 'latch')),
                 Parameter('layout.full_scale_mpa', value=0.5), Parameter('p_max', value=0.25)]
    with pytest.raises(InvalidParameterValueException,
                       match=r'p_max out of range Min: 0\.0, Max: 0\.2, value: 0\.25'):
        ValveDriverNode(context=context, parameter_overrides=overrides)


def test_a_bus_that_cannot_be_opened_is_reported_and_retried_until_it_appears(rig):
    """
    The udp_multicast port is held by a socket without SO_REUSEADDR: the bus cannot open.

    The driver stays up, says ERROR in /diagnostics and reopens with backoff; once the port
    is free, the bus opens and the safe output goes out first.
    """
    port = 40000 + random.randint(0, 20000)
    group = f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(('', port))
    try:
        with pytest.raises(can.CanInitializationError):   # the premise: python-can cannot
            can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0)
        r = rig(interface='udp_multicast', channel=group, record=False, **{'can.port': port})
        error = r.diag_where(lambda s: s.level == DiagnosticStatus.ERROR)
        assert error and 'cannot open CAN interface' in error.message, \
            [(s.level, s.message) for s in r.diag()]
        assert 'Address already in use' in error.message
        assert r.node_state() == State.PRIMARY_STATE_ACTIVE
        attempts = int(values_of(error)['reconnect_attempts'])
    finally:
        holder.close()   # the bus appears
    r.start_recorder()
    assert r.diag_where(lambda s: s.level != DiagnosticStatus.ERROR
                        and values_of(s)['bus_health'] == 'ok', 10.0)
    assert int(values_of(r.diag()[-1])['reconnect_attempts']) >= max(attempts, 1)
    assert wait_until(lambda: r.recorder.latest(N) == [0.0] * N, 2.0)   # vented, resent
    with Commander(r.send, [0.1] * N):
        assert r.wait_for([0.1] * N, 2.0)


def test_process_exit_vents(context, tmp_path):
    """Run the node as `ros2 run` would (separate process, udp_multicast) and SIGINT it."""
    port = 40000 + (os.getpid() + 7) % 20000
    group = '239.74.163.2'
    recorder = CanRecorder(can.Bus(interface='udp_multicast', channel=group, port=port,
                                   hop_limit=0))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(REPO), os.environ.get('PYTHONPATH')])))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'agonist_ros.nodes.valve_driver', '--ros-args',
         '-p', 'can.interface:=udp_multicast', '-p', f'can.port:={port}',
         '-p', 'actuators:=[a, b]', '-p', 'command_timeout:=5.0',
         '-p', f'stop_latch_file:={tmp_path / "latch"}',
         '-r', '__node:=valve_driver_exit_test'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    graph = Graph(context)
    try:
        pub = graph.helper.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        assert wait_until(lambda: pub.get_subscription_count() > 0, 20.0), 'node not up'

        def commanded():
            pub.publish(command([0.1, 0.1]))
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


# -- live parameters ---------------------------------------------------------------------------
def _param_client(r):
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(r.graph.helper, 'valve_driver')
    assert client.wait_for_services(timeout_sec=5.0)
    return client


def _done(future, timeout=3.0):
    assert wait_until(future.done, timeout), 'parameter service call timed out'
    return future.result()


def test_live_parameters_are_set_validated_and_act(rig):
    """safe_pressure, feedback_timeout live; the wiring read-only; refusals say why."""
    r = rig(**{'command_timeout': 5.0})
    client = _param_client(r)
    (res,) = _done(client.set_parameters([Parameter('safe_pressure', value=0.02)])).results
    assert res.successful, res.reason
    (res,) = _done(client.set_parameters([Parameter('feedback_timeout', value=1)])).results
    assert res.successful, res.reason            # an integer for a double, too
    assert r.diag_where(lambda s: values_of(s).get('feedback_timeout') == '1')
    r.send([0.1] * N)
    assert r.wait_for([0.1] * N)
    response = r.graph.call(r.stop, Trigger.Request())
    assert response.success and '0.02 MPa' in response.message, response.message
    assert r.wait_for([0.02] * N)                # the vent of a stop is the new safe pressure
    assert wait_until(lambda: r.applied and r.applied[-1] == pytest.approx([0.02] * N))
    for name, value, reason in (('safe_pressure', 0.5, 'out of range'),
                                ('p_max', 0.1, 'read-only'),
                                ('can.channel', 'other', 'read-only'),
                                ('layout.protocol', 'canopen', 'read-only')):
        (res,) = _done(client.set_parameters([Parameter(name, value=value)])).results
        assert not res.successful and reason in res.reason, (name, res.reason)
    values = _done(client.get_parameters(['safe_pressure', 'p_max'])).values
    assert [v.double_value for v in values] == [0.02, 0.2]
    names = ['command_timeout', 'feedback_timeout', 'feedback_tolerance', 'safe_pressure',
             'rate_hz', 'p_max', 'actuators', 'can.channel', 'can.interface', 'layout.protocol',
             'stop_latch_file']
    described = _done(client.describe_parameters(names)).descriptors
    assert {d.name: d.read_only for d in described} == {
        **dict.fromkeys(names[:5], False), **dict.fromkeys(names[5:], True)}
    r.graph.call(r.reset, Trigger.Request())
