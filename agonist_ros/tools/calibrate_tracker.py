"""
calibrate_tracker: fit a joint's zero pose and hinge axis from its two tracker sensors.

Run once per mounting of the sensors, with sensor_bridge stopped (the tracker serves one
program). It opens the tracker as sensor_bridge does (the ``tracker.*`` parameters of the
config's ``sensor_bridge`` block, the same ATC3DG library and record checks), then records

1. the zero pose: hold the joint straight and still (``--zero-time`` s);
2. the sweep: flex the joint slowly through its range, flexion first, and back
   (``--sweep-time`` s).

The zero pose is the average relative rotation of the distal sensor in the proximal
sensor's frame; the hinge axis is the principal axis of the sweep's rotation vectors,
pointing so that the flexion of the sweep reads negative (agonist_ros.core.hinge). A sweep
that does not turn about one axis (RMS of the rotation about other axes > ``--max-residual``
deg), covers less than 20 deg, or a zero pose that moved by more than 2 deg is refused and
nothing is written (exit status 1). Otherwise ``tracker.<joint>.axis`` and
``tracker.<joint>.zero`` are written into a parameters YAML (``sensor_bridge:`` block) that
sensor_bridge takes as a second ``--params-file``; the joints already in that file keep
their calibration.
"""

import argparse
import datetime
import math
import os
import sys
import threading
import time
from typing import List, Optional, Sequence

from agonist_ros.core import hinge
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.devices import atc3dg
import yaml

EXAMPLES = """\
Examples (lab PC, sensor_bridge stopped):
  ros2 run agonist_ros calibrate_tracker --config one_dof_tracker --joint hinge \\
      --out hinge_calibration.yaml
  CFG=$(ros2 pkg prefix agonist_ros)/share/agonist_ros/config/one_dof_tracker.yaml
  ros2 run agonist_ros sensor_bridge --ros-args --params-file $CFG \\
      --params-file hinge_calibration.yaml
Exit status: 0 written, 1 the fit was refused (nothing written), 2 configuration or
tracker error.
"""


def _arguments(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog='calibrate_tracker', description=__doc__.strip(),
                                epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--config', default='one_dof_tracker',
                   help='shipped config name or parameters YAML path whose sensor_bridge '
                        'block has the tracker.* parameters (default one_dof_tracker)')
    p.add_argument('--joint', default=None,
                   help='joint to calibrate (default: the first joint of the config)')
    p.add_argument('--out', default=None,
                   help='YAML to write (default <joint>_calibration.yaml); an existing file '
                        'keeps its other entries')
    p.add_argument('--library', default=None,
                   help='ATC3DG library to load (default: tracker.library of the config)')
    p.add_argument('--zero-time', type=float, default=2.0, metavar='S',
                   help='seconds recorded while the joint is held straight (default 2)')
    p.add_argument('--sweep-time', type=float, default=8.0, metavar='S',
                   help='seconds recorded while the joint is flexed through its range '
                        '(default 8)')
    p.add_argument('--max-residual', type=float, default=5.0, metavar='DEG',
                   help='refuse a sweep whose RMS rotation about other axes exceeds this '
                        '(default 5 deg)')
    p.add_argument('--no-wait', action='store_true',
                   help='start each phase at once instead of waiting for Enter')
    opts = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    for name in ('zero_time', 'sweep_time', 'max_residual'):
        v = getattr(opts, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f'--{name.replace("_", "-")} must be > 0, got {v}')
    return opts


class Recorder:
    """Relative rotations of one sensor pair, collected from the tracker's thread."""

    def __init__(self, proximal: int, distal: int, convention: str) -> None:
        self.pair = (proximal, distal)
        self.convention = convention
        self._lock = threading.Lock()
        self._phase: Optional[List] = None

    def on_sample(self, sample: atc3dg.TrackerSample, receive_time: float) -> None:
        """Keep the sample's relative rotation while a phase records."""
        o = sample.orientations(self.convention)
        q = hinge.relative_rotation(o[self.pair[0]], o[self.pair[1]])
        with self._lock:
            if self._phase is not None:
                self._phase.append(q)

    def record(self, seconds: float) -> List:
        """Record for ``seconds`` and return the relative rotations."""
        samples: List = []
        with self._lock:
            self._phase = samples
        time.sleep(seconds)
        with self._lock:
            self._phase = None
        return samples


def _prompt(text: str, wait: bool) -> None:
    print(text, flush=True)
    if wait:
        input('  press Enter to start ... ')


