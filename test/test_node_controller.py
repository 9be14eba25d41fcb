"""ar_ac_controller as a live rclpy node: parameters (what `ros2 param` does), topics, safety."""

import math
import time

from agonist_ros.core.params import config_path
from agonist_ros.nodes.ar_ac_controller import ArAcControllerNode, STATE_FIELDS
from agonist_ros.nodes.common import ConfigError
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import Graph, wait_for_status, wait_until
import pytest
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

DEG = math.pi / 180.0


class ControllerGraph:
    """A controller node plus a test-side node, spun in a background thread."""

    def __init__(self, config, extra_args=()):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, args=['--ros-args', '--params-file', config_path(config),
                                           *extra_args])
        self.graph = Graph(self.ctx)
        self.node = self.graph.add(ArAcControllerNode(context=self.ctx))
        self.peer = self.graph.helper
        self.commands = []
        self.states = []
        self.diags = []
        self.peer.create_subscription(Float64MultiArray, '/pressure_commands',
                                      lambda m: self.commands.append(list(m.data)), 50)
        self.peer.create_subscription(Float64MultiArray, '/ar_ac_controller/state',
                                      lambda m: self.states.append(m), 50)
        self.peer.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda m: self.diags.extend(s for s in m.status if 'ar_ac_controller' in s.name), 10)
        self.meas_pub = self.peer.create_publisher(
            JointState, '/joint_states', QoSProfile(depth=5,
                                                    reliability=ReliabilityPolicy.BEST_EFFORT))
        self.target_pub = self.peer.create_publisher(JointState, '/joint_targets', 10)
        self.params = AsyncParameterClient(self.peer, 'ar_ac_controller')
        assert self.params.wait_for_services(timeout_sec=5.0)

    def wait(self, predicate, timeout=3.0):
        return bool(wait_until(predicate, timeout))

    def call(self, future, timeout=3.0):
        assert self.wait(future.done, timeout), 'parameter service call timed out'
        return future.result()

    def set_params(self, **values):
        params = [Parameter(k.replace('__', '.'), value=v) for k, v in values.items()]
        return self.call(self.params.set_parameters(params)).results

    def set_atomically(self, **values):
        params = [Parameter(k.replace('__', '.'), value=v) for k, v in values.items()]
        return self.call(self.params.set_parameters_atomically(params)).result

    def get_params(self, *names):
        return [p.double_value if p.type == 3 else p
                for p in self.call(self.params.get_parameters(list(names))).values]

    def measure(self, ahead=0.0, **angles):
        """Publish a measurement stamped now (plus ``ahead`` s) on the node clock."""
        msg = JointState(name=list(angles), position=[float(v) for v in angles.values()])
        msg.header.stamp = (self.node.get_clock().now()
                            + Duration(nanoseconds=int(ahead * 1e9))).to_msg()
        self.meas_pub.publish(msg)

    def report(self, predicate, timeout=3.0):
        """Wait for a diagnostics status whose (status, key/values) satisfy ``predicate``."""
        return wait_for_status(lambda: self.diags, predicate, timeout)

    def target(self, **angles):
        self.target_pub.publish(JointState(name=list(angles),
                                           position=[float(v) for v in angles.values()]))

    def next_command(self, timeout=2.0):
        n = len(self.commands)
        assert self.wait(lambda: len(self.commands) > n, timeout), 'no new /pressure_commands'
        return self.commands[-1]

    def close(self):
        self.graph.close()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def one_dof():
    g = ControllerGraph('one_dof')
    yield g
    g.close()


@pytest.fixture
def finger():
    g = ControllerGraph('index_finger')
    yield g
    g.close()


def test_feedforward_runs_without_any_sensor(finger):
    """No /joint_states at all: the rate_hz timer still drives the configured targets."""
    assert finger.wait(lambda: len(finger.commands) >= 40, timeout=3.0)
    # eq. 8-17 for the section 6 targets once the MP delay (0.5 s) has passed
    assert finger.wait(lambda: finger.commands[-1][3] > 0.0)
    assert finger.commands[-1] == pytest.approx([5 / 117, 1 / 18, 0.8 / 9, 1 / 9])


