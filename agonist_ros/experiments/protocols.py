"""
The paper's experiments, run offline: the real ArAcController against the simulated plant.

Each protocol builds one controller per trial (``core.controller.ArAcController`` with the
config's model, changed only where the protocol says: Ac, mode, delay), steps it at the
config's ``rate_hz`` on the sensor model's readings, and integrates all trials of the
protocol as one :class:`~agonist_ros.sim.plant.BatchPlant` (trial b has its own actuator
spread from its own seed, its own sensor noise and its own controller).

Protocols (paper section in brackets):

* :func:`ar_sweep` (4.2): desired -90 ... 90 deg in 10 deg steps, Ac 0.1 / 0.15 / 0.2 MPa,
  feedforward, steady state read after 10 s, six trials.
* :func:`step_response` (5.2): -30 and -60 deg, Ac 0.15 / 0.2 MPa, feedforward vs PID
  (Table 5 gains), five trials.
* :func:`finger_step` (6.2): DIP -25, PIP -30, MP -40 deg, Ac3 0.2 MPa, with and without the
  0.5 s MP delay (and, beyond the paper, in the feedback modes).
"""

from dataclasses import dataclass, field
import math
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.sim.plant import BatchPlant
from agonist_ros.sim.sensor import SensorModel
import numpy as np

DEG = math.pi / 180.0


def load_config(config: Union[str, Mapping[str, Any]]) -> Dict[str, Any]:
    """Return the flat ar_ac_controller parameters of a config name, path or mapping."""
    if isinstance(config, Mapping):
        return dict(config)
    return load_parameters(config_path(config))


def controller_for(params: Mapping[str, Any], mode: Optional[str] = None,
                   ac: Optional[float] = None, delay: Optional[float] = None,
                   changes: Optional[Mapping[str, Any]] = None) -> ArAcController:
    """
    Build the controller of ``params`` with the protocol's changes applied.

    ``ac`` replaces Ac on every master joint, ``delay`` the delay of every master joint that
    has one (the paper's MP delay), ``changes`` any other flat parameters.
    """
    model = HandModel.from_parameters(params)
    upd: Dict[str, Any] = dict(changes or {})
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
    targets: np.ndarray           # (B, N) rad
    joints: tuple
    actuators: tuple
    info: List[Dict[str, Any]] = field(default_factory=list)   # per trial: labels

    def final(self, window: float = 0.0) -> np.ndarray:
        """Return the true angles at the end (mean over the last ``window`` s), (B, N)."""
        if window <= 0.0:
            return self.theta[:, -1]
        keep = self.t >= self.t[-1] - window - 1e-9
        return self.theta[:, keep].mean(axis=1)


