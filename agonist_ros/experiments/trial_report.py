"""
Runs of a live trial or of any recorded bag: segmentation, metrics tables, plots (no rclpy).

``trial_runner`` collects one :class:`Run` per (mode, target) step or tracking protocol and
names them in its bag's metadata; :func:`runs_from_bag` rebuilds them from that, or, for a
bag some other recorder wrote (``ros2 bag record``), from the recorded topics alone:

* the runs are cut where the joint's target *changes* (:func:`segment_targets`): a target
  published again unchanged continues its run; a change followed by at least ``min_hold``
  s of the same target is a ``step`` (or a ``hold`` when it moved the target by less than
  ``min_step``, or, right after a stream, by no more than ``min_step`` plus the stream's
  largest change between two messages); changes that come faster than that (a stream, a
  ramp, a sinusoid) form one ``track`` run, measured with tracking metrics (RMS error, lag);
* mode, Ac and gains come from what the bag holds: ``/parameter_events`` of the controller
  (the value in force when the run starts, if the bag saw it set), then
  ``/ar_ac_controller/state`` (Ac per joint; feedforward is recognised by ``u = target``).
  What the bag cannot tell is reported as unknown, with the reason (:meth:`Run.unknown`).

Metrics are those of :mod:`agonist_ros.experiments.analysis`.
"""

from dataclasses import dataclass, field
import json
import math
import pathlib
from typing import Dict, List, Optional, Sequence, Tuple

from agonist_ros.experiments.analysis import step_metrics, tracking_metrics
from agonist_ros.experiments.bags import read_bag, read_custom_data
import numpy as np

RUNS_KEY = 'agonist_ros.runs'
CONTROLLER = '/ar_ac_controller'
STATE_TOPIC = '/ar_ac_controller/state'
#: rad: a target change smaller than this does not make a step (default of segment_targets).
MIN_STEP = math.radians(0.5)
#: s: a target held at least this long is a step or hold; faster changes are a stream.
MIN_HOLD = 0.5
#: Step metrics are shown for these kinds; tracking metrics for ``track``.
STEP_KINDS = ('step', 'hold')


@dataclass
class Run:
    """
    One run of one joint: samples relative to its start ``t0_ns``.

    ``kind``: ``step`` (target ``target`` from ``start``), ``hold`` (target changed by less
    than a step) or ``track`` (a time-varying target, ``target_t`` / ``targets``; ``target``
    is its last value). ``sources`` names where mode, Ac and gains came from, or why they
    are unknown (``unknown: <reason>``).
    """

    mode: str
    joint: str
    ac: float
    target: float
    start: float
    t: List[float] = field(default_factory=list)
    measured: List[float] = field(default_factory=list)
    t0_ns: int = 0          # run start on the recording clock (bag timestamps)
    t1_ns: int = 0          # end of the recorded window
    kind: str = 'step'
    gains: Optional[List[float]] = None     # p, i, d
    sources: Dict[str, str] = field(default_factory=dict)
    target_t: List[float] = field(default_factory=list)
    targets: List[float] = field(default_factory=list)
    note: str = ''          # the protocol's condition, e.g. 'MP delay 0.5 s'

    def describe(self) -> dict:
        """Return what a bag stores of the run to find it again (no samples)."""
        out = {'mode': self.mode, 'joint': self.joint, 'ac': self.ac, 'target': self.target,
               'start': self.start, 't0_ns': self.t0_ns, 't1_ns': self.t1_ns,
               'kind': self.kind, 'gains': self.gains, 'sources': self.sources,
               'note': self.note}
        return out

    def label(self) -> str:
        """Return a short name of the run for progress lines and errors."""
        if self.kind == 'track':
            return f'{self.mode} tracking of {self.joint}'
        return f'{self.mode} {self.joint} {math.degrees(self.target):.0f} deg'

    def target_at(self, t: Sequence[float]) -> np.ndarray:
        """Return the target in force at the sample times ``t`` (zero-order hold)."""
        t = np.asarray(t, dtype=float)
        if not self.target_t:
            return np.full(t.shape, self.target)
        idx = np.searchsorted(np.asarray(self.target_t), t, side='right') - 1
        values = np.asarray(self.targets, dtype=float)
        return np.where(idx >= 0, values[np.clip(idx, 0, None)], self.start)

    def metrics(self) -> Dict[str, float]:
        """Return the step metrics of a step or hold, the tracking metrics of a track."""
        if len(self.t) < 3:
            raise ValueError(f'run {self.label()} has {len(self.t)} samples: no angles '
                             f'during the run')
        if self.kind == 'track':
            return tracking_metrics(self.t, self.target_at(self.t), self.measured)
        return step_metrics(self.t, self.measured, self.target, start=self.start)

    def unknown(self) -> Dict[str, str]:
        """Return ``{field: reason}`` of what the recording could not tell about the run."""
        return {k: v[len('unknown: '):] for k, v in self.sources.items()
                if v.startswith('unknown: ')}