def test_command_layout_is_labelled(finger):
    finger.next_command()
    assert finger.wait(lambda: finger.states)
    st = finger.states[-1]
    assert [d.label for d in st.layout.dim] == ['joints', ','.join(STATE_FIELDS)]
    assert len(st.data) == 3 * len(STATE_FIELDS)


def test_gain_change_alters_the_next_cycle(one_dof):
    assert one_dof.set_params(mode='feedback')[0].successful
    one_dof.set_params(gains__hinge__i=0.0, gains__hinge__d=0.0)
    for _ in range(3):
        one_dof.measure(hinge=-10 * DEG)
        before = one_dof.next_command()
    assert all(r.successful for r in one_dof.set_params(gains__hinge__p=2.0))
    one_dof.measure(hinge=-10 * DEG)
    after = one_dof.next_command()
    # feedback (eq. 6-7), Kp only: u = Kp e, e = -30 - (-10) deg; Pe = Ar Ac
    for cmd, kp in ((before, 0.51), (after, 2.0)):
        u = kp * (-20 * DEG)
        ar = (u + math.pi / 2) / math.pi
        assert cmd == pytest.approx([(1 - ar) * 0.15, ar * 0.15], abs=1e-9)


@pytest.mark.parametrize('values, reason', [
    ({'joint__hinge__theta_min': 2.0}, 'theta_min = 2.0 must be < theta_max'),
    ({'joint__hinge__ac': 0.3}, 'out of range'),
    ({'joint__hinge__ac': 0.0}, 'joint.hinge.ac = 0.0 MPa must be within (0, p_max = 0.2]'),
    ({'gains__hinge__p': -1.0}, 'out of range'),
    ({'gains__hinge__p': 'fast'}, 'Wrong parameter type'),
    ({'joint__hinge__flexor': 'extensor'}, 'read-only'),
    ({'joints': ['a']}, 'read-only'),
    ({'p_max': 0.1}, 'read-only'),
    ({'mode': 'pid'}, "mode = 'pid' must be one of"),
    ({'stale_policy': 'panic'}, "stale_policy = 'panic' must be one of"),
])
def test_invalid_sets_are_refused_with_a_reason_and_change_nothing(one_dof, values, reason):
    names = ['joint.hinge.theta_min', 'joint.hinge.theta_max', 'joint.hinge.ac',
             'gains.hinge.p', 'mode']
    before = one_dof.get_params(*names)
    cmd_before = one_dof.next_command()
    (res,) = one_dof.set_params(**values)
    assert not res.successful
    assert reason in res.reason
    assert one_dof.get_params(*names) == before
    assert one_dof.next_command() == pytest.approx(cmd_before)


def test_atomic_set_is_all_or_nothing(one_dof):
    res = one_dof.set_atomically(joint__hinge__ac=0.2, joint__hinge__theta_max=-2.0)
    assert not res.successful and 'theta_max' in res.reason
    assert one_dof.get_params('joint.hinge.ac') == [0.15]
    assert one_dof.set_atomically(joint__hinge__ac=0.2, gains__hinge__p=0.6).successful
    assert one_dof.get_params('joint.hinge.ac', 'gains.hinge.p') == [0.2, 0.6]


def test_live_ac_limits_and_mode(one_dof):
    one_dof.next_command()
    assert one_dof.set_params(joint__hinge__ac=0.2)[0].successful
    # -30 deg in [-90, 90]: Ar = 1/3; Pf = (2/3) 0.2, Pe = (1/3) 0.2
    assert one_dof.next_command() == pytest.approx([0.4 / 3, 0.2 / 3])
    assert all(r.successful for r in one_dof.set_params(joint__hinge__theta_min=-1.0))
    cmd = one_dof.next_command()
    ar = (-30 * DEG + 1.0) / (math.pi / 2 + 1.0)
    assert cmd == pytest.approx([(1 - ar) * 0.2, ar * 0.2])


def test_describe_shows_ranges_and_read_only(one_dof):
    descs = one_dof.call(one_dof.params.describe_parameters(
        ['joint.hinge.ac', 'gains.hinge.p', 'joint.hinge.flexor', 'mode']))
    ac, kp, flexor, mode = descs.descriptors
    assert ac.floating_point_range[0].to_value == pytest.approx(0.2)
    assert 'MPa' in ac.description
    assert kp.floating_point_range[0].from_value == 0.0
    assert flexor.read_only and not ac.read_only
    assert 'feedforward_feedback' in mode.additional_constraints


