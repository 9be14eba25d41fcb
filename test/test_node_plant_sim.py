"""plant_sim as a live node: raw CAN setpoints in, glove stream and ground truth out."""

import threading
import time
import uuid

from agonist_ros.core.params import config_path
from agonist_ros.devices.can_codec import RawCodec, RawLayout
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.nodes.plant_sim import PlantSimNode
import can
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState


def wait_for(predicate, timeout):
    """Poll ``predicate`` until it holds or ``timeout`` s pass; return its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


class Rig:
    """plant_sim on its own virtual bus, a raw CAN sender, a UDP glove receiver, a peer."""

    def __init__(self, config, **overrides):
        self.channel = f'plant_sim_test_{uuid.uuid4().hex}'
        self.samples = []
        self._samples_lock = threading.Lock()
        self.glove = GloveReceiver('127.0.0.1', 0, self._on_sample)
        self.glove.start()
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx,
                   args=['--ros-args', '--params-file', config_path(config)])
        params = {'can.channel': self.channel, 'glove.port': self.glove.address[1]}
        params.update(overrides)
        self.node = PlantSimNode(context=self.ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        self.peer = Node('plant_sim_peer', context=self.ctx)
        self.truth = []
        self.diags = []
        self.peer.create_subscription(JointState, '/plant_sim/ground_truth',
                                      self.truth.append, 50)
        self.peer.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda m: self.diags.extend(s for s in m.status if 'plant_sim' in s.name), 10)
        self.bus = can.Bus(interface='virtual', channel=self.channel)
        self.codec = RawCodec(RawLayout(), len(self.node.plant.actuators))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.peer)
        self._run = True
        self._feed_lock = threading.Lock()
        self._feed = [0.0] * len(self.node.plant.actuators)
        self._feeding = threading.Event()
        self._feeding.set()
        self._feeder = None
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on_sample(self, sample, receive_time):
        with self._samples_lock:
            self.samples.append(sample)

    def last_sample(self):
        with self._samples_lock:
            return self.samples[-1] if self.samples else None

    def _spin(self):
        while self._run and self.ctx.ok():
            self.ex.spin_once(timeout_sec=0.01)

    def command(self, pressures):
        """Command ``pressures`` from now on: resent at 100 Hz, as the valve driver does."""
        with self._feed_lock:
            self._feed = list(pressures)
        self._send_cycle()
        if self._feeder is None:
            self._feeder = threading.Thread(target=self._feed_loop, daemon=True)
            self._feeder.start()

    def stop_commands(self):
        """Stop sending command frames (a driver that died)."""
        self._feeding.clear()
        if self._feeder is not None:
            self._feeder.join(timeout=2.0)

    def _send_cycle(self):
        with self._feed_lock:
            frames = self.codec.encode_commands(self._feed)
        for msg in frames:
            self.bus.send(msg)

    def _feed_loop(self):
        while self._feeding.wait(0.0) and self._run:
            self._send_cycle()
            time.sleep(0.01)

    def close(self):
        self.stop_commands()
        self._run = False
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        self.peer.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)
        self.bus.shutdown()
        self.glove.close()


@pytest.fixture
def one_dof():
    rig = Rig('one_dof')
    yield rig
    rig.close()


def feedback_pressures(rig, timeout=1.0):
    """Drop queued frames, then return the pressures of the next feedback frame (0x280)."""
    while rig.bus.recv(0.0) is not None:
        pass
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = rig.bus.recv(0.05)
        if msg is not None and msg.arbitration_id == 0x280:
            return np.array(rig.codec.decode_feedback(msg).slot_values[:2])
    return None


def test_setpoints_move_the_joint_both_ways_in_glove_stream_and_ground_truth(one_dof):
    rig = one_dof
    assert wait_for(lambda: rig.last_sample() is not None and rig.truth, 2.0)
    start = rig.last_sample().values[0]
    # flexor up, extensor vented -> flexion (negative angle, REP 103 / paper convention)
    rig.command([0.2, 0.0])
    assert wait_for(lambda: rig.last_sample().values[0] < start - 0.5, 3.0), \
        f'glove stream did not flex: {rig.last_sample().values}'
    assert wait_for(lambda: rig.truth[-1].position[0] < -0.5, 1.0)
    # The feedback frames report the simulated pressures, which follow the setpoint with the
    # plant's first-order lag (pressure_tau 0.15 s: 0.15 MPa about 0.2 s after the command).
    seen = []
    assert wait_for(lambda: seen.append(feedback_pressures(rig)) or (
        seen[-1] is not None and seen[-1][0] > 0.15), 2.0), seen[-3:]
    assert all(fb is not None and fb[1] < 0.01 for fb in seen), seen
    # extensor up, flexor vented -> extension (positive)
    rig.command([0.0, 0.2])
    assert wait_for(lambda: rig.last_sample().values[0] > 0.5, 3.0), \
        f'glove stream did not extend: {rig.last_sample().values}'
    truth = rig.truth[-1]
    assert list(truth.name) == ['hinge'] and truth.position[0] > 0.5
    assert len(truth.velocity) == 1
    assert truth.header.stamp.sec > 0          # stamped with the node clock
    assert rig.node.regulators.stats()['frames'] >= 2


def test_ground_truth_runs_in_real_time(one_dof):
    rig = one_dof
    assert wait_for(lambda: len(rig.truth) >= 2, 2.0)
    n0 = len(rig.truth)
    assert wait_for(lambda: len(rig.truth) >= n0 + 50, 2.0)     # 100 Hz
    # simulated time per wall second between two 1 Hz reports (sim_time in /diagnostics)
    assert wait_for(lambda: len(rig.diags) >= 3, 5.0)
    first, last = ({kv.key: kv.value for kv in d.values} for d in rig.diags[-2:])
    assert float(last['sim_time']) > float(first['sim_time'])
    rate = float(last['achieved_real_time_factor'])
    assert 0.8 < rate < 1.2, f'simulated s per wall s = {rate}'


def test_sim_fields_are_declared_read_only_where_the_configuration_gives_them():
    rig = Rig('one_dof', **{'sim.viscosity': 0.02})
    try:
        assert rig.node.has_parameter('sim.viscosity')
        assert rig.node.get_parameter('sim.viscosity').value == 0.02
        assert rig.node.describe_parameter('sim.viscosity').read_only
        assert not rig.node.has_parameter('sim.muscle_friction')   # not given: not declared
    finally:
        rig.close()


def test_diagnostics_report_overruns_when_the_clock_cannot_be_kept():
    rig = Rig('squse_hand')
    try:
        assert wait_for(lambda: rig.diags, 2.5)
        # (no OK check first: a loaded test machine may already cost a few overruns)
        assert rig.node.set_parameters(
            [Parameter('real_time_factor', value=1000.0)])[0].successful
        n = len(rig.diags)

        def dropping():
            fresh = rig.diags[n:]
            return fresh and fresh[-1].level == DiagnosticStatus.WARN and float(
                {kv.key: kv.value for kv in fresh[-1].values}['dropped_sim_time']) > 0.0
        assert wait_for(dropping, 3.5)
        status = rig.diags[-1]
        values = {kv.key: kv.value for kv in status.values}
        assert 'behind the clock' in status.message
        assert int(values['overruns']) > 0
        assert float(values['dropped_sim_time']) > 0.0
        assert float(values['achieved_real_time_factor']) < 1000.0
    finally:
        rig.close()


def test_real_time_factor_out_of_range_is_refused(one_dof):
    result = one_dof.node.set_parameters([Parameter('real_time_factor', value=0.0)])[0]
    assert not result.successful
    assert 'real_time_factor' in result.reason
    assert one_dof.node.get_parameter('real_time_factor').value == 1.0


def test_initial_angles_and_read_only_topology():
    rig = Rig('index_finger', initial_angles=[-0.2, -0.3, -0.4])
    try:
        assert wait_for(lambda: rig.truth, 2.0)
        assert np.allclose(rig.truth[0].position, [-0.2, -0.3, -0.4], atol=0.05)
        assert not rig.node.set_parameters([Parameter('seed', value=3)])[0].successful
    finally:
        rig.close()


@pytest.mark.parametrize('overrides, match', [
    ({'config': ''}, 'config'),
    ({'actuators': ['a', 'b', 'c']}, 'differs'),
    ({'initial_angles': [0.1, 0.2]}, 'angles'),
    ({'layout.byte_order': 'middle'}, "parameter 'layout.byte_order' = 'middle'"),
    ({'layout.channel_map': [0, 0]}, "parameter 'layout.channel_map' = \\[0, 0\\]"),
    ({'can.interface': 'nope'}, "parameter 'can.interface' = 'nope' is not a python-can"),
])
def test_bad_configuration_is_refused_with_a_reason(overrides, match):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', config_path('one_dof')])
    try:
        with pytest.raises(ValueError, match=match):
            PlantSimNode(context=ctx, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()])
    finally:
        rclpy.try_shutdown(context=ctx)


def test_external_torque_topic_moves_the_joint_and_refusals_are_reported(one_dof):
    from std_msgs.msg import Float64MultiArray
    rig = one_dof
    pub = rig.peer.create_publisher(Float64MultiArray, '/plant_sim/external_torque', 10)
    assert wait_for(lambda: rig.truth and pub.get_subscription_count() > 0, 2.0)
    # vented muscles: a torque towards extension turns the joint until the upper stop
    pub.publish(Float64MultiArray(data=[0.01]))
    assert wait_for(lambda: rig.truth[-1].position[0] > 1.0, 3.0), rig.truth[-1].position
    pub.publish(Float64MultiArray(data=[-0.01]))
    assert wait_for(lambda: rig.truth[-1].position[0] < -1.0, 3.0), rig.truth[-1].position
    # a wrong length and a NaN are refused: the torque in force stays, diagnostics say why
    n = len(rig.diags)
    pub.publish(Float64MultiArray(data=[0.01, 0.01]))
    pub.publish(Float64MultiArray(data=[float('nan')]))

    def values():
        return {kv.key: kv.value for kv in rig.diags[-1].values}
    assert wait_for(lambda: len(rig.diags) > n and values()['torque_errors'] == '2', 3.0)
    assert rig.diags[-1].level == DiagnosticStatus.WARN
    # (the message may be an overrun's on a loaded machine; last_error keeps the reason)
    assert values()['last_error'] == ('external torque refused: external torque on joint '
                                      'hinge = nan N m is not finite')
    assert list(rig.node.plant.external_torque) == [-0.01]
    assert rig.truth[-1].position[0] < -1.0


def test_the_boards_vent_when_the_command_frames_stop(one_dof):
    """
    device_timeout (default 0.25 s): no frame on a board's ID -> its channels vent.

    The measured pressure (the feedback frames) then falls with the valve's lag. (The
    simulated table has no gravity and the muscles no rest force: the joint stays where it
    was, and no muscle force holds it.)
    """
    rig = one_dof
    assert wait_for(lambda: rig.truth, 2.0)
    rig.command([0.2, 0.1])
    seen = []
    assert wait_for(lambda: seen.append(feedback_pressures(rig)) or (
        seen[-1] is not None and seen[-1][0] > 0.19), 3.0), seen[-3:]
    rig.stop_commands()
    assert wait_for(lambda: seen.append(feedback_pressures(rig)) or (
        seen[-1] is not None and max(seen[-1]) < 0.01), 3.0), seen[-3:]

    def vented():
        return [s for s in rig.diags if s.level == DiagnosticStatus.WARN
                and {kv.key: kv.value for kv in s.values}.get('boards_vented') == '1']
    assert wait_for(vented, 3.0), [(s.level, s.message) for s in rig.diags[-3:]]
    assert 'vented: no command frame for device_timeout 0.25 s' in vented()[0].message
    assert rig.node.regulators.device_timeouts == 1
