#!/usr/bin/env python3
"""
Time one ``ArAcController.step`` per config and mode (median and p99 in microseconds).

Run from the repository root::

    .venv/bin/python bench/core_step.py [--steps 20000] [--warmup 2000] [--markdown]

Cases: ``one_dof`` and ``squse_hand`` in each mode (``feedforward``, ``feedback``,
``feedforward_feedback``), on a smooth target trajectory at 200 Hz with fresh, noisy
measurements.  Each case gets its own controller, is warmed up, then timed with
``time.perf_counter_ns`` around the ``step`` call alone (inputs are built beforehand); the
cases are interleaved in rounds so a burst of load on the machine hits all of them alike.

Baseline, measured in the same run: the same controller with its ``PidBank`` replaced by a
loop of one scalar ``Pid.update`` per joint (``test/pid_reference.py``, the plain reference
the bank is tested against, bit for bit), so the difference between the two rows is the PID
part alone and everything else is identical.  Two PID-only rows (the bank's ``update``
against that loop, 17 channels) and a numpy floor (one ``np.add`` on 17 floats: the cost of
any numpy call here) help to read the numbers on another machine.  The garbage collector is
left as the process has it (enabled, like a node) unless ``--no-gc``; the collections during
the timed steps are reported.
"""

import argparse
import datetime
import gc
import math
import os
import platform
import subprocess
import sys
import time
import types

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = ('one_dof', 'squse_hand')
GOAL_US = 50.0          # issue 2: squse_hand step <= 50 us median in CPython
DT = 0.005              # 200 Hz control cycle


def _core():
    """Import the core from this checkout and the scalar reference PID from its test/."""
    for path in (os.path.join(ROOT, 'test'), ROOT):
        if path not in sys.path:
            sys.path.insert(0, path)
    from agonist_ros.core import controller, hand, params, pid
    import pid_reference
    return controller, hand, params, pid, pid_reference


class ScalarPidLoop:
    """The baseline PID: one scalar reference ``Pid`` per joint, in a loop."""

    def __init__(self, reference, gains):
        """Create one reference ``Pid`` per channel."""
        self._pids = [reference.Pid(g) for g in gains]

    def __len__(self):
        """Return the number of channels."""
        return len(self._pids)

    def reset(self, keep_integral=False):
        """Reset every ``Pid``."""
        for p in self._pids:
            p.reset(keep_integral=keep_integral)

    def update(self, setpoints, measurements, dt, u_ff=None):
        """Return the outputs as an array, one ``Pid.update`` per channel."""
        if u_ff is None:
            u_ff = np.zeros(len(self._pids))
        return np.array([p.update(sp, m, dt, ff) for p, sp, m, ff in
                         zip(self._pids, setpoints, measurements, u_ff)])

    def update_lists(self, setpoints, measurements, dt, u_ff=None):
        """Do :meth:`update` on lists and return a list (the call ``step`` makes)."""
        if u_ff is None:
            u_ff = [0.0] * len(self._pids)
        return [p.update(sp, m, dt, ff) for p, sp, m, ff in
                zip(self._pids, setpoints, measurements, u_ff)]


def _inputs(model, steps, seed=1):
    """Return targets and measurements per step: 0.5 Hz sines, 10 ms lag, 0.01 rad noise."""
    rng = np.random.default_rng(seed)
    lo = np.array([s.theta_min for s in model.specs])
    hi = np.array([s.theta_max for s in model.specs])
    mid, amp = (lo + hi) / 2.0, 0.35 * (hi - lo)
    phase = rng.uniform(0.0, 2.0 * math.pi, len(lo))
    t = np.arange(steps)[:, None] * DT
    targets = mid + amp * np.sin(2.0 * math.pi * 0.5 * t + phase)
    measured = mid + amp * np.sin(2.0 * math.pi * 0.5 * (t - 0.01) + phase)
    measured = measured + rng.normal(0.0, 0.01, measured.shape)
    return [row.copy() for row in targets], [row.copy() for row in measured]


