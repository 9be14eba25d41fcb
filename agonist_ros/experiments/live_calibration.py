"""
Calibration of the Ar-theta correspondence on a live rig (hardware or sim), no rclpy.

The offline routines of :mod:`agonist_ros.experiments.calibration` fit the effective
``theta_min`` / ``theta_max`` from steady angles the simulator computes; this module gets
those angles from whatever measures the joints, through a :class:`Rig` (``calibrate_live``
implements it on the ROS graph: targets confirmed from ``~/state``, angles from
``/joint_states``, parameters through the controller's services), and reuses the same fit:

* a lone antagonistic pair (``one_dof``): an Ar sweep in feedforward, each point reached
  from the rest angle (0 rad, clamped into the range) and read once it is steady, then
  :func:`~agonist_ros.experiments.calibration.fit_ranges` over the points in the working
  window;
* a tendon group with a shared extensor (``index_finger``):
  :func:`~agonist_ros.experiments.calibration.calibrate_synergy` with each Ar row held on
  the rig (``measure``), along the posture family ``s * direction``.

Before and after, the feedforward error is measured at the check targets (steps from rest),
with the controller's range as it was and as fitted. A row is *steady* when the mean of the
last ``window`` s differs from the mean of the ``window`` before by less than ``tolerance``
on every joint (robust to sensor noise), or after ``max_time`` s (then counted as unsettled).
"""

from dataclasses import dataclass, field
import math
from typing import Callable, Dict, List, Mapping, Optional, Protocol, Sequence, Tuple

from agonist_ros.experiments import calibration
import numpy as np


class Rig(Protocol):
    """What the calibration needs of a live graph (``calibrate_live`` implements it)."""

    def hold(self, targets: Mapping[str, float]) -> None:
        """Set targets (rad) and return once the controller shows them."""

    def angles_since(self, t0: float, joints: Sequence[str]) -> Tuple[np.ndarray, np.ndarray]:
        """Return sample times (s) and angles (rad, (K, N)) of ``joints`` received since t0."""

    def now(self) -> float:
        """Return the time of the samples' clock, s."""

    def sleep(self, seconds: float) -> None:
        """Wait (wall clock)."""


def steady(t: np.ndarray, angles: np.ndarray, window: float, tolerance: float) -> bool:
    """Return True if the last two ``window`` s means of every joint differ < ``tolerance``."""
    t = np.asarray(t, dtype=float)
    if t.size < 4 or t[-1] - t[0] < 2.0 * window:
        return False
    last = angles[t > t[-1] - window]
    before = angles[(t > t[-1] - 2.0 * window) & (t <= t[-1] - window)]
    if not len(last) or not len(before):
        return False
    return bool(np.all(np.abs(last.mean(axis=0) - before.mean(axis=0)) < tolerance))


@dataclass
class Settling:
    """How the rig's steady states are read."""

    min_time: float = 1.0        # s after a target before a row may count as steady
    max_time: float = 8.0        # s: read anyway (counted as unsettled)
    window: float = 0.3          # s of each of the two compared means
    tolerance: float = math.radians(0.05)
    rest_time: float = 1.0       # s at least at rest before each point
    poll: float = 0.1            # s between checks


@dataclass
class LiveCalibration:
    """Measures steady angles on a rig and fits the effective ranges (module docstring)."""

    rig: Rig
    joints: List[str]
    settling: Settling = field(default_factory=Settling)
    rest: Optional[Dict[str, float]] = None
    log: Callable[..., None] = print
    unsettled: int = 0
    rows: int = 0

    def _wait_steady(self, t0: float, min_time: float) -> np.ndarray:
        s = self.settling
        start = self.rig.now()
        while True:
            self.rig.sleep(s.poll)
            elapsed = self.rig.now() - start
            t, a = self.rig.angles_since(t0, self.joints)
            if elapsed >= min_time and len(t) and steady(t, a, s.window, s.tolerance):
                break
            if elapsed >= s.max_time:
                if not len(t):
                    raise RuntimeError(f'no angles of {self.joints} within {s.max_time:g} s '
                                       '(is the sensor running?)')
                self.unsettled += 1
                break
        return a[t > t[-1] - s.window].mean(axis=0)

    def steady_at(self, targets: Mapping[str, float]) -> np.ndarray:
        """Rest, then hold ``targets`` (rad); return the steady angles of ``joints``."""
        if self.rest:
            self.rig.hold(self.rest)
            self._wait_steady(self.rig.now(), self.settling.rest_time)
        t0 = self.rig.now()
        self.rig.hold(targets)
        self.rows += 1
        return self._wait_steady(t0, self.settling.min_time)

    def errors(self, postures: Sequence[Mapping[str, float]]) -> np.ndarray:
        """Return the feedforward errors ``final - target`` (P, N) of steps to ``postures``."""
        out = []
        for goal in postures:
            final = self.steady_at(goal)
            out.append([final[k] - goal[j] for k, j in enumerate(self.joints)])
        return np.asarray(out)

    def measure_rows(self, ranges: Mapping[str, Tuple[float, float]]):
        """Return ``measure(ar_rows)`` for calibration: each Ar row held through ``ranges``."""
        def measure(ar_rows) -> np.ndarray:
            out = []
            for k, row in enumerate(np.atleast_2d(ar_rows)):
                goal = {j: ranges[j][0] + a * (ranges[j][1] - ranges[j][0])
                        for j, a in zip(self.joints, row)}
                out.append(self.steady_at(goal))
                self.log(f'  row {self.rows}: Ar ' + ', '.join(f'{a:.3f}' for a in row)
                         + ' -> ' + ', '.join(f'{math.degrees(v):.1f}' for v in out[-1])
                         + ' deg', flush=True)
            return np.asarray(out)
        return measure

    def sweep_fit(self, ranges: Mapping[str, Tuple[float, float]], ars: Sequence[float],
                  window: Optional[Tuple[float, float]],
                  stops: Mapping[str, Tuple[float, float]]) -> Dict[str, float]:
        """Ar sweep of a lone pair (one joint) and the line fit; return the range changes."""
        (joint,) = self.joints
        theta = self.measure_rows(ranges)(np.asarray(ars, dtype=float)[:, None])
        lo, hi = stops[joint]
        new_min, new_max = calibration.fit_ranges(ars, theta, [lo], [hi], window=window)
        return {f'joint.{joint}.theta_min': float(new_min[0]),
                f'joint.{joint}.theta_max': float(new_max[0])}


def error_table(joints: Sequence[str], postures: Sequence[Mapping[str, float]],
                before: np.ndarray, after: np.ndarray) -> str:
    """Return a markdown table of the feedforward errors before and after (deg)."""
    lines = ['| target deg | joint | feedforward error before deg | after deg | after / before |',
             '|---|---|---|---|---|']
    for p, goal in enumerate(postures):
        for k, j in enumerate(joints):
            b, a = math.degrees(before[p, k]), math.degrees(after[p, k])
            ratio = abs(a) / abs(b) if abs(b) > 1e-9 else float('nan')
            lines.append(f'| {math.degrees(goal[j]):.0f} | {j} | {b:+.2f} | {a:+.2f} | '
                         f'{ratio:.2f} |')
    return '\n'.join(lines)