# -- segmentation (pure) -------------------------------------------------------------------
def segment_targets(times: Sequence[float], values: Sequence[float], end: float,
                    min_hold: float = MIN_HOLD, tol: float = 1e-9
                    ) -> List[Tuple[str, int, int]]:
    """
    Cut a joint's target messages into runs; return ``(kind, first, last)`` index ranges.

    ``times`` (s, increasing) and ``values`` (rad) are the joint's target messages, ``end``
    the end of the recording. Messages repeating the previous value (within ``tol``) belong
    to the run of that value. A value held for ``min_hold`` s or more (until the next change
    or ``end``) is a ``hold`` run of its own; consecutive values held shorter form one
    ``track`` run. ``first`` is the index of the message that starts the run, ``last`` of the
    last message in it. :func:`classify` decides which holds are steps.
    """
    changes = [k for k in range(len(values))
               if k == 0 or abs(values[k] - values[k - 1]) > tol]
    ends = [times[c] for c in changes[1:]] + [end]
    runs: List[Tuple[str, int, int]] = []
    for n, (c, t_end) in enumerate(zip(changes, ends)):
        last = (changes[n + 1] - 1) if n + 1 < len(changes) else len(values) - 1
        if t_end - times[c] >= min_hold:
            runs.append(('hold', c, last))
        elif runs and runs[-1][0] == 'track':
            runs[-1] = ('track', runs[-1][1], last)
        else:
            runs.append(('track', c, last))
    return runs


def classify(kind: str, previous: float, target: float, min_step: float = MIN_STEP) -> str:
    """Return ``step`` for a hold that moved the target by ``min_step`` or more, else kind."""
    if kind == 'hold' and math.isfinite(previous) and abs(target - previous) >= min_step:
        return 'step'
    return kind


# -- what a bag tells about the controller ---------------------------------------------------
def _param_value(value) -> object:
    """Return the Python value of an rcl_interfaces/ParameterValue (None if unset)."""
    attr = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
            6: 'bool_array_value', 7: 'integer_array_value', 8: 'double_array_value',
            9: 'string_array_value'}.get(int(value.type))
    if attr is None:
        return None
    v = getattr(value, attr)
    return list(v) if attr.endswith('array_value') else v


def parameter_timeline(events, node: str = CONTROLLER) -> Dict[str, List[Tuple[int, object]]]:
    """Return ``{name: [(t_ns, value), ...]}`` of one node's /parameter_events."""
    out: Dict[str, List[Tuple[int, object]]] = {}
    for t_ns, ev in events:
        if ev.node != node:
            continue
        for p in list(ev.new_parameters) + list(ev.changed_parameters):
            out.setdefault(p.name, []).append((t_ns, _param_value(p.value)))
    return out


def _value_at(timeline, name: str, t_ns: int):
    """Return (value, found) of ``name`` in force at ``t_ns``."""
    found = [v for t, v in timeline.get(name, []) if t <= t_ns]
    return (found[-1], True) if found else (None, False)


class StateRows:
    """``/ar_ac_controller/state`` of one joint: time (ns) and the named columns."""

    def __init__(self, messages, row: int):
        self.t = []
        self.cols: Dict[str, List[float]] = {}
        for t_ns, msg in messages:
            dims = msg.layout.dim
            if len(dims) < 2:
                continue
            names = dims[1].label.split(',')
            n, f = int(dims[0].size), int(dims[1].size)
            data = np.asarray(msg.data, dtype=float)
            if row >= n or data.size < n * f:
                continue
            values = data[row * f:(row + 1) * f]
            self.t.append(t_ns)
            for name, v in zip(names, values):
                self.cols.setdefault(name, []).append(float(v))

    def window(self, t0: int, t1: int, name: str) -> np.ndarray:
        """Return the column ``name`` of the rows in ``[t0, t1]``."""
        t = np.asarray(self.t)
        keep = (t >= t0) & (t <= t1)
        return np.asarray(self.cols.get(name, []), dtype=float)[keep] if t.size else \
            np.zeros(0)


