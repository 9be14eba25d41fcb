"""
trial_runner: run a protocol of the paper against the live graph and record it.

Works on any running graph (the lab hardware or the simulator): it talks to
``ar_ac_controller`` only through its parameter services (what ``ros2 param set`` does),
``/joint_targets`` (each held target confirmed from ``/ar_ac_controller/state``, so none is
lost) and ``~/state``, records every trial topic (``/diagnostics`` and
``/parameter_events`` included) into an MCAP rosbag2 bag, and writes a markdown report and
a PNG into ``<out>/<timestamp>/``.

Protocols (``--protocol``):

* ``step_response`` (section 5.2): per mode, rest at 0 deg, then a step to each target;
  steady-state error, rise time, overshoot, settling time;
* ``sinusoid``: per mode, ``--center`` +- ``--amplitude`` deg at ``--frequency`` Hz for
  ``--cycles`` cycles, streamed on ``/joint_targets`` at ``--stream-hz``; RMS error, lag;
* ``ramp``: per mode, from rest to each target in ``--ramp-time`` s, streamed, then held
  ``--hold`` s; RMS error, lag;
* ``finger_posture`` (section 6.2): DIP/PIP/MP (the controller's first three joints, Ac on
  the third) step from full extension to a posture (default DIP -25, PIP -30, MP -40 deg;
  ``--posture NAME`` of the config), feedforward with the MP delay, feedforward without it,
  then feedback; per-joint metrics, a plot of all three joints. Before the posture step of
  the run with the delay it calls the controller's ``~/rearm_delays``, so the MP pair starts
  ``--mp-delay`` s after DIP/PIP at the start of that motion, on any running controller
  (hardware or sim; no fresh controller needed).

``--launch-sim CONFIG`` first starts the simulated graph (``bringup --config CONFIG --sim``)
as a child process, from a copy of the config without initial targets (saved as
``config.yaml`` in the trial folder), and stops it at the end: that is ``make demo``.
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
from typing import Callable, Dict, List, Optional, Sequence

from agonist_ros.core import targets as target_rules
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.experiments import trial_report
from agonist_ros.experiments.bags import BagWriter, TRIAL_TOPICS
from agonist_ros.experiments.protocols import FINGER_TARGETS_DEG
from agonist_ros.nodes import common
from agonist_ros.nodes.target_client import TargetClient, TargetError
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import ParameterEvent
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml

_TYPES = {'sensor_msgs/msg/JointState': JointState,
          'std_msgs/msg/Float64MultiArray': Float64MultiArray,
          'diagnostic_msgs/msg/DiagnosticArray': DiagnosticArray,
          'rcl_interfaces/msg/ParameterEvent': ParameterEvent}
PROTOCOLS = ('step_response', 'sinusoid', 'ramp', 'finger_posture')


class TrialError(RuntimeError):
    """The graph did not answer or refused a step of the protocol (the message says which)."""


class TrialRunner(Node):
    """Drives targets and controller parameters, records topics, collects the response."""

    def __init__(self, bag: Optional[BagWriter] = None, truth: bool = False, **kwargs):
        super().__init__('trial_runner', **kwargs)
        self._bag = bag
        self._lock = threading.Lock()
        self._samples: collections.deque = collections.deque(maxlen=400_000)
        self.angle_topic = '/plant_sim/ground_truth' if truth else '/joint_states'
        # Best effort accepts reliable and best-effort publishers alike (no QoS mismatch).
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, msgtype in TRIAL_TOPICS.items():
            self.create_subscription(_TYPES[msgtype], topic,
                                     lambda raw, topic=topic: self._on_raw(topic, raw),
                                     qos, raw=True)
        self.targets = TargetClient(self)
        self._rearm = self.create_client(Trigger, f'/{self.targets.controller}/rearm_delays')

    def _on_raw(self, topic: str, raw: bytes) -> None:
        now = self.get_clock().now().nanoseconds
        if self._bag is not None:
            with self._lock:
                self._bag.write(topic, now, raw)
        if topic == self.angle_topic:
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
        """Wait for the controller (parameter services and ``~/state``)."""
        try:
            self.targets.connect(timeout)
        except TargetError as exc:
            raise TrialError(f'{exc} (or use --launch-sim)') from None

    def wait_for_angles(self, joint: str, timeout: float) -> None:
        """Wait until ``joint``'s angle arrives on the angle topic (its publisher matched)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if self._samples and joint in self._samples[-1][1]:
                    return
            if time.monotonic() > deadline:
                raise TrialError(f'no angles of {joint} on {self.angle_topic} within '
                                 f'{timeout:g} s (is sensor_bridge running and is {joint} a '
                                 'joint?)')
            time.sleep(0.05)

    def get(self, name: str):
        """Return the controller's parameter value."""
        (value,) = self._wait(self.targets.params.get_parameters([name]), 3.0,
                              f'get {name}').values
        return parameter_value_to_python(value)

    def set_params(self, **values) -> None:
        """Set controller parameters atomically; raise TrialError with the controller's reason."""
        params = [Parameter(k, value=v) for k, v in values.items()]
        res = self._wait(self.targets.params.set_parameters_atomically(params), 3.0,
                         f'set {values}').result
        if not res.successful:
            raise TrialError(f'controller refused {values}: {res.reason}')

    def rearm_delays(self) -> str:
        """Make the controller's next target start a new motion (its delays run again)."""
        if not self._rearm.wait_for_service(timeout_sec=3.0):
            raise TrialError('the controller offers no ~/rearm_delays service (an older '
                             'ar_ac_controller?): the MP delay cannot run again')
        response = self._wait(self._rearm.call_async(Trigger.Request()), 3.0, 'rearm_delays')
        if not response.success:
            raise TrialError(f'~/rearm_delays refused: {response.message}')
        return response.message

    def hold(self, **angles: float) -> None:
        """Set targets (rad) and wait until ``~/state`` shows them (resending meanwhile)."""
        try:
            self.targets.send(angles, timeout=5.0)
        except TargetError as exc:
            raise TrialError(str(exc)) from None

    def stream(self, **angles: float) -> None:
        """Publish targets (rad) once (one message of a streamed trajectory)."""
        self.targets.publish(angles)

    def samples_since(self, t0: float, joint: str, t1: float = math.inf):
        """Return (t - t0, angle) of ``joint`` received in [t0, t1] (node clock, s)."""
        with self._lock:
            data = [(t, s[joint]) for t, s in self._samples if t0 <= t <= t1 and joint in s]
        return [t - t0 for t, _ in data], [a for _, a in data]

    def rest_angle(self, joint: str, since: float) -> float:
        """Return the mean angle of ``joint`` since ``since`` (raise if none was measured)."""
        _, angles = self.samples_since(since, joint)
        if not angles:
            raise TrialError(f'no angles of {joint} on {self.angle_topic} while resting '
                             f'(is sensor_bridge running and is {joint} a joint?)')
        return sum(angles) / len(angles)

    def now(self) -> float:
        """Return the node clock in seconds."""
        return self.get_clock().now().nanoseconds * 1e-9

    def controller_info(self, joint: str) -> Dict[str, object]:
        """Return Ac and gains of ``joint`` as the controller has them, for the runs."""
        names = [f'gains.{joint}.{k}' for k in 'pid']
        res = self._wait(self.targets.params.get_parameters(names), 3.0, 'get gains')
        gains = [float(parameter_value_to_python(v)) for v in res.values]
        return {'gains': gains, 'sources': {'mode': 'trial_runner', 'ac': 'trial_runner',
                                            'gains': 'trial_runner'}}


