"""
ArAcController: targets + measurements -> pressures per actuator (paper sections 3.3-3.5).

One call of :meth:`ArAcController.step` is one control cycle:

1. Ar per joint from the mode:

   * ``feedforward``: eq. 5 on the target, ``Ar = (theta_d - theta_min) / range``;
   * ``feedback``: the paper's eq. 6-7 as written, ``u = PID(e)``, ``Ar = (u - theta_min)/range``
     (the integrator carries the operating point);
   * ``feedforward_feedback``: ``u = theta_d + PID(e)``, then eq. 7.

   The PID output is clamped to ``[theta_min, theta_max]`` and its anti-windup sees that clamp.
2. Pressures per tendon group (eq. 3-4 for a lone pair, eq. 11-17 for a shared extensor),
   with Ac given on the group's master joint.
3. Activation delay: a joint's pair (its flexor, and for a master also the shared extensor)
   stays vented until ``delay`` seconds after the first target (the paper delays P3f and Pe of
   MP by 0.5 s). The clock starts at the first step that has targets; :meth:`restart_delays`
   restarts it at a given time (a new motion), :meth:`reset` at the next step.
4. Saturation into ``[0, p_max]``, flagged per actuator and per joint.

Measurement policy in the feedback modes: a measurement is *stale* when none was given or its
stamp is older than ``stale_timeout``. Then, by ``stale_policy``:

* ``feedforward`` (default): the PID integrators are held and Ar falls back to eq. 5; when fresh
  measurements return, the PIDs resume from the held integral with their derivative re-seeded
  (no kick);
* ``hold``: the last pressures are repeated;
* ``vent``: every actuator goes to 0 MPa.

Before the first target arrives the controller commands 0 MPa on every actuator (nothing is
pressurised until somebody asks for an angle).
"""

from dataclasses import dataclass, replace
import math
from typing import List, Optional, Sequence, Tuple

from agonist_ros.core.coordination import (
    angles_to_ar, ar_row, clip_pressures, group_row, tendon_pressures)
from agonist_ros.core.floats import plain_floats
from agonist_ros.core.hand import HandModel
from agonist_ros.core.pid import PidBank, PidGains, PidState
import numpy as np

MODES = ('feedforward', 'feedback', 'feedforward_feedback')
STALE_POLICIES = ('feedforward', 'hold', 'vent')


class ControllerError(ValueError):
    """An input a control cycle refuses (wrong length, non-finite); nothing was changed."""


@dataclass(frozen=True)
class ControllerConfig:
    """Mode and policies of the controller (parameters ``mode``, ``stale_timeout``, ...)."""

    mode: str = 'feedforward'
    stale_timeout: float = 0.1
    stale_policy: str = 'feedforward'
    antiwindup: str = 'back_calculation'
    d_filter_tau: float = 0.01

    def validate(self) -> 'ControllerConfig':
        """Return self, or raise ControllerError naming the field, value and rule."""
        if self.mode not in MODES:
            raise ControllerError(f'mode = {self.mode!r} must be one of {list(MODES)}')
        if self.stale_policy not in STALE_POLICIES:
            raise ControllerError(
                f'stale_policy = {self.stale_policy!r} must be one of {list(STALE_POLICIES)}')
        if not (math.isfinite(self.stale_timeout) and self.stale_timeout > 0.0):
            raise ControllerError(f'stale_timeout = {self.stale_timeout!r} s must be > 0')
        if not (math.isfinite(self.d_filter_tau) and self.d_filter_tau >= 0.0):
            raise ControllerError(f'd_filter_tau = {self.d_filter_tau!r} s must be >= 0')
        # antiwindup is validated by PidGains.
        self._gains(0.0, 0.0, 0.0, -1.0, 1.0)
        return self

    def _gains(self, p, i, d, u_min, u_max) -> PidGains:
        return PidGains(p=p, i=i, d=d, u_min=u_min, u_max=u_max, antiwindup=self.antiwindup,
                        d_filter_tau=self.d_filter_tau).validate()


class _Column:
    """A StepResult array built from its list on first access, then kept."""

    def __init__(self, index: int, dtype) -> None:
        self.index, self.dtype = index, dtype

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        arrays = obj._arrays
        array = arrays[self.index]
        if array is None:
            array = arrays[self.index] = np.array(obj._columns[self.index], dtype=self.dtype)
        return array