class StepCase:
    """One controller stepping through its own inputs, timed step by step."""

    def __init__(self, core, config, mode, pid_impl, total, controller=None):
        """
        Build the controller (with the scalar loop for the baseline) and its inputs.

        ``controller``: the module of ``ArAcController`` (default: this checkout's).
        """
        default, hand, params, _, reference = core
        controller = controller or default
        self.config, self.mode, self.pid_impl = config, mode, pid_impl
        model = hand.HandModel.from_parameters(params.load_parameters(params.config_path(config)))
        self.joints = len(model.joints)
        self.c = controller.ArAcController(model, controller.ControllerConfig(mode=mode))
        if pid_impl == 'scalar loop':
            # Swap the bank for the reference loop (private attribute: this is a benchmark).
            self.c._pid_bank = ScalarPidLoop(reference, self.c._pid_bank.gains)
        self.targets, self.measured = _inputs(model, total)
        self.k = 0
        self.samples = []
        self.last = None

    def run(self, steps, record):
        """Run ``steps`` steps, appending their durations (ns) if ``record``."""
        c, clock, out = self.c, time.perf_counter_ns, self.samples
        result = self.last
        for _ in range(steps):
            k = self.k
            t = k * DT
            tg, me = self.targets[k], self.measured[k]
            start = clock()
            result = c.step(t, tg, me, t)
            stop = clock()
            if record:
                out.append(stop - start)
            self.k = k + 1
        self.last = result

    def label(self):
        """Return the row label: config, joints, mode and PID implementation."""
        pid_impl = self.pid_impl
        if self.mode == 'feedforward':      # no PID: name only where the controller is from
            pid_impl = '-' + pid_impl[pid_impl.find(' @ '):] if ' @ ' in pid_impl else '-'
        return (self.config, str(self.joints), self.mode, pid_impl)


class CallCase:
    """A bare call timed like a step (PID-only rows and the numpy floor)."""

    def __init__(self, name, what, call):
        """Keep the call; ``name`` and ``what`` label the row."""
        self.name, self.what, self.call = name, what, call
        self.samples = []

    def run(self, steps, record):
        """Call ``steps`` times, appending the durations (ns) if ``record``."""
        call, clock, out = self.call, time.perf_counter_ns, self.samples
        for _ in range(steps):
            start = clock()
            call()
            stop = clock()
            if record:
                out.append(stop - start)

    def label(self):
        """Return the row label."""
        return (self.name, '17', self.what, '')


def _call_cases(core):
    controller, hand, params, pid, reference = core
    model = hand.HandModel.from_parameters(
        params.load_parameters(params.config_path('squse_hand')))
    gains = controller.ArAcController(model)._pid_bank.gains
    bank, loop = pid.PidBank(gains), ScalarPidLoop(reference, gains)
    targets, measured = _inputs(model, 1)
    sp, me = targets[0], measured[0]
    for impl in (bank, loop):
        impl.update(sp, me, DT)            # past the first sample (no derivative yet)
    a, b, out = np.ones(17), np.ones(17), np.empty(17)
    return [
        CallCase('PID only', 'PidBank.update, 17 channels', lambda: bank.update(sp, me, DT)),
        CallCase('PID only', '17 x Pid.update (reference)', lambda: loop.update(sp, me, DT)),
        CallCase('numpy floor', 'np.add on 17 floats', lambda: np.add(a, b, out=out)),
    ]


def machine():
    """Return what the numbers depend on: CPU, cores, Python, numpy, BLAS env, load, date."""
    cpu = 'unknown'
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        'cpu': cpu,
        'cores': f'{os.cpu_count()} logical ({usable} usable by this process)',
        'python': f'{platform.python_implementation()} {platform.python_version()}',
        'numpy': np.__version__,
        'OPENBLAS_CORETYPE': os.environ.get('OPENBLAS_CORETYPE', 'not set'),
        'load average at the start': ', '.join(f'{x:.2f}' for x in os.getloadavg()),
        'date': datetime.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z'),
    }


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--steps', type=int, default=20000,
                        help='timed steps per case (default 20000, at least 10000 for the '
                             'recorded numbers)')
    parser.add_argument('--warmup', type=int, default=2000,
                        help='untimed steps per case first (default 2000)')
    parser.add_argument('--rounds', type=int, default=5,
                        help='interleave the cases in this many rounds (default 5)')
    parser.add_argument('--no-gc', action='store_true',
                        help='disable the garbage collector while timing (default: leave it '
                             'enabled, as in a node)')
    parser.add_argument('--against', metavar='REV',
                        help='also time core/controller.py as it is at git revision REV (the '
                             'rest of the core from this checkout), interleaved with this '
                             "checkout's: a before/after in the same run")
    parser.add_argument('--markdown', action='store_true',
                        help='print a markdown report (machine, table, verdict) instead of '
                             'a plain table')
    args = parser.parse_args(argv)
    if args.steps < args.rounds or args.rounds < 1 or args.warmup < 0:
        parser.error('need --steps >= --rounds >= 1 and --warmup >= 0')
    return args


def _controller_at(rev):
    """Load ``agonist_ros/core/controller.py`` of git revision ``rev`` as a module."""
    path = f'{rev}:agonist_ros/core/controller.py'
    proc = subprocess.run(['git', '-C', ROOT, 'show', path], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f'--against {rev}: git show {path} failed: {proc.stderr.strip()}')
    name = f'controller_at_{rev}'
    module = types.ModuleType(name)
    module.__file__ = path
    sys.modules[name] = module      # dataclasses look their module up there
    exec(compile(proc.stdout, path, 'exec'), module.__dict__)
    return module


