"""
The paper's experiments, run offline: the real ArAcController against the simulated plant.

A protocol is a table of *cases* (mode, Ac, target, delay, sinusoid, external torque, gains:
see :func:`run_cases`), each run on every seed: a seed is one simulated robot (its actuator
spread) with its own sensor noise. Every trial has its own controller (the config's
``core.controller.ArAcController``, changed only where the case says, or a baseline of
:mod:`agonist_ros.experiments.baselines`), stepped at the config's ``rate_hz`` on the sensor
model's readings, and all trials of a protocol are integrated as one
:class:`~agonist_ros.sim.plant.BatchPlant`.

Protocols (paper section in brackets):

* :func:`ar_sweep` (4.2): desired -90 ... 90 deg in 10 deg steps, Ac 0.1 / 0.15 / 0.2 MPa,
  feedforward, steady state read after 10 s.
* :func:`step_response` (5.2): steps from 0 deg (the paper's -30 and -60, and beyond it the
  extension side), Ac 0.15 / 0.2 MPa, feedforward vs PID (Table 5 gains).
* :func:`finger_step` (6.2): DIP -25, PIP -30, MP -40 deg, Ac3 0.2 MPa, with and without the
  0.5 s MP delay (and, beyond the paper, in the feedback modes).
* :func:`p_bar` (eq. 2): the least Ac that reaches both stops, per seed.
"""

from dataclasses import dataclass, field
import math
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union

from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.experiments.baselines import BASELINE_MODES, BaselineBatch
from agonist_ros.sim.plant import BatchPlant
from agonist_ros.sim.sensor import SensorModel
import numpy as np

DEG = math.pi / 180.0
#: Offset of a trial's sensor-noise seed from its plant seed.
SENSOR_SEED_OFFSET = 7919


def load_config(config: Union[str, Mapping[str, Any]]) -> Dict[str, Any]:
    """Return the flat ar_ac_controller parameters of a config name, path or mapping."""
    if isinstance(config, Mapping):
        return dict(config)
    return load_parameters(config_path(config))


def controller_for(params: Mapping[str, Any], mode: Optional[str] = None,
                   ac: Optional[float] = None, delay: Optional[float] = None,
                   changes: Optional[Mapping[str, Any]] = None,
                   gains: Optional[Sequence[float]] = None) -> ArAcController:
    """
    Build the controller of ``params`` with the protocol's changes applied.

    ``ac`` replaces Ac on every master joint, ``delay`` the delay of every master joint that
    has one (the paper's MP delay), ``gains`` (p, i, d) the PID gains of every joint,
    ``changes`` any other flat parameters.
    """
    model = HandModel.from_parameters(params)
    upd: Dict[str, Any] = dict(changes or {})
    if gains is not None:
        for name in model.joints:
            upd.update({f'gains.{name}.{k}': float(v) for k, v in zip('pid', gains)})
    for g in model.groups:
        name = model.joints[g.master_joint]
        if ac is not None:
            upd[f'joint.{name}.ac'] = float(ac)
        if delay is not None and (model.specs[g.master_joint].delay > 0.0 or delay == 0.0):
            upd[f'joint.{name}.delay'] = float(delay)
    if upd:
        model = model.with_parameters(upd)
    cfg = ControllerConfig(mode=mode or str(params.get('mode', 'feedforward')),
                           stale_timeout=float(params.get('stale_timeout', 0.1)))
    return ArAcController(model, cfg)


@dataclass
class BatchResult:
    """Time series of a batch of trials (trial index first)."""

    t: np.ndarray                 # (T,) s, control ticks that were recorded
    theta: np.ndarray             # (B, T, N) true angles, rad
    measured: np.ndarray          # (B, T, N) sensor readings used (NaN before the first)
    commands: np.ndarray          # (B, T, M) controller output, MPa
    pressures: np.ndarray         # (B, T, M) actual muscle pressures, MPa
    targets: np.ndarray           # (B, T, N) rad, the targets given at each recorded tick
    joints: tuple
    actuators: tuple
    info: List[Dict[str, Any]] = field(default_factory=list)   # per trial: labels

    def final(self, window: float = 0.0) -> np.ndarray:
        """Return the true angles at the end (mean over the last ``window`` s), (B, N)."""
        if window <= 0.0:
            return self.theta[:, -1]
        keep = self.t >= self.t[-1] - window - 1e-9
        return self.theta[:, keep].mean(axis=1)