def _sleep(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))


def _stream(runner: TrialRunner, joint: str, trajectory: Callable[[float], float],
            duration: float, rate: float) -> None:
    """Publish ``trajectory(t)`` for ``duration`` s at ``rate`` Hz on a fixed schedule."""
    t0 = time.monotonic()
    k = 0
    while True:
        t = k / rate
        if t > duration:
            break
        delay = t0 + t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        runner.stream(**{joint: trajectory(t)})
        k += 1


# -- protocols -------------------------------------------------------------------------------
def _record(runner, joint, mode, ac, target, start, t0, t1, **extra) -> trial_report.Run:
    t, theta = runner.samples_since(t0, joint, t1)
    info = runner.controller_info(joint)
    return trial_report.Run(mode, joint, ac, target, start, t, theta, t0_ns=int(t0 * 1e9),
                            t1_ns=int(t1 * 1e9), gains=info['gains'], sources=info['sources'],
                            **extra)


def _ac(runner: TrialRunner, joint: str, ac: Optional[float]) -> float:
    if ac is not None:
        runner.set_params(**{f'joint.{joint}.ac': ac})
        return ac
    return float(runner.get(f'joint.{joint}.ac'))


def run_step_response(runner: TrialRunner, opts, log=print) -> List[trial_report.Run]:
    """Run the section 5.2 protocol: for each mode, rest, then step to each target."""
    joint = opts.joint
    runs = []
    total = len(opts.modes) * len(opts.targets)
    ac_used = _ac(runner, joint, opts.ac)
    for mode in opts.modes:
        runner.set_params(mode=mode)
        for target_deg in opts.targets:
            runner.hold(**{joint: math.radians(opts.rest_deg)})
            t_rest = runner.now()
            _sleep(opts.rest)
            start = runner.rest_angle(joint, t_rest + 0.75 * opts.rest)
            target = math.radians(target_deg)
            log(f'[{len(runs) + 1}/{total}] {mode:<22} step {math.degrees(start):6.1f} -> '
                f'{target_deg:6.1f} deg, recording {opts.hold:g} s ...', end='', flush=True)
            t0 = runner.now()
            runner.hold(**{joint: target})
            _sleep(opts.hold)
            run = _record(runner, joint, mode, ac_used, target, start, t0, runner.now())
            m = run.metrics()
            log(f' final {math.degrees(m["final"]):6.1f} deg, '
                f'error {math.degrees(m["steady_error"]):+.2f} deg')
            runs.append(run)
    runner.hold(**{joint: math.radians(opts.rest_deg)})
    return runs


