"""
Speed of the simulator and of ``reproduce``, for docs/benchmarks.md (section sim_speed).

* plant alone: plant-seconds per wall second, summed over the batch, of one BatchPlant of B
  trials (1-DOF joint, index finger) advanced in 5 ms chunks with fresh commands (the
  controller period), and of one squse_hand Plant in 2 ms chunks (what plant_sim does);
* closed loop (``protocols.run_batch``, one real ArAcController per trial): the Ar sweep of
  one model variant (19 angles x 3 Ac x 10 seeds = 570 feedforward trials, 10 s), with the
  feedforward trials held while their output cannot change (how reproduce runs them) and,
  the baseline measured in the same run, every trial stepped on every tick; 20 feedback
  trials (10 s);
* ``--reproduce``: one whole ``reproduce`` run on ``--seeds`` seeds with ``--jobs`` worker
  processes (its default), and its time per experiment.

Every row gives wall and CPU seconds of this process and the 1-minute load average after it:
on a shared machine the wall time under load is not the code's, the CPU time is closer.

Run from the repository root: ``.venv/bin/python bench/sim_speed.py [--seconds 3]
[--loop-seconds 10] [--reproduce]``.
"""

import argparse
import os
import tempfile
import time

import benchlib

benchlib.use_checkout()

from agonist_ros.experiments import protocols, reproduce  # noqa: E402, I100
from agonist_ros.sim.plant import BatchPlant, Plant  # noqa: E402
import numpy as np  # noqa: E402


def _timed(fn):
    """Return (result, wall s, cpu s, 1-min load after) of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c, os.getloadavg()[0]


def plant_seconds(config: str, batch: int, seconds: float, chunk: float) -> float:
    """Advance a batch in ``chunk`` s pieces with fresh commands; return the plant-seconds."""
    if batch == 0:
        plant = Plant.from_config(config)
        cmd = np.full(len(plant.actuators), 0.08)
    else:
        plant = BatchPlant.from_config(config, seeds=range(batch))
        cmd = np.full((batch, len(plant.actuators)), 0.08)
    for _ in range(int(round(seconds / chunk))):
        plant.set_commands(cmd)
        plant.advance(chunk)
    return max(batch, 1) * plant.t


def sweep(hold: bool, seconds: float = 10.0):
    """Run the 570-trial Ar sweep of one variant (10 seeds, ``seconds`` of simulated time)."""
    params = protocols.load_config('one_dof')
    cases = protocols.sweep_cases()
    ctrls = [protocols.controller_for(params, mode='feedforward', ac=c['ac'])
             for c in cases for _ in range(10)]
    targets = np.radians([[c['target_deg']] for c in cases for _ in range(10)])
    return protocols.run_batch(params, ctrls, targets, list(range(10)) * len(cases), seconds,
                               record_every=20, hold_feedforward=hold)


def feedback(seconds: float = 10.0):
    """Run 20 feedback steps (-30/-60 deg, Ac 0.15, 10 seeds, ``seconds`` simulated)."""
    return protocols.step_response(targets_deg=(-30.0, -60.0), acs=(0.15,),
                                   modes=('feedback',), seeds=range(10), duration=seconds)


def main(argv=None) -> int:
    """Print the machine and the tables."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--seconds', type=float, default=3.0,
                        help='plant seconds per plant-alone row (default: %(default)s)')
    parser.add_argument('--loop-seconds', type=float, default=10.0,
                        help='simulated seconds of each closed-loop row (default: %(default)s, '
                             'as in reproduce)')
    parser.add_argument('--reproduce', action='store_true',
                        help='also time one whole reproduce run (about a minute when idle)')
    parser.add_argument('--seeds', type=int, default=reproduce.DEFAULT_SEEDS,
                        help='seeds of that run (default: %(default)s)')
    parser.add_argument('--jobs', type=int, default=reproduce.DEFAULT_JOBS,
                        help='worker processes of that run (default: %(default)s)')
    args = parser.parse_args(argv)
    print('\n'.join(benchlib.machine()) + '\n')
    print('| plant alone | trials | plant-s per wall-s | plant-s per cpu-s | load |')
    print('|---|---:|---:|---:|---:|')
    for config, chunk, batches in (('one_dof', 0.005, (1, 20, 100, 600)),
                                   ('index_finger', 0.005, (1, 20, 160)),
                                   ('squse_hand', 0.002, (0,))):
        for b in batches:
            done, wall, cpu, load = _timed(
                lambda: plant_seconds(config, b, args.seconds, chunk))
            name = f'{config}, one Plant, 2 ms chunks' if b == 0 else f'{config}, BatchPlant'
            print(f'| {name} | {max(b, 1)} | {done / wall:.0f} | {done / cpu:.0f} | '
                  f'{load:.1f} |')
    print('\n| closed loop (real controllers) | trials | wall s | cpu s | load |')
    print('|---|---:|---:|---:|---:|')
    loop = args.loop_seconds
    for name, fn, n in (('Ar sweep, feedforward held (reproduce)', lambda: sweep(True, loop),
                         570),
                        ('Ar sweep, every trial stepped (baseline)',
                         lambda: sweep(False, loop), 570),
                        ('PID steps, feedback', lambda: feedback(loop), 20)):
        _, wall, cpu, load = _timed(fn)
        print(f'| {name} | {n} | {wall:.1f} | {cpu:.1f} | {load:.1f} |')
    if args.reproduce:
        with tempfile.TemporaryDirectory() as out:
            res, wall, _, load = _timed(lambda: reproduce.run(
                out, args.seeds, log=lambda *a, **k: None, jobs=args.jobs))
        parts = ', '.join(f'{k} {v:.1f}' for k, v in res['elapsed'].items() if k != 'total')
        print(f'\nreproduce --seeds {args.seeds} --jobs {args.jobs}: wall {wall:.1f} s, load '
              f'{load:.1f} after; per experiment (wall s, in its worker): {parts}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