def _step_cases(core, total, against):
    """Return the step cases: every config and mode, each PID, and the --against controller."""
    controller = core[0]
    other = None if against is None else _controller_at(against)
    cases = []
    for config in CONFIGS:
        for mode in controller.MODES:
            cases.append(StepCase(core, config, mode, 'PidBank', total))
            if other is not None:
                cases.append(StepCase(core, config, mode, f'PidBank @ {against}', total,
                                      controller=other))
            if mode != 'feedforward':
                cases.append(StepCase(core, config, mode, 'scalar loop', total))
    return cases


def _time(cases, args):
    """Warm every case up, then time them in interleaved rounds; return the GC collections."""
    per_round = args.steps // args.rounds
    for case in cases:
        case.run(args.warmup, record=False)
    gc_was = gc.isenabled()
    if args.no_gc:
        gc.disable()
    collections = sum(s['collections'] for s in gc.get_stats())
    for _ in range(args.rounds):
        for case in cases:
            case.run(per_round, record=True)
    collections = sum(s['collections'] for s in gc.get_stats()) - collections
    if args.no_gc and gc_was:
        gc.enable()
    return collections


def _check_baselines(cases):
    """
    Refuse a scalar-loop baseline that computes otherwise than the bank (an unfair row).

    Return a note per ``--against`` case: whether its last cycle equals this checkout's bit
    for bit.
    """
    by_key = {(c.config, c.mode, c.pid_impl): c for c in cases}
    notes = []
    for (config, mode, impl), case in by_key.items():
        mine = by_key[(config, mode, 'PidBank')].last
        if impl == 'scalar loop':
            if not np.allclose(case.last.u, mine.u, rtol=1e-12, atol=1e-15):
                raise SystemExit(f'{config} {mode}: PidBank and the scalar loop disagree')
        elif impl != 'PidBank':
            same = repr(case.last) == repr(mine)
            notes.append(f'{config} {mode}: last cycle of {impl} '
                         f'{"identical to" if same else "DIFFERS from"} this checkout')
    return notes


def _rows(cases):
    rows = []
    for case in cases:
        ns = np.array(case.samples, dtype=float)
        rows.append(case.label() + (f'{np.median(ns) / 1e3:.1f}',
                                    f'{np.percentile(ns, 99) / 1e3:.1f}',
                                    f'{ns.mean() / 1e3:.1f}', str(ns.size)))
    return rows


def _verdict(cases):
    parts = []
    for case in cases:
        if case.config == 'squse_hand' and case.pid_impl == 'PidBank':
            med = float(np.median(case.samples)) / 1e3
            parts.append(f'{case.mode} {med:.1f} us ({"met" if med <= GOAL_US else "NOT met"})')
    return f'goal squse_hand step <= {GOAL_US:.0f} us median: ' + '; '.join(parts)


HEADER = ('config', 'joints', 'mode', 'PID', 'median us', 'p99 us', 'mean us', 'samples')


def _print_markdown(rows, notes, verdict, context):
    for key, value in machine().items():
        print(f'- {key}: {value}')
    for line in context + notes:
        print(f'- {line}')
    print()
    print('| ' + ' | '.join(HEADER) + ' |')
    print('|' + '|'.join('---:' if h.endswith(('us', 'samples', 'joints')) else '---'
                         for h in HEADER) + '|')
    for row in rows:
        print('| ' + ' | '.join(row) + ' |')
    print()
    print(f'**{verdict}**')


def _print_plain(rows, notes, verdict, context):
    widths = [max(len(r[i]) for r in rows + [HEADER]) for i in range(len(HEADER))]
    for row in [HEADER] + rows:
        print('  '.join(cell.ljust(w) for cell, w in zip(row, widths)))
    for line in context[1:] + notes:
        print(line)
    print(verdict)


def main(argv=None):
    """Parse the flags, time every case and print the table."""
    args = _parse(argv)
    core = _core()
    steps = args.steps // args.rounds * args.rounds
    cases = _step_cases(core, args.warmup + steps, args.against)
    calls = _call_cases(core)
    collections = _time(cases + calls, args)
    notes = _check_baselines(cases)
    context = [
        f'command: `{" ".join(["bench/core_step.py"] + list(argv or sys.argv[1:]))}`',
        f'{steps} timed steps per case after {args.warmup} warm-up steps, {args.rounds} '
        f'interleaved rounds; GC {"disabled" if args.no_gc else "enabled"} while timing, '
        f'{collections} collections during the timed steps']
    printer = _print_markdown if args.markdown else _print_plain
    printer(_rows(cases + calls), notes, _verdict(cases), context)
    return 0


if __name__ == '__main__':
    sys.exit(main())