class _ArAcTrial:
    """
    One ArAcController in a batch; a feedforward one is held while nothing it reads moves.

    In feedforward mode the controller's output is a function of the target and of which
    joints are active (eq. 3-5, 11-17 and the delay; no state, the measurement unused), so
    once every joint is active it repeats its output until the target changes: the trial is
    then not stepped, and its last output stands. ``hold=False`` steps it every tick.
    """

    __slots__ = ('ctrl', 'row', 'ff', 'held', 'target')

    def __init__(self, ctrl: ArAcController, row: int, hold: bool) -> None:
        self.ctrl, self.row = ctrl, row
        self.ff = hold and ctrl.config.mode == 'feedforward'
        self.held, self.target = False, None

    def step(self, t, targets, measured, stamp, rows, blocks) -> bool:
        """Step the controller unless held; put its pressures in ``rows``; return True if so."""
        target = targets[self.row]
        if self.held and target == self.target:
            return False
        meas = None if measured is None else measured()[self.row]
        res = self.ctrl.step(t, target, meas, stamp)
        rows[self.row] = res.pressure_values
        self.target = target
        self.held = self.ff and res.active.all()
        return True


class _BatchTrials:
    """A baseline controller covering rows ``start:stop`` of the batch."""

    __slots__ = ('ctrl', 'rows')

    def __init__(self, ctrl, start: int) -> None:
        self.ctrl, self.rows = ctrl, slice(start, start + ctrl.trials)

    held = False

    def step(self, t, targets, measured, stamp, rows, blocks) -> bool:
        """Step the batch; put its pressures in ``blocks``; return True."""
        sl = self.rows
        meas = None if measured is None else np.asarray(measured()[sl])
        blocks.append((sl, self.ctrl.step_batch(t, np.asarray(targets[sl]), meas, stamp)))
        return True


def _trials(controllers, hold: bool):
    """Return (trial runners, number of trials) for ArAc controllers and baseline batches."""
    runners, row = [], 0
    for c in controllers:
        if isinstance(c, ArAcController):
            runners.append(_ArAcTrial(c, row, hold))
            row += 1
        else:
            runners.append(_BatchTrials(c, row))
            row += c.trials
    return runners, row


def _as_function(value, b: int, n: int) -> Callable[[float], np.ndarray]:
    """Return ``value`` (a (B, N) array, broadcastable, or a function of t) as a function."""
    if callable(value):
        return value
    arr = np.broadcast_to(np.asarray(value, dtype=float), (b, n)).copy()
    return lambda t: arr