@pytest.mark.parametrize('msg', [
    JointState(name=['elbow'], position=[0.1]),
    JointState(name=['hinge'], position=[math.nan]),
    JointState(name=['hinge'], position=[math.inf]),
    JointState(name=['hinge'], position=[0.1, 0.2]),
    JointState(name=[], position=[]),
])
def test_bad_targets_are_refused_counted_and_the_last_valid_target_stays(one_dof, msg):
    one_dof.target(hinge=-60 * DEG)
    # -60 deg: Ar = 30/180, Pf = (5/6) 0.15, Pe = (1/6) 0.15 (feedforward: no sensor here)
    sixty = [0.125, 0.025]
    assert one_dof.wait(lambda: one_dof.commands and
                        one_dof.commands[-1] == pytest.approx(sixty))
    one_dof.target_pub.publish(msg)
    one_dof.report(lambda s, v: v['refused_targets'] == '1')
    assert one_dof.next_command() == pytest.approx(sixty)   # still -60 deg


def test_bad_measurements_counted_in_diagnostics(one_dof):
    one_dof.meas_pub.publish(JointState(name=['hinge'], position=[math.nan]))
    one_dof.meas_pub.publish(JointState(name=['x'], position=[0.0]))
    assert one_dof.wait(lambda: any(
        kv.key == 'refused_measurements' and kv.value == '2'
        for s in one_dof.diags for kv in s.values), timeout=3.0)


def test_stale_measurements_fall_back_to_feedforward_and_warn(one_dof):
    feedforward = [0.1, 0.05]
    assert one_dof.set_params(mode='feedback')[0].successful
    n = len(one_dof.commands)

    def feedback_acts():
        # measured 10 deg off the target: the PID moves Ar away from the feedforward value
        one_dof.measure(hinge=-20 * DEG)
        return any(c != pytest.approx(feedforward) for c in one_dof.commands[n:])
    assert wait_until(feedback_acts, 3.0, period=0.01), 'fresh measurements did not act'
    # no more measurements: after stale_timeout (0.1 s) the timer runs feedforward (eq. 5)
    assert one_dof.wait(lambda: one_dof.commands[-1] == pytest.approx(feedforward))
    assert one_dof.wait(lambda: any(s.level == DiagnosticStatus.WARN and 'stale' in s.message
                                    for s in one_dof.diags), timeout=3.0)


def test_safe_output_on_shutdown(one_dof):
    one_dof.next_command()
    n = len(one_dof.commands)
    one_dof.node.publish_safe_output()
    assert one_dof.wait(lambda: [0.0, 0.0] in one_dof.commands[n:])


def test_a_measurement_stamped_in_the_future_cannot_keep_a_dead_sensor_fresh(one_dof):
    """
    The sensor dies, then one /joint_states stamped 30 s ahead arrives (feedback mode).

    It is refused and counted; the measurement turns stale and the stale policy runs
    feedforward (eq. 5, integrators held) instead of a PID winding up on the frozen angle.
    """
    assert one_dof.get_params('mode')[0].string_value == 'feedback'
    for _ in range(20):                     # the bridge, alive: the joint straight (0 rad)
        one_dof.measure(hinge=0.0)
        time.sleep(0.01)
    one_dof.next_command()
    # ... dead. One message stamped 30 s ahead (sent three times: best effort QoS)
    for _ in range(3):
        one_dof.measure(ahead=30.0, hinge=0.0)
    # feedforward of -30 deg at Ac 0.15: Ar = 1/3, Pf = 0.1, Pe = 0.05 (stale_timeout, 0.1 s,
    # after the last fresh measurement), and it stays there
    feedforward = [0.1, 0.05]
    assert one_dof.wait(lambda: one_dof.commands[-1] == pytest.approx(feedforward, abs=1e-9),
                        timeout=5.0), one_dof.commands[-1]
    n = len(one_dof.commands)
    assert one_dof.wait(lambda: len(one_dof.commands) >= n + 200, timeout=5.0)
    assert all(c == pytest.approx(feedforward, abs=1e-9) for c in one_dof.commands[n:]), \
        f'flexor up to {max(c[0] for c in one_dof.commands[n:]):.4f} MPa'
    status = one_dof.report(lambda s, v: v.get('future_stamps', '0') != '0'
                            and 'stale' in s.message)
    assert status.level == DiagnosticStatus.WARN and 'running' not in status.message
    assert 'ahead refused' in status.message, status.message


