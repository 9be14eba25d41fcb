"""The installed ``bringup`` executable: the whole sim graph in one process, clean exits."""

import signal
import subprocess
import threading
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

STARTUP = 30.0     # s: interpreter + four nodes + discovery, on a loaded 2-core machine


class Observer:
    """A node in the test process watching the bringup graph (same ROS_DOMAIN_ID)."""

    def __init__(self):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = Node('bringup_observer', context=self.ctx)
        self.truth = []
        self.commands = []
        best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.node.create_subscription(JointState, '/plant_sim/ground_truth',
                                      lambda m: self.truth.append(m.position[0]), best_effort)
        self.node.create_subscription(Float64MultiArray, '/pressure_commands',
                                      lambda m: self.commands.append(list(m.data)),
                                      best_effort)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._run = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self._run and self.ctx.ok():
            self.ex.spin_once(timeout_sec=0.02)

    def close(self):
        self._run = False
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def observer():
    obs = Observer()
    yield obs
    obs.close()


def wait_for(predicate, timeout, proc=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return bool(predicate())
        time.sleep(0.05)
    return bool(predicate())


def start(colcon_install, env, *args):
    exe = colcon_install / 'lib/agonist_ros/bringup'
    return subprocess.Popen([str(exe), '--config', 'one_dof', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc, timeout):
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f'bringup did not exit within {timeout} s:\n{out}')
    return out


@pytest.mark.slow
def test_bringup_runs_the_graph_for_the_duration_and_exits_cleanly(
        colcon_install, installed_env, observer):
    proc = start(colcon_install, installed_env, '--duration', '12')
    try:
        # the controller's commands reach the plant: the hinge flexes toward the -30 deg
        # target of config/one_dof.yaml (ground truth, not the controller's own view)
        assert wait_for(lambda: observer.truth and observer.truth[-1] < -0.3, STARTUP, proc), \
            f'no flexion seen; last angles {observer.truth[-5:]}'
        assert observer.commands, 'no /pressure_commands seen'
        assert any(c[0] > c[1] for c in observer.commands)      # flexor above extensor
        # the executor also serves the parameter services (what `ros2 param` calls)
        client = AsyncParameterClient(observer.node, 'ar_ac_controller')
        assert client.wait_for_services(timeout_sec=10.0)
        future = client.get_parameters(['gains.hinge.p'])
        assert wait_for(future.done, 10.0)
        assert future.result().values[0].double_value == pytest.approx(0.51)
    finally:
        out = finish(proc, 30.0)
    assert proc.returncode == 0, out
    assert 'shut down cleanly' in out, out
    assert 'plant_sim received' in out and 'received 0 setpoint' not in out, out
    assert 'Traceback' not in out, out


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_bringup_exits_zero_on_signal_after_venting(colcon_install, installed_env, observer,
                                                    sig):
    proc = start(colcon_install, installed_env)
    try:
        assert wait_for(lambda: len(observer.truth) > 5, STARTUP, proc), 'graph never ran'
        proc.send_signal(sig)
    finally:
        out = finish(proc, 20.0)
    assert proc.returncode == 0, out
    assert 'shut down cleanly' in out, out
    assert 'valve_driver]: shutdown: sent 0.0 MPa' in out, out     # vented on the way out
    assert 'Traceback' not in out, out


def test_bringup_help_and_bad_config(colcon_install, installed_env):
    exe = str(colcon_install / 'lib/agonist_ros/bringup')
    proc = subprocess.run([exe, '--help'], env=installed_env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0
    for option in ('--config', '--sim', '--hardware', '--duration', '--executor'):
        assert option in proc.stdout
    proc = subprocess.run([exe, '--config', 'no_such_hand', '--duration', '1'],
                          env=installed_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and 'unknown config' in proc.stderr
