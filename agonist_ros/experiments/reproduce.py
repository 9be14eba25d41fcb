"""
Reproduce the paper's experiments offline on the simulator (no ROS): ``reproduce``.

The experiments are a table (:data:`EXPERIMENTS`): each runs its protocols with the real
ArAcController (and the baselines) against the simulated plant on every seed, writes its
figures into ``--out`` and returns its numbers; :mod:`agonist_ros.experiments.paper_report`
states every claim over the seeds and renders ``report.md``.
"""

import argparse
import multiprocessing
import os
import sys
import time
from typing import Callable, List, NamedTuple, Optional, Sequence, Tuple

from agonist_ros.experiments import paper_report, studies_finger, studies_joint
import numpy as np

DESCRIPTION = """\
Reproduce the experiments of "Angle control of a pneumatically driven musculoskeletal model
based on coordination of agonist-antagonist muscle" on the simulator (agonist_ros.sim), with
the real Ar/Ac controller in the loop, on --seeds simulated robots (a seed: one actuator
spread and its sensor noise); every claim is reported as mean, min and max over the seeds:
  * proposition (3.6): eq. 40 in the ideal joint, D of eq. 39 as a number
  * Ar sweep (4.2): -90..90 deg, Ac 0.1/0.15/0.2 MPa -> Figs. 8, 9, R^2, P-bar; feedforward
    errors at -60/-30/+30/+60 deg; each with 7 ablation variants of the model
  * step responses (5.2): feedforward, PID (Table 5), feedforward+PID -> Figs. 10-11
  * stiffness: static stiffness at 3 Ac x 5 angles against eq. 29, a torque step
  * tracking: 0.1/0.5/1 Hz sinusoids; baselines (pressure-difference PID, single-muscle PID)
  * index finger (6.2): DIP -25, PIP -30, MP -40 deg, with/without the 0.5 s MP delay,
    ablations, extensor length, feedback modes -> Figs. 13-15; the delay's mechanism
  * calibration of theta_min/theta_max per robot (1-DOF: Ar sweep; finger: grasp synergy)
Writes report.md, *.png and calibrated_*.yaml (of the first seed, usable with
--params-file) into --out."""


class Experiment(NamedTuple):
    """One experiment of the reproduction: its key, title and function of a Context."""

    key: str
    title: str
    run: Callable[[studies_joint.Context], dict]


EXPERIMENTS = (
    Experiment('proposition', 'proposition (3.6): eq. 40, D of eq. 39',
               studies_joint.proposition),
    Experiment('feedforward', 'Ar sweep, P-bar, feedforward errors, ablations (4.2-5.4)',
               studies_joint.feedforward),
    Experiment('pid_steps', 'step responses, PID residual per ablation (5.2-5.4)',
               studies_joint.pid_steps),
    Experiment('stiffness', 'stiffness: static vs eq. 29, torque step',
               studies_joint.stiffness),
    Experiment('tracking', 'tracking and baselines', studies_joint.tracking),
    Experiment('finger', 'index finger, ablations, extensor length (6.2-6.4)',
               studies_finger.finger),
    Experiment('delay', 'the MP delay: where its benefit comes from (6.4)',
               studies_finger.delay_mechanism),
    Experiment('calibration', 'calibration per robot (future research 1)',
               studies_finger.calibration),
)
#: Seeds of a full run, and of ``--quick``; worker processes by default.
DEFAULT_SEEDS = 10
QUICK_SEEDS = 2
DEFAULT_JOBS = 2
#: Relative cost of each experiment (CPU s at 10 seeds, rounded), so that a pool starts the
#: long ones first.
COST = {'feedforward': 9, 'calibration': 8, 'tracking': 8, 'pid_steps': 8, 'finger': 6,
        'stiffness': 3, 'delay': 2, 'proposition': 1}


def _run_experiment(key: str, out: str, seeds: Tuple[int, ...], t_start: float,
                    verbose: bool):
    """Run one experiment; return (key, results, wall s, figures). Also a worker's job."""
    exp = next(e for e in EXPERIMENTS if e.key == key)

    def progress(msg):
        if verbose:
            print(f'[{time.perf_counter() - t_start:5.1f} s] {key}: {msg}', flush=True)

    ctx = studies_joint.Context(out, seeds, progress)
    progress(exp.title)
    t0 = time.perf_counter()
    res = exp.run(ctx)
    return key, res, time.perf_counter() - t0, dict(ctx.figures)