def run_batch(params: Mapping[str, Any], controllers: Sequence[Any], targets,
              seeds: Sequence[int], duration: float,
              sim_overrides: Optional[Mapping[str, Any]] = None, record_every: int = 1,
              initial=None, info: Optional[List[Dict[str, Any]]] = None,
              plant_config: Union[str, Mapping[str, Any], None] = None, torque=None,
              hold_feedforward: bool = True) -> BatchResult:
    """
    Run trials closed-loop: sensor -> controller (config rate) -> regulators -> plant.

    ``controllers``: one ArAcController per trial, or a baseline batch covering ``trials``
    trials. ``targets`` (rad) and ``torque`` (external torque, N m, None = none) are (B, N)
    arrays or functions of t returning them. ``seeds``: one per trial (actuator spread; the
    sensor noise is seeded ``seed + SENSOR_SEED_OFFSET``). The plant's geometry (stops,
    moment arms) comes from ``plant_config``, never from a calibrated controller range.
    """
    model = HandModel.from_parameters(params)
    n, m = len(model.joints), len(model.actuators)
    runners, b = _trials(controllers, hold_feedforward)
    if len(seeds) != b:
        raise ValueError(f'{len(seeds)} seeds for {b} trials')
    plant_params = params if plant_config is None else load_config(plant_config)
    plant = BatchPlant.from_config(dict(plant_params), seeds=seeds,
                                   **dict(sim_overrides or {}))
    plant.reset(initial)
    sensor = SensorModel.for_joints(n, seeds=[s + SENSOR_SEED_OFFSET for s in seeds])
    loop = _Loop(plant, sensor, runners, targets, torque, m)
    period = 1.0 / float(params.get('rate_hz', 200.0))
    ticks = int(round(duration / period))
    rec = _Recorder(ticks // record_every + 1, b, n, m)
    for k in range(ticks + 1):
        t = k * period
        meas, target = loop.tick(t)
        if k % record_every == 0:
            rec.add(t, plant, meas, loop.commands, target)
    return rec.result(model, info)


class _Loop:
    """One control tick of a batch: sample, step the controllers, command, disturb."""

    def __init__(self, plant: BatchPlant, sensor: SensorModel, runners, targets, torque,
                 m: int) -> None:
        b, n = plant.batch, len(plant.joints)
        self.plant, self.sensor, self.runners = plant, sensor, runners
        self.fixed_targets = not callable(targets)
        self.target_at = _as_function(targets, b, n)
        self.torque_at = None if torque is None else _as_function(torque, b, n)
        self.commands = np.zeros((b, m))
        self.command_rows = [(0.0,) * m] * b     # the ArAc trials' pressures, per trial
        self.rows = self.target_at(0.0).tolist()

    def tick(self, t: float):
        """Advance to ``t`` and run the controllers; return (reading or None, targets)."""
        plant, sensor = self.plant, self.sensor
        while sensor.due(t):                     # sensor samples up to (and at) this tick
            ts = sensor.next_sample_time
            plant.advance(ts - plant.t)
            sensor.sample(ts, plant.theta)
        plant.advance(t - plant.t)
        meas, stamp = sensor.reading(t)
        target = self.target_at(t)
        if not self.fixed_targets:
            self.rows = target.tolist()
        measured = None if meas is None else _Rows(meas)
        blocks: List = []
        changed = False
        for r in self.runners:
            changed |= r.step(t, self.rows, measured, stamp, self.command_rows, blocks)
        if self.fixed_targets:                   # a held trial stays held: drop it
            self.runners = [r for r in self.runners if not r.held]
        if changed:
            self.commands = np.array(self.command_rows, dtype=float)
            for sl, block in blocks:
                self.commands[sl] = block
            plant.set_commands(self.commands)
        if self.torque_at is not None:
            plant.set_external_torque(self.torque_at(t))
        return meas, target


class _Rows:
    """The sensor readings of a tick as lists of floats, converted on first use."""

    __slots__ = ('array', 'rows')

    def __init__(self, array: np.ndarray) -> None:
        self.array, self.rows = array, None

    def __call__(self):
        if self.rows is None:
            self.rows = self.array.tolist()
        return self.rows


class _Recorder:
    """Preallocated time series of a batch run."""

    def __init__(self, size: int, b: int, n: int, m: int) -> None:
        self.r = 0
        self.t = np.zeros(size)
        self.theta = np.zeros((b, size, n))
        self.measured = np.full((b, size, n), np.nan)
        self.commands = np.zeros((b, size, m))
        self.pressures = np.zeros((b, size, m))
        self.targets = np.zeros((b, size, n))

    def add(self, t, plant, meas, commands, targets) -> None:
        r = self.r
        if r >= len(self.t):
            return
        self.t[r] = t
        self.theta[:, r] = plant.theta
        if meas is not None:
            self.measured[:, r] = meas
        self.commands[:, r] = commands
        self.pressures[:, r] = plant.pressure
        self.targets[:, r] = targets
        self.r = r + 1

    def result(self, model: HandModel, info) -> BatchResult:
        r = self.r
        return BatchResult(self.t[:r], self.theta[:, :r], self.measured[:, :r],
                           self.commands[:, :r], self.pressures[:, :r], self.targets[:, :r],
                           model.joints, model.actuators, info or [])


# -- cases: the experiments as data ----------------------------------------------------------
@dataclass
class StepSet:
    """One BatchResult plus a label per trial (its case's keys and its seed)."""

    result: BatchResult
    labels: List[Dict[str, Any]]

    def select(self, **match) -> List[int]:
        """Return the trial indices whose labels match every ``key=value``."""
        return [i for i, lab in enumerate(self.labels)
                if all(lab.get(key) == v for key, v in match.items())]

    def seeds(self) -> List[int]:
        """Return the seeds of the set, in order of first appearance."""
        return list(dict.fromkeys(lab['seed'] for lab in self.labels))


def _per_joint(value, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0])) if n == 1 else np.concatenate([arr, np.zeros(n - 1)])
    if arr.size != n:
        raise ValueError(f'{what} = {value!r}: expected 1 or {n} values')
    return arr