def _tracking(runner, opts, log, name, trajectories) -> List[trial_report.Run]:
    """Per mode and trajectory: rest at its start, stream it, record a tracking run."""
    joint = opts.joint
    ac_used = _ac(runner, joint, opts.ac)
    runs = []
    total = len(opts.modes) * len(trajectories)
    for mode in opts.modes:
        runner.set_params(mode=mode)
        for label, f, duration in trajectories:
            runner.hold(**{joint: f(0.0)})
            t_rest = runner.now()
            _sleep(opts.rest)
            start = runner.rest_angle(joint, t_rest + 0.75 * opts.rest)
            log(f'[{len(runs) + 1}/{total}] {mode:<22} {name} {label}, {duration:g} s at '
                f'{opts.stream_hz:g} Hz ...', end='', flush=True)
            t0 = runner.now()
            _stream(runner, joint, f, duration, opts.stream_hz)
            runner.hold(**{joint: f(duration)})
            t1 = runner.now()
            times = np.arange(0.0, duration + 0.5 / opts.stream_hz, 1.0 / opts.stream_hz)
            run = _record(runner, joint, mode, ac_used, f(duration), start, t0, t1,
                          kind='track', target_t=[float(t) for t in times],
                          targets=[f(float(t)) for t in times], note=label)
            m = run.metrics()
            log(f' RMS {math.degrees(m["rms_error"]):.2f} deg, lag {m["lag"]:.3f} s')
            runs.append(run)
    runner.hold(**{joint: math.radians(opts.rest_deg)})
    return runs


def run_sinusoid(runner: TrialRunner, opts, log=print) -> List[trial_report.Run]:
    """Track ``center + amplitude sin(2 pi f t)`` (deg) for ``cycles`` cycles per mode."""
    c, a, f = math.radians(opts.center), math.radians(opts.amplitude), opts.frequency
    duration = opts.cycles / f
    label = f'{opts.center:g} +- {opts.amplitude:g} deg at {f:g} Hz'
    return _tracking(runner, opts, log, 'sinusoid',
                     [(label, lambda t: c + a * math.sin(2 * math.pi * f * t), duration)])


