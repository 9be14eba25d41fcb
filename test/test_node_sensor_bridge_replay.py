"""sensor_bridge with ``backend: replay``: a recorded session (CSV or bag) drives /joint_states."""

import math

from agonist_ros.nodes.sensor_bridge import SensorBridgeNode
from node_harness import Graph, wait_until
import pytest
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from test_glove_replay import _csv, _write_bag


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def _run(context, params, count):
    graph = Graph(context)
    states = []
    graph.helper.create_subscription(
        JointState, '/joint_states', states.append,
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    node = graph.add(SensorBridgeNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {'stale_timeout': 5.0, **params}.items()]))
    try:
        assert wait_until(lambda: len(states) >= count, 5.0), len(states)
        return states
    finally:
        graph.close()
        node.close()


def test_a_csv_session_is_replayed_through_the_channel_map(context, tmp_path):
    # joints dip, pip; dip from channel 2 (mp), pip from channel 0 with sign -1; degrees
    states = _run(context, {
        'joints': ['dip', 'pip'], 'backend': 'replay', 'replay.path': str(_csv(tmp_path)),
        'replay.speed': 2.0, 'map.dip.channel': 2, 'map.pip.channel': 0, 'map.pip.sign': -1.0,
        'jump_guard.max_step': 0.0}, 3)
    got = [v for m in states[:3] for v in m.position]
    assert got == pytest.approx([math.radians(v) for v in (3.0, -1.0, 3.5, -1.5, -30.0, 10.0)])


def test_a_bag_of_joint_states_is_replayed(context, tmp_path):
    bag = _write_bag(tmp_path / 'bag', [(10.0 + 0.01 * k, [0.01 * k, -0.02 * k])
                                        for k in range(20)])
    states = _run(context, {'joints': ['dip', 'pip'], 'backend': 'replay',
                            'replay.path': str(bag)}, 20)
    got = [v for m in states[:20] for v in m.position]
    assert got == pytest.approx([v for k in range(20) for v in (0.01 * k, -0.02 * k)])


@pytest.mark.parametrize('params, words', [
    ({}, 'replay.path is not set'),
    ({'replay.path': '/nonexistent/session.csv'}, 'cannot read the recording'),
    ({'map.dip.channel': 9}, 'has 4 channels, the channel map (map.<joint>.channel) needs 10'),
])
def test_an_unplayable_session_fails_configure_with_the_reason(context, tmp_path, capfd,
                                                               params, words):
    overrides = {'joints': ['dip'], 'backend': 'replay', 'autostart': False,
                 'replay.path': str(_csv(tmp_path)) if params else '', **params}
    node = SensorBridgeNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    try:
        capfd.readouterr()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert words in capfd.readouterr().err
    finally:
        node.destroy_node()