def _case_controller(params, case: Mapping[str, Any], trials: int):
    """Return the controllers of one case on ``trials`` seeds (a list)."""
    mode = case.get('mode', params.get('mode', 'feedforward'))
    if mode in BASELINE_MODES:
        model = HandModel.from_parameters(params)
        return [BaselineBatch(mode, model, trials, case['gains'], ac=case.get('ac'),
                              stale_timeout=float(params.get('stale_timeout', 0.1)))]
    return [controller_for(params, mode=mode, ac=case.get('ac'), delay=case.get('delay'),
                           changes=case.get('changes'), gains=case.get('gains'))
            for _ in range(trials)]


def _schedules(cases, seeds, n: int):
    """Return per-trial targets (a function of t) and torques (a function, or None)."""
    rep = len(seeds)
    rows = [(np.radians(_per_joint(c['target_deg'], n, 'target_deg')),
             np.radians(_per_joint(c.get('sine_amp_deg', 0.0), n, 'sine_amp_deg')),
             2.0 * math.pi * float(c.get('sine_hz', 0.0)),
             _per_joint(c.get('torque', 0.0), n, 'torque'), float(c.get('torque_at', 0.0)))
            for c in cases for _ in range(rep)]
    centre, amp = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    omega = np.array([[r[2]] for r in rows])
    tq, t_on = np.array([r[3] for r in rows]), np.array([r[4] for r in rows])
    if np.any(amp) and np.any(omega):
        def targets(t):
            return centre + amp * np.sin(omega * t)
    else:
        targets = centre
    if not np.any(tq):
        return targets, None
    return targets, lambda t: tq * (t >= t_on - 1e-9)[:, None]


def run_cases(config: Union[str, Mapping[str, Any]], cases: Sequence[Mapping[str, Any]],
              seeds: Sequence[int] = (0,), duration: float = 10.0,
              sim_overrides: Optional[Mapping[str, Any]] = None, plant_config=None,
              record_every: int = 1, initial=None) -> StepSet:
    """
    Run every case on every seed in one batch; labels are the case's keys plus ``seed``.

    Case keys: ``target_deg`` (required; one value for the first joint or one per joint),
    ``mode`` (an ArAc mode or a baseline mode; default the config's), ``ac`` (MPa),
    ``delay`` (s, master joints), ``gains`` ((p, i, d): every joint's PID gains, or a
    baseline's in MPa/rad), ``changes`` (flat controller parameters), ``sine_hz`` and
    ``sine_amp_deg`` (a sinusoid about ``target_deg``), ``torque`` (N m, external, per joint
    or on the first) from ``torque_at`` s; any other key is a label only.
    """
    params = load_config(config)
    n = len(HandModel.from_parameters(params).joints)
    seeds = [int(s) for s in seeds]
    controllers, labels = [], []
    for case in cases:
        controllers += _case_controller(params, case, len(seeds))
        labels += [dict(case, seed=s) for s in seeds]
    targets, torque = _schedules(cases, seeds, n)
    res = run_batch(params, controllers, targets, seeds * len(cases), duration,
                    sim_overrides, record_every=record_every, initial=initial,
                    info=labels, plant_config=plant_config, torque=torque)
    return StepSet(res, labels)


