"""
Plausibility of joint-angle samples: ``JumpGuard`` refuses implausible steps (pure).

Works on joint angles (rad), so every backend (glove, tracker) can put it after its mapping.
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

from agonist_ros.devices.checks import require_int, require_positive
import numpy as np


@dataclass(frozen=True)
class JumpVerdict:
    """Outcome of :meth:`JumpGuard.check`."""

    accepted: bool
    #: joints whose step exceeded max_step_rad (the sample is refused if any)
    rejected: Tuple[int, ...] = ()
    #: joints re-acquired at a new level after reacquire_count consistent samples
    reacquired: Tuple[int, ...] = ()
    reason: str = 'ok'


class JumpGuard:
    """
    Refuse samples in which a joint moved more than ``max_step_rad`` since its reference.

    Each joint keeps a reference (its last plausible value). A sample is accepted only if
    every joint is plausible; plausible joints update their reference either way. A joint
    that jumped re-acquires once ``reacquire_count`` consecutive samples agree with each other
    (steps within ``max_step_rad``), so a real fast move or a recalibration cannot lock the
    guard out forever.
    """

    def __init__(self, max_step_rad: float, reacquire_count: int = 3) -> None:
        self.max_step_rad = require_positive('max_step_rad', max_step_rad, 'rad')
        self.reacquire_count = require_int('reacquire_count', reacquire_count, 1)
        self.reset()

    def reset(self) -> None:
        """Forget all references (the next sample is accepted as is)."""
        # Plain lists of floats: a sample is a handful of joints, for which numpy's per-call
        # cost is most of the work.
        self._ref: Optional[List[float]] = None
        self._cand: List[float] = []
        self._cand_n: List[int] = []
        self.rejected_samples = 0
        self.reacquisitions = 0

    @staticmethod
    def _floats(angles: Sequence[float]) -> List[float]:
        if isinstance(angles, np.ndarray):
            if angles.ndim != 1 or angles.size == 0:
                raise ValueError(f'angles must be a non-empty 1-D sequence, '
                                 f'got shape {angles.shape}')
            return angles.astype(float).tolist()
        try:
            a = [float(v) for v in angles]
        except TypeError:
            a = None
        if not a:   # empty, or not a flat sequence of numbers: diagnose with numpy
            shape = np.asarray(angles, dtype=float).shape
            raise ValueError(f'angles must be a non-empty 1-D sequence, got shape {shape}')
        return a

    def check(self, angles: Sequence[float]) -> JumpVerdict:
        """Check one sample of joint angles (rad)."""
        a = self._floats(angles)
        isfinite = math.isfinite
        if not isfinite(sum(a)) and not all(isfinite(v) for v in a):
            self.rejected_samples += 1
            bad = tuple(i for i, v in enumerate(a) if not isfinite(v))
            return JumpVerdict(False, bad, (), f'non-finite angle at joint(s) {list(bad)}')
        ref = self._ref
        if ref is None or len(ref) != len(a):
            self._ref = list(a)
            self._cand = list(a)
            self._cand_n = [0] * len(a)
            return _ACCEPTED
        max_step = self.max_step_rad
        cand, cand_n = self._cand, self._cand_n
        if not any(cand_n) and all(abs(v - r) <= max_step for v, r in zip(a, ref)):
            ref[:] = a       # the common case: no candidate pending, every joint within a step
            return _ACCEPTED
        rejected: List[int] = []
        reacquired: List[int] = []
        steps = {}
        for j, v in enumerate(a):
            step = abs(v - ref[j])
            if not step > max_step:
                ref[j] = v
                cand_n[j] = 0
                continue
            steps[j] = step
            if cand_n[j] > 0 and abs(v - cand[j]) <= max_step:
                cand_n[j] += 1
            else:
                cand_n[j] = 1
            cand[j] = v
            if cand_n[j] >= self.reacquire_count:
                reacquired.append(j)
                ref[j] = v
                cand_n[j] = 0
            else:
                rejected.append(j)
        if not steps:
            return _ACCEPTED
        self.reacquisitions += len(reacquired)
        if rejected:
            self.rejected_samples += 1
            detail = ', '.join(f'joint {j}: step {steps[j]:.3f} rad' for j in rejected)
            return JumpVerdict(False, tuple(rejected), tuple(reacquired),
                               f'{detail} > max_step_rad {self.max_step_rad}')
        return JumpVerdict(True, (), tuple(reacquired),
                           f're-acquired joint(s) {reacquired}' if reacquired else 'ok')


_ACCEPTED = JumpVerdict(True)