class StepResult:
    """
    Outcome of one control cycle. Per-actuator and per-joint arrays in model order.

    * ``pressures``: MPa per actuator, within [0, p_max];
    * ``saturated``: bool per actuator, the solve asked for more than p_max;
    * ``target``: rad per joint (clamped into [theta_min, theta_max]);
    * ``measured``: rad per joint (NaN when no fresh measurement was given);
    * ``error``: target - measured (NaN when no fresh measurement);
    * ``u``: control signal (eq. 6; = target in feedforward);
    * ``ar``: Ar used (after clamp and group floor);
    * ``ac``: Ac per joint (given on masters, eq. 14-15 elsewhere);
    * ``target_clamped``: bool per joint, target outside [theta_min, theta_max];
    * ``joint_saturated``: bool per joint, Ar clamped/floored or an actuator saturated;
    * ``active``: bool per joint, activation delay elapsed;
    * ``feedback``: a fresh measurement closed the loop this cycle;
    * ``stale``: a feedback mode ran without a fresh measurement;
    * ``waiting``: no target yet, everything vented.

    A cycle computes with lists of floats; each array is built on first access and then kept
    (the same object on every access). :attr:`pressure_values` and :attr:`any_saturated`
    give what a control loop needs on every cycle without building one. Read-only.
    """

    __slots__ = ('t', 'feedback', 'stale', 'waiting', '_columns', '_arrays')
    pressures = _Column(0, float)
    saturated = _Column(1, bool)
    target = _Column(2, float)
    measured = _Column(3, float)
    error = _Column(4, float)
    u = _Column(5, float)
    ar = _Column(6, float)
    ac = _Column(7, float)
    target_clamped = _Column(8, bool)
    joint_saturated = _Column(9, bool)
    active = _Column(10, bool)

    def __init__(self, t: float, pressures, saturated, target, measured, error, u, ar, ac,
                 target_clamped, joint_saturated, active, feedback: bool, stale: bool,
                 waiting: bool) -> None:
        """Keep the columns (sequences, one value per actuator or joint) and the flags."""
        put = object.__setattr__
        put(self, 't', t)
        put(self, 'feedback', feedback)
        put(self, 'stale', stale)
        put(self, 'waiting', waiting)
        put(self, '_columns', (tuple(pressures), saturated, target, measured, error, u, ar,
                               ac, target_clamped, joint_saturated, active))
        put(self, '_arrays', [None] * 11)

    def __setattr__(self, name, value):
        raise AttributeError(f'StepResult is read-only (tried to set {name!r})')

    @property
    def pressure_values(self) -> Tuple[float, ...]:
        """Return the pressures (MPa per actuator) as a tuple of floats."""
        return self._columns[0]

    @property
    def any_saturated(self) -> bool:
        """Return True if any actuator saturated this cycle."""
        return any(self._columns[1])

    def __repr__(self) -> str:
        names = sorted((c.index, name) for name, c in vars(StepResult).items()
                       if isinstance(c, _Column))
        columns = ', '.join(f'{name}={list(self._columns[k])!r}' for k, name in names)
        return (f'StepResult(t={self.t!r}, {columns}, feedback={self.feedback!r}, '
                f'stale={self.stale!r}, waiting={self.waiting!r})')


