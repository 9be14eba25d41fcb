"""
trial_runner: run the paper's step-response protocol against the live graph and record it.

Works on any running graph (the lab hardware or the simulator): it talks to
``ar_ac_controller`` only through its parameter services (what ``ros2 param set`` does) and
``/joint_targets``, records every trial topic into an MCAP rosbag2 bag, and writes a
markdown report and a PNG of target/measured angle vs time into ``<out>/<timestamp>/``.

``--launch-sim CONFIG`` first starts the simulated graph (``bringup --config CONFIG --sim``)
as a child process and stops it at the end: that is ``make demo``.
"""

import argparse
import collections
import datetime
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time
from typing import List, Optional, Sequence

from agonist_ros.experiments import trial_report
from agonist_ros.experiments.bags import BagWriter, TRIAL_TOPICS
from agonist_ros.nodes import common
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

_TYPES = {'sensor_msgs/msg/JointState': JointState,
          'std_msgs/msg/Float64MultiArray': Float64MultiArray}


class TrialError(RuntimeError):
    """The graph did not answer or refused a step of the protocol (the message says which)."""


class TrialRunner(Node):
    """Drives targets and controller parameters, records topics, collects the response."""

    def __init__(self, bag: Optional[BagWriter] = None, truth: bool = False, **kwargs):
        super().__init__('trial_runner', **kwargs)
        self._bag = bag
        self._lock = threading.Lock()
        self._samples: collections.deque = collections.deque(maxlen=200_000)
        self._angle_topic = '/plant_sim/ground_truth' if truth else '/joint_states'
        # Best effort accepts reliable and best-effort publishers alike (no QoS mismatch).
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, msgtype in TRIAL_TOPICS.items():
            self.create_subscription(_TYPES[msgtype], topic,
                                     lambda raw, topic=topic: self._on_raw(topic, raw),
                                     qos, raw=True)
        self._targets = self.create_publisher(JointState, '/joint_targets', common.COMMAND_QOS)
        self.params = AsyncParameterClient(self, 'ar_ac_controller')

    def _on_raw(self, topic: str, raw: bytes) -> None:
        now = self.get_clock().now().nanoseconds
        if self._bag is not None:
            with self._lock:
                self._bag.write(topic, now, raw)
        if topic == self._angle_topic:
            msg = deserialize_message(raw, JointState)
            with self._lock:
                self._samples.append((now * 1e-9, dict(zip(msg.name, msg.position))))

    # -- graph access -------------------------------------------------------------------
    def _wait(self, future, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TrialError(f'{what}: no answer from /ar_ac_controller within {timeout} s')
            time.sleep(0.005)
        return future.result()

    def wait_for_controller(self, timeout: float) -> None:
        """Wait for the controller's parameter services (is the graph running?)."""
        if not self.params.wait_for_services(timeout_sec=timeout):
            raise TrialError(f'/ar_ac_controller did not appear within {timeout} s: start the '
                             'graph (ros2 launch agonist_ros sim.launch.py, or bringup) or '
                             'use --launch-sim')

    def get(self, name: str):
        """Return the controller's parameter value."""
        (value,) = self._wait(self.params.get_parameters([name]), 3.0, f'get {name}').values
        return parameter_value_to_python(value)

    def set_params(self, **values) -> None:
        """Set controller parameters atomically; raise TrialError with the controller's reason."""
        params = [Parameter(k, value=v) for k, v in values.items()]
        res = self._wait(self.params.set_parameters_atomically(params), 3.0,
                         f'set {values}').result
        if not res.successful:
            raise TrialError(f'controller refused {values}: {res.reason}')

    def target(self, **angles: float) -> None:
        """Publish targets (rad) on /joint_targets."""
        msg = JointState(name=list(angles), position=[float(v) for v in angles.values()])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._targets.publish(msg)

    def samples_since(self, t0: float, joint: str):
        """Return (t - t0, angle) of ``joint`` received after ``t0`` (node clock, s)."""
        with self._lock:
            data = [(t, s[joint]) for t, s in self._samples if t >= t0 and joint in s]
        return [t - t0 for t, _ in data], [a for _, a in data]

    def now(self) -> float:
        """Return the node clock in seconds."""
        return self.get_clock().now().nanoseconds * 1e-9


def run_step_response(runner: TrialRunner, joint: str, targets_deg: Sequence[float],
                      modes: Sequence[str], ac: Optional[float], rest: float, hold: float,
                      rest_deg: float = 0.0, log=print) -> List[trial_report.Run]:
    """Run the section 5.2 protocol: for each mode, rest, then step to each target."""
    runs = []
    total = len(modes) * len(targets_deg)
    if ac is not None:
        runner.set_params(**{f'joint.{joint}.ac': ac})
    ac_used = runner.get(f'joint.{joint}.ac') if ac is None else ac
    for mode in modes:
        runner.set_params(mode=mode)
        for target_deg in targets_deg:
            k = len(runs) + 1
            runner.target(**{joint: math.radians(rest_deg)})
            t_rest = runner.now()
            _sleep(rest)
            _, rest_angles = runner.samples_since(t_rest + 0.75 * rest, joint)
            if not rest_angles:
                raise TrialError(f'no angles of {joint} on {runner._angle_topic} while resting '
                                 f'(is sensor_bridge running and is {joint} a joint?)')
            start = sum(rest_angles) / len(rest_angles)
            target = math.radians(target_deg)
            t0 = runner.now()
            runner.target(**{joint: target})
            log(f'[{k}/{total}] {mode:<22} step {math.degrees(start):6.1f} -> '
                f'{target_deg:6.1f} deg, recording {hold:g} s ...', end='', flush=True)
            _sleep(hold)
            t, theta = runner.samples_since(t0, joint)
            run = trial_report.Run(mode, joint, ac_used, target, start, t, theta,
                                   t0_ns=int(t0 * 1e9), t1_ns=int(runner.now() * 1e9))
            m = run.metrics()
            log(f' final {math.degrees(m["final"]):6.1f} deg, '
                f'error {math.degrees(m["steady_error"]):+.2f} deg')
            runs.append(run)
    runner.target(**{joint: math.radians(rest_deg)})
    return runs


def _sleep(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--protocol', choices=['step_response'], default='step_response',
                   help='the protocol to run (section 5.2 step response)')
    p.add_argument('--joint', default=None,
                   help='joint to step (default: the first joint of the controller)')
    p.add_argument('--targets', type=float, nargs='+', default=[-30.0, -60.0],
                   metavar='DEG', help='step targets in degrees (default: -30 -60)')
    p.add_argument('--modes', nargs='+', default=['feedforward', 'feedback'],
                   choices=['feedforward', 'feedback', 'feedforward_feedback'],
                   help='controller modes to run, in order (default: feedforward feedback)')
    p.add_argument('--ac', type=float, default=0.15,
                   help='Ac of the joint in MPa for every run (default 0.15, section 5.2)')
    p.add_argument('--rest', type=float, default=2.0, help='seconds at 0 deg before a step')
    p.add_argument('--hold', type=float, default=6.0, help='seconds recorded after a step')
    p.add_argument('--out', default='trials', help='output folder (default: trials/)')
    p.add_argument('--no-bag', action='store_true', help='do not record an MCAP bag')
    p.add_argument('--truth', action='store_true',
                   help='measure on /plant_sim/ground_truth instead of /joint_states (sim)')
    p.add_argument('--launch-sim', metavar='CONFIG', default=None,
                   help='start `bringup --config CONFIG --sim` first and stop it at the end '
                        '(one_dof | index_finger | squse_hand)')
    p.add_argument('--timeout', type=float, default=30.0,
                   help='seconds to wait for the controller to appear')


def _launch_sim(config: str) -> subprocess.Popen:
    cmd = [sys.executable, '-m', 'agonist_ros.nodes.bringup', '--config', config, '--sim']
    print(f'starting the simulated graph: {" ".join(cmd[1:])}', flush=True)
    return subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _stop(proc: Optional[subprocess.Popen]) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(args=None) -> int:
    """Run a protocol and write report, plot and bag (``ros2 run agonist_ros trial_runner``)."""
    opts = common.parse_cli(args, __doc__.strip(), _add_arguments,
                            epilog='Example: trial_runner --launch-sim one_dof --out trials')
    out = pathlib.Path(opts.out) / datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=False)
    sim = _launch_sim(opts.launch_sim) if opts.launch_sim else None
    common.init(args)
    bag = None if opts.no_bag else BagWriter(out / 'bag')
    runner = TrialRunner(bag=bag, truth=opts.truth)
    executor = SingleThreadedExecutor()
    executor.add_node(runner)
    spinning = threading.Event()
    spinning.set()

    def spin():
        while spinning.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    status = 0
    runs = []
    try:
        t_start = time.monotonic()
        runner.wait_for_controller(opts.timeout)
        joints = runner.get('joints')
        joint = opts.joint or joints[0]
        if joint not in joints:
            raise TrialError(f'--joint {joint!r} is not a joint of the controller ({joints})')
        print(f'controller up after {time.monotonic() - t_start:.1f} s; '
              f'{len(opts.modes) * len(opts.targets)} runs on joint {joint!r}', flush=True)
        runs = run_step_response(runner, joint, opts.targets, opts.modes, opts.ac,
                                 opts.rest, opts.hold)
        report = trial_report.table(runs)
        png = trial_report.plot(runs, out / 'step_response.png',
                                f'step response of {joint} (live graph)')
        (out / 'report.md').write_text(
            f'# step response, joint {joint}\n\n{report}\n\n![]({png.name})\n')
        print()
        print(report)
        print(f'\nsaved {png}' + ('' if bag is None else f' and the bag {out / "bag"}'))
    except TrialError as exc:
        print(f'trial_runner: {exc}', file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        status = 130
    finally:
        spinning.clear()
        thread.join(timeout=2.0)
        if bag is not None:
            with runner._lock:
                if runs:
                    bag.set_custom_data(trial_report.RUNS_KEY,
                                        json.dumps([r.describe() for r in runs]))
                bag.close()
        runner.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        _stop(sim)
        if sim is not None and status != 0 and sim.stderr is not None:
            print(sim.stderr.read()[-2000:], file=sys.stderr)
    return status


if __name__ == '__main__':
    sys.exit(main())