def run_ramp(runner: TrialRunner, opts, log=print) -> List[trial_report.Run]:
    """Ramp from the rest angle to each target in ``ramp_time`` s, then hold ``hold`` s."""
    rest, tr = math.radians(opts.rest_deg), opts.ramp_time
    trajectories = []
    for target_deg in opts.targets:
        goal = math.radians(target_deg)
        trajectories.append((f'{opts.rest_deg:g} -> {target_deg:g} deg in {tr:g} s',
                             lambda t, goal=goal: rest + (goal - rest) * min(1.0, t / tr),
                             tr + opts.hold))
    return _tracking(runner, opts, log, 'ramp', trajectories)


def finger_posture(opts) -> Dict[str, float]:
    """Return the posture (deg per finger joint index) the finger protocol steps to."""
    if opts.posture is None:
        return dict(zip(range(3), FINGER_TARGETS_DEG))
    cfg = opts.config or opts.launch_sim or 'index_finger'
    named = target_rules.postures(load_parameters(config_path(cfg), node='send_targets'))
    if opts.posture not in named:
        raise TrialError(f'--posture {opts.posture!r} is not a posture of {cfg} '
                         f'(postures: {sorted(named) or "none"})')
    return named[opts.posture]


def run_finger_posture(runner: TrialRunner, opts, log=print) -> List[trial_report.Run]:
    """Section 6.2 live: feedforward with and without the MP delay, then feedback."""
    joints = list(runner.targets.joints[:3])
    if len(joints) < 3:
        raise TrialError(f'finger_posture needs three joints (DIP, PIP, MP); the controller '
                         f'has {joints}')
    posture = finger_posture(opts)
    if all(isinstance(k, int) for k in posture):
        goal = {j: math.radians(posture[k]) for k, j in enumerate(joints)}
    else:
        goal = {j: float(posture[j]) for j in joints if j in posture}
    mp = joints[2]
    ac_used = _ac(runner, mp, opts.ac)
    delay = opts.mp_delay
    open_ = dict.fromkeys(joints, 0.0)
    conditions = [('feedforward', delay, f'MP delay {delay:g} s'),
                  ('feedforward', 0.0, 'no MP delay')]
    conditions += [(m, 0.0, '') for m in opts.modes if m != 'feedforward']
    runs: List[trial_report.Run] = []
    for k, (mode, mp_delay, note) in enumerate(conditions, 1):
        runner.set_params(mode=mode, **{f'joint.{mp}.delay': float(mp_delay)})
        if not runner.targets.waiting():
            runner.hold(**open_)
        t_rest = runner.now()
        _sleep(opts.rest)
        starts = {j: runner.rest_angle(j, t_rest + 0.5 * opts.rest) for j in joints}
        log(f'[{k}/{len(conditions)}] {mode} ({note or "PID"}): posture '
            + ', '.join(f'{j} {math.degrees(v):.0f}' for j, v in goal.items())
            + f' deg, recording {opts.hold:g} s ...', end='', flush=True)
        if mp_delay > 0.0:
            runner.rearm_delays()     # the posture step is a new motion: MP starts late
        t0 = runner.now()
        runner.hold(**goal)
        _sleep(opts.hold)
        t1 = runner.now()
        errors = []
        for j in joints:
            run = _record(runner, j, mode, ac_used if j == mp else float('nan'),
                          goal.get(j, 0.0), starts[j], t0, t1, note=note)
            errors.append(f'{j} {math.degrees(run.metrics()["steady_error"]):+.1f}')
            runs.append(run)
        log(' error (target - final) ' + ', '.join(errors) + ' deg')
    runner.hold(**open_)
    return runs


RUNNERS = {'step_response': run_step_response, 'sinusoid': run_sinusoid, 'ramp': run_ramp,
           'finger_posture': run_finger_posture}