def describe_controller(run: Run, timeline, state: Optional[StateRows]) -> None:
    """Fill ``run.mode``, ``ac``, ``gains`` and ``sources`` from what the bag recorded."""
    j = run.joint
    mode, found = _value_at(timeline, 'mode', run.t0_ns)
    rows = None if state is None else state
    u = tgt = np.zeros(0)
    if rows is not None:
        u, tgt = (rows.window(run.t0_ns, run.t1_ns, k) for k in ('u', 'target'))
    if found:
        run.mode, run.sources['mode'] = str(mode), '/parameter_events'
    elif u.size and np.all(np.isfinite(u)) and np.allclose(u, tgt, rtol=0.0, atol=1e-12):
        run.mode, run.sources['mode'] = 'feedforward', '~/state (u = target)'
    elif u.size:
        run.mode = 'PID'
        run.sources['mode'] = ('~/state (u != target: feedback or feedforward_feedback; '
                               'which one is not in the bag)')
    else:
        run.mode = 'unknown'
        run.sources['mode'] = ('unknown: no /parameter_events setting mode before the run '
                               f'and no {STATE_TOPIC} during it')
    ac = np.zeros(0) if rows is None else rows.window(run.t0_ns, run.t1_ns, 'ac')
    ac = ac[np.isfinite(ac)]
    value, found = _value_at(timeline, f'joint.{j}.ac', run.t0_ns)
    if ac.size:
        run.ac, run.sources['ac'] = float(np.median(ac)), '~/state'
    elif found:
        run.ac, run.sources['ac'] = float(value), '/parameter_events'
    else:
        run.ac = float('nan')
        run.sources['ac'] = f'unknown: no {STATE_TOPIC} during the run and no Ac set before it'
    gains = [_value_at(timeline, f'gains.{j}.{k}', run.t0_ns) for k in 'pid']
    if all(found for _, found in gains):
        run.gains = [float(v) for v, _ in gains]
        run.sources['gains'] = '/parameter_events'
    else:
        run.gains = None
        run.sources['gains'] = ('unknown: the bag holds no /parameter_events that set '
                                f'gains.{j}.p/i/d before the run (record from the '
                                "controller's start, or set them while recording)")


# -- bags -> runs ----------------------------------------------------------------------------
def _joint_row(joint: str, timeline, samples) -> Tuple[int, str]:
    joints, found = _value_at(timeline, 'joints', 2 ** 62)
    if found and joint in joints:
        return list(joints).index(joint), '/parameter_events'
    names = list(samples[0][1]) if samples else []
    return (names.index(joint) if joint in names else 0), 'the order of /joint_states'


def runs_from_bag(path, joint: Optional[str] = None, truth: bool = False,
                  min_hold: float = MIN_HOLD, min_step: float = MIN_STEP) -> List[Run]:
    """
    Rebuild the runs of a trial bag (``trial_runner``'s or any other recorder's).

    Bags written by ``trial_runner`` name their runs in ``custom_data`` (kind, mode, joint,
    Ac, gains, target, window). Other bags are segmented by target change (module
    docstring). Angles come from ``/joint_states`` (or ``/plant_sim/ground_truth`` with
    ``truth``). Runs with fewer than 3 samples are left out.
    """
    topic = '/plant_sim/ground_truth' if truth else '/joint_states'
    data = read_bag(path, [topic, '/joint_targets', STATE_TOPIC, '/parameter_events'])
    samples = [(t, dict(zip(m.name, m.position))) for t, m in data.get(topic, [])]
    if not samples:
        raise ValueError(f'{path}: no messages on {topic}')
    custom = read_custom_data(path)
    targets = [(t, dict(zip(m.name, m.position))) for t, m in data.get('/joint_targets', [])]
    if RUNS_KEY in custom:
        runs = [Run(**d) for d in json.loads(custom[RUNS_KEY])
                if joint is None or d['joint'] == joint]
    else:
        if joint is None:
            joint = next((n for _, tg in targets for n in tg), next(iter(samples[0][1])))
        runs = _segment(path, joint, samples, targets, data, min_hold, min_step)
    for r in runs:
        window = [(t, s[r.joint]) for t, s in samples if r.t0_ns <= t <= r.t1_ns
                  and r.joint in s]
        r.t = [(t - r.t0_ns) * 1e-9 for t, _ in window]
        r.measured = [a for _, a in window]
        if not r.target_t:
            steps = [(t, tg[r.joint]) for t, tg in targets
                     if r.t0_ns <= t <= r.t1_ns and r.joint in tg]
            if r.kind == 'track' and steps:
                r.target_t = [(t - r.t0_ns) * 1e-9 for t, _ in steps]
                r.targets = [v for _, v in steps]
    return [r for r in runs if len(r.t) >= 3 and math.isfinite(r.start)]


