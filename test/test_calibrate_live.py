"""
calibrate_live on the live sim graph: the feedforward error shrinks to a third or less.

At -30 and -60 deg (one_dof) and on the section 6.2 posture (index_finger), after
calibration the feedforward error is at most a third of the error before.

Each config runs as the installed ``bringup`` (sim) with the installed ``calibrate_live``
against it, both graphs at once, each in a ROS domain of its own. The one_dof result is
checked again from outside: the test sets feedforward, steps to -60 deg and reads the true
angle on ``/plant_sim/ground_truth``.
"""

import math
import re
import subprocess
import threading
import time

from agonist_ros.core.params import load_parameters
import domains
import pytest
from waiting import stop_process
import yaml

pytestmark = [pytest.mark.graph, pytest.mark.slow]

ROW = re.compile(r'^\| (-?\d+) \| (\w+) \| ([+-]\d+\.\d+) \| ([+-]\d+\.\d+) \|', re.M)


def _domain(offset):
    return str(domains.domain(('calibrate_one_dof', 'calibrate_finger')[offset]))


class Pair:
    """bringup --config CONFIG and calibrate_live against it, in one ROS domain."""

    def __init__(self, install, env, tmp_path, config, offset, *args):
        self.env = dict(env, ROS_DOMAIN_ID=_domain(offset))
        self.config, self.out = config, tmp_path / f'calibrated_{config}.yaml'
        lib = install / 'lib/agonist_ros'
        self.graph = subprocess.Popen([str(lib / 'bringup'), '--config', config],
                                      env=self.env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
        self.cal = subprocess.Popen([str(lib / 'calibrate_live'), '--config', config,
                                     '--out', str(self.out), '--timeout', '60', *args],
                                    env=self.env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)

    def wait(self, timeout):
        try:
            self.output, _ = self.cal.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.cal.kill()
            self.output = self.cal.communicate()[0]
            pytest.fail(f'calibrate_live {self.config} did not finish in {timeout} s:\n'
                        f'{self.output}')
        return self.cal.returncode

    def errors(self):
        """Return {(target deg, joint): (before deg, after deg)} of the printed table."""
        return {(int(t), j): (float(b), float(a))
                for t, j, b, a in ROW.findall(self.output)}

    def close(self):
        if self.cal.poll() is None:
            self.cal.kill()
            self.cal.communicate()
        if self.graph.poll() is None:
            stop_process(self.graph)


def _true_angle_after_step(domain, target):
    """Set feedforward, step to ``target`` rad, return the mean true angle 4-5 s later."""
    import rclpy
    from agonist_ros.nodes.send_targets import send
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(domain))
    node = Node('calibration_checker', context=ctx)
    truth = []
    node.create_subscription(JointState, '/plant_sim/ground_truth',
                             lambda m: truth.append((time.monotonic(), m.position[0])),
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    run = threading.Event()
    run.set()
    thread = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.02)
                                              for _ in iter(run.is_set, False)], daemon=True)
    thread.start()
    try:
        client = AsyncParameterClient(node, 'ar_ac_controller')
        assert client.wait_for_services(timeout_sec=10.0)
        future = client.set_parameters([Parameter('mode', value='feedforward')])
        deadline = time.monotonic() + 5.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert future.done() and future.result().results[0].successful
        send({'hinge': 0.0}, timeout=10.0, context=ctx, log=lambda *a: None)
        time.sleep(2.0)
        send({'hinge': target}, timeout=10.0, context=ctx, log=lambda *a: None)
        t0 = time.monotonic()
        time.sleep(5.0)
        window = [a for t, a in truth if t0 + 4.0 <= t <= t0 + 5.0]
        assert len(window) > 10, f'{len(window)} ground-truth samples'
        return sum(window) / len(window)
    finally:
        run.clear()
        thread.join(timeout=2.0)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_live_calibration_cuts_the_feedforward_error_to_a_third(
        colcon_install, installed_env, tmp_path):
    pairs = []
    try:
        one = Pair(colcon_install, installed_env, tmp_path, 'one_dof', 0)
        pairs.append(one)
        finger = Pair(colcon_install, installed_env, tmp_path, 'index_finger', 1)
        pairs.append(finger)
        assert one.wait(300) == 0, one.output
        errors = one.errors()
        assert set(errors) == {(-30, 'hinge'), (-60, 'hinge')}, one.output
        for target, (before, after) in errors.items():
            assert abs(after) <= abs(before) / 3, (target, before, after, one.output)
        fitted = load_parameters(str(one.out))
        assert fitted['joint.hinge.theta_min'] < -math.pi / 2 < math.pi / 2 < \
            fitted['joint.hinge.theta_max'], fitted       # flexor dominant: a wider range
        assert yaml.safe_load(one.out.read_text())['plant_sim']   # the whole config, copied
        # from outside: the fitted range is set on the controller; -60 deg in feedforward
        theta = _true_angle_after_step(one.env['ROS_DOMAIN_ID'], math.radians(-60.0))
        before = errors[(-60, 'hinge')][0]
        assert abs(math.degrees(theta) + 60.0) <= abs(before) / 3, (math.degrees(theta), before)

        assert finger.wait(480) == 0, finger.output
        errors = finger.errors()
        assert {j for _, j in errors} == {'dip', 'pip', 'mp'}, finger.output
        worst_before = max(abs(b) for b, _ in errors.values())
        worst_after = max(abs(a) for _, a in errors.values())
        assert worst_after <= worst_before / 3, finger.output
        fitted = load_parameters(str(finger.out))
        assert {f'joint.{j}.theta_{e}' for j in ('dip', 'pip', 'mp') for e in ('min', 'max')} \
            <= set(fitted)
    finally:
        for pair in pairs:
            pair.close()
