"""sensor_bridge with ``backend: atc3dg``: the compiled stand-in fed by a tracker emulator."""

import math
import os
import socket
import time

from agonist_ros.core import hinge
from agonist_ros.nodes.sensor_bridge import SensorBridgeNode
from agonist_ros.sim.tracker_standin import (ENV_ADDRESS, ENV_OPTIONS, free_udp_port,
                                             StandinLink, TrackerEmulator)
from conftest import REPO
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import Graph, values_of, wait_until
import pytest
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
import yaml

DEG = math.pi / 180.0
MOUNT_P = hinge.from_axis_angle((1, 0, 0), 90 * DEG)
MOUNT_D = hinge.from_axis_angle((1, 1, 1), 120 * DEG)


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


class Rig:
    """sensor_bridge on the stand-in; an emulated two-sensor hinge; recorders."""

    def __init__(self, context, library, calibrate=True, **params):
        self.port = free_udp_port()
        os.environ[ENV_ADDRESS] = f'127.0.0.1:{self.port}'
        os.environ[ENV_OPTIONS] = ''
        self.link = StandinLink('127.0.0.1', self.port)
        self.emulator = TrackerEmulator(self.link, ['hinge'], {'hinge': (0, 1)},
                                        mountings={0: MOUNT_P, 1: MOUNT_D},
                                        axes={'hinge': (0, 1, 0)})
        cal = self.emulator.calibration('hinge')
        overrides = {'joints': ['hinge'], 'backend': 'atc3dg', 'tracker.library': library,
                     'tracker.measurement_rate': 100.0, 'stale_timeout': 0.1}
        if calibrate:
            overrides.update({'tracker.hinge.axis': list(cal.axis),
                              'tracker.hinge.zero': list(cal.zero)})
        overrides.update(params)
        self.graph = Graph(context)
        self.states, self.diagnostics = [], []
        h = self.graph.helper
        h.create_subscription(JointState, '/joint_states', self.states.append,
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        h.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        self.node = self.graph.add(SensorBridgeNode(
            context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))

    def feed(self, angle, seconds, t0=[1000.0], rate=100.0):
        for _ in range(int(seconds * rate)):
            t0[0] += 1.0 / rate
            self.emulator.send(t0[0], [angle])
            time.sleep(1.0 / rate)

    def diag(self):
        return [s for m in self.diagnostics for s in m.status if 'sensor_bridge' in s.name]

    def close(self):
        self.graph.close()
        self.node.close()
        self.link.close()


@pytest.fixture
def rig(context, atc3dg_standin):
    rigs = []

    def make(**params):
        r = Rig(context, str(atc3dg_standin), **params)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()
    os.environ.pop(ENV_ADDRESS, None)
    os.environ.pop(ENV_OPTIONS, None)


def test_flexing_the_joint_publishes_negative_angles_whatever_the_rig_pose(rig):
    r = rig()
    for angle in (-20 * DEG, -45 * DEG, -15 * DEG, 10 * DEG):   # steps < jump_guard.max_step
        n = len(r.states)
        r.feed(angle, 0.1)
        assert wait_until(lambda: len(r.states) >= n + 3, 2.0), \
            [x.message for x in r.diag()][-3:]
        assert list(r.states[-1].name) == ['hinge']
        assert r.states[-1].position[0] == pytest.approx(angle, abs=1e-9)
    # the whole rig turned in the transmitter's field: the angle stays
    r.emulator.base = hinge.from_axis_angle((0.3, -1, 0.5), 70 * DEG)
    n = len(r.states)
    r.feed(-15 * DEG, 0.1)
    assert wait_until(lambda: len(r.states) >= n + 3, 2.0)
    assert r.states[-1].position[0] == pytest.approx(-15 * DEG, abs=1e-9)

    def streaming():
        r.feed(-15 * DEG, 0.05)
        return [s for s in r.diag() if s.level == DiagnosticStatus.OK
                and s.message.startswith('streaming')]
    ok = wait_until(streaming, 3.0, period=0.0)
    assert ok, [s.message for s in r.diag()]
    v = values_of(ok[-1])
    assert v['backend'] == 'atc3dg' and v['sensor.0.status'] == 'ok'
    assert v['sensor.1.serial'] == '1001' and v['measurement_rate_hz'] == '100'
    assert 'sensors 0#1000,1#1001' in ok[-1].hardware_id


@pytest.mark.parametrize('control, kind, words', [
    ({'attached': 0b01}, 'not_attached', 'sensor 1: status 0x0002 (not_attached)'),
    ({'status': {1: 0x0004}}, 'saturated', 'sensor 1: status 0x0004 (saturated)'),
    ({'status': {0: 0x1000}}, 'out_of_motion_box', 'sensor 0: status 0x1000 '
     '(out_of_motion_box)'),
    ({'record_error': 0x80000041}, 'error_return', 'USB connection has been lost'),
])
def test_a_failing_tracker_is_a_warning_with_the_reason_and_a_count(rig, control, kind, words):
    r = rig(stale_timeout=5.0)
    r.feed(-0.2, 0.1)
    assert wait_until(lambda: r.states, 2.0)
    r.link.send_control(**control)
    # the samples fed from now on carry their own angle: a state with it is a refused read
    # published (samples read before the fault may still be on their way to the recorder)

    def warned():
        r.feed(-0.3, 0.05)
        return [s for s in r.diag() if s.level == DiagnosticStatus.WARN and words in s.message]
    warn = wait_until(warned, 5.0, period=0.0)
    assert warn, [s.message for s in r.diag()]
    v = values_of(warn[-1])
    assert int(v[f'refused.{kind}']) >= 1 and words in v['last_error']
    if kind in ('not_attached', 'saturated'):
        assert kind in v['sensor.1.status']
    time.sleep(0.2)
    refused = [s.position[0] for s in r.states if s.position[0] == pytest.approx(-0.3, abs=1e-6)]
    assert not refused, f'{len(refused)} refused reads were published'
    r.link.send_control()
    r.feed(-0.25, 0.1)
    assert wait_until(lambda: any(s.position[0] == pytest.approx(-0.25, abs=1e-6)
                                  for s in r.states), 2.0)


def test_a_calibration_that_does_not_fit_the_mounting_is_a_warning(rig):
    r = rig(**{'tracker.hinge.zero': list(hinge.multiply(
        hinge.from_axis_angle((1, 0, 0), 12 * DEG),
        TrackerEmulator(None, ['hinge'], {'hinge': (0, 1)}, mountings={0: MOUNT_P, 1: MOUNT_D},
                        axes={'hinge': (0, 1, 0)}).calibration('hinge').zero))})

    def warned():
        # (a stall of this test's feeder can add a "records frozen" warning: look past it)
        r.feed(-0.2, 0.05)
        return [s for s in r.diag() if s.level == DiagnosticStatus.WARN
                and 'rotation not about the calibrated hinge axis (> 5 deg)' in s.message]
    warn = wait_until(warned, 5.0, period=0.0)
    assert warn, [s.message for s in r.diag()][-5:]
    assert float(values_of(warn[-1])['joint.hinge.swing_deg']) > 5.0


def test_frozen_records_are_counted_and_turn_stale(rig):
    r = rig()
    r.feed(-0.2, 0.1)
    assert wait_until(lambda: r.states, 2.0)
    r.link.send_control(frozen=True)
    n = len(r.diag())
    r.feed(-0.3, 0.3)
    err = wait_until(lambda: [s for s in r.diag()[n:] if s.level == DiagnosticStatus.ERROR], 3.0)
    assert err and 'stale' in err[0].message
    # counted once per episode: at least this one (a pause of this test's feeder before the
    # freeze can count one more), and no more while the records stay frozen
    count = int(values_of(err[-1])['refused.frozen'])
    assert count >= 1
    assert 'records frozen' in values_of(err[-1])['last_error']
    m = len(r.diag())

    def next_error():
        r.feed(-0.3, 0.05)
        return [s for s in r.diag()[m:] if s.level == DiagnosticStatus.ERROR]
    later = wait_until(next_error, 3.0, period=0.0)
    assert later and int(values_of(later[-1])['refused.frozen']) == count


def test_deactivate_closes_the_tracker_and_activate_opens_it_again(rig):
    r = rig()
    r.feed(-0.2, 0.1)
    assert wait_until(lambda: r.states, 2.0)
    assert r.graph.change_state('sensor_bridge', 'deactivate')
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', r.port))          # CloseBIRDSystem released the device
    assert r.graph.change_state('sensor_bridge', 'activate')
    n = len(r.states)
    assert wait_until(lambda: (r.feed(-0.3, 0.02), len(r.states) > n)[1], 5.0, period=0.0)
    assert r.states[-1].position[0] == pytest.approx(-0.3, abs=1e-9)


def test_no_calibration_fails_configure_and_says_what_to_run(context, atc3dg_standin, capfd):
    os.environ[ENV_ADDRESS] = f'127.0.0.1:{free_udp_port()}'
    node = SensorBridgeNode(context=context, parameter_overrides=[
        Parameter('joints', value=['hinge']), Parameter('backend', value='atc3dg'),
        Parameter('tracker.library', value=str(atc3dg_standin)),
        Parameter('autostart', value=False)])
    try:
        capfd.readouterr()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        logged = capfd.readouterr().err
        assert "joint(s) ['hinge'] have no tracker calibration" in logged
        assert 'calibrate_tracker' in logged
    finally:
        node.destroy_node()
        os.environ.pop(ENV_ADDRESS, None)


def test_a_missing_library_fails_configure_with_its_path(context, capfd):
    node = SensorBridgeNode(context=context, parameter_overrides=[
        Parameter('joints', value=['hinge']), Parameter('backend', value='atc3dg'),
        Parameter('tracker.library', value='/nonexistent/libATC3DG.so'),
        Parameter('tracker.hinge.axis', value=[0.0, 0.0, 1.0]),
        Parameter('tracker.hinge.zero', value=[1.0, 0.0, 0.0, 0.0]),
        Parameter('autostart', value=False)])
    try:
        capfd.readouterr()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "cannot load the ATC3DG library '/nonexistent/libATC3DG.so'" in \
            capfd.readouterr().err
    finally:
        node.destroy_node()


def test_the_shipped_config_and_a_calibration_file_after_it(context, tmp_path):
    overlay = tmp_path / 'hinge_calibration.yaml'
    overlay.write_text(yaml.safe_dump({'sensor_bridge': {'ros__parameters': {
        'tracker.hinge.axis': [1.0, 0.0, 0.0], 'tracker.hinge.zero': [0.0, 0.0, 0.0, 1.0]}}}))
    config = str(REPO / 'config' / 'one_dof_tracker.yaml')
    shipped = SensorBridgeNode(context=context, cli_args=[
        '--ros-args', '--params-file', config, '-p', 'autostart:=false'])
    calibrated = SensorBridgeNode(context=context, cli_args=[
        '--ros-args', '--params-file', config, '--params-file', str(overlay),
        '-p', 'autostart:=false'])
    try:
        assert shipped.get_parameter('backend').value == 'atc3dg'
        assert shipped.get_parameter('tracker.library').value == 'libATC3DG.so'
        assert (shipped.get_parameter('tracker.hinge.proximal').value,
                shipped.get_parameter('tracker.hinge.distal').value) == (0, 1)
        assert list(shipped.get_parameter('tracker.hinge.axis').value) != [1.0, 0.0, 0.0]
        assert list(calibrated.get_parameter('tracker.hinge.axis').value) == [1.0, 0.0, 0.0]
        assert list(calibrated.get_parameter('tracker.hinge.zero').value) == [0, 0, 0, 1.0]
        assert calibrated.get_parameter('tracker.measurement_rate').value == 80.0
    finally:
        shipped.destroy_node()
        calibrated.destroy_node()