def run_batch(params: Mapping[str, Any], controllers: Sequence[ArAcController],
              targets, seeds: Sequence[int], duration: float,
              sim_overrides: Optional[Mapping[str, Any]] = None, record_every: int = 1,
              initial=None, info: Optional[List[Dict[str, Any]]] = None,
              plant_config: Union[str, Mapping[str, Any], None] = None) -> BatchResult:
    """Run trials closed-loop: sensor -> controller (config rate) -> regulators -> plant."""
    model = HandModel.from_parameters(params)
    n, m = len(model.joints), len(model.actuators)
    b = len(controllers)
    targets = np.broadcast_to(np.asarray(targets, dtype=float), (b, n)).copy()
    if len(seeds) != b:
        raise ValueError(f'{len(seeds)} seeds for {b} trials')
    # the plant's geometry (stops, moment arms) comes from the robot's config, never from a
    # calibrated controller range
    plant_params = params if plant_config is None else load_config(plant_config)
    plant = BatchPlant.from_config(dict(plant_params), seeds=seeds,
                                   **dict(sim_overrides or {}))
    plant.reset(initial)
    sensor = SensorModel.for_joints(n, seeds=[s + 7919 for s in seeds])
    rate = float(params.get('rate_hz', 200.0))
    ticks = int(round(duration * rate))
    period = 1.0 / rate
    n_rec = ticks // record_every + 1
    rec_t = np.zeros(n_rec)
    rec_th = np.zeros((b, n_rec, n))
    rec_meas = np.full((b, n_rec, n), np.nan)
    rec_cmd = np.zeros((b, n_rec, m))
    rec_p = np.zeros((b, n_rec, m))
    commands = np.zeros((b, m))
    r = 0
    for k in range(ticks + 1):
        t = k * period
        while sensor.due(t):                 # sensor samples up to (and at) this tick
            ts = sensor.next_sample_time
            plant.advance(ts - plant.t)
            sensor.sample(ts, plant.theta)
        plant.advance(t - plant.t)
        meas, stamp = sensor.reading(t)
        for i, ctrl in enumerate(controllers):
            res = ctrl.step(t, targets[i], None if meas is None else meas[i], stamp)
            commands[i] = res.pressures
        plant.set_commands(commands)
        if k % record_every == 0 and r < n_rec:
            rec_t[r] = t
            rec_th[:, r] = plant.theta
            if meas is not None:
                rec_meas[:, r] = meas
            rec_cmd[:, r] = commands
            rec_p[:, r] = plant.pressure
            r += 1
    return BatchResult(rec_t[:r], rec_th[:, :r], rec_meas[:, :r], rec_cmd[:, :r],
                       rec_p[:, :r], targets, model.joints, model.actuators, info or [])


# -- the paper's protocols --------------------------------------------------------------------
@dataclass
class SweepResult:
    """Steady states of an Ar sweep: ``theta[a, k, i]`` for Ac a, trial k, desired angle i."""

    acs: np.ndarray
    desired: np.ndarray           # rad
    ar: np.ndarray                # Ar the controller commanded per desired angle
    theta: np.ndarray             # rad (A, K, I), true angle after ``duration``
    measured: np.ndarray          # rad (A, K, I), what the sensor read at that time
    theta_min: float
    theta_max: float
    duration: float


def ar_sweep(config: Union[str, Mapping] = 'one_dof', acs=(0.1, 0.15, 0.2),
             desired_deg: Sequence[float] = tuple(range(-90, 91, 10)), trials: int = 6,
             duration: float = 10.0, seed: int = 0,
             sim_overrides: Optional[Mapping[str, Any]] = None,
             joint: Optional[str] = None) -> SweepResult:
    """Ar sweep of section 4.2 on a one-joint config (feedforward, eq. 3-5)."""
    params = load_config(config)
    model = HandModel.from_parameters(params)
    k = 0 if joint is None else model.joint_index(joint)
    spec = model.specs[k]
    desired = np.radians(np.asarray(desired_deg, dtype=float))
    ctrls, targets, seeds = [], [], []
    for ac in acs:
        for trial in range(trials):
            for d in desired:
                ctrls.append(controller_for(params, mode='feedforward', ac=ac))
                tgt = np.array([s.target if s.target is not None else 0.0
                                for s in model.specs])
                tgt[k] = d
                targets.append(tgt)
                seeds.append(seed * 1000 + trial)
    res = run_batch(params, ctrls, targets, seeds, duration, sim_overrides)
    shape = (len(acs), trials, len(desired))
    ar = (desired - spec.theta_min) / (spec.theta_max - spec.theta_min)
    return SweepResult(np.asarray(acs, dtype=float), desired, np.clip(ar, 0.0, 1.0),
                       res.theta[:, -1, k].reshape(shape),
                       res.measured[:, -1, k].reshape(shape),
                       spec.theta_min, spec.theta_max, duration)


@dataclass
class StepSet:
    """Step responses: one BatchResult plus a label per trial (target, Ac, mode, trial)."""

    result: BatchResult
    labels: List[Dict[str, Any]]

    def select(self, **match) -> List[int]:
        """Return the trial indices whose labels match every ``key=value``."""
        return [i for i, lab in enumerate(self.labels)
                if all(lab.get(key) == v for key, v in match.items())]


