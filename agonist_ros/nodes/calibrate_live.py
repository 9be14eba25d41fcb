"""
calibrate_live: fit the effective theta_min/theta_max on the running graph (hardware or sim).

The paper's future work (1): the Ar-theta line of each joint, measured where the joints
are, not assumed. With the controller in feedforward, it measures the feedforward error at
the check targets, then

* for a lone antagonistic pair (one_dof): sweeps Ar (each point a step from 0 deg, read
  when steady) and fits theta = a + k Ar over the points inside the working window;
* for a tendon group with a shared extensor (index_finger): searches, along the posture
  family s * direction, the Ar that holds each posture (Newton steps, each a posture held
  on the rig) and fits each joint's line through them,

sets the fitted range on the controller (parameter services), measures the feedforward
error again, prints both, and writes the config with the fitted range as a parameters YAML
(--out) for --params-file or a launch file's config:=. The controller's mode is restored
at the end; the fitted range stays set (--restore puts the old one back).

The rules live in agonist_ros.experiments.live_calibration and .calibration (no rclpy).
"""

import math
import sys
import threading
import time
from typing import Dict, List, Optional, Sequence, Tuple

from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.experiments import calibration, live_calibration
from agonist_ros.nodes import common
from agonist_ros.nodes.target_client import TargetClient, TargetError
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from sensor_msgs.msg import JointState

EPILOG = """Examples (the graph running, e.g. bringup --config one_dof):
  calibrate_live --config one_dof --out calibrated_one_dof.yaml
  calibrate_live --config index_finger --out calibrated_index_finger.yaml
  calibrate_live --config one_dof --check -30 -60 --window -80 -10 --points 13
Then: ros2 launch agonist_ros hardware.launch.py config:=$PWD/calibrated_one_dof.yaml"""


class CalibrationError(RuntimeError):
    """The graph refused or did not answer (the message says what)."""


