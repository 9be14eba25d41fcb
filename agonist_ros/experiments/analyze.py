"""
analyze: rosbag2 trial bags -> metrics tables and plot (no ROS graph needed).

Reads bags written by ``trial_runner`` (their runs are named in the bag's metadata) or by
any other recorder (``ros2 bag record``): their runs are cut where the joint's target
changes, so a target published again unchanged stays one run, a held target is a step and
a streamed or ramped target one tracking run. Prints steady-state error (target - final),
rise time, overshoot (past the final value) and settling time per step, RMS error and lag
per tracking run, says where mode, Ac and gains came from (/parameter_events,
/ar_ac_controller/state) and what the bag could not tell, and saves a PNG of target and
measured angle vs time next to the bag (or into ``--out``).
"""

import argparse
import math
import pathlib
import sys
from typing import List, Optional

from agonist_ros.experiments import trial_report
from rosbags.rosbag2 import ReaderError


def main(argv: Optional[List[str]] = None) -> int:
    """Analyse the bags given on the command line; return the exit status."""
    parser = argparse.ArgumentParser(
        prog='analyze', description=__doc__.strip().split('\n\n')[0],
        epilog='Example: analyze trials/20261214-193246/bag --joint hinge')
    parser.add_argument('--min-hold', type=float, default=trial_report.MIN_HOLD, metavar='S',
                        help='a target held this long is a step; faster changes are one '
                             f'tracking run (default {trial_report.MIN_HOLD:g} s)')
    parser.add_argument('--min-step', type=float, default=math.degrees(trial_report.MIN_STEP),
                        metavar='DEG', help='smallest target change that makes a step '
                        f'(default {math.degrees(trial_report.MIN_STEP):g} deg)')
    parser.add_argument('bags', nargs='+', help='rosbag2 directories (MCAP or sqlite3)')
    parser.add_argument('--joint', default=None,
                        help='joint to analyse (default: the joint of the runs, or the first)')
    parser.add_argument('--truth', action='store_true',
                        help='use /plant_sim/ground_truth instead of /joint_states (sim bags)')
    parser.add_argument('--out', default=None,
                        help='folder for the PNGs (default: next to each bag)')
    args = parser.parse_args(argv)
    status = 0
    for bag in args.bags:
        path = pathlib.Path(bag)
        try:
            runs = trial_report.runs_from_bag(path, args.joint, args.truth, args.min_hold,
                                              math.radians(args.min_step))
            if not runs:
                raise ValueError('no run with at least three angle samples')
            print(f'## {path}\n')
            print(trial_report.table(runs))
            out = pathlib.Path(args.out) if args.out else path.parent
            out.mkdir(parents=True, exist_ok=True)
            png = trial_report.plot(runs, out / f'{path.name}_steps.png',
                                    f'{path}: joint {runs[0].joint}')
            print(f'\nsaved {png}\n')
        except (OSError, ValueError, KeyError, ReaderError) as exc:
            print(f'analyze: {path}: {exc}', file=sys.stderr)
            status = 2
    return status


if __name__ == '__main__':
    sys.exit(main())
