"""
Step-response runs of a live trial: metrics table and target/measured plot (no rclpy).

``trial_runner`` collects one :class:`Run` per (mode, target) step; this module turns them
into the table it prints and the PNG it saves. Metrics are those of
:func:`agonist_ros.experiments.analysis.step_metrics`.
"""

from dataclasses import dataclass, field
import json
import math
import pathlib
from typing import List, Optional, Sequence

from agonist_ros.experiments.analysis import step_metrics
from agonist_ros.experiments.bags import read_bag, read_custom_data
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
    t0_ns: int = 0          # step time on the recording clock (bag timestamps)
    t1_ns: int = 0          # end of the recorded window

    def describe(self) -> dict:
        """Return what a bag stores of the run to find it again (no samples)."""
        return {'mode': self.mode, 'joint': self.joint, 'ac': self.ac, 'target': self.target,
                'start': self.start, 't0_ns': self.t0_ns, 't1_ns': self.t1_ns}

    def metrics(self):
        """Return steady-state error, rise time, overshoot and settling time of the run."""
        if len(self.t) < 2:
            raise ValueError(f'run {self.mode} {math.degrees(self.target):.0f} deg has '
                             f'{len(self.t)} samples: no /joint_states during the step')
        return step_metrics(self.t, self.measured, self.target, start=self.start)


RUNS_KEY = 'agonist_ros.runs'


def runs_from_bag(path, joint: Optional[str] = None, truth: bool = False) -> List[Run]:
    """
    Rebuild the step runs of a trial bag (ours or ``ros2 bag record``'s).

    Bags written by ``trial_runner`` name their runs in ``custom_data`` (mode, joint, Ac,
    target, window). Other bags are cut at every ``/joint_targets`` message that names the
    joint: each target starts a run that lasts until the next one (mode ``unknown``, Ac NaN).
    Angles come from ``/joint_states`` (or ``/plant_sim/ground_truth`` with ``truth``).
    """
    topic = '/plant_sim/ground_truth' if truth else '/joint_states'
    data = read_bag(path, [topic, '/joint_targets'])
    samples = [(t, dict(zip(m.name, m.position))) for t, m in data.get(topic, [])]
    if not samples:
        raise ValueError(f'{path}: no messages on {topic}')
    custom = read_custom_data(path)
    if RUNS_KEY in custom:
        runs = [Run(**d) for d in json.loads(custom[RUNS_KEY])
                if joint is None or d['joint'] == joint]
    else:
        if joint is None:
            joint = next(iter(samples[0][1]))
        steps = [(t, dict(zip(m.name, m.position))[joint]) for t, m in
                 data.get('/joint_targets', []) if joint in m.name]
        if not steps:
            raise ValueError(f'{path}: no /joint_targets for joint {joint!r}')
        ends = [t for t, _ in steps[1:]] + [samples[-1][0]]
        runs = []
        for (t0, target), t1 in zip(steps, ends):
            before = [s[joint] for t, s in samples if t <= t0 and joint in s]
            after = [s[joint] for t, s in samples if t0 < t <= t1 and joint in s]
            start = before[-1] if before else (after[0] if after else float('nan'))
            runs.append(Run('unknown', joint, float('nan'), target, start, t0_ns=t0,
                            t1_ns=t1))
    for r in runs:
        window = [(t, s[r.joint]) for t, s in samples if r.t0_ns <= t <= r.t1_ns
                  and r.joint in s]
        r.t = [(t - r.t0_ns) * 1e-9 for t, _ in window]
        r.measured = [a for _, a in window]
    return [r for r in runs if len(r.t) >= 2 and math.isfinite(r.start)]


def table(runs: Sequence[Run]) -> str:
    """Return a markdown table of the runs' metrics (degrees and seconds)."""
    lines = ['| mode | joint | Ac MPa | target deg | final deg | '
             'steady-state error (target - final) deg | '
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
            ac = f' (Ac {r.ac:.2f} MPa)' if math.isfinite(r.ac) else ''
            ax.plot(r.t, np.degrees(r.measured), styles.get(r.mode, '-'), label=r.mode + ac)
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
