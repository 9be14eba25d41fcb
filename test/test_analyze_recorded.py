"""
analyze on a bag it did not write, recorded from the live sim graph by another recorder.

The recorder is independent of trial_runner: rclpy raw subscriptions -> the rosbags writer,
sqlite3 storage, receive times as stamps, as ``ros2 bag record`` does. Meanwhile a user
script repeats, streams and ramps targets and changes parameters.

The bag is recorded once for the module; the tests read it back through ``analyze``.
"""

import math
import subprocess
import threading
import time

from agonist_ros.experiments import analyze, trial_report
import pytest
from waiting import stop_process

pytestmark = pytest.mark.graph
DEG = math.pi / 180.0
TOPICS = {'/joint_states': ('sensor_msgs/msg/JointState', False),
          '/joint_targets': ('sensor_msgs/msg/JointState', True),
          '/ar_ac_controller/state': ('std_msgs/msg/Float64MultiArray', True),
          '/parameter_events': ('rcl_interfaces/msg/ParameterEvent', True),
          '/diagnostics': ('diagnostic_msgs/msg/DiagnosticArray', True)}


class Recorder:
    """
    Raw subscriptions, queued with their receive time, into a rosbags sqlite3 bag.

    Python's sqlite3 objects belong to the thread that made them, so the queue is written
    by the thread that closes the recorder (ros2 bag record also writes from a queue).
    """

    def __init__(self, node, path):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import get_typestore, Stores
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.msg import ParameterEvent
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        classes = {'sensor_msgs/msg/JointState': JointState,
                   'std_msgs/msg/Float64MultiArray': Float64MultiArray,
                   'rcl_interfaces/msg/ParameterEvent': ParameterEvent,
                   'diagnostic_msgs/msg/DiagnosticArray': DiagnosticArray}
        self.lock = threading.Lock()
        self.queue = []
        self.writer = Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3)
        self.writer.open()
        store = get_typestore(Stores.ROS2_JAZZY)
        self.conns = {}
        for topic, (msgtype, reliable) in TOPICS.items():
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=store)
            qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            node.create_subscription(classes[msgtype], topic,
                                     lambda raw, topic=topic: self.write(topic, raw), qos,
                                     raw=True)
        self.clock = node.get_clock()

    def write(self, topic, raw):
        with self.lock:
            self.queue.append((topic, self.clock.now().nanoseconds, bytes(raw)))

    def count(self, topic):
        with self.lock:
            return sum(1 for t, _, _ in self.queue if t == topic)

    def close(self):
        with self.lock:
            for topic, stamp, raw in self.queue:
                self.writer.write(self.conns[topic], stamp, raw)
            self.writer.close()


def _user_session(node, ctx):
    """Act as a lab user while recording: params, repeated, ramped and streamed targets."""
    from agonist_ros.nodes.send_targets import send
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from sensor_msgs.msg import JointState
    client = AsyncParameterClient(node, 'ar_ac_controller')
    assert client.wait_for_services(timeout_sec=20.0)

    def set_params(**values):
        future = client.set_parameters_atomically(
            [Parameter(k, value=v) for k, v in values.items()])
        deadline = time.monotonic() + 5.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert future.done() and future.result().result.successful, values

    pub = node.create_publisher(JointState, '/joint_targets', 10)

    def publish(v):
        pub.publish(JointState(name=['hinge'], position=[v]))

    def hold(v):
        send({'hinge': v}, timeout=10.0, context=ctx, log=lambda *a: None)

    def stream(f, duration, rate=50.0):
        t0 = time.monotonic()
        for k in range(int(duration * rate) + 1):
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
            publish(f(k / rate))

    set_params(mode='feedforward')
    hold(0.0)
    time.sleep(2.0)
    hold(-30 * DEG)                      # one step, published three times
    for _ in range(2):
        time.sleep(0.2)
        publish(-30 * DEG)
    time.sleep(3.0)
    set_params(mode='feedback', **{'gains.hinge.p': 0.6, 'gains.hinge.i': 1.85,
                                   'gains.hinge.d': 0.03})
    hold(-50 * DEG)
    time.sleep(4.0)
    stream(lambda t: -50 * DEG + 30 * DEG * min(1.0, t / 2.0), 2.0)      # ramp to -20
    time.sleep(2.0)
    stream(lambda t: -20 * DEG - 10 * DEG * math.sin(math.pi * t), 2.0)  # sinusoid
    time.sleep(1.5)