def test_a_second_publisher_on_joint_states_is_a_warning(one_dof):
    one_dof.report(lambda s, v: v['joint_states_publishers'] == '1')
    stray = one_dof.graph.add(Node('stray_joint_states', context=one_dof.ctx))
    stray.create_publisher(JointState, '/joint_states', 5)
    status = one_dof.report(lambda s, v: v['joint_states_publishers'] == '2', timeout=5.0)
    assert status.level == DiagnosticStatus.WARN
    assert '2 publishers on /joint_states' in status.message, status.message
    assert '/stray_joint_states' in status.message, status.message


def test_use_sim_time_without_a_clock_says_so_and_commands_nothing(capfd):
    capfd.readouterr()
    g = ControllerGraph('one_dof', ['-p', 'ar_ac_controller:use_sim_time:=true'])
    try:
        g.target(hinge=-0.3)
        g.measure(hinge=-0.2)
        status = g.report(lambda s, v: v['no_clock'] != '0', timeout=5.0)
        assert status.level == DiagnosticStatus.ERROR and '/clock' in status.message
        assert g.commands == []
        logged = capfd.readouterr().err
        assert 'no /clock message has been received' in logged, logged
        assert 'went backwards' not in logged
    finally:
        g.close()


def test_ac_and_target_are_declared_only_where_the_configuration_gives_them(finger):
    listed = finger.call(finger.params.list_parameters(prefixes=['joint'])).result.names
    assert 'joint.mp.ac' in listed and 'joint.dip.ac' not in listed
    assert {'joint.dip.target', 'joint.pip.target', 'joint.mp.target'} <= set(listed)


def test_starting_without_a_config_explains_itself():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    try:
        with pytest.raises(ConfigError, match="parameter 'joints' is not set.*--params-file"):
            ArAcControllerNode(context=ctx)
    finally:
        rclpy.shutdown(context=ctx)


@pytest.mark.parametrize('overrides, message', [
    ({'joints': ['hinge', 'hinge']}, "parameter 'joints' = ['hinge', 'hinge'] lists 'hinge' "
     'twice'),
    ({'actuators': ['flexor', 'extensor', 'flexor']}, "parameter 'actuators' = ['flexor', "
     "'extensor', 'flexor'] lists 'flexor' twice"),
    ({'joint.hinge.flexor': ''}, "parameter 'joint.hinge.flexor' is not set"),
    ({'joint.hinge.flexor': 'biceps'}, "joint.hinge.flexor = 'biceps' is not an actuator "
     "(actuators: ['flexor', 'extensor'])"),
])
def test_a_bad_configuration_names_the_parameter_the_value_and_the_rule(overrides, message):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', config_path('one_dof')])
    try:
        with pytest.raises(ConfigError) as err:
            ArAcControllerNode(context=ctx, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()])
        assert str(err.value).startswith(message), str(err.value)
    finally:
        rclpy.shutdown(context=ctx)


def test_an_integer_for_a_double_is_judged_by_the_range_not_refused_as_a_type(one_dof):
    """`ros2 param set /ar_ac_controller gains.hinge.p -1` sends an INTEGER."""
    (res,) = one_dof.set_params(gains__hinge__p=-1)
    assert not res.successful and 'out of range' in res.reason, res.reason
    assert 'type' not in res.reason.lower(), res.reason
    (res,) = one_dof.set_params(gains__hinge__p=1)
    assert res.successful, res.reason
    (value,) = one_dof.call(one_dof.params.get_parameters(['gains.hinge.p'])).values
    assert value.type == Parameter.Type.DOUBLE.value and value.double_value == 1.0
    assert one_dof.set_atomically(joint__hinge__theta_min=-1, joint__hinge__theta_max=1)\
        .successful
    (res,) = one_dof.set_params(gains__hinge__p='fast')
    assert not res.successful and 'Wrong parameter type' in res.reason