# -- the paper's protocols --------------------------------------------------------------------
#: Section 4.2 desired angles, deg.
SWEEP_DEG = tuple(float(d) for d in range(-90, 91, 10))


@dataclass
class SweepResult:
    """Steady states of an Ar sweep: ``theta[a, k, i]`` for Ac a, seed k, desired angle i."""

    acs: np.ndarray
    desired: np.ndarray           # rad
    ar: np.ndarray                # Ar the controller commanded per desired angle
    theta: np.ndarray             # rad (A, K, I), true angle after ``duration``
    measured: np.ndarray          # rad (A, K, I), what the sensor read at that time
    theta_min: float
    theta_max: float
    duration: float
    seeds: tuple = ()


def sweep_cases(acs=(0.1, 0.15, 0.2), desired_deg: Sequence[float] = SWEEP_DEG) -> List[Dict]:
    """Return the cases of the section 4.2 sweep (feedforward, label ``sweep``)."""
    return [{'protocol': 'sweep', 'mode': 'feedforward', 'ac': float(ac),
             'target_deg': float(d)} for ac in acs for d in desired_deg]


def sweep_result(steps: StepSet, params: Mapping[str, Any]) -> SweepResult:
    """Collect the sweep cases of ``steps`` (run on a one-joint config) into a SweepResult."""
    spec = HandModel.from_parameters(params).specs[0]
    idx = steps.select(protocol='sweep')
    labs = [steps.labels[i] for i in idx]
    acs = sorted({lab['ac'] for lab in labs})
    desired = sorted({lab['target_deg'] for lab in labs})
    seeds = steps.seeds()
    shape = (len(acs), len(seeds), len(desired))
    theta, meas = np.full(shape, np.nan), np.full(shape, np.nan)
    for i, lab in zip(idx, labs):
        at = (acs.index(lab['ac']), seeds.index(lab['seed']), desired.index(lab['target_deg']))
        theta[at] = steps.result.theta[i, -1, 0]
        meas[at] = steps.result.measured[i, -1, 0]
    d = np.radians(desired)
    ar = np.clip((d - spec.theta_min) / (spec.theta_max - spec.theta_min), 0.0, 1.0)
    return SweepResult(np.asarray(acs), d, ar, theta, meas, spec.theta_min, spec.theta_max,
                       float(steps.result.t[-1]), tuple(seeds))


def ar_sweep(config: Union[str, Mapping] = 'one_dof', acs=(0.1, 0.15, 0.2),
             desired_deg: Sequence[float] = SWEEP_DEG, seeds: Sequence[int] = (0,),
             duration: float = 10.0,
             sim_overrides: Optional[Mapping[str, Any]] = None) -> SweepResult:
    """Ar sweep of section 4.2 on a one-joint config (feedforward, eq. 3-5)."""
    steps = run_cases(config, sweep_cases(acs, desired_deg), seeds, duration, sim_overrides,
                      record_every=50)
    return sweep_result(steps, load_config(config))


def step_cases(targets_deg=(-30.0, -60.0), acs=(0.15, 0.2),
               modes=('feedforward', 'feedback')) -> List[Dict]:
    """Return the cases of the section 5.2 steps (label ``step``)."""
    return [{'protocol': 'step', 'target_deg': float(tg), 'ac': float(ac), 'mode': mode}
            for tg in targets_deg for ac in acs for mode in modes]


