"""
Run the fault suite (test/test_faults.py) several times and report the spread of its bounds.

Every run of the suite keeps the delays it measured on each regulator layout (vent after
kill -9 of the controller, feedforward after kill -9 of the bridge, the regulators' own vent
and the held joint letting go after kill -9 of the driver, ...) and appends them as one JSON
line per layout to ``$AGONIST_FAULT_RECORD``. This script sets that file, runs ``pytest
test/test_faults.py`` ``--runs`` times (each run builds the package with colcon and starts
one graph per layout, raw and canopen, about 2.5 min on the 2-core VM) and prints, per
layout and measurement, the number of values, min, median and max, plus which runs passed:
the "measured" column of docs/safety.md.

    .venv/bin/python bench/fault_repeats.py --runs 5 --markdown
    .venv/bin/python bench/fault_repeats.py --runs 3 -- -k kill_9     # pytest arguments
    .venv/bin/python bench/fault_repeats.py --runs 3 -- -k canopen    # one layout
    .venv/bin/python bench/fault_repeats.py --summarise record.jsonl   # no new runs
"""

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_suite(record: str, extra: list) -> int:
    """Run the fault suite once, appending its measurements to ``record``; return its status."""
    env = dict(os.environ, AGONIST_FAULT_RECORD=record)
    cmd = [sys.executable, '-m', 'pytest', 'test/test_faults.py', '-q', '-p', 'no:cacheprovider',
           *extra]
    return subprocess.run(cmd, cwd=ROOT, env=env).returncode


def summarise(path: str) -> dict:
    """
    Return {(layout, measurement): [values over every run]}, runs and totals per layout.

    A line without a layout (a record of the raw-only suite) counts as ``raw``.
    """
    values = collections.defaultdict(list)
    counts = collections.defaultdict(collections.Counter)
    runs = collections.Counter()
    with open(path, encoding='utf-8') as f:
        for line in f:
            if not line.strip():
                continue
            entry = json.loads(line)
            layout = entry.get('layout', 'raw')
            runs[layout] += 1
            for name, vals in entry['measured'].items():
                values[(layout, name)].extend(vals)
            counts[layout].update(entry.get('counts', {}))
    return {'runs': dict(runs), 'values': dict(values),
            'counts': {k: dict(v) for k, v in counts.items()}}


def table(summary: dict, markdown: bool) -> str:
    """Format the summary: one row per layout and measurement (n, min, median, max)."""
    rows = [(layout, name, len(v), min(v), statistics.median(v), max(v))
            for (layout, name), v in sorted(summary['values'].items())]
    if markdown:
        out = ['| layout | measurement | n | min | median | max |',
               '|---|---|---|---|---|---|']
        out += [f'| {lay} | `{n}` | {k} | {lo:.4g} | {med:.4g} | {hi:.4g} |'
                for lay, n, k, lo, med, hi in rows]
    else:
        out = [f'{lay:8s} {n:45s} n={k:3d}  min {lo:9.4g}  median {med:9.4g}  max {hi:9.4g}'
               for lay, n, k, lo, med, hi in rows]
    for layout, runs in sorted(summary['runs'].items()):
        out.append(f'{layout}: runs recorded {runs}; totals: ' + ', '.join(
            f'{k} {v}' for k, v in sorted(summary['counts'].get(layout, {}).items())))
    return '\n'.join(out)


def main(argv=None) -> int:
    """Run the suite --runs times (or only summarise a record) and print the spread."""
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0],
                                     epilog=__doc__.split('\n', 2)[2],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--runs', type=int, default=5, help='suite runs (default 5)')
    parser.add_argument('--record', help='JSON-lines file to append to (default: a new '
                        'temporary file, printed)')
    parser.add_argument('--summarise', metavar='RECORD', help='only summarise RECORD')
    parser.add_argument('--markdown', action='store_true', help='print a markdown table')
    parser.add_argument('pytest_args', nargs='*', help='passed to pytest (e.g. -k kill_9)')
    args = parser.parse_args(argv)
    if args.summarise:
        print(table(summarise(args.summarise), args.markdown))
        return 0
    record = args.record or tempfile.mkstemp(prefix='fault_record_', suffix='.jsonl')[1]
    statuses = []
    for k in range(args.runs):
        t0 = time.monotonic()
        status = run_suite(record, args.pytest_args)
        statuses.append(status)
        print(f'run {k + 1}/{args.runs}: exit {status} after {time.monotonic() - t0:.0f} s',
              flush=True)
    print(f'record: {record}; exit statuses {statuses}')
    print(table(summarise(record), args.markdown))
    return 0 if all(s == 0 for s in statuses) else 1


if __name__ == '__main__':
    sys.exit(main())