# -- command line ----------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--protocol', choices=PROTOCOLS, default='step_response',
                   help='step_response (section 5.2, default), sinusoid, ramp, or '
                        'finger_posture (section 6.2)')
    p.add_argument('--joint', default=None,
                   help='joint to drive (default: the first joint of the controller)')
    p.add_argument('--targets', type=float, nargs='+', default=[-30.0, -60.0],
                   metavar='DEG', help='step / ramp targets in degrees (default: -30 -60)')
    p.add_argument('--modes', nargs='+', default=['feedforward', 'feedback'],
                   choices=['feedforward', 'feedback', 'feedforward_feedback'],
                   help='controller modes to run, in order (default: feedforward feedback)')
    p.add_argument('--ac', type=float, default=None,
                   help='Ac in MPa for every run (default: 0.15 for the 1-DOF protocols '
                        '(section 5.2), 0.2 on MP for finger_posture (section 6.2))')
    p.add_argument('--rest', type=float, default=2.0, help='seconds at rest before a run')
    p.add_argument('--rest-deg', type=float, default=0.0, help='rest angle, deg (default 0)')
    p.add_argument('--hold', type=float, default=6.0, help='seconds recorded after a step')
    p.add_argument('--center', type=float, default=-45.0, help='sinusoid centre, deg')
    p.add_argument('--amplitude', type=float, default=15.0, help='sinusoid amplitude, deg')
    p.add_argument('--frequency', type=float, default=0.25, help='sinusoid frequency, Hz')
    p.add_argument('--cycles', type=float, default=3.0, help='sinusoid cycles (default 3)')
    p.add_argument('--ramp-time', type=float, default=3.0, help='ramp duration, s')
    p.add_argument('--stream-hz', type=float, default=50.0,
                   help='rate of the streamed /joint_targets of sinusoid and ramp, Hz')
    p.add_argument('--posture', default=None,
                   help='finger_posture: a named posture of the config (send_targets block; '
                        'default DIP -25, PIP -30, MP -40 deg)')
    p.add_argument('--mp-delay', type=float, default=0.5,
                   help='finger_posture: MP activation delay of the first run, s (default 0.5)')
    p.add_argument('--config', default=None,
                   help='config holding --posture (default: the --launch-sim config)')
    p.add_argument('--out', default='trials', help='output folder (default: trials/)')
    p.add_argument('--no-bag', action='store_true', help='do not record an MCAP bag')
    p.add_argument('--truth', action='store_true',
                   help='measure on /plant_sim/ground_truth instead of /joint_states (sim)')
    p.add_argument('--launch-sim', metavar='CONFIG', default=None,
                   help='start `bringup --config CONFIG --sim` first and stop it at the end '
                        '(one_dof | index_finger | squse_hand | a YAML path)')
    p.add_argument('--timeout', type=float, default=30.0,
                   help="seconds to wait for the controller, then for the joint's angles "
                        'on /joint_states, to appear')


EPILOG = """Examples:
  trial_runner --launch-sim one_dof --out trials
  trial_runner --launch-sim one_dof --protocol sinusoid --frequency 0.5 --cycles 4
  trial_runner --launch-sim one_dof --protocol ramp --targets -60 --ramp-time 3
  trial_runner --launch-sim index_finger --protocol finger_posture
  trial_runner --protocol finger_posture     # a running index_finger graph (lab or sim)
  trial_runner --protocol step_response --joint hinge --modes feedback   # running graph"""


def sim_config(config: str, out: pathlib.Path) -> pathlib.Path:
    """Write the config without the controller's initial targets into ``out``; return it."""
    with open(config_path(config), encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    block = doc.get('ar_ac_controller', {}).get('ros__parameters', {})
    for key in [k for k in block if k.startswith('joint.') and k.endswith('.target')]:
        del block[key]
    plant = doc.get('plant_sim', {}).get('ros__parameters', {})
    if 'config' in plant and os.path.sep in str(plant['config']):
        plant['config'] = os.path.abspath(plant['config'])
    path = out / 'config.yaml'
    with open(path, 'w', encoding='utf-8') as f:
        f.write(f'# {config} without initial targets (trial_runner --launch-sim): the '
                'controller waits, vented, for the first target.\n')
        yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)
    return path


def _launch_sim(config: pathlib.Path) -> subprocess.Popen:
    cmd = [sys.executable, '-m', 'agonist_ros.nodes.bringup', '--config', str(config), '--sim']
    print(f'starting the simulated graph: bringup --config {config} --sim', flush=True)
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