def _trajectory(names, points, stamp=None):
    from builtin_interfaces.msg import Duration as DurationMsg
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    msg = JointTrajectory(joint_names=list(names))
    if stamp is not None:
        msg.header.stamp = stamp
    for t, positions in points:
        sec = int(t)
        msg.points.append(JointTrajectoryPoint(
            positions=[float(v) for v in positions],
            time_from_start=DurationMsg(sec=sec, nanosec=int(round((t - sec) * 1e9)))))
    return msg


def _rows(state):
    from agonist_ros.core.targets import state_rows
    return state_rows(state.data, [(d.label, d.size) for d in state.layout.dim])


def test_a_joint_trajectory_moves_the_target_and_its_progress_is_in_state(one_dof):
    """`~/joint_trajectory` as joint_trajectory_controller's topic: -30 -> -60 deg in 1 s."""
    assert one_dof.set_params(mode='feedforward')[0].successful
    pub = one_dof.peer.create_publisher(_trajectory([], []).__class__,
                                        '/ar_ac_controller/joint_trajectory', 10)
    assert one_dof.wait(lambda: pub.get_subscription_count() == 1)
    pub.publish(_trajectory(['hinge'], [(1.0, [-60 * DEG])]))
    assert one_dof.wait(lambda: one_dof.states and
                        _rows(one_dof.states[-1])[0]['trajectory_active'] == 1.0)
    seen = []
    assert one_dof.wait(lambda: seen.append(_rows(one_dof.states[-1])[0]) or
                        seen[-1]['trajectory_progress'] == 1.0, timeout=5.0)
    row = seen[-1]
    assert row['target'] == pytest.approx(-60 * DEG) and row['trajectory_active'] == 0.0
    between = [r['target'] for r in seen if 0.2 < r['trajectory_progress'] < 0.8]
    assert between and all(-60 * DEG < t < -30 * DEG for t in between), between
    # -60 deg feedforward at Ac 0.15: Pf = (5/6) 0.15, Pe = (1/6) 0.15
    assert one_dof.wait(lambda: one_dof.commands[-1] == pytest.approx([0.125, 0.025]))
    # a refused one: the reason in the log, the count in /diagnostics, the target stays
    pub.publish(_trajectory(['hinge'], [(1.0, [-0.1]), (0.5, [-0.2])]))
    one_dof.report(lambda s, v: v['refused_trajectories'] == '1')
    assert _rows(one_dof.states[-1])[0]['target'] == pytest.approx(-60 * DEG)
    # a target by hand takes over
    one_dof.target(hinge=-10 * DEG)
    assert one_dof.wait(lambda: _rows(one_dof.states[-1])[0]['target'] ==
                        pytest.approx(-10 * DEG))
    assert math.isnan(_rows(one_dof.states[-1])[0]['trajectory_progress'])


def test_rearm_delays_service_restarts_the_mp_delay_at_the_next_target(finger):
    """The section 6.2 delay on a controller that has had targets: ~/rearm_delays."""
    from std_srvs.srv import Trigger
    assert finger.set_params(joint__mp__delay=0.5)[0].successful
    assert finger.wait(lambda: finger.commands and finger.commands[-1][3] > 0.0, timeout=3.0)
    client = finger.peer.create_client(Trigger, '/ar_ac_controller/rearm_delays')
    response = finger.graph.call(client, Trigger.Request())
    assert response.success and 'mp 0.5 s' in response.message, response.message
    n = len(finger.commands)
    finger.target(dip=-25 * DEG, pip=-30 * DEG, mp=-40 * DEG)
    assert finger.wait(lambda: any(c[2] == 0.0 and c[3] == 0.0 and c[0] > 0.0
                                   for c in finger.commands[n:]), timeout=2.0)
    assert finger.wait(lambda: finger.commands[-1][3] > 0.0, timeout=3.0)   # after 0.5 s
    finger.report(lambda s, v: v['delay_rearms'] == '1')