def _job(args):
    return _run_experiment(*args)


def run(out: str, seeds: int = DEFAULT_SEEDS, first_seed: int = 0,
        only: Optional[Sequence[str]] = None, log=print, jobs: int = 1) -> dict:
    """
    Run the experiments (all, or the keys in ``only``) on ``seeds`` seeds; return results.

    ``jobs > 1`` runs the experiments in that many worker processes (spawned, so a caller
    holding threads, rclpy's for one, is never forked); the results do not depend on it.
    Progress goes to stdout when ``log`` is ``print``, the report's summary to ``log``.
    """
    keys = [e.key for e in EXPERIMENTS]
    unknown = sorted(set(only or ()) - set(keys))
    if unknown:
        raise ValueError(f'unknown experiment(s) {unknown}; known: {keys}')
    if seeds < 1:
        raise ValueError(f'seeds = {seeds} must be >= 1')
    if jobs < 1:
        raise ValueError(f'jobs = {jobs} must be >= 1')
    os.makedirs(out, exist_ok=True)
    t_start = time.perf_counter()
    seed_list = tuple(range(first_seed, first_seed + seeds))
    todo = [(k, out, seed_list, t_start, log is print) for k in keys if not only or k in only]
    if jobs > 1 and len(todo) > 1:
        with multiprocessing.get_context('spawn').Pool(min(jobs, len(todo))) as pool:
            done = pool.map(_job, sorted(todo, key=lambda a: -COST.get(a[0], 1)), chunksize=1)
    else:
        done = [_job(a) for a in todo]
    res: dict = {'seeds': seed_list, 'elapsed': {}, 'figures': {}}
    for key, r, wall, figures in sorted(done, key=lambda d: keys.index(d[0])):
        res[key], res['elapsed'][key] = r, wall
        res['figures'].update(figures)
    res['elapsed']['total'] = time.perf_counter() - t_start
    res['claims'] = paper_report.evaluate(res)
    with open(os.path.join(out, 'report.md'), 'w', encoding='utf-8') as f:
        f.write(paper_report.render(res))
    held = sum(bool(np.all(c.holds)) for c in res['claims'])
    log(f'[{res["elapsed"]["total"]:5.1f} s] {held} of {len(res["claims"])} claims hold on '
        f'every seed; wrote {out}/report.md', flush=True)
    return res


def main(argv: Optional[List[str]] = None) -> int:
    """Parse arguments and run the reproduction."""
    parser = argparse.ArgumentParser(prog='reproduce', description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', default='reproduce_out',
                        help='output folder for report.md, PNGs, YAMLs (default: %(default)s)')
    parser.add_argument('--seeds', type=int, default=DEFAULT_SEEDS,
                        help='number of simulated robots (default: %(default)s)')
    parser.add_argument('--first-seed', type=int, default=0,
                        help='first seed; the run uses first-seed .. first-seed + seeds - 1 '
                             '(default: %(default)s)')
    parser.add_argument('--quick', action='store_true',
                        help=f'reduced run: {QUICK_SEEDS} seeds (overrides --seeds)')
    parser.add_argument('--jobs', type=int, default=DEFAULT_JOBS,
                        help='worker processes for the experiments (default: %(default)s; '
                             'the results do not depend on it)')
    parser.add_argument('--only', default='',
                        help='comma-separated experiments to run (default: all): '
                             + ', '.join(e.key for e in EXPERIMENTS))
    args = parser.parse_args(argv)
    only = [k for k in args.only.split(',') if k] or None
    try:
        res = run(args.out, QUICK_SEEDS if args.quick else args.seeds, args.first_seed, only,
                  jobs=args.jobs)
    except ValueError as exc:
        parser.error(str(exc))
    failed = [c.key for c in res['claims'] if not np.all(c.holds)]
    if failed:
        print(f'claims that do not hold on every seed: {", ".join(failed)}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
