"""sensor_bridge node fed by a glove emulator over UDP on 127.0.0.1 (ephemeral port)."""

import math
import socket
import struct
import time

from agonist_ros.nodes.common import ConfigError
from agonist_ros.nodes.sensor_bridge import SensorBridgeNode
from agonist_ros.nodes.valve_driver import ValveDriverNode
from agonist_ros.sim.emulators import GloveEmulator
from conftest import REPO
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import diagnostics_of, Graph, values_of, wait_for_status, wait_until
import pytest
import rclpy
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

JOINTS = ['dip', 'pip', 'mp']
N_CHANNELS = 4


def _packet(seq, t, values, unit=0, magic=b'AGLV', version=1, count=None):
    """Build a datagram by hand from docs/sensor_stream.md (independent of our encoder)."""
    n = len(values) if count is None else count
    return struct.pack('<4sBBHId', magic, version, unit, n, seq, t) + struct.pack(
        f'<{len(values)}f', *values)


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


class Rig:
    """A sensor_bridge on an ephemeral port, a glove emulator, /joint_states recorder."""

    def __init__(self, context, unit='rad', **params):
        overrides = {'joints': JOINTS, 'glove.host': '127.0.0.1', 'glove.port': 0,
                     'stale_timeout': 0.1}
        overrides.update(params)
        self.graph = Graph(context)
        self.node = self.graph.add(SensorBridgeNode(
            context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        self.hardware_id = self.node.address
        host, port = self.hardware_id.rsplit(':', 1)
        self.glove = GloveEmulator(host, int(port), N_CHANNELS, unit=unit)
        self.states = []
        self.diagnostics = []
        h = self.graph.helper
        self.sub = h.create_subscription(
            JointState, '/joint_states', self._on_state,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        h.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        assert self.discovered()

    def discovered(self):
        """Wait until the bridge's /joint_states publisher is matched with ours."""
        return wait_until(lambda: self.sub.get_publisher_count() > 0, 5.0)

    def _on_state(self, msg):
        self.states.append((msg, self.node.get_clock().now().nanoseconds * 1e-9))

    def send_raw(self, data):
        self.glove.sender.send_raw(data)

    def diag(self):
        return diagnostics_of(self.diagnostics, self.hardware_id)

    def report(self, predicate, timeout=3.0):
        """Wait for a diagnostics status whose key/values satisfy ``predicate``; return it."""
        return wait_for_status(self.diag, lambda s, v: predicate(v), timeout)

    def close(self):
        self.graph.close()
        self.node.close()
        self.glove.close()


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


MAPPING = {'map.dip.channel': 2, 'map.dip.sign': -1.0, 'map.dip.offset': 0.1,
           'map.dip.scale': 2.0, 'map.pip.channel': 0, 'map.mp.channel': 3,
           'map.mp.offset': -0.05}


def _expected(values):
    return [-1.0 * 2.0 * values[2] + 0.1, values[0], values[3] - 0.05]


@pytest.mark.parametrize('publish_from', ['receive_thread', 'executor'])
@pytest.mark.parametrize('unit', ['rad', 'deg'])
def test_packets_become_joint_states_with_mapping_and_stamps(rig, publish_from, unit):
    r = rig(unit=unit, publish_from=publish_from, **MAPPING)
    sent = []
    for k in range(20):
        values = [0.01 * k, -0.2, -0.3 + 0.005 * k, 0.4]
        t_before = r.node.get_clock().now().nanoseconds * 1e-9
        r.glove.send_angles(values)
        sent.append((values, t_before))
        assert wait_until(lambda: len(r.states) == k + 1, 1.0), f'packet {k} not published'
    for (values, t_before), (msg, t_received) in zip(sent, r.states):
        assert list(msg.name) == JOINTS
        assert msg.position == pytest.approx(_expected(values), abs=1e-6)   # float32 wire
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        assert t_before <= stamp <= t_received
    r.report(lambda v: v['published'] == '20' and v['received'] == '20')


def test_malformed_and_out_of_order_packets_are_counted_not_published(rig):
    r = rig()
    good = [0.1, 0.2, 0.3, 0.4]
    for seq in range(5):
        r.send_raw(_packet(seq, 1.0 + seq * 0.01, good))
    assert wait_until(lambda: len(r.states) == 5)
    bad = [
        b'AGLV\x01',                                      # short
        _packet(5, 1.1, good, magic=b'XXXX'),             # bad_magic
        _packet(5, 1.1, good, version=2),                 # bad_version
        _packet(5, 1.1, good, unit=7),                    # bad_unit
        _packet(5, 1.1, good, count=3),                   # count_mismatch
        _packet(5, 1.1, [0.1, math.nan, 0.3, 0.4]),       # non_finite
        _packet(5, math.inf, good),                       # non_finite (time)
        _packet(4, 1.04, good),                           # duplicate
        _packet(2, 1.02, good),                           # out of order
        _packet(3, 1.03, [0.9, 0.9, 0.9, 0.9]),           # out of order
    ]
    for data in bad:
        r.send_raw(data)
    r.report(lambda v: v['received'] == '15')
    r.send_raw(_packet(5, 1.05, [0.11, 0.2, 0.3, 0.4]))
    assert wait_until(lambda: len(r.states) == 6)
    assert r.states[-1][0].position[0] == pytest.approx(0.11, abs=1e-6)
    status = wait_until(lambda: [s for s in r.diag() if values_of(s)['accepted'] == '6'], 3.0)
    assert status, [values_of(s) for s in r.diag()]
    v = values_of(status[-1])
    assert v['malformed'] == '7' and v['duplicates'] == '1' and v['out_of_order'] == '2'
    for kind, n in (('short', 1), ('bad_magic', 1), ('bad_version', 1), ('bad_unit', 1),
                    ('count_mismatch', 1), ('non_finite', 2)):
        assert v[f'malformed.{kind}'] == str(n)
    assert v['published'] == '6'


def test_too_few_channels_for_the_map_is_a_count_mismatch(rig):
    r = rig(**{'map.mp.channel': 7})
    r.send_raw(_packet(0, 1.0, [0.1, 0.2, 0.3, 0.4]))
    r.send_raw(_packet(1, 1.0, [0.1] * 8))
    assert wait_until(lambda: len(r.states) == 1)
    status = wait_until(lambda: [s for s in r.diag() if values_of(s)['received'] == '2'], 3.0)
    assert status, [values_of(s) for s in r.diag()]
    v = values_of(status[-1])
    assert v['malformed.count_mismatch'] == '1' and v['mapping_errors'] == '0', v
    assert '4 channels' in v['last_error'] and 'at least 8' in v['last_error'], v


def test_jump_guard_refuses_implausible_steps_then_reacquires(rig):
    r = rig(**{'jump_guard.max_step': 0.2})
    r.glove.send_angles([0.0, 0.0, 0.0, 0.0])
    assert wait_until(lambda: len(r.states) == 1)
    r.glove.send_angles([0.0, 0.0, 1.0, 0.0])   # mp (channel 2) jumps 1 rad: refused
    r.glove.send_angles([0.05, 0.0, 0.0, 0.0])  # back to plausible: published
    assert wait_until(lambda: len(r.states) == 2)
    assert r.states[-1][0].position[0] == pytest.approx(0.05, abs=1e-6)
    r.report(lambda v: v['jump_rejected'] == '1' and v['received'] == '3')
    for _ in range(3):                           # a real move: re-acquired on the third
        r.glove.send_angles([0.05, 0.0, -1.0, 0.0])
    assert wait_until(lambda: len(r.states) == 3)
    assert r.states[-1][0].position[2] == pytest.approx(-1.0, abs=1e-6)
    r.report(lambda v: v['jump_reacquired'] == '1' and v['jump_rejected'] == '3')


def test_stale_stream_is_a_diagnostics_error_and_recovers(rig):
    r = rig(**{'stale_timeout': 0.1})
    for _ in range(5):
        r.glove.send_angles([0.1] * N_CHANNELS)
        time.sleep(0.01)
    assert wait_until(lambda: len(r.states) == 5)
    t_last = time.monotonic()
    err = wait_until(lambda: [s for s in r.diag() if s.level == DiagnosticStatus.ERROR], 1.0)
    assert err and 'stale' in err[0].message
    assert time.monotonic() - t_last <= 0.1 + 0.1
    n = len(r.diag())
    r.glove.send_angles([0.1] * N_CHANNELS)
    ok = wait_until(lambda: [s for s in r.diag()[n:] if s.level == DiagnosticStatus.OK], 1.0)
    assert ok, [s.message for s in r.diag()]


def test_stale_is_reported_when_the_newest_sample_turns_stale(rig):
    """The check is timed for the last sample's deadline, not polled (3 stream stops)."""
    r = rig(**{'stale_timeout': 0.1})
    for _ in range(3):
        n = len(r.diag())
        for _ in range(20):                      # 200 Hz for 0.1 s
            r.glove.send_angles([0.1] * N_CHANNELS)
            time.sleep(0.005)
        err = wait_until(lambda: [s for s in r.diag()[n:]
                                  if s.level == DiagnosticStatus.ERROR], 1.0)
        assert err and 'stale' in err[0].message
        age = float(values_of(err[0])['age_s'])
        # a poll every 50 ms would report 0.10-0.15 s; margin for a loaded machine
        assert 0.1 < age <= 0.1 + 0.02, age


def test_start_up_is_quiet_then_warns_then_errors_after_the_grace_period(rig, capfd):
    """No sample at all: nothing logged and WARN at first; ERROR once startup_grace is over."""
    capfd.readouterr()
    r = rig(**{'stale_timeout': 0.05, 'startup_grace': 3.0})   # reports come at 1 Hz
    warn = r.report(lambda v: v['state'] == 'waiting' and float(v['age_s']) > 0.05)
    assert warn.level == DiagnosticStatus.WARN and 'no sample yet' in warn.message
    assert float(values_of(warn)['age_s']) < 3.0
    assert '[ERROR]' not in capfd.readouterr().err
    err = wait_until(lambda: [s for s in r.diag() if s.level == DiagnosticStatus.ERROR], 5.0)
    assert err and 'since activation' in err[0].message, [s.message for s in r.diag()]
    assert float(values_of(err[0])['age_s']) >= 3.0
    logged = capfd.readouterr().err
    assert logged.count('[ERROR]') == 1 and 'startup_grace 3 s' in logged, logged
    # the first sample ends it, logged at INFO
    r.glove.send_angles([0.1] * N_CHANNELS)
    r.report(lambda v: v['state'] == 'flowing')
    assert 'first sample' in capfd.readouterr().err


def test_a_second_sender_cannot_lock_out_the_glove(rig):
    """A stray sender with higher sequence numbers is refused, counted and reported."""
    r = rig()
    host, port = r.hardware_id.rsplit(':', 1)
    warned = []
    with GloveEmulator(host, int(port), N_CHANNELS, start_sequence=10_000_000) as stray:
        deadline = time.monotonic() + 5.0
        k = 0
        while not warned and time.monotonic() < deadline:   # both at ~200 Hz, until reported
            r.glove.send_angles([0.001 * k, 0.2, 0.3, 0.4])
            stray.send_angles([-1.0, -1.0, -1.0, -1.0])
            k += 1
            time.sleep(0.005)
            warned = [s for s in r.diag() if s.level == DiagnosticStatus.WARN]
    assert warned, [(s.message, values_of(s)) for s in r.diag()]
    assert 'packets from another sender' in warned[0].message, warned[0].message
    v = values_of(warned[0])
    assert int(v['foreign_packets']) > 0 and v['source_changes'] == '0'
    assert wait_until(lambda: len(r.states) == k), (len(r.states), k)   # every real packet
    assert all(m.position[1] == pytest.approx(0.2, abs=1e-6) for m, _ in r.states)


def test_deactivate_stops_publishing_and_activate_resumes(rig):
    r = rig()
    r.glove.send_angles([0.1] * N_CHANNELS)
    assert wait_until(lambda: len(r.states) == 1)
    assert r.graph.change_state('sensor_bridge', 'deactivate')
    r.glove.send_angles([0.2] * N_CHANNELS)
    time.sleep(0.1)
    assert len(r.states) == 1
    assert r.graph.change_state('sensor_bridge', 'activate')
    assert r.discovered()

    def resumed():
        r.glove.send_angles([0.3] * N_CHANNELS)
        return r.states and r.states[-1][0].position[0] == pytest.approx(0.3, abs=1e-6)
    assert wait_until(resumed, 2.0, period=0.02)


def test_port_in_use_fails_configure_with_the_reason(context, capfd):
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(('127.0.0.1', 0))
    port = blocker.getsockname()[1]
    graph = Graph(context)
    graph.add(SensorBridgeNode(context=context, parameter_overrides=[
        Parameter('joints', value=JOINTS), Parameter('glove.port', value=port),
        Parameter('autostart', value=False)]))
    try:
        capfd.readouterr()
        assert graph.change_state('sensor_bridge', 'configure') is False
        logged = capfd.readouterr().err
        assert f'127.0.0.1:{port}' in logged and 'glove.port' in logged, logged
        assert graph.state('sensor_bridge') == 'unconfigured'
    finally:
        graph.close()
        blocker.close()


def test_port_in_use_at_start_is_a_configuration_error(context):
    """With autostart the configure failure is not swallowed: the node cannot be built."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(('127.0.0.1', 0))
        port = blocker.getsockname()[1]
        with pytest.raises(ConfigError, match=f'cannot bind UDP 127.0.0.1:{port}.*glove.port'):
            SensorBridgeNode(context=context, parameter_overrides=[
                Parameter('joints', value=JOINTS), Parameter('glove.port', value=port)])


@pytest.mark.parametrize('params, message', [
    ({'backend': 'atc3dg_not_yet'},
     "parameter 'backend' = 'atc3dg_not_yet' is not one of ['atc3dg', 'glove_stream', 'replay']"),
    ({'joints': None}, "parameter 'joints' is not set"),
    ({'joints': ['dip', 'pip', 'dip']},
     "parameter 'joints' = ['dip', 'pip', 'dip'] lists 'dip' twice"),
    ({'map.pip.sign': 0.5}, "parameter 'map.pip.sign' = 0.5: sign must be +1 or -1"),
    ({'map.pip.sign': 0.0}, "parameter 'map.pip.sign' = 0.0: sign must be +1 or -1"),
    ({'publish_from': 'timer'},
     "parameter 'publish_from' = 'timer' is not one of ['receive_thread', 'executor']"),
])
def test_bad_configuration_names_the_parameter_the_value_and_the_rule(
        context, params, message):
    overrides = {'autostart': False, 'joints': JOINTS, 'glove.port': 0}
    overrides.update(params)
    with pytest.raises(ConfigError) as err:
        SensorBridgeNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items() if v is not None])
    assert str(err.value).startswith(message), str(err.value)


def test_mapping_outside_the_descriptor_range_is_refused_at_start(context):
    with pytest.raises(InvalidParameterValueException, match='map.dip.scale'):
        SensorBridgeNode(context=context, parameter_overrides=[
            Parameter('joints', value=JOINTS), Parameter('autostart', value=False),
            Parameter('map.dip.scale', value=-1.0)])


@pytest.mark.parametrize('config', ['one_dof', 'index_finger', 'squse_hand'])
def test_shipped_configs_load_into_both_nodes(context, config):
    args = ['--ros-args', '--params-file', str(REPO / 'config' / f'{config}.yaml'),
            '-p', 'autostart:=false']
    bridge = SensorBridgeNode(context=context, cli_args=args)
    driver = ValveDriverNode(context=context, cli_args=args)
    try:
        assert bridge.get_parameter('glove.port').value == 50000
        assert bridge.get_parameter('backend').value == 'glove_stream'
        joints = bridge.get_parameter('joints').value
        assert [bridge.get_parameter(f'map.{j}.channel').value for j in joints] == \
            list(range(len(joints)))
        assert driver.get_parameter('can.interface').value == 'socketcan'
        assert driver.get_parameter('can.channel').value == 'can0'
        assert driver.get_parameter('can.bitrate').value == 1000000
        assert driver.get_parameter('p_max').value == pytest.approx(0.2)
        assert driver.get_parameter('layout.command_base_id').value == 0x200
    finally:
        bridge.destroy_node()
        driver.destroy_node()


# -- live parameters ---------------------------------------------------------------------------
def test_the_calibration_jump_guard_and_stale_timeout_are_live(rig):
    """`ros2 param set /sensor_bridge map.dip.offset ...` recalibrates the next sample."""
    from rclpy.parameter_client import AsyncParameterClient
    r = rig(**MAPPING)
    client = AsyncParameterClient(r.graph.helper, 'sensor_bridge')
    assert client.wait_for_services(timeout_sec=5.0)

    def set_(**values):
        future = client.set_parameters([Parameter(k.replace('__', '.'), value=v)
                                        for k, v in values.items()])
        assert wait_until(future.done, 3.0)
        return future.result().results

    def published(values):
        n = len(r.states)
        r.glove.send_angles(values)
        assert wait_until(lambda: len(r.states) > n, 1.0), 'sample not published'
        return list(r.states[-1][0].position)

    values = [0.1, -0.2, -0.3, 0.4]
    assert published(values) == pytest.approx(_expected(values), abs=1e-6)
    # the jump guard: a step of 1 rad is refused at 0.5 rad, published at 2 rad
    jump = [1.1, -0.2, -0.3, 0.4]
    n = len(r.states)
    r.glove.send_angles(jump)
    r.report(lambda v: v['jump_rejected'] == '1')
    assert len(r.states) == n
    assert set_(jump_guard__max_step=2.0)[0].successful
    assert published(jump)[1] == pytest.approx(1.1, abs=1e-6)
    # the calibration: the next sample is mapped with the new offset and sign
    assert all(res.successful for res in set_(map__dip__offset=0.3, map__mp__sign=-1))
    assert published(jump) == pytest.approx(
        [-1.0 * 2.0 * jump[2] + 0.3, jump[0], -jump[3] - 0.05], abs=1e-6)
    (res,) = set_(map__dip__sign=0.5)            # in the descriptor range, not +-1
    assert not res.successful and "parameter 'map.dip.sign' = 0.5" in res.reason, res.reason
    (res,) = set_(map__dip__channel=1)
    assert not res.successful and 'read-only' in res.reason
    (res,) = set_(glove__port=1234)
    assert not res.successful and 'read-only' in res.reason
    # stale_timeout: 0.1 s -> 5 s: a 0.5 s pause is no longer stale
    assert set_(stale_timeout=5.0)[0].successful
    published(jump)
    status = r.report(lambda v: float(v['age_s']) > 0.5, timeout=5.0)   # no sample since
    assert status.level == DiagnosticStatus.OK and values_of(status)['state'] == 'flowing', \
        status.message