class GraphRig(Node):
    """The :class:`~agonist_ros.experiments.live_calibration.Rig` of the ROS graph."""

    def __init__(self, **kwargs):
        super().__init__('calibrate_live', **kwargs)
        self._lock = threading.Lock()
        self._samples: List[Tuple[float, Dict[str, float]]] = []
        self.create_subscription(JointState, '/joint_states', self._on_angles,
                                 common.SENSOR_QOS)
        self.targets = TargetClient(self)

    def _on_angles(self, msg: JointState) -> None:
        with self._lock:
            self._samples.append((time.monotonic(), dict(zip(msg.name, msg.position))))
            if len(self._samples) > 50_000:
                del self._samples[:10_000]

    def hold(self, targets) -> None:
        """Set targets and wait until ``~/state`` shows them."""
        try:
            self.targets.send(dict(targets), timeout=5.0)
        except TargetError as exc:
            raise CalibrationError(str(exc)) from None

    def angles_since(self, t0: float, joints: Sequence[str]):
        """Return times and angles (K, N) of ``joints`` since ``t0`` (monotonic s)."""
        with self._lock:
            rows = [(t, [s[j] for j in joints]) for t, s in self._samples
                    if t >= t0 and all(j in s for j in joints)]
        return (np.array([t for t, _ in rows]),
                np.array([a for _, a in rows]).reshape(len(rows), len(joints)))

    def now(self) -> float:
        """Return the clock of the samples (monotonic s)."""
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (the executor thread keeps receiving)."""
        time.sleep(seconds)

    def _result(self, future, what: str):
        deadline = time.monotonic() + 5.0
        while not future.done():
            if time.monotonic() > deadline:
                raise CalibrationError(f'{what}: no answer from /ar_ac_controller within 5 s')
            time.sleep(0.005)
        return future.result()

    def get(self, names: Sequence[str]) -> List[object]:
        """Return controller parameter values."""
        res = self._result(self.targets.params.get_parameters(list(names)), 'get parameters')
        return [parameter_value_to_python(v) for v in res.values]

    def set_params(self, **values) -> None:
        """Set controller parameters atomically (CalibrationError with the reason if refused)."""
        params = [Parameter(k, value=v) for k, v in values.items()]
        res = self._result(self.targets.params.set_parameters_atomically(params),
                           'set parameters').result
        if not res.successful:
            raise CalibrationError(f'the controller refused {values}: {res.reason}')


def _add_arguments(p) -> None:
    p.add_argument('--config', required=True,
                   help='the config the graph runs (one_dof | index_finger | squse_hand or a '
                        'YAML path): copied with the fitted range into --out')
    p.add_argument('--out', default=None,
                   help='parameters YAML to write (default calibrated_<config>.yaml)')
    p.add_argument('--joints', nargs='+', default=None,
                   help='joints to calibrate: one lone pair, or one tendon group (default: '
                        'every joint of the controller)')
    p.add_argument('--check', type=float, nargs='+', default=[-30.0, -60.0], metavar='DEG',
                   help='lone pair: check targets of the feedforward error (default -30 -60)')
    p.add_argument('--window', type=float, nargs=2, default=None, metavar=('LO', 'HI'),
                   help='lone pair: fit only points in this range, deg (default: the check '
                        'targets +- 20 deg)')
    p.add_argument('--points', type=int, default=13,
                   help='lone pair: Ar sweep points between 0.05 and 0.95 (default 13)')
    p.add_argument('--direction', type=float, nargs='+', default=None, metavar='DEG',
                   help='tendon group: the posture family direction, deg per joint, also the '
                        'check posture (default: DIP -25, PIP -30, MP -40)')
    p.add_argument('--scales', type=float, nargs='+', default=[0.75, 1.25],
                   help='tendon group: scales of the direction calibrated (default 0.75 1.25)')
    p.add_argument('--iterations', type=int, default=4,
                   help='tendon group: posture search iterations (default 4)')
    p.add_argument('--tolerance', type=float, default=0.3,
                   help='tendon group: posture tolerance, deg (default 0.3)')
    p.add_argument('--max-settle', type=float, default=8.0,
                   help='seconds a point may take to become steady (default 8)')
    p.add_argument('--restore', action='store_true',
                   help='put the old range back at the end (default: the fitted one stays set)')
    p.add_argument('--timeout', type=float, default=30.0,
                   help='seconds to wait for the controller to appear')


class Calibrator:
    """One run of the command: read the controller, measure, fit, apply, measure, write."""

    def __init__(self, rig: GraphRig, opts, log=print):
        self.rig, self.opts, self.log = rig, opts, log
        self.joints = list(opts.joints or rig.targets.joints)
        unknown = [j for j in self.joints if j not in rig.targets.joints]
        if unknown:
            raise CalibrationError(f'--joints {unknown}: not joints of the controller '
                                   f'{rig.targets.joints}')
        self.ranges = {j: rig.targets.limits[j] for j in self.joints}
        extensors = rig.get([f'joint.{j}.extensor' for j in self.joints])
        self.group = len(self.joints) > 1
        if self.group and len(set(extensors)) != 1:
            raise CalibrationError(f'joints {self.joints} are not one tendon group (extensors '
                                   f'{extensors}): calibrate one lone pair or one group at a '
                                   'time with --joints')
        rest = {j: min(max(0.0, lo), hi) for j, (lo, hi) in self.ranges.items()}
        settling = live_calibration.Settling(max_time=opts.max_settle)
        self.cal = live_calibration.LiveCalibration(rig, self.joints, settling, rest, log)

    def _range_params(self, ranges) -> Dict[str, float]:
        out = {}
        for j, (lo, hi) in ranges.items():
            out[f'joint.{j}.theta_min'] = float(lo)
            out[f'joint.{j}.theta_max'] = float(hi)
        return out

    def checks(self) -> List[Dict[str, float]]:
        """Return the check postures (rad)."""
        if self.group:
            return [dict(zip(self.joints, np.radians(self.direction())))]
        (j,) = self.joints
        return [{j: math.radians(d)} for d in self.opts.check]

    def direction(self) -> List[float]:
        """Return the posture family direction, deg per joint."""
        d = self.opts.direction or list(calibration.FINGER_TARGETS_DEG)
        if len(d) != len(self.joints):
            raise CalibrationError(f'--direction has {len(d)} angles for {len(self.joints)} '
                                   f'joints {self.joints}')
        return d

    def fit(self) -> Dict[str, float]:
        """Measure and fit; return the range changes."""
        if not self.group:
            ars = np.linspace(0.05, 0.95, self.opts.points)
            window = self.opts.window
            if window is None:
                window = (min(self.opts.check) - 20.0, max(self.opts.check) + 20.0)
            self.log(f'Ar sweep of {self.joints[0]}: {len(ars)} points, fit within '
                     f'{window[0]:g} .. {window[1]:g} deg', flush=True)
            return self.cal.sweep_fit(self.ranges, ars, tuple(np.radians(window)),
                                      self.ranges)
        params = load_parameters(config_path(self.opts.config))
        params.update(self._range_params(self.ranges))
        self.log(f'posture search along s * ({", ".join(f"{d:g}" for d in self.direction())})'
                 f' deg, s = {", ".join(f"{s:g}" for s in self.opts.scales)}', flush=True)
        try:
            changes = calibration.calibrate_synergy(
                params, self.direction(), self.opts.scales, iterations=self.opts.iterations,
                tolerance=math.radians(self.opts.tolerance),
                measure=self.cal.measure_rows(self.ranges))
        except ValueError as exc:
            raise CalibrationError(f'posture search: {exc}') from None
        return {k: v for k, v in changes.items() if k.endswith(('theta_min', 'theta_max'))}

    def run(self) -> int:
        """Run everything; return the exit status (1 if the error did not shrink)."""
        opts, rig = self.opts, self.rig
        (mode,) = rig.get(['mode'])
        rig.set_params(mode='feedforward')
        try:
            checks = self.checks()
            self.log('feedforward error before: ' + self._check_text(checks), flush=True)
            before = self.cal.errors(checks)
            changes = self.fit()
            rig.set_params(**changes)
            self.log('fitted: ' + ', '.join(f'{k} = {v:.4f} rad ({math.degrees(v):.1f} deg)'
                                            for k, v in changes.items()), flush=True)
            after = self.cal.errors(checks)
        finally:
            if opts.restore and 'changes' in locals():
                rig.set_params(**self._range_params(self.ranges))
            rig.set_params(mode=mode)
        print()
        print(live_calibration.error_table(self.joints, checks, before, after))
        print(f'\n{self.cal.rows} steps held; {self.cal.unsettled} read unsettled after '
              f'{opts.max_settle:g} s')
        out = opts.out or f'calibrated_{opts.config.rsplit("/", 1)[-1].replace(".yaml", "")}'\
            '.yaml'
        note = ('Measured on the live graph by calibrate_live (feedforward, steps from rest'
                + (f', posture family s * {self.direction()} deg, s = {opts.scales}'
                   if self.group else '') + ').')
        calibration.write_params_file(opts.config, changes, out, note=note)
        print(f'wrote {out}' + ('' if opts.restore else
                                ' (the fitted range is set on the controller)'))
        return 0 if np.abs(after).max() < np.abs(before).max() else 1

    def _check_text(self, checks) -> str:
        return '; '.join(', '.join(f'{j} {math.degrees(v):.0f}' for j, v in c.items())
                         for c in checks) + ' deg'


def main(args: Optional[Sequence[str]] = None) -> int:
    """Calibrate on the live graph (``ros2 run agonist_ros calibrate_live --config one_dof``)."""
    opts = common.parse_cli(args, __doc__.strip(), _add_arguments, epilog=EPILOG)
    try:
        config_path(opts.config)
    except FileNotFoundError as exc:
        print(f'calibrate_live: {exc}', file=sys.stderr)
        return 2
    common.init(args)
    rig = GraphRig()
    executor = SingleThreadedExecutor()
    executor.add_node(rig)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.02)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    status = 0
    try:
        rig.targets.connect(opts.timeout)
        status = Calibrator(rig, opts).run()
    except (CalibrationError, TargetError, RuntimeError) as exc:
        print(f'calibrate_live: {exc}', file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        status = 130
    finally:
        stop.set()
        thread.join(timeout=2.0)
        executor.shutdown()
        rig.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
