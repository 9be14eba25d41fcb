"""
The controllers a lab would build instead of Ar/Ac, for the comparison in ``reproduce``.

Both close the loop on the joint angle with the package's one PID (:class:`PidBank`, the
controller's anti-windup and derivative filter), one channel per trial, so a batch of trials
costs one bank update per control tick. Gains are in MPa per rad (per rad s, rad/s).

* ``pressure_pid``: the classical pressure-difference PID at fixed co-contraction (the
  paper's refs. [6-7]): ``u = PID(e)`` in MPa, ``Pe = (Ac + u) / 2``, ``Pf = (Ac - u) / 2``,
  ``u`` within ``[-Ac, Ac]``. On a joint whose range is symmetric about 0 this is the Ar/Ac
  ``feedback`` mode (eq. 6-7) with its gains times ``2 Ac / (theta_max - theta_min)``
  (:func:`equivalent_gains`): ``Pe - Pf = (2 Ar - 1) Ac`` is linear in ``u``.
* ``single_muscle_pid``: one muscle at a time (the paper's ref. [5]): ``u = PID(e)`` in MPa
  goes to the extensor when positive, its magnitude to the flexor when negative, the other
  muscle is vented; ``u`` within ``[-p_max, p_max]``. No co-contraction, so the joint's
  stiffness is what one muscle gives.

Without a fresh measurement (none yet, or older than ``stale_timeout``) the integrators are
held and ``u = 0``: the pressure PID holds ``Ac / 2`` on both muscles, the single-muscle PID
vents both. The derivative is re-seeded when measurements return, as in the controller.
"""

import math
from typing import Optional, Sequence, Tuple

from agonist_ros.core.hand import HandModel
from agonist_ros.core.pid import PidBank, PidGains
import numpy as np

BASELINE_MODES = ('pressure_pid', 'single_muscle_pid')


def equivalent_gains(gains: Tuple[float, float, float], ac: float, theta_min: float,
                     theta_max: float) -> Tuple[float, float, float]:
    """Return the pressure-PID gains (MPa/rad) equal to Ar/Ac angle gains at ``ac``."""
    scale = 2.0 * ac / (theta_max - theta_min)
    return tuple(g * scale for g in gains)


class BaselineBatch:
    """``trials`` trials of one baseline on a one-joint model, evaluated together."""

    def __init__(self, mode: str, model: HandModel, trials: int, gains: Sequence[float],
                 ac: Optional[float] = None, stale_timeout: float = 0.1,
                 d_filter_tau: float = 0.01):
        """Build the bank; ``gains`` = (p, i, d) in MPa/rad, ``ac`` for ``pressure_pid``."""
        if mode not in BASELINE_MODES:
            raise ValueError(f'baseline mode = {mode!r} must be one of {list(BASELINE_MODES)}')
        if len(model.joints) != 1:
            raise ValueError(f'baselines drive one antagonistic pair; the model has joints '
                             f'{list(model.joints)}')
        spec = model.specs[0]
        self.mode = mode
        self.trials = int(trials)
        self.p_max = float(model.p_max)
        self.ac = float(spec.ac if ac is None else ac)
        if mode == 'pressure_pid' and not 0.0 < self.ac <= self.p_max:
            raise ValueError(f'pressure_pid: Ac = {self.ac!r} MPa must be in (0, '
                             f'{self.p_max}]')
        self.flexor = model.actuator_index(spec.flexor)
        self.extensor = model.actuator_index(spec.extensor)
        self.n_actuators = len(model.actuators)
        limit = self.ac if mode == 'pressure_pid' else self.p_max
        p, i, d = (float(g) for g in gains)
        self.gains = (p, i, d)
        self._bank = PidBank([PidGains(p=p, i=i, d=d, u_min=-limit, u_max=limit,
                                       d_filter_tau=d_filter_tau).validate()] * self.trials)
        self._stale_timeout = float(stale_timeout)
        self._t_prev: Optional[float] = None
        self._was_fresh = False

    def step_batch(self, t: float, targets: np.ndarray, measured: Optional[np.ndarray],
                   stamp: Optional[float]) -> np.ndarray:
        """Return the pressures (trials, M) for targets and measurements (trials, 1), rad."""
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        fresh = measured is not None and stamp is not None and math.isfinite(stamp) and \
            t - stamp <= self._stale_timeout
        if fresh:
            if not self._was_fresh:
                self._bank.reset(keep_integral=True)
            u = np.array(self._bank.update_lists(targets[:, 0].tolist(),
                                                 measured[:, 0].tolist(), dt))
        else:
            u = np.zeros(self.trials)
        self._was_fresh = fresh
        out = np.zeros((self.trials, self.n_actuators))
        if self.mode == 'pressure_pid':
            out[:, self.extensor] = 0.5 * (self.ac + u)
            out[:, self.flexor] = 0.5 * (self.ac - u)
        else:
            out[:, self.extensor] = np.maximum(u, 0.0)
            out[:, self.flexor] = np.maximum(-u, 0.0)
        return np.clip(out, 0.0, self.p_max)