class ArAcController:
    """The Ar/Ac controller of one hand model (pure: no ROS, time passed in)."""

    def __init__(self, model: HandModel, config: ControllerConfig = ControllerConfig()):
        self._config = config.validate()
        self._pid_bank: Optional[PidBank] = None
        self._install(model, keep_pids=False)
        self.reset()

    # -- configuration (atomic: validated first, then swapped) ---------------------------
    @property
    def model(self) -> HandModel:
        """Return the hand model in use."""
        return self._model

    @property
    def config(self) -> ControllerConfig:
        """Return the mode and policies in use."""
        return self._config

    def set_model(self, model: HandModel) -> None:
        """Swap in a new model (limits, Ac, delays, gains) bumplessly; topology must match."""
        if (model.joints, model.actuators) != (self._model.joints, self._model.actuators) or \
                model.groups != self._model.groups:
            raise ControllerError('set_model: the topology (joints, actuators, tendon groups) '
                                  'is fixed at start; restart the controller to change it')
        self._install(model, keep_pids=True)

    def set_config(self, config: ControllerConfig) -> None:
        """Swap mode/policies; a mode change resets the PIDs (new operating point)."""
        config = config.validate()
        mode_changed = config.mode != self._config.mode
        old = self._config
        self._config = config
        try:
            self._install(self._model, keep_pids=not mode_changed)
        except ValueError:
            self._config = old
            raise

    def _install(self, model: HandModel, keep_pids: bool) -> None:
        specs = model.specs
        gains = [self._config._gains(s.gains.p, s.gains.i, s.gains.d, s.theta_min, s.theta_max)
                 for s in specs]
        n = len(specs)
        # PIDs first: a refused gain swap (validated, then atomic) leaves everything as it was.
        if keep_pids and self._pid_bank is not None and len(self._pid_bank) == n:
            self._pid_bank.set_gains(gains)
        else:
            self._pid_bank = PidBank(gains)
        master_of = [0] * n
        shared = [False] * n
        extensor_of = [0] * n       # joint -> actuator index of its group's extensor
        for g in model.groups:
            for k in g.joints:
                master_of[k] = g.master_joint
                shared[k] = len(g.joints) > 1
                extensor_of[k] = g.extensor
        ac_given = [float(s.ac) if s.ac is not None else 0.0 for s in specs]
        self._model = model
        self._n = n
        self._n_act = len(model.actuators)
        self._p_max = float(model.p_max)
        self._limits = [(float(s.theta_min), float(s.theta_max)) for s in specs]
        self._delay = [float(s.delay) for s in specs]
        # Per joint, the constants of eq. 7 and of eq. 11-17 (the model validated them).
        self._ar_rows = [ar_row(s.theta_min, s.theta_max, shared[k])
                         for k, s in enumerate(specs)]
        self._joint_rows = [
            group_row(master_of[k], ac_given[k] if master_of[k] == k else None,
                      ac_given[master_of[k]], model.actuator_index(s.flexor), extensor_of[k])
            for k, s in enumerate(specs)]

    @property
    def pid_states(self) -> Tuple[PidState, ...]:
        """PID state per joint (model order) after the last feedback cycle, or the reset one."""
        return self._pid_bank.states

    # -- run -----------------------------------------------------------------------------
    def restart_delays(self, t: float) -> None:
        """
        Restart the activation-delay clock at ``t`` (s): the start of a new motion.

        Every joint with a ``delay`` keeps its pair vented until ``delay`` s after ``t``, as
        after the first target (the paper's MP pair starting 0.5 s after DIP/PIP).
        """
        t = float(t)
        if not math.isfinite(t):
            raise ControllerError(f't = {t!r} is not finite')
        self._t0 = t

    def reset(self) -> None:
        """Forget time, targets and PID state: the next target restarts the delay clock."""
        self._t0: Optional[float] = None
        self._t_prev: Optional[float] = None
        self._was_fresh = False
        self._last_pressures = (0.0,) * len(self._model.actuators)
        self._pid_bank.reset()

    def step(self, t: float, targets: Optional[Sequence[float]],
             measured: Optional[Sequence[float]] = None,
             measured_stamp: Optional[float] = None) -> StepResult:
        """Run one cycle at time ``t`` (s); ``targets``/``measured`` in rad, joint order."""
        t = float(t)
        if not math.isfinite(t):
            raise ControllerError(f't = {t!r} is not finite')
        n = self._n
        if targets is None:
            return self._waiting(t)
        target = self._vector('targets', targets)
        meas = None if measured is None else self._vector('measured', measured)
        if self._t0 is None:
            self._t0 = t
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        if dt < 0.0:
            raise ControllerError(f'time went backwards: t = {t!r} < previous {self._t_prev!r}')
        self._t_prev = t
        cfg = self._config
        clamped_t = [lo if x < lo else (hi if x > hi else x)
                     for x, (lo, hi) in zip(target, self._limits)]
        target_clamped = [a != b for a, b in zip(clamped_t, target)]
        fresh = meas is not None and (measured_stamp is None or (
            math.isfinite(measured_stamp) and t - measured_stamp <= cfg.stale_timeout))
        feedback_mode = cfg.mode != 'feedforward'
        stale = feedback_mode and not fresh
        if stale and cfg.stale_policy != 'feedforward':
            self._was_fresh = False
            nan = [math.nan] * n
            if cfg.stale_policy != 'hold':
                self._last_pressures = (0.0,) * self._n_act
            return StepResult(t, self._last_pressures, [False] * self._n_act, clamped_t, nan,
                              nan, nan, nan, nan, target_clamped, [False] * n,
                              self._active(t), False, True, False)
        if feedback_mode and fresh:
            if not self._was_fresh:
                self._pid_bank.reset(keep_integral=True)   # re-seed the derivative, keep I
            u_ff = clamped_t if cfg.mode == 'feedforward_feedback' else None
            u = self._pid_bank.update_lists(clamped_t, meas, dt, u_ff)
            measured_out = meas
        else:
            u = clamped_t
            # A stale or missing measurement is not reported as if it were the joint's angle.
            measured_out = meas if fresh else [math.nan] * n
        error = [a - b for a, b in zip(clamped_t, measured_out)]
        self._was_fresh = feedback_mode and fresh
        pressures, saturated, ar, ac, joint_sat, active = self._solve(t, u)
        self._last_pressures = pressures
        joint_sat = [a or b for a, b in zip(joint_sat, target_clamped)]
        return StepResult(t, pressures, saturated, clamped_t, measured_out, error, u, ar, ac,
                          target_clamped, joint_sat, active, feedback_mode and fresh, stale,
                          False)

    # -- internals -----------------------------------------------------------------------
    def _vector(self, name: str, values: Sequence[float]) -> List[float]:
        """Return ``values`` as a list of n finite floats, or raise ControllerError."""
        v = plain_floats(values)
        if v is None or len(v) != self._n:
            # other input types, wrong length: numpy's view of it (the numbers or the error)
            arr = np.asarray(values, dtype=float)
            if arr.shape != (self._n,):
                raise ControllerError(f'{name}: expected {self._n} values (joints '
                                      f'{list(self._model.joints)}), got shape {arr.shape}')
            v = arr.tolist()
        if not math.isfinite(sum(v)):   # one sum; diagnose only then (it may just overflow)
            for k, x in enumerate(v):
                if not math.isfinite(x):
                    raise ControllerError(
                        f'{name}[{self._model.joints[k]}] = {x!r} is not finite')
        return v

    def _active(self, t: float) -> List[bool]:
        if self._t0 is None:
            return [False] * self._n
        elapsed = t - self._t0
        return [elapsed >= d for d in self._delay]

    def _waiting(self, t: float) -> StepResult:
        n, m = self._n, self._n_act
        nan = [math.nan] * n
        self._last_pressures = (0.0,) * m
        false_j = [False] * n
        return StepResult(t, self._last_pressures, [False] * m, nan, nan, nan, nan, nan, nan,
                          false_j, false_j, false_j, False, False, True)

    def _solve(self, t: float, u: List[float]):
        """Eq. 7 -> eq. 11-17 with the activation delays -> saturation (coordination.py)."""
        ar, ar_limited = angles_to_ar(u, self._ar_rows)
        active = self._active(t)
        pressures, ac = tendon_pressures(ar, self._joint_rows, active, self._n_act)
        # pressures are bounded by Ac, so only a non-finite entry makes the sum non-finite
        if not math.isfinite(sum(pressures)):   # cannot happen with a valid model
            raise ControllerError(f'non-finite pressure computed: {pressures!r}')
        clipped, saturated = clip_pressures(pressures, self._p_max)
        joint_sat = [lim or saturated[flexor] or saturated[extensor]
                     for lim, (_, _, _, flexor, extensor) in zip(ar_limited, self._joint_rows)]
        return tuple(clipped), saturated, ar, ac, joint_sat, active


def replace_config(config: ControllerConfig, **changes) -> ControllerConfig:
    """Return a validated copy of ``config`` with ``changes`` (for parameter updates)."""
    return replace(config, **changes).validate()