class Session:
    """One trial: output folder, optional sim graph, the runner node spun in a thread."""

    def __init__(self, opts, args: Optional[Sequence[str]] = None):
        self.opts = opts
        self.out = pathlib.Path(opts.out) / datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
        self.out.mkdir(parents=True, exist_ok=False)
        self.sim = None
        if opts.launch_sim:
            self.sim = _launch_sim(sim_config(opts.launch_sim, self.out))
        common.init(args)
        self.bag = None if opts.no_bag else BagWriter(self.out / 'bag')
        self.runner = TrialRunner(bag=self.bag, truth=opts.truth)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.runner)
        self._spinning = threading.Event()
        self._spinning.set()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        self.runs: List[trial_report.Run] = []

    def _spin(self):
        while self._spinning.is_set() and rclpy.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def run(self) -> None:
        """Wait for the controller, pick the joint, run the protocol into ``self.runs``."""
        opts = self.opts
        t_start = time.monotonic()
        self.runner.wait_for_controller(opts.timeout)
        joints = self.runner.targets.joints
        opts.joint = opts.joint or joints[0]
        if opts.joint not in joints:
            raise TrialError(f'--joint {opts.joint!r} is not a joint of the controller '
                             f'({joints})')
        if opts.ac is None:
            opts.ac = 0.2 if opts.protocol == 'finger_posture' else 0.15
        self.runner.wait_for_angles(opts.joint, opts.timeout)
        print(f'controller up after {time.monotonic() - t_start:.1f} s; protocol '
              f'{opts.protocol}', flush=True)
        self.runs = RUNNERS[opts.protocol](self.runner, opts)

    def report(self) -> None:
        """Write report.md and the PNG, print the tables."""
        opts, runs = self.opts, self.runs
        if not runs:
            raise TrialError('the protocol recorded no run')
        report = trial_report.table(runs)
        if opts.protocol == 'finger_posture':
            png = trial_report.plot_joints(runs, self.out / 'finger_posture.png',
                                           'finger posture step (live graph)')
        else:
            png = trial_report.plot(runs, self.out / f'{opts.protocol}.png',
                                    f'{opts.protocol} of {opts.joint} (live graph)')
        (self.out / 'report.md').write_text(
            f'# {opts.protocol}, joint(s) {", ".join(dict.fromkeys(r.joint for r in runs))}'
            f'\n\n{report}\n\n![]({png.name})\n')
        print()
        print(report)
        print(f'\nsaved {png}' + ('' if self.bag is None else f' and the bag {self.out / "bag"}'))

    def close(self, status: int) -> None:
        """Stop spinning, finish the bag (runs in its metadata), stop the sim graph."""
        self._spinning.clear()
        self._thread.join(timeout=2.0)
        if self.bag is not None:
            with self.runner._lock:
                if self.runs:
                    self.bag.set_custom_data(trial_report.RUNS_KEY,
                                             json.dumps([r.describe() for r in self.runs]))
                self.bag.close()
        self.runner.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown()
        _stop(self.sim)
        if self.sim is not None and status != 0 and self.sim.stderr is not None:
            print(self.sim.stderr.read()[-2000:], file=sys.stderr)


def check_options(opts) -> Optional[str]:
    """Return what is wrong with the numeric options, or None."""
    positive = ('rest', 'hold', 'frequency', 'cycles', 'ramp_time', 'stream_hz', 'timeout')
    for name in positive:
        value = getattr(opts, name)
        if not (math.isfinite(value) and value > 0.0):
            return f'--{name.replace("_", "-")} = {value} must be > 0'
    if opts.mp_delay < 0.0:
        return f'--mp-delay = {opts.mp_delay} must be >= 0 s'
    return None


def main(args: Optional[Sequence[str]] = None) -> int:
    """Run a protocol and write report, plot and bag (``ros2 run agonist_ros trial_runner``)."""
    opts = common.parse_cli(args, __doc__.strip(), _add_arguments, epilog=EPILOG)
    problem = check_options(opts)
    if problem:
        print(f'trial_runner: {problem}', file=sys.stderr)
        return 2
    session = Session(opts, args)
    status = 0
    try:
        session.run()
        session.report()
    except (TrialError, FileNotFoundError) as exc:
        print(f'trial_runner: {exc}', file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        status = 130
    finally:
        session.close(status)
    return status


if __name__ == '__main__':
    sys.exit(main())
