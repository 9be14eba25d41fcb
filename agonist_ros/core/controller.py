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
   MP by 0.5 s). The clock starts at the first step that has targets; :meth:`reset` restarts it.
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
from typing import Optional, Sequence, Tuple

from agonist_ros.core.coordination import AR_FLOOR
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


@dataclass(frozen=True)
class StepResult:
    """Outcome of one control cycle. Per-actuator and per-joint arrays in model order."""

    t: float
    pressures: np.ndarray          # MPa per actuator, within [0, p_max]
    saturated: np.ndarray          # bool per actuator: the solve asked for more than p_max
    target: np.ndarray             # rad per joint (clamped into [theta_min, theta_max])
    measured: np.ndarray           # rad per joint (NaN when no fresh measurement was given)
    error: np.ndarray              # target - measured (NaN when no fresh measurement)
    u: np.ndarray                  # control signal (eq. 6; = target in feedforward)
    ar: np.ndarray                 # Ar used (after clamp and group floor)
    ac: np.ndarray                 # Ac per joint (given on masters, eq. 14-15 elsewhere)
    target_clamped: np.ndarray     # bool per joint: target outside [theta_min, theta_max]
    joint_saturated: np.ndarray    # bool per joint: Ar clamped/floored or an actuator saturated
    active: np.ndarray             # bool per joint: activation delay elapsed
    feedback: bool                 # a fresh measurement closed the loop this cycle
    stale: bool                    # a feedback mode ran without a fresh measurement
    waiting: bool                  # no target yet: everything vented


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
        tmin = np.array([s.theta_min for s in specs])
        tmax = np.array([s.theta_max for s in specs])
        master_of = np.zeros(n, dtype=int)
        is_master = np.zeros(n, dtype=bool)
        shared = np.zeros(n, dtype=bool)
        for g in model.groups:
            for k in g.joints:
                master_of[k] = g.master_joint
                shared[k] = len(g.joints) > 1
            is_master[g.master_joint] = True
        self._model = model
        self._n = n
        self._tmin, self._tmax, self._range = tmin, tmax, tmax - tmin
        self._ac_given = np.array([s.ac if s.ac is not None else 0.0 for s in specs])
        self._delay = np.array([s.delay for s in specs])
        self._master_of, self._is_master, self._shared = master_of, is_master, shared
        self._floor = np.where(shared, AR_FLOOR, 0.0)
        self._flexor = np.array([model.actuator_index(s.flexor) for s in specs])
        self._masters = np.flatnonzero(is_master)
        self._extensor = np.array([model.actuator_index(specs[k].extensor)
                                   for k in self._masters])
        # joint -> position of its group's master in _masters (for the extensor's flag)
        self._group_pos = np.searchsorted(self._masters, master_of)
        self._n_act = len(model.actuators)

    @property
    def pid_states(self) -> Tuple[PidState, ...]:
        """PID state per joint (model order) after the last feedback cycle, or the reset one."""
        return self._pid_bank.states

    # -- run -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget time, targets and PID state: the next target restarts the delay clock."""
        self._t0: Optional[float] = None
        self._t_prev: Optional[float] = None
        self._was_fresh = False
        self._last_pressures = np.zeros(len(self._model.actuators))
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
        # np.minimum/np.maximum: the same as np.clip for finite input, a third of its cost.
        clamped_t = np.minimum(np.maximum(target, self._tmin), self._tmax)
        target_clamped = clamped_t != target
        fresh = meas is not None and (measured_stamp is None or (
            math.isfinite(measured_stamp) and t - measured_stamp <= cfg.stale_timeout))
        feedback_mode = cfg.mode != 'feedforward'
        stale = feedback_mode and not fresh
        if stale and cfg.stale_policy != 'feedforward':
            self._was_fresh = False
            nan = np.full(n, np.nan)
            p = self._last_pressures if cfg.stale_policy == 'hold' else np.zeros_like(
                self._last_pressures)
            self._last_pressures = p.copy()
            false_a = np.zeros(len(p), dtype=bool)
            false_j = np.zeros(n, dtype=bool)
            return StepResult(t, p.copy(), false_a, clamped_t, nan, nan, nan, nan, nan,
                              target_clamped, false_j, self._active(t), False, True, False)
        if feedback_mode and fresh:
            if not self._was_fresh:
                self._pid_bank.reset(keep_integral=True)   # re-seed the derivative, keep I
            u_ff = clamped_t if cfg.mode == 'feedforward_feedback' else None
            u = self._pid_bank.update(clamped_t, meas, dt, u_ff)
            measured_out, error = meas, clamped_t - meas
        else:
            u = clamped_t
            # A stale or missing measurement is not reported as if it were the joint's angle.
            measured_out = meas if fresh else np.full(n, np.nan)
            error = clamped_t - measured_out
        self._was_fresh = feedback_mode and fresh
        pressures, saturated, ar, ac, joint_sat, active = self._solve(t, u)
        self._last_pressures = pressures
        return StepResult(t, pressures.copy(), saturated, clamped_t, measured_out, error, u,
                          ar, ac, target_clamped, joint_sat | target_clamped, active,
                          feedback_mode and fresh, stale, False)

    # -- internals -----------------------------------------------------------------------
    def _vector(self, name: str, values: Sequence[float]) -> np.ndarray:
        arr = np.asarray(values, dtype=float)
        if arr.shape != (self._n,):
            raise ControllerError(f'{name}: expected {self._n} values (joints '
                                  f'{list(self._model.joints)}), got shape {arr.shape}')
        if not math.isfinite(np.add.reduce(arr)):   # one reduction; diagnose only then
            bad = ~np.isfinite(arr)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ControllerError(
                    f'{name}[{self._model.joints[k]}] = {float(arr[k])!r} is not finite')
        return arr

    def _active(self, t: float) -> np.ndarray:
        if self._t0 is None:
            return np.zeros(self._n, dtype=bool)
        return (t - self._t0) >= self._delay

    def _waiting(self, t: float) -> StepResult:
        n, m = self._n, len(self._model.actuators)
        nan = np.full(n, np.nan)
        self._last_pressures = np.zeros(m)
        false_j = np.zeros(n, dtype=bool)
        return StepResult(t, np.zeros(m), np.zeros(m, dtype=bool), nan, nan, nan, nan, nan,
                          nan, false_j, false_j, false_j, False, False, True)

    def _solve(self, t: float, u: np.ndarray):
        """Eq. 7 -> eq. 11-17 -> delay -> saturation, vectorised over all joints."""
        raw = (u - self._tmin) / self._range
        ar = np.minimum(np.maximum(raw, self._floor), 1.0)
        ar_limited = ar != raw
        pe_group = ar[self._master_of] * self._ac_given[self._master_of]
        # Non-masters are always in shared groups, so their Ar >= AR_FLOOR > 0.
        ac = np.where(self._is_master, self._ac_given,
                      pe_group / np.where(self._is_master, 1.0, ar))
        pf = (1.0 - ar) * ac
        active = self._active(t)
        pressures = np.zeros(self._n_act)
        pressures[self._flexor] = np.where(active, pf, 0.0)
        masters = self._masters
        pressures[self._extensor] = np.where(active[masters], pe_group[masters], 0.0)
        # pressures are bounded by Ac, so only a non-finite entry makes the sum non-finite
        if not math.isfinite(np.add.reduce(pressures)):   # cannot happen with a valid model
            raise ControllerError(f'non-finite pressure computed: {pressures!r}')
        clipped = np.minimum(np.maximum(pressures, 0.0), self._model.p_max)
        saturated = clipped != pressures
        joint_sat = ar_limited | saturated[self._flexor]
        ext_sat = saturated[self._extensor]
        joint_sat |= ext_sat[self._group_pos]
        return clipped, saturated, ar, ac, joint_sat, active


def replace_config(config: ControllerConfig, **changes) -> ControllerConfig:
    """Return a validated copy of ``config`` with ``changes`` (for parameter updates)."""
    return replace(config, **changes).validate()
