"""
analyze: rosbag2 trial bags -> step-response metrics table and plot (no ROS graph needed).

Reads bags written by ``trial_runner`` (their runs are named in the bag's metadata) or by
``ros2 bag record`` (runs are cut at each ``/joint_targets`` message of the joint), prints
steady-state error, rise time, overshoot and settling time per run, and saves a PNG of
target and measured angle vs time next to the bag (or into ``--out``).
"""

import argparse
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
            runs = trial_report.runs_from_bag(path, args.joint, args.truth)
            if not runs:
                raise ValueError('no step with at least two samples')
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
