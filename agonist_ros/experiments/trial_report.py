"""
Step-response runs of a live trial: metrics table and target/measured plot (no rclpy).

``trial_runner`` collects one :class:`Run` per (mode, target) step; this module turns them
into the table it prints and the PNG it saves. Metrics are those of
:func:`agonist_ros.experiments.analysis.step_metrics`.
"""

from dataclasses import dataclass, field
import math
import pathlib
from typing import List, Sequence

from agonist_ros.experiments.analysis import step_metrics
import numpy as np


@dataclass
class Run:
    """One step of one joint: target (rad) from ``start`` (rad), samples relative to the step."""

    mode: str
    joint: str
    ac: float
    target: float
    start: float
    t: List[float] = field(default_factory=list)
    measured: List[float] = field(default_factory=list)

    def metrics(self):
        """Return steady-state error, rise time, overshoot and settling time of the run."""
        if len(self.t) < 2:
            raise ValueError(f'run {self.mode} {math.degrees(self.target):.0f} deg has '
                             f'{len(self.t)} samples: no /joint_states during the step')
        return step_metrics(self.t, self.measured, self.target, start=self.start)


def table(runs: Sequence[Run]) -> str:
    """Return a markdown table of the runs' metrics (degrees and seconds)."""
    lines = ['| mode | joint | Ac MPa | target deg | final deg | steady-state error deg | '
             'rise time s | overshoot % | settling (2 deg) s |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in runs:
        m = r.metrics()
        lines.append(
            f'| {r.mode} | {r.joint} | {r.ac:.2f} | {math.degrees(r.target):.0f} | '
            f'{math.degrees(m["final"]):.1f} | {math.degrees(m["steady_error"]):+.2f} | '
            f'{_num(m["rise_time"], 2)} | {m["overshoot_pct"]:.1f} | '
            f'{_num(m["settling_time"], 2)} |')
    return '\n'.join(lines)


def _num(v: float, digits: int) -> str:
    return f'{v:.{digits}f}' if math.isfinite(v) else 'n/a'


def plot(runs: Sequence[Run], path: pathlib.Path, title: str) -> pathlib.Path:
    """Save target and measured angle vs time of every run into one PNG."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    targets = sorted({r.target for r in runs}, reverse=True)
    fig, axes = plt.subplots(1, len(targets), figsize=(5.5 * len(targets), 4.2), squeeze=False)
    styles = {'feedforward': '-', 'feedback': '--', 'feedforward_feedback': ':'}
    for ax, target in zip(axes[0], targets):
        for r in (r for r in runs if r.target == target):
            ax.plot(r.t, np.degrees(r.measured), styles.get(r.mode, '-'),
                    label=f'{r.mode} (Ac {r.ac:.2f} MPa)')
        ax.axhline(math.degrees(target), color='k', lw=0.8, label='target')
        ax.set_title(f'step to {math.degrees(target):.0f} deg')
        ax.set_xlabel('time since step [s]')
        ax.set_ylabel('joint angle [deg]')
        ax.grid(alpha=0.3)
        ax.legend(loc='best', fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
