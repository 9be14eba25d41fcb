"""
Time-varying targets: a JointTrajectory follower for the controller cycle (pure: no rclpy).

The semantics are those of joint_trajectory_controller's topic interface, so a lab's
trajectory tools work unchanged: ar_ac_controller subscribes ``~/joint_trajectory``
(``trajectory_msgs/JointTrajectory``) and its policy
(:class:`~agonist_ros.core.controller_policy.ControllerPolicy`) samples the follower once per
control cycle:

* a trajectory names a subset of the joints (partial joint sets): the others keep their
  targets;
* it starts at its header stamp, or when it is received if the stamp is zero; each point is
  reached ``time_from_start`` after the start;
* before the first point, the target moves from where it was at the start to the first
  point (linearly; a first point at ``time_from_start`` 0 is taken at once); between points
  it is interpolated linearly, or as a cubic Hermite segment when both points carry
  velocities; after the last point it holds the last positions;
* a new trajectory replaces the running one: from its start on, the new one is followed,
  starting from the target the old one had reached at that moment; before its start the
  old one still runs.

:meth:`TrajectoryFollower.sample` is called once per control cycle with the cycle's time
and returns the target of every joint plus the progress (for ``~/state``).
"""

from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple


class TrajectoryError(ValueError):
    """A trajectory the follower refuses (the message names the value and the rule)."""


@dataclass(frozen=True)
class Point:
    """One trajectory point: positions (rad) of the trajectory's joints, reached at ``t`` s."""

    t: float
    positions: Tuple[float, ...]
    velocities: Optional[Tuple[float, ...]] = None


@dataclass(frozen=True)
class Progress:
    """Where the follower is: point index reached, fraction of the whole, done."""

    active: bool
    point: int          # index of the next point to reach (len(points) when done)
    fraction: float     # elapsed / duration of the trajectory, in [0, 1]
    done: bool


@dataclass(frozen=True)
class _Running:
    start: float
    index: Tuple[int, ...]          # joint index of each trajectory joint
    origin: Tuple[float, ...]       # targets of those joints at the start
    points: Tuple[Point, ...]


def _finite(values, what: str) -> Tuple[float, ...]:
    out = tuple(float(v) for v in values)
    for k, v in enumerate(out):
        if not math.isfinite(v):
            raise TrajectoryError(f'{what}[{k}] = {v!r} is not finite')
    return out


