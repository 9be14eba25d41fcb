"""
Real-time factor of the simulator (agonist_ros.sim.plant), for docs/benchmarks.md.

* 1-DOF: B trials in one BatchPlant (batch dimension), plant-seconds per wall second summed
  over the batch, advanced in 5 ms chunks (the controller period) with new commands each chunk.
* full hand (squse_hand, 17 joints, 25 muscles): one Plant advanced in 2 ms chunks (what the
  plant_sim node's timer does), real-time factor.

Run from the repository root: ``.venv/bin/python bench/sim_speed.py [--seconds 5]``.
"""

import argparse
import time

import benchlib
import numpy as np


def one_dof(batch: int, seconds: float) -> float:
    """Return simulated plant-seconds per wall second for a batch of 1-DOF trials."""
    from agonist_ros.sim.plant import BatchPlant
    plant = BatchPlant.from_config('one_dof', seeds=range(batch))
    cmd = np.tile([0.1, 0.05], (batch, 1))
    t0 = time.perf_counter()
    for _ in range(int(seconds / 0.005)):
        plant.set_commands(cmd)
        plant.advance(0.005)
    return batch * plant.t / (time.perf_counter() - t0)


def hand(seconds: float) -> float:
    """Return the real-time factor of one full hand advanced in 2 ms chunks."""
    from agonist_ros.sim.plant import Plant
    plant = Plant.from_config('squse_hand')
    cmd = np.full(len(plant.actuators), 0.08)
    t0 = time.perf_counter()
    for _ in range(int(seconds / 0.002)):
        plant.set_commands(cmd)
        plant.advance(0.002)
    return plant.t / (time.perf_counter() - t0)


def main(argv=None) -> int:
    """Print the benchmark table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--seconds', type=float, default=5.0, help='plant seconds per case')
    args = parser.parse_args(argv)
    benchlib.use_checkout()
    print('\n'.join(benchlib.machine()))
    print(f'- {args.seconds:g} plant-s per case\n')
    print('| case | plant-s per wall-s |')
    print('|---|---|')
    for batch in (1, 20, 100):
        print(f'| 1-DOF, batch of {batch} | {one_dof(batch, args.seconds):.0f} |')
    print(f'| squse_hand (17 DOF), one plant, 2 ms chunks | {hand(args.seconds):.1f} |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