def _segment(path, joint, samples, targets, data, min_hold, min_step) -> List[Run]:
    steps = [(t, tg[joint]) for t, tg in targets if joint in tg]
    if not steps:
        raise ValueError(f'{path}: no /joint_targets for joint {joint!r}')
    times = [t * 1e-9 for t, _ in steps]
    values = [v for _, v in steps]
    end_ns = samples[-1][0]
    timeline = parameter_timeline(m for m in data.get('/parameter_events', []))
    row, _ = _joint_row(joint, timeline, samples)
    state = StateRows(data[STATE_TOPIC], row) if data.get(STATE_TOPIC) else None
    cuts = segment_targets(times, values, end_ns * 1e-9, min_hold)
    runs = []
    for n, (kind, first, last) in enumerate(cuts):
        t0 = steps[first][0]
        t1 = steps[cuts[n + 1][1]][0] if n + 1 < len(cuts) else end_ns
        before = [s[joint] for t, s in samples if t <= t0 and joint in s]
        after = [s[joint] for t, s in samples if t0 < t <= t1 and joint in s]
        start = before[-1] if before else (after[0] if after else float('nan'))
        previous = values[first - 1] if first > 0 else start
        step = min_step
        if n > 0 and cuts[n - 1][0] == 'track':   # a stream's end: its own steps continue it
            a, b = cuts[n - 1][1], cuts[n - 1][2]
            step += max((abs(values[k + 1] - values[k]) for k in range(a, b)), default=0.0)
        run = Run('unknown', joint, float('nan'), values[last], start, t0_ns=t0, t1_ns=t1,
                  kind=classify(kind, previous, values[first], step))
        describe_controller(run, timeline, state)
        runs.append(run)
    return runs


# -- tables and plots --------------------------------------------------------------------------
def _num(v: float, digits: int, signed: bool = False) -> str:
    if not math.isfinite(v):
        return 'n/a'
    return f'{v:+.{digits}f}' if signed else f'{v:.{digits}f}'


def _mode(r: Run) -> str:
    return f'{r.mode} ({r.note})' if r.note else r.mode


def _gains(r: Run) -> str:
    return 'unknown' if r.gains is None else '/'.join(f'{g:g}' for g in r.gains)