class TrajectoryFollower:
    """Follows the latest accepted trajectory over the controller's joints (see module doc)."""

    def __init__(self, joints: Sequence[str]):
        self.joints = list(joints)
        self._index = {j: k for k, j in enumerate(self.joints)}
        self._queue: List[_Running] = []     # accepted, sorted by start; [0] may be running

    def validate(self, names: Sequence[str], points: Sequence[Point]) -> Tuple[int, ...]:
        """Return the joint indices of ``names``; raise TrajectoryError if invalid."""
        names = list(names)
        if not names:
            raise TrajectoryError('joint_names is empty')
        unknown = [n for n in names if n not in self._index]
        if unknown:
            raise TrajectoryError(f'unknown joint names {unknown} (joints: {self.joints})')
        if len(set(names)) != len(names):
            raise TrajectoryError(f'a joint is named twice in {names}')
        if not points:
            raise TrajectoryError('the trajectory has no points')
        previous = -math.inf
        for k, p in enumerate(points):
            if not (math.isfinite(p.t) and p.t >= 0.0):
                raise TrajectoryError(f'points[{k}].time_from_start = {p.t!r} s must be >= 0')
            if p.t <= previous:
                raise TrajectoryError(f'points[{k}].time_from_start = {p.t!r} s must be after '
                                      f'points[{k - 1}] ({previous!r} s)')
            previous = p.t
            if len(p.positions) != len(names):
                raise TrajectoryError(f'points[{k}] has {len(p.positions)} positions for '
                                      f'{len(names)} joints')
            _finite(p.positions, f'points[{k}].positions')
            if p.velocities is not None:
                if len(p.velocities) != len(names):
                    raise TrajectoryError(f'points[{k}] has {len(p.velocities)} velocities '
                                          f'for {len(names)} joints')
                _finite(p.velocities, f'points[{k}].velocities')
        return tuple(self._index[n] for n in names)

    def set_trajectory(self, now: float, names: Sequence[str], points: Sequence[Point],
                       stamp: Optional[float] = None) -> None:
        """
        Accept a trajectory received at ``now`` (s); it starts at ``stamp`` (None/0: now).

        It replaces the running one from its start; a queued one starting later is dropped.
        """
        index = self.validate(names, points)
        start = float(now) if not stamp else float(stamp)
        pts = tuple(Point(float(p.t), _finite(p.positions, 'positions'),
                          None if p.velocities is None else _finite(p.velocities, 'velocities'))
                    for p in points)
        self._queue = [r for r in self._queue if r.start < start]
        self._queue.append(_Running(start, index, (), pts))

    def cancel(self) -> None:
        """Drop every trajectory (the targets stay where they are)."""
        self._queue = []

    @property
    def pending(self) -> bool:
        """Return True while a trajectory is accepted (running, waiting or holding its end)."""
        return bool(self._queue)

    def sample(self, now: float, targets: Sequence[float]) -> Tuple[List[float], Progress]:
        """
        Return the targets of every joint at ``now`` and the progress of the running one.

        ``targets``: the targets in force before this cycle (joint order); joints the
        running trajectory does not name keep them.
        """
        out = [float(v) for v in targets]
        while len(self._queue) > 1 and self._queue[1].start <= now:
            # the next one takes over; it starts from where the current one is at its start
            nxt = self._queue[1]
            at_start = self._evaluate(self._queue[0], nxt.start, out) \
                if self._queue[0].origin else out
            for k, v in zip(self._queue[0].index, at_start):
                out[k] = v
            self._queue.pop(0)
        if not self._queue or self._queue[0].start > now:
            return out, Progress(False, 0, 0.0, False)
        run = self._queue[0]
        if not run.origin:                      # first cycle: remember where it starts from
            run = _Running(run.start, run.index, tuple(out[k] for k in run.index), run.points)
            self._queue[0] = run
        for k, v in zip(run.index, self._evaluate(run, now, out)):
            out[k] = v
        elapsed = now - run.start
        duration = run.points[-1].t
        point = sum(1 for p in run.points if p.t <= elapsed)
        fraction = 1.0 if duration <= 0.0 else min(1.0, max(0.0, elapsed / duration))
        return out, Progress(True, point, fraction, elapsed >= duration)

    @staticmethod
    def _evaluate(run: _Running, t: float, current: Sequence[float]) -> List[float]:
        """Return the positions of ``run``'s joints at time ``t``."""
        origin = run.origin or tuple(current[k] for k in run.index)
        elapsed = t - run.start
        pts = run.points
        if elapsed >= pts[-1].t:
            return list(pts[-1].positions)
        if elapsed < pts[0].t:                   # from the start's targets to the first point
            f = max(0.0, elapsed) / pts[0].t
            return [a + (b - a) * f for a, b in zip(origin, pts[0].positions)]
        k = max(i for i, p in enumerate(pts) if p.t <= elapsed)
        p0, p1 = pts[k], pts[k + 1]
        h = p1.t - p0.t
        s = (elapsed - p0.t) / h
        if p0.velocities is None or p1.velocities is None:
            return [a + (b - a) * s for a, b in zip(p0.positions, p1.positions)]
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        return [h00 * a + h10 * h * va + h01 * b + h11 * h * vb
                for a, b, va, vb in zip(p0.positions, p1.positions, p0.velocities,
                                        p1.velocities)]

    def running(self, now: float) -> Tuple[Tuple[int, ...], float, float]:
        """
        Return (joint indices, elapsed, duration) of the trajectory in force at ``now``.

        Call after :meth:`sample` at ``now``; ``((), nan, nan)`` when none has started.
        """
        if not self._queue or self._queue[0].start > now:
            return (), math.nan, math.nan
        run = self._queue[0]
        return run.index, now - run.start, run.points[-1].t

    def progress_fields(self, progress: Progress) -> Dict[str, float]:
        """Return the progress as the numbers a ``~/state`` row could carry."""
        return {'trajectory_active': float(progress.active),
                'trajectory_fraction': progress.fraction,
                'trajectory_done': float(progress.done)}