def write_overlay(path: str, joint: str, fit: hinge.HingeFit, pair, source: str) -> None:
    """Write (or update) the parameters YAML with the joint's ``axis`` and ``zero``."""
    doc = {}
    if os.path.isfile(path):
        with open(path, encoding='utf-8') as f:
            doc = yaml.safe_load(f) or {}
        if not isinstance(doc, dict):
            raise ValueError(f'{path} is not a parameters YAML (not a mapping)')
    block = doc.setdefault('sensor_bridge', {}).setdefault('ros__parameters', {}) or {}
    doc['sensor_bridge']['ros__parameters'] = block
    c = fit.calibration
    block[f'tracker.{joint}.proximal'] = pair[0]
    block[f'tracker.{joint}.distal'] = pair[1]
    block[f'tracker.{joint}.axis'] = [float(v) for v in c.axis]
    block[f'tracker.{joint}.zero'] = [float(v) for v in c.zero]
    lo, hi = (math.degrees(v) for v in fit.covered)
    header = (f'# calibrate_tracker {datetime.datetime.now().isoformat(timespec="seconds")}, '
              f'{source}\n# joint {joint}: sensors {pair[0]} (proximal) / {pair[1]} (distal); '
              f'residual {math.degrees(fit.residual):.2f} deg RMS (largest '
              f'{math.degrees(fit.max_swing):.2f}), zero pose spread '
              f'{math.degrees(fit.zero_spread):.2f} deg, sweep {lo:.1f} ... {hi:.1f} deg, '
              f'{fit.samples} samples\n')
    tmp = f'{path}.tmp'
    with open(tmp, 'w', encoding='utf-8') as f:
        f.write(header)
        yaml.safe_dump(doc, f, default_flow_style=None, sort_keys=False)
    os.replace(tmp, path)


def run(opts: argparse.Namespace) -> int:
    """Record, fit and write; return the exit status."""
    try:
        path = config_path(opts.config)
        params = load_parameters(path, 'sensor_bridge')
        joints = list(params.get('joints') or [])
        if not joints:
            raise ValueError(f'{path}: no joints in the shared block')
        joint = opts.joint or joints[0]
        if joint not in joints:
            raise ValueError(f'--joint {joint!r} is not one of the joints {joints}')
        if opts.library:
            params['tracker.library'] = opts.library
        config = atc3dg.TrackerConfig.from_parameters(params, joints)
        pair = config.pairs[joint]
        recorder = Recorder(*pair, config.quaternion_convention)
        tracker = atc3dg.Atc3dgTracker(
            config.library, pair, measurement_rate=config.measurement_rate,
            transmitter=config.transmitter, max_quality=config.max_quality, read=config.read)
    except (ValueError, OSError) as exc:
        print(f'calibrate_tracker: {exc}', file=sys.stderr)
        return 2
    print(f'calibrate_tracker: {tracker.hardware_id}; joint {joint}: sensor {pair[0]} on the '
          f'proximal link, sensor {pair[1]} on the distal link', flush=True)
    try:
        tracker.start(recorder.on_sample)
        _prompt(f'1/2 Hold {joint} straight (0 deg) and still.', not opts.no_wait)
        print(f'  recording the zero pose for {opts.zero_time:g} s ...', flush=True)
        zero = recorder.record(opts.zero_time)
        _prompt(f'2/2 Flex {joint} slowly through its range (flexion first), then back.',
                not opts.no_wait)
        print(f'  recording the sweep for {opts.sweep_time:g} s ...', flush=True)
        sweep = recorder.record(opts.sweep_time)
    except (EOFError, KeyboardInterrupt):
        print('calibrate_tracker: interrupted, nothing written', file=sys.stderr)
        return 1
    finally:
        stats = tracker.stats()
        tracker.close()
    print(f'  {len(zero)} zero-pose and {len(sweep)} sweep samples; '
          f'{stats.malformed} reads refused {stats.malformed_by_kind or ""}'
          + (f' (last: {stats.last_error})' if stats.malformed else ''), flush=True)
    try:
        fit = hinge.fit_hinge(zero, sweep, max_residual=math.radians(opts.max_residual))
    except hinge.CalibrationError as exc:
        print(f'calibrate_tracker: refused: {exc}; nothing written', file=sys.stderr)
        return 1
    out = opts.out or f'{joint}_calibration.yaml'
    try:
        write_overlay(out, joint, fit, pair, f'config {opts.config}, {tracker.hardware_id}')
    except (OSError, ValueError, yaml.YAMLError) as exc:
        print(f'calibrate_tracker: cannot write {out}: {exc}', file=sys.stderr)
        return 2
    lo, hi = (math.degrees(v) for v in fit.covered)
    print(f'  residual {math.degrees(fit.residual):.2f} deg RMS (largest '
          f'{math.degrees(fit.max_swing):.2f} deg), sweep {lo:.1f} ... {hi:.1f} deg\n'
          f'  axis {[round(v, 6) for v in fit.calibration.axis]}, zero '
          f'{[round(v, 6) for v in fit.calibration.zero]}\nwrote {out}', flush=True)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the calibration (``ros2 run agonist_ros calibrate_tracker``)."""
    return run(_arguments(argv))


if __name__ == '__main__':
    sys.exit(main())
