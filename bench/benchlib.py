"""
Helpers shared by the benchmarks that run a ROS graph: isolation, pacing, machine, stats.

Imported by the bench scripts as ``import benchlib`` (a script's own directory is first on
``sys.path``); :func:`use_checkout` puts this checkout of ``agonist_ros`` on the path.
"""

import importlib.metadata
import os
import platform
import sys
import time
from typing import Callable, Dict, List, Sequence

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def use_checkout() -> None:
    """Import ``agonist_ros`` from this checkout (the benches run without installing it)."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)


def isolate_ros_graph(env: Dict[str, str] = os.environ) -> Dict[str, str]:
    """
    Give the graph its own ROS domain (150-229 unless set) and localhost-only discovery.

    Changes ``env`` in place (the process environment by default, which children inherit)
    and returns it.
    """
    env.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env


def pace(send: Callable[[int], None], rate: float, count: int,
         clock: Callable[[], float] = time.monotonic) -> List[float]:
    """
    Call ``send(k)`` for k = 0 .. count-1 at ``rate`` Hz; return ``clock()`` before each.

    A periodic source, not a catch-up one: if this process was held up for more than a
    period (a stall of the machine), the schedule restarts from now instead of sending the
    late calls back to back. A burst of tens of packets within a millisecond is not what a
    sensor at ``rate`` sends; a graph with a depth-5 best-effort queue rightly drops most of
    it, which would then be counted against the graph. :func:`stalls` counts these restarts
    from the returned times.
    """
    sends = []
    period = 1.0 / rate
    t = time.monotonic()
    for k in range(count):
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        late = time.monotonic() - t
        if late > period:       # held up (before or in the sleep): restart from this call
            t += late
        sends.append(clock())
        send(k)
        t += period
    return sends


def stalls(sends: Sequence[float], rate: float) -> int:
    """Count the gaps of more than two periods in the times :func:`pace` returned."""
    return int((np.diff(np.asarray(sends, dtype=float)) > 2.0 / rate).sum())


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return 'not installed'


def machine() -> List[str]:
    """Describe this machine and the software, one markdown list line each."""
    cpu = platform.processor() or platform.machine()
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as f:
            cpu = next(line.split(':', 1)[1].strip() for line in f
                       if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    return [f'- cpu: {cpu}, {os.cpu_count()} logical cores ({usable} usable); load average '
            f'{load} at the start',
            f'- python: {platform.python_implementation()} {platform.python_version()}; '
            f'rclpy {_version("rclpy")}, python-can {_version("python-can")}, numpy '
            f'{_version("numpy")}; RMW {os.environ.get("RMW_IMPLEMENTATION") or "default"}',
            f'- date: {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}']


def percentiles(values: Sequence[float], scale: float = 1.0) -> Dict[str, float]:
    """Return p50, p99 and max of ``values`` times ``scale`` (NaN if empty)."""
    v = np.asarray(values, dtype=float) * scale
    if v.size == 0:
        return {'p50': float('nan'), 'p99': float('nan'), 'max': float('nan')}
    return {'p50': float(np.percentile(v, 50)), 'p99': float(np.percentile(v, 99)),
            'max': float(v.max())}