def table(runs: Sequence[Run]) -> str:
    """Return markdown tables of the runs' metrics (degrees and seconds), steps then tracking."""
    out = []
    steps = [r for r in runs if r.kind in STEP_KINDS]
    tracks = [r for r in runs if r.kind == 'track']
    if steps:
        lines = ['| run | kind | mode | joint | Ac MPa | gains p/i/d | target deg | final deg | '
                 'steady-state error (target - final) deg | rise time s | overshoot % | '
                 'settling (2 deg) s |', '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for r in steps:
            m = r.metrics()
            step = r.kind == 'step'
            lines.append(
                f'| {runs.index(r) + 1} | {r.kind} | {_mode(r)} | {r.joint} | {_num(r.ac, 2)} | '
                f'{_gains(r)} | {math.degrees(r.target):.0f} | '
                f'{math.degrees(m["final"]):.1f} | {math.degrees(m["steady_error"]):+.2f} | '
                f'{_num(m["rise_time"], 2) if step else "-"} | '
                f'{_num(m["overshoot_pct"], 1) if step else "-"} | '
                f'{_num(m["settling_time"], 2) if step else "-"} |')
        out.append('\n'.join(lines))
    if tracks:
        lines = ['| run | mode | joint | Ac MPa | gains p/i/d | target range deg | duration s | '
                 'RMS error deg | max error deg | mean error (target - angle) deg | lag s | '
                 'RMS error after the lag deg |',
                 '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for r in tracks:
            m = r.metrics()
            tg = np.degrees(r.target_at(r.t))
            lines.append(
                f'| {runs.index(r) + 1} | {_mode(r)} | {r.joint} | {_num(r.ac, 2)} | '
                f'{_gains(r)} | '
                f'{tg.min():.0f} .. {tg.max():.0f} | {r.t[-1]:.1f} | '
                f'{math.degrees(m["rms_error"]):.2f} | {math.degrees(m["max_error"]):.2f} | '
                f'{math.degrees(m["mean_error"]):+.2f} | {m["lag"]:.3f} | '
                f'{math.degrees(m["rms_error_lag"]):.2f} |')
        out.append('\n'.join(lines))
    notes = provenance(runs)
    if notes:
        out.append(notes)
    return '\n\n'.join(out)


def provenance(runs: Sequence[Run]) -> str:
    """Return where mode, Ac and gains came from, and what the bag could not tell."""
    known: Dict[Tuple[str, str], List[int]] = {}
    unknown: Dict[Tuple[str, str], List[int]] = {}
    for k, r in enumerate(runs, 1):
        for what, source in r.sources.items():
            if source.startswith('unknown: '):
                unknown.setdefault((what, source[len('unknown: '):]), []).append(k)
            else:
                known.setdefault((what, source), []).append(k)
    lines = [f'* {what} from {source} (runs {_ranges(ks)})'
             for (what, source), ks in known.items()]
    lines += [f'* **not known**: {what} of runs {_ranges(ks)}: {why}'
              for (what, why), ks in unknown.items()]
    return '\n'.join(lines)


def _ranges(ks: Sequence[int]) -> str:
    parts, start = [], None
    for i, k in enumerate(ks):
        if start is None:
            start = k
        if i + 1 == len(ks) or ks[i + 1] != k + 1:
            parts.append(f'{start}' if start == k else f'{start}-{k}')
            start = None
    return ', '.join(parts)


def plot(runs: Sequence[Run], path: pathlib.Path, title: str) -> pathlib.Path:
    """Save target and measured angle vs time: one panel per step target and per track run."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    steps = [r for r in runs if r.kind in STEP_KINDS]
    targets = sorted({round(r.target, 9) for r in steps}, reverse=True)
    tracks = [r for r in runs if r.kind == 'track']
    panels = len(targets) + len(tracks)
    fig, axes = plt.subplots(1, max(1, panels), figsize=(5.5 * max(1, panels), 4.2),
                             squeeze=False)
    styles = {'feedforward': '-', 'feedback': '--', 'feedforward_feedback': ':'}
    for ax, target in zip(axes[0], targets):
        for r in (r for r in steps if round(r.target, 9) == target):
            ac = f' (Ac {r.ac:.2f} MPa)' if math.isfinite(r.ac) else ''
            ax.plot(r.t, np.degrees(r.measured), styles.get(r.mode, '-'),
                    label=f'{r.mode}{ac}, {r.joint}')
        ax.axhline(math.degrees(target), color='k', lw=0.8, label='target')
        ax.set_title(f'step to {math.degrees(target):.0f} deg')
    for ax, r in zip(axes[0][len(targets):], tracks):
        ax.plot(r.t, np.degrees(r.target_at(r.t)), 'k-', lw=0.8, label='target')
        ax.plot(r.t, np.degrees(r.measured), styles.get(r.mode, '-'),
                label=f'{r.mode}, {r.joint}')
        ax.set_title(f'tracking, run {runs.index(r) + 1}')
    for ax in axes[0]:
        ax.set_xlabel('time since the run started [s]')
        ax.set_ylabel('joint angle [deg]')
        ax.grid(alpha=0.3)
        ax.legend(loc='best', fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_joints(runs: Sequence[Run], path: pathlib.Path, title: str) -> pathlib.Path:
    """Save one panel per joint: every run's angle vs time and the joint's target."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    joints = list(dict.fromkeys(r.joint for r in runs))
    fig, axes = plt.subplots(1, len(joints), figsize=(5.0 * len(joints), 4.0), squeeze=False)
    for ax, joint in zip(axes[0], joints):
        for r in (r for r in runs if r.joint == joint):
            ax.plot(r.t, np.degrees(r.measured), label=_mode(r))
        target = next(r.target for r in runs if r.joint == joint)
        ax.axhline(math.degrees(target), color='k', lw=0.8, ls='--', label='target')
        ax.set_title(f'{joint}: {math.degrees(target):.0f} deg')
        ax.set_xlabel('time since the step [s]')
        ax.set_ylabel(f'{joint} angle [deg]')
        ax.grid(alpha=0.3)
        ax.legend(loc='best', fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