def step_response(config: Union[str, Mapping] = 'one_dof', targets_deg=(-30.0, -60.0),
                  acs=(0.15, 0.2), modes=('feedforward', 'feedback'), trials: int = 5,
                  duration: float = 10.0, seed: int = 0,
                  sim_overrides: Optional[Mapping[str, Any]] = None,
                  changes: Optional[Mapping[str, Any]] = None,
                  plant_config=None) -> StepSet:
    """Step responses of section 5.2 on a one-joint config, from 0 deg."""
    params = load_config(config)
    ctrls, targets, seeds, labels = [], [], [], []
    for target in targets_deg:
        for ac in acs:
            for mode in modes:
                for trial in range(trials):
                    ctrls.append(controller_for(params, mode=mode, ac=ac, changes=changes))
                    targets.append([math.radians(target)])
                    seeds.append(seed * 1000 + trial)
                    labels.append({'target_deg': float(target), 'ac': float(ac),
                                   'mode': mode, 'trial': trial})
    res = run_batch(params, ctrls, targets, seeds, duration, sim_overrides,
                    plant_config=plant_config)
    return StepSet(res, labels)


#: Section 6.2 targets (DIP, PIP, MP), deg.
FINGER_TARGETS_DEG = (-25.0, -30.0, -40.0)


def finger_step(config: Union[str, Mapping] = 'index_finger', delays=(0.0, 0.5),
                modes=('feedforward',), trials: int = 1, duration: float = 10.0,
                seed: int = 0, targets_deg=FINGER_TARGETS_DEG, ac: float = 0.2,
                sim_overrides: Optional[Mapping[str, Any]] = None,
                changes: Optional[Mapping[str, Any]] = None, plant_config=None) -> StepSet:
    """Index-finger step of section 6.2 from full extension, Ac3 = ``ac``."""
    params = load_config(config)
    ctrls, seeds, labels = [], [], []
    for mode in modes:
        for delay in delays:
            for trial in range(trials):
                ctrls.append(controller_for(params, mode=mode, ac=ac, delay=delay,
                                            changes=changes))
                seeds.append(seed * 1000 + trial)
                labels.append({'mode': mode, 'delay': float(delay), 'trial': trial})
    res = run_batch(params, ctrls, np.radians(targets_deg), seeds, duration, sim_overrides,
                    plant_config=plant_config)
    return StepSet(res, labels)


def p_bar(config: Union[str, Mapping] = 'one_dof', acs=None, tolerance_deg: float = 1.0,
          duration: float = 5.0, seed: int = 0,
          sim_overrides: Optional[Mapping[str, Any]] = None) -> float:
    """
    Estimate P-bar (eq. 2): the least Ac that drives the joint to both stops (Ar = 0, 1).

    Runs the plant with the pressures of eq. 3-4 at Ar = 0 and Ar = 1 directly (the controller
    would command exactly these); returns NaN if no Ac in ``acs`` reaches both stops.
    """
    params = load_config(config)
    acs = np.arange(0.05, 0.2001, 0.005) if acs is None else np.asarray(acs, dtype=float)
    plant = BatchPlant.from_config(dict(params), seeds=[seed] * (2 * len(acs)),
                                   **dict(sim_overrides or {}))
    model = plant.model
    f = model.actuator_index(model.specs[0].flexor)
    e = model.actuator_index(model.specs[0].extensor)
    cmd = np.zeros((plant.batch, len(model.actuators)))
    cmd[:len(acs), f] = acs                     # Ar = 0: full flexion
    cmd[len(acs):, e] = acs                     # Ar = 1: full extension
    plant.set_commands(cmd)
    plant.advance(duration)
    lo, hi = plant.layout.lower[0], plant.layout.upper[0]
    tol = math.radians(tolerance_deg)
    ok = (plant.theta[:len(acs), 0] <= lo + tol) & (plant.theta[len(acs):, 0] >= hi - tol)
    return float(acs[np.argmax(ok)]) if ok.any() else float('nan')
