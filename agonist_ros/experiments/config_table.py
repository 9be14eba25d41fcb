"""
Print, for each shipped config, targets, Ar, Ac and the resulting pressures per actuator.

``python -m agonist_ros.experiments.config_table [config ...]`` — what ``make demo`` shows
first: the feedforward solve of the paper (eq. 5, eq. 3-4 and eq. 8-17) for the example
targets of each config, after every activation delay has elapsed.
"""

import argparse
import math
import sys
from typing import List, Optional

from agonist_ros.core.controller import ArAcController
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import CONFIG_NAMES, config_path, load_parameters
import numpy as np


def _example_targets(model: HandModel) -> np.ndarray:
    """Return the config's targets, or the middle of each range where none is given."""
    return np.array([s.target if s.target is not None else 0.5 * (s.theta_min + s.theta_max)
                     for s in model.specs])


def table(name: str) -> str:
    """Return the readable table of one config."""
    model = HandModel.from_parameters(load_parameters(config_path(name)))
    ctl = ArAcController(model)
    targets = _example_targets(model)
    ctl.step(0.0, targets)
    r = ctl.step(max(s.delay for s in model.specs) + 1e-3, targets)
    lines = [f'## {name}: {len(model.joints)} joints, {len(model.actuators)} actuators, '
             f'p_max {model.p_max:.3f} MPa', '',
             f'{"joint":<14} {"target":>8} {"range deg":>14} {"Ar":>6} {"Ac MPa":>7} '
             f'{"flexor":<14} {"Pf MPa":>7} {"extensor":<14} {"Pe MPa":>7}  notes']
    for k, s in enumerate(model.specs):
        g = model.group_of(k)
        fi = model.actuator_index(s.flexor)
        notes = []
        if k == g.master_joint:
            notes.append('master Ac' if len(g.joints) > 1 else '')
        else:
            notes.append('Ac by eq. 14-15')
        if s.delay > 0:
            notes.append(f'delay {s.delay:g} s')
        if r.joint_saturated[k]:
            notes.append('SATURATED')
        lines.append(
            f'{s.name:<14} {math.degrees(r.target[k]):>7.1f}d '
            f'{math.degrees(s.theta_min):>6.0f}..{math.degrees(s.theta_max):<6.0f} '
            f'{r.ar[k]:>6.3f} {r.ac[k]:>7.4f} {s.flexor:<14} {r.pressures[fi]:>7.4f} '
            f'{s.extensor:<14} {r.pressures[g.extensor]:>7.4f}  '
            + ', '.join(n for n in notes if n))
    lines.append('')
    lines.append('/pressure_commands order:')
    cells = [f'{a}={p:.4f}' for a, p in zip(model.actuators, r.pressures)]
    lines.extend('  ' + ', '.join(cells[i:i + 6]) for i in range(0, len(cells), 6))
    return '\n'.join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    """Print the tables; return the exit status."""
    parser = argparse.ArgumentParser(
        description='Print target angles, Ar, Ac and the resulting pressures per actuator '
                    'for each config (the feedforward solve of eq. 3-5 and 8-17).')
    parser.add_argument('configs', nargs='*', default=list(CONFIG_NAMES),
                        help=f'config names ({", ".join(CONFIG_NAMES)}) or YAML paths; '
                             'default: all shipped configs')
    args = parser.parse_args(argv)
    for name in args.configs:
        try:
            print(table(name))
        except (OSError, ValueError) as exc:
            print(f'{name}: {exc}', file=sys.stderr)
            return 2
        print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