def _wait_for_controller(node, ctx):
    """Wait until the controller answers and its joint has had 3 s to reach -30 deg."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(node, 'ar_ac_controller')
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        assert client.wait_for_services(timeout_sec=30.0), 'no /ar_ac_controller'
        future = client.get_parameters(['mode'])
        ex.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.done()
    finally:
        ex.remove_node(node)
        ex.shutdown()
    time.sleep(3.0)


@pytest.fixture(scope='module')
def recorded_bag(colcon_install, installed_env, tmp_path_factory):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    path = tmp_path_factory.mktemp('recorded') / 'bag'
    graph = subprocess.Popen([str(colcon_install / 'lib/agonist_ros/bringup'), '--config',
                              'one_dof'], env=installed_env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = recorder = ex = thread = None
    run = threading.Event()
    run.set()

    def spin():
        while run.is_set():
            ex.spin_once(timeout_sec=0.02)

    try:                                  # everything after the graph's start is undone
        node = Node('independent_recorder', context=ctx)
        # Recording starts on a running graph whose joint holds the config's -30 deg target
        # (as a user starts `ros2 bag record`): the nodes' start-up parameter events are
        # not in the bag, and the first target, 0 deg, is a step.
        _wait_for_controller(node, ctx)
        recorder = Recorder(node, path)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
        deadline = time.monotonic() + 10.0
        while recorder.count('/ar_ac_controller/state') < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)                   # the other subscriptions matched as well
        _user_session(node, ctx)
    finally:
        run.clear()
        if thread is not None:
            thread.join(timeout=5.0)
        if recorder is not None:
            recorder.close()
        if ex is not None:
            ex.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        stop_process(graph)
    return path


def test_runs_are_cut_where_the_target_changes(recorded_bag):
    runs = trial_report.runs_from_bag(recorded_bag)
    kinds = [(r.kind, round(math.degrees(r.target))) for r in runs]
    # 0 deg (from the config's initial -30 deg target: a step), -30 (published three
    # times: one step), -50, the ramp (one tracking run) and its end held, the sinusoid
    # and its end held
    assert [k for k, _ in kinds] == ['step', 'step', 'step', 'track', 'hold', 'track',
                                     'hold'], kinds
    assert [t for _, t in kinds][:3] == [0, -30, -50]
    step30, step50, ramp = runs[1], runs[2], runs[3]
    assert step30.t[-1] > 3.0                       # not a 0.2 s fragment
    assert (step30.mode, step30.sources['mode']) == ('feedforward', '/parameter_events')
    assert (step50.mode, step50.gains) == ('feedback', [0.6, 1.85, 0.03])
    assert step30.ac == pytest.approx(0.15) and step30.sources['ac'] == '~/state'
    assert 'gains' in step30.unknown()              # set only after this run started
    m30, m50 = step30.metrics(), step50.metrics()
    assert math.degrees(m30['steady_error']) > 3.0          # feedforward: flexor dominance
    assert abs(math.degrees(m50['steady_error'])) < 1.5     # PID
    assert m30['overshoot_pct'] < 50.0
    tm = ramp.metrics()
    assert 0.0 <= tm['lag'] <= 1.0 and math.degrees(tm['rms_error']) < 15.0
    assert len(ramp.targets) > 50                   # the streamed targets, not one value


def test_cli_says_what_the_bag_could_not_tell(recorded_bag, tmp_path, capsys):
    assert analyze.main([str(recorded_bag), '--out', str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert '| 2 | step | feedforward | hinge | 0.15 | unknown | -30 |' in out
    assert '| 3 | step | feedback | hinge | 0.15 | 0.6/1.85/0.03 | -50 |' in out
    assert '**not known**: gains of runs 1-2' in out
    assert 'RMS error deg' in out and 'lag s' in out
    assert (tmp_path / 'bag_steps.png').stat().st_size > 10_000