def step_response(config: Union[str, Mapping] = 'one_dof', targets_deg=(-30.0, -60.0),
                  acs=(0.15, 0.2), modes=('feedforward', 'feedback'),
                  seeds: Sequence[int] = (0,), duration: float = 10.0,
                  sim_overrides: Optional[Mapping[str, Any]] = None,
                  changes: Optional[Mapping[str, Any]] = None,
                  plant_config=None) -> StepSet:
    """Step responses of section 5.2 on a one-joint config, from 0 deg."""
    cases = step_cases(targets_deg, acs, modes)
    if changes:
        cases = [dict(c, changes=dict(changes)) for c in cases]
    return run_cases(config, cases, seeds, duration, sim_overrides, plant_config)


#: Section 6.2 targets (DIP, PIP, MP), deg.
FINGER_TARGETS_DEG = (-25.0, -30.0, -40.0)


def finger_cases(delays=(0.0, 0.5), modes=('feedforward',), targets_deg=FINGER_TARGETS_DEG,
                 ac: float = 0.2) -> List[Dict]:
    """Return the cases of the section 6.2 finger step (label ``finger``)."""
    return [{'protocol': 'finger', 'mode': mode, 'delay': float(delay), 'ac': float(ac),
             'target_deg': tuple(float(x) for x in targets_deg)}
            for mode in modes for delay in delays]


def finger_step(config: Union[str, Mapping] = 'index_finger', delays=(0.0, 0.5),
                modes=('feedforward',), seeds: Sequence[int] = (0,), duration: float = 10.0,
                targets_deg=FINGER_TARGETS_DEG, ac: float = 0.2,
                sim_overrides: Optional[Mapping[str, Any]] = None,
                changes: Optional[Mapping[str, Any]] = None, plant_config=None) -> StepSet:
    """Index-finger step of section 6.2 from full extension, Ac3 = ``ac``."""
    cases = finger_cases(delays, modes, targets_deg, ac)
    if changes:
        cases = [dict(c, changes=dict(changes)) for c in cases]
    return run_cases(config, cases, seeds, duration, sim_overrides, plant_config)


def p_bar(config: Union[str, Mapping] = 'one_dof', acs=None, tolerance_deg: float = 1.0,
          duration: float = 5.0, seeds: Sequence[int] = (0,),
          sim_overrides: Optional[Mapping[str, Any]] = None) -> np.ndarray:
    """
    Estimate P-bar (eq. 2) per seed: the least Ac that drives the joint to both stops.

    Runs the plant with the pressures of eq. 3-4 at Ar = 0 and Ar = 1 directly (the controller
    would command exactly these); NaN for a seed where no Ac in ``acs`` reaches both stops.
    """
    params = load_config(config)
    acs = np.arange(0.05, 0.2001, 0.005) if acs is None else np.asarray(acs, dtype=float)
    seeds = [int(s) for s in seeds]
    a, k = len(acs), len(seeds)
    plant = BatchPlant.from_config(dict(params), seeds=[s for s in seeds for _ in range(2 * a)],
                                   **dict(sim_overrides or {}))
    model = plant.model
    f = model.actuator_index(model.specs[0].flexor)
    e = model.actuator_index(model.specs[0].extensor)
    cmd = np.zeros((k, 2, a, len(model.actuators)))
    cmd[:, 0, :, f] = acs                       # Ar = 0: full flexion
    cmd[:, 1, :, e] = acs                       # Ar = 1: full extension
    plant.set_commands(cmd.reshape(plant.batch, -1))
    plant.advance(duration)
    lo, hi = plant.layout.lower[0], plant.layout.upper[0]
    tol = math.radians(tolerance_deg)
    theta = plant.theta[:, 0].reshape(k, 2, a)
    ok = (theta[:, 0] <= lo + tol) & (theta[:, 1] >= hi - tol)
    return np.array([float(acs[np.argmax(row)]) if row.any() else math.nan for row in ok])
