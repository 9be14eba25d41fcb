"""
The pneumatically driven musculoskeletal plant: 1-DOF joint, index finger, whole hand.

Model (every number in :mod:`agonist_ros.sim.parameters`):

* Regulator + tube per actuator: the setpoint passes a transport delay, then a first-order
  lag (exact discretisation; its time constant may differ between filling and venting),
  giving the actual muscle pressure.
* Muscles: Tondu force (eq. 25) with the passive rubber term and Kelvin-Voigt viscosity
  (eq. 18), see :mod:`agonist_ros.sim.muscle`.
* Kinematics: muscle lengths are affine in the joint angles, ``x = x_bar + G (theta -
  theta_mid)`` (eq. 21-22 generalised), with ``G[m, j]`` the signed moment arm of muscle m at
  joint j (flexor +r, it lengthens as the joint extends; extensor -r). A 1-DOF pair has one
  flexor and one extensor on a pulley; a finger has one flexor per joint and ONE extensor
  spanning all its joints (paper Fig. 6); the hand is the composition of the tendon groups of
  its config. Torques are ``tau = -G^T T`` (virtual work). With ``finger_flexor_arm_slope``
  a finger flexor's arm grows linearly with flexion from its value at full extension,
  ``G(theta) = G (1 - S (theta - theta_max))``, and its length is the integral of that arm.
* Joints: ``I theta'' = tau + tau_ext - b theta' - tau_c sign(theta')`` (eq. 19 plus
  friction and an external torque, N m per joint, positive towards extension), each link its
  own inertia (links are light: inertial coupling between phalanges is neglected; the joints
  are coupled through the shared extensor). Flat table, no gravity (paper 4.2).
* Integration: fixed step, semi-implicit Euler; joint viscosity implicit, Coulomb friction as
  an implicit stick/slip projection (no chattering), hard stops as inelastic constraints
  (angle clamped, inward velocity removed), so the step is stable at the stops.

A :class:`BatchPlant` integrates B independent trials at once (batch dimension first), which
is how the experiments reach hundreds of plant-seconds per wall second; :class:`Plant` is a
single trial with the interface the ``plant_sim`` node uses.
"""

from dataclasses import dataclass
import math
from typing import Mapping, Optional, Sequence, Union

from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.core.ratings import RATED_PRESSURE
from agonist_ros.sim import muscle
from agonist_ros.sim.parameters import (EXTENSOR_1DOF, FLEXOR_1DOF, sim_parameters,
                                        SimParameters)
import numpy as np


#: Largest external torque accepted, N m: some 60 times what a 1-DOF muscle holds at 0.2 MPa
#: (29 N on a 5.2 mm arm, 0.15 N m), so any test load passes and a unit mistake (N mm, say)
#: is refused.
MAX_EXTERNAL_TORQUE = 10.0


@dataclass(frozen=True)
class Layout:
    """Geometry and per-muscle / per-joint constants of a plant (before trial variation)."""

    arms: np.ndarray          # G, (M, N) signed moment arms at mid-range, m
    arm_slope: np.ndarray     # S, (M, N) relative growth of the arm per rad below arm_ref
    arm_ref: np.ndarray       # (N,) angle at which every arm equals G (the upper stop)
    length: np.ndarray        # (M,) natural length x0, m
    max_force: np.ndarray     # (M,) N at RATED_PRESSURE, eps = 0
    contraction: np.ndarray   # (M,) max contraction at RATED_PRESSURE
    threshold: np.ndarray     # (M,) pressure at which the passive rubber term is overcome
    pre_contraction: np.ndarray  # (M,) contraction at theta_mid
    inertia: np.ndarray       # (N,) kg m^2
    viscous: np.ndarray       # (N,) N m s/rad
    coulomb: np.ndarray       # (N,) N m
    lower: np.ndarray         # (N,) hard stop, rad
    upper: np.ndarray         # (N,) hard stop, rad
    mid: np.ndarray           # (N,) angle at which every muscle is at its pre-contraction


def model_from_config(config: Union[str, Mapping]) -> HandModel:
    """Return the HandModel of a config name, a YAML path or a flat parameter mapping."""
    if isinstance(config, Mapping):
        return HandModel.from_parameters(config)
    if not isinstance(config, str):
        raise TypeError(f'config must be a name, a path or a mapping, not {type(config)}')
    return HandModel.from_parameters(load_parameters(config_path(config)))


def build_layout(model: HandModel, p: SimParameters) -> Layout:
    """Compose the plant geometry from the tendon groups of ``model``."""
    n, m = len(model.joints), len(model.actuators)
    lower = np.array([s.theta_min for s in model.specs]) - p.stop_margin
    upper = np.array([s.theta_max for s in model.specs]) + p.stop_margin
    a = {'arms': np.zeros((m, n)), 'arm_slope': np.zeros((m, n)), 'length': np.zeros(m),
         'max_force': np.zeros(m), 'contraction': np.zeros(m),
         'threshold': np.full(m, p.p_threshold), 'inertia': np.zeros(n),
         'viscous': np.zeros(n), 'coulomb': np.zeros(n)}
    for g in model.groups:
        if len(g.joints) == 1:
            _pair(a, g, p, 0.5 * (upper - lower), n)
        else:
            _finger(a, g, p, 0.5 * (upper - lower))
    return Layout(**a, arm_ref=upper.copy(), pre_contraction=np.full(m, p.pre_contraction),
                  lower=lower, upper=upper, mid=0.5 * (lower + upper))


def _pair(a, g, p: SimParameters, half, n: int) -> None:
    """Fill the arrays ``a`` for a lone antagonistic pair on a pulley (section 2.2)."""
    ext_data, flex_data = EXTENSOR_1DOF, FLEXOR_1DOF
    if p.identical_muscles:
        ext_data = flex_data = type(EXTENSOR_1DOF)(
            *(0.5 * (x + y) for x, y in zip(
                (EXTENSOR_1DOF.length, EXTENSOR_1DOF.contraction, EXTENSOR_1DOF.max_force),
                (FLEXOR_1DOF.length, FLEXOR_1DOF.contraction, FLEXOR_1DOF.max_force))))
    # strain swing of the 1-DOF muscles between mid-range and a stop
    pair_stroke = p.pulley_radius * (math.pi / 2.0) / FLEXOR_1DOF.length
    k, e, f = g.joints[0], g.extensor, g.flexors[0]
    r_e = pair_stroke * flex_data.length / half[k]
    a['arms'][e, k] = -r_e
    a['arms'][f, k] = r_e * p.flexor_arm_ratio
    for i, d in ((e, ext_data), (f, flex_data)):
        a['length'][i], a['max_force'][i], a['contraction'][i] = \
            d.length, d.max_force, d.contraction
    a['inertia'][k] = p.inertia if n == 1 else p.wrist_inertia
    a['viscous'][k] = p.joint_viscous if n == 1 else p.joint_viscous * 10.0
    a['coulomb'][k] = p.coulomb if n == 1 else p.coulomb * 10.0


def _finger(a, g, p: SimParameters, half) -> None:
    """Fill the arrays ``a`` for a tendon group: one flexor per joint, one extensor."""
    e = g.extensor
    a['threshold'][[e, *g.flexors]] = p.finger_p_threshold
    a['length'][e] = p.finger_extensor_length
    a['max_force'][e], a['contraction'][e] = p.finger_max_force, p.finger_contraction
    distal = [k for i, k in enumerate(g.joints) if i != g.master]
    distal_inertia = list(p.finger_inertia[:2])[-len(distal):] if distal else []
    while len(distal_inertia) < len(distal):       # groups longer than a finger
        distal_inertia.insert(0, p.finger_inertia[0])
    for i, (k, f) in enumerate(zip(g.joints, g.flexors)):
        a['max_force'][f], a['contraction'][f] = p.finger_max_force, p.finger_contraction
        if i == g.master:
            a['length'][f] = p.finger_mp_flexor_length
            r_e = p.finger_stroke * a['length'][f] / half[k]
            r_f = r_e * p.mp_flexor_arm_ratio
            a['inertia'][k] = p.finger_inertia[2]
        else:
            a['length'][f] = p.finger_flexor_length
            r_f = p.finger_stroke * a['length'][f] / half[k]
            r_e = r_f * p.finger_extensor_arm_ratio
            a['inertia'][k] = distal_inertia[distal.index(k)]
        a['arms'][f, k] = r_f
        a['arms'][e, k] = -r_e
        a['arm_slope'][f, k] = p.finger_flexor_arm_slope
        a['viscous'][k] = p.finger_viscous
        a['coulomb'][k] = p.finger_coulomb


class BatchPlant:
    """B independent trials of one plant, integrated together (arrays are (B, ...))."""

    def __init__(self, model: HandModel, params: Optional[SimParameters] = None,
                 seeds: Sequence[int] = (0,)):
        """Build the plant of ``model``; trial b's actuator spread is drawn from ``seeds[b]``."""
        self.model = model
        self.params = (params or SimParameters()).validate()
        self.layout = build_layout(model, self.params)
        self.joints = tuple(model.joints)
        self.actuators = tuple(model.actuators)
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError('a BatchPlant needs at least one trial (one seed)')
        self.seeds = tuple(seeds)
        p, lay = self.params, self.layout
        batch, m = len(seeds), len(self.actuators)
        base = muscle.coefficients(lay.max_force, lay.contraction, lay.threshold, p.force_law)
        spread = np.stack([np.random.default_rng(s).standard_normal((3, m)) for s in seeds])
        scale = np.maximum(1.0 + p.variation * spread, 0.5)              # (B, 3, M)
        self.coef = muscle.MuscleCoefficients(
            gain=base.gain * scale[:, 0], beta=base.beta * scale[:, 1],
            rubber=base.rubber * scale[:, 2])
        self._g_t = lay.arms.T.copy()                  # (N, M): x_dev = dtheta @ G^T
        self._g = lay.arms.copy()                      # (M, N): tau = -T @ G
        # (M, N) G * S for angle-dependent arms (None: constant arms, the common case)
        self._gs = lay.arms * lay.arm_slope if np.any(lay.arm_slope) else None
        self._e_mid2 = (lay.mid - lay.arm_ref) ** 2
        self._inv_x0 = 1.0 / lay.length
        self._lag_fill = self._lag(p.pressure_tau)
        self._lag_vent = self._lag(p.pressure_tau * p.vent_tau_ratio)
        self._ndelay = int(round(p.transport_delay / p.dt))
        self._visc = p.viscosity
        self._dt = p.dt
        self._dt_over_i = p.dt / lay.inertia
        self._damp = 1.0 / (1.0 + p.dt * lay.viscous / lay.inertia)
        self._stick = p.dt * lay.coulomb / lay.inertia
        # (M, N): braid dry friction, per MPa, as a joint velocity change per step
        self._fric_arms = np.abs(lay.arms) * (p.muscle_friction * p.dt / lay.inertia)
        self._stiction = max(p.stiction, 1.0)
        self.batch = batch
        self.reset()

    def _lag(self, tau: float) -> float:
        """Return the exact per-step gain of a first-order lag (1: no lag)."""
        return 1.0 if tau <= 0.0 else 1.0 - math.exp(-self.params.dt / tau)

    # -- state ------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Return the fixed internal step, s."""
        return self._dt

    @property
    def t(self) -> float:
        """Return the simulated time, s."""
        return self._steps * self._dt

    @property
    def external_torque(self) -> np.ndarray:
        """Return the external torque in force, N m per joint, (B, N) (a copy)."""
        return self._ext.copy()

    def reset(self, angles=None) -> None:
        """Vent everything, remove external torques, stop the joints at ``angles`` (0 clipped)."""
        lay = self.layout
        n, m, b = len(self.joints), len(self.actuators), self.batch
        if angles is None:
            theta = np.clip(np.zeros(n), lay.lower, lay.upper)
        else:
            theta = np.asarray(angles, dtype=float)
            if theta.shape not in ((n,), (b, n)) or not np.all(np.isfinite(theta)):
                raise ValueError(f'angles: expected {n} finite values (joints {self.joints})')
            theta = np.clip(theta, lay.lower, lay.upper)
        self.theta = np.broadcast_to(theta, (b, n)).copy()
        self.omega = np.zeros((b, n))
        self.pressure = np.zeros((b, m))
        self.command = np.zeros((b, m))
        self._ext = np.zeros((b, n))
        self._line = np.zeros((max(self._ndelay, 1), b, m))
        self._head = 0
        self._steps = 0
        self._target_steps = 0.0

    def set_commands(self, pressures) -> None:
        """Set regulator setpoints in MPa, (M,) for all trials or (B, M); clipped to [0, 0.2]."""
        arr = np.asarray(pressures, dtype=float)
        m = len(self.actuators)
        if arr.shape not in ((m,), (self.batch, m)):
            raise ValueError(f'set_commands: expected {m} pressures (actuators '
                             f'{list(self.actuators)}) or shape ({self.batch}, {m}), '
                             f'got shape {arr.shape}')
        if not np.isfinite(arr).all():
            raise ValueError('set_commands: pressures must be finite')
        np.minimum(np.maximum(arr, 0.0), RATED_PRESSURE, out=self.command)

    def set_external_torque(self, torques) -> None:
        """
        Apply external torques, N m per joint (positive extends), (N,) for all trials or (B, N).

        They act from the next step until changed (``reset`` removes them). Refused with
        ValueError, changing nothing, when the shape is wrong or a value is not finite or
        beyond :data:`MAX_EXTERNAL_TORQUE`.
        """
        arr = np.asarray(torques, dtype=float)
        n = len(self.joints)
        if arr.shape not in ((n,), (self.batch, n)):
            raise ValueError(f'external torque: expected {n} values in N m (joints '
                             f'{list(self.joints)}) or shape ({self.batch}, {n}), got shape '
                             f'{arr.shape}')
        flat = arr.reshape(-1)
        bad = np.flatnonzero(~(np.abs(flat) <= MAX_EXTERNAL_TORQUE))       # NaN is bad too
        if bad.size:
            k, value = int(bad[0]) % n, float(flat[bad[0]])
            why = 'is not finite' if not math.isfinite(value) else \
                f'is outside +-{MAX_EXTERNAL_TORQUE:g} N m'
            raise ValueError(f'external torque on joint {self.joints[k]} = {value!r} N m {why}')
        # a new array, bound in one assignment: a step running in another thread sees the
        # old torques or the new ones, never a mix
        self._ext = np.broadcast_to(arr, (self.batch, n)).copy()

    def advance(self, duration: float) -> None:
        """Integrate ``duration`` seconds in fixed steps (a remainder carries to the next call)."""
        duration = float(duration)
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f'advance: duration = {duration!r} s must be finite and >= 0')
        self._target_steps += duration / self._dt
        n = int(math.floor(self._target_steps + 1e-9)) - self._steps
        for _ in range(n):
            self._step()
        self._steps += n

    # -- internals --------------------------------------------------------------------------
    def _setpoint(self) -> np.ndarray:
        """Pass the commands through the transport delay line; return this step's setpoint."""
        if not self._ndelay:
            return self.command
        setpoint = self._line[self._head].copy()
        self._line[self._head] = self.command
        self._head = (self._head + 1) % self._ndelay
        return setpoint

    def _kinematics(self, theta, omega):
        """Return strain eps and dx/dt (B, M), and theta - arm_ref (B, N; None: constant G)."""
        lay = self.layout
        dx = (theta - lay.mid) @ self._g_t
        xdot = omega @ self._g_t
        e = None
        if self._gs is not None:
            # dx/dtheta = G (1 - S e), e = theta - ref: x - x_bar = G (theta - mid)
            # - G S (e^2 - (mid - ref)^2) / 2
            e = theta - lay.arm_ref
            dx -= 0.5 * (e * e - self._e_mid2) @ self._gs.T
            xdot -= (e * omega) @ self._gs.T
        return lay.pre_contraction - dx * self._inv_x0, xdot, e

    def _step(self) -> None:
        lay, coef = self.layout, self.coef
        setpoint = self._setpoint()
        p = self.pressure
        if self._lag_fill == self._lag_vent:
            p += (setpoint - p) * self._lag_fill
        else:
            p += (setpoint - p) * np.where(setpoint > p, self._lag_fill, self._lag_vent)
        eps, xdot, d = self._kinematics(self.theta, self.omega)
        tension = muscle.tension(p, eps, xdot, coef, self._visc, self.params.force_law,
                                 self.params.rubber_term)
        tau = self._ext - tension @ self._g
        if self._gs is not None:
            tau += (tension @ self._gs) * d
        v = (self.omega + self._dt_over_i * tau) * self._damp
        stick = self._stick + p @ self._fric_arms
        stick = np.where(self.omega == 0.0, stick * self._stiction, stick)
        # |v| <= stick: stuck; else slowed by stick (ufuncs: np.clip costs more per call)
        v -= np.minimum(np.maximum(v, -stick), stick)
        th = self.theta + self._dt * v
        clipped = np.minimum(np.maximum(th, lay.lower), lay.upper)
        if (clipped != th).any():
            v = np.where(th < lay.lower, np.maximum(v, 0.0), v)
            v = np.where(th > lay.upper, np.minimum(v, 0.0), v)
            th = clipped
        self.theta = th
        self.omega = v

    def muscle_tensions(self) -> np.ndarray:
        """Return the current tendon tensions, N, (B, M) (for analysis and plots)."""
        eps, xdot, _ = self._kinematics(self.theta, self.omega)
        return muscle.tension(self.pressure, eps, xdot, self.coef, self._visc,
                              self.params.force_law, self.params.rubber_term)

    def joint_stiffness(self) -> np.ndarray:
        """
        Return the muscles' static joint stiffness at the current state, N m/rad, (B, N).

        ``sum_m G[m, j]^2 dF_m/dx_m`` with the tangent of the force law (eq. 29 generalised to
        eq. 25: a slack muscle adds nothing); constant arms assumed (``arm_slope`` ignored).
        """
        eps, xdot, _ = self._kinematics(self.theta, np.zeros_like(self.omega))
        taut = muscle.tension(self.pressure, eps, xdot, self.coef, 0.0, self.params.force_law,
                              self.params.rubber_term) > 0.0
        if self.params.force_law == 'linear':
            taut = np.ones_like(taut)
        k = muscle.stiffness(self.pressure, eps, self.coef, self.params.force_law)
        return (np.where(taut, k, 0.0) * self._inv_x0) @ (self._g * self._g)

    @classmethod
    def from_config(cls, config: Union[str, Mapping], seeds: Sequence[int] = (0,),
                    **overrides) -> 'BatchPlant':
        """Build from a config name / path / flat parameters with simulator ``overrides``."""
        return cls(model_from_config(config), sim_parameters(**overrides), seeds)


class Plant:
    """One simulated robot: the interface of the ``plant_sim`` node (1-D arrays)."""

    def __init__(self, model: HandModel, params: Optional[SimParameters] = None,
                 seed: int = 0):
        """Build the plant of ``model`` with the actuator spread drawn from ``seed``."""
        self._b = BatchPlant(model, params, (seed,))
        self.joints = self._b.joints
        self.actuators = self._b.actuators
        self.model = model
        self.params = self._b.params
        self.seed = int(seed)

    @classmethod
    def from_config(cls, config: Union[str, Mapping], seed: int = 0, **overrides) -> 'Plant':
        """Build from 'one_dof' | 'index_finger' | 'squse_hand' | a YAML path | flat params."""
        return cls(model_from_config(config), sim_parameters(**overrides), seed)

    @property
    def batch_plant(self) -> BatchPlant:
        """Return the underlying one-trial BatchPlant."""
        return self._b

    @property
    def dt(self) -> float:
        """Return the fixed internal step, s."""
        return self._b.dt

    @property
    def t(self) -> float:
        """Return the simulated time, s."""
        return self._b.t

    @property
    def angles(self) -> np.ndarray:
        """Joint angles, rad."""
        return self._b.theta[0].copy()

    @property
    def velocities(self) -> np.ndarray:
        """Joint velocities, rad/s."""
        return self._b.omega[0].copy()

    @property
    def pressures(self) -> np.ndarray:
        """Actual muscle pressures after the regulator and tube, MPa."""
        return self._b.pressure[0].copy()

    @property
    def commands(self) -> np.ndarray:
        """Regulator setpoints in force, MPa (after clipping)."""
        return self._b.command[0].copy()

    def tensions(self) -> np.ndarray:
        """Tendon tensions, N."""
        return self._b.muscle_tensions()[0]

    def reset(self, angles=None) -> None:
        """Vent everything, remove external torques, stop the joints at ``angles`` (0 clipped)."""
        self._b.reset(angles)

    def set_commands(self, pressures) -> None:
        """Set regulator setpoints, MPa per actuator; validated, clipped to [0, 0.2]."""
        arr = np.asarray(pressures, dtype=float)
        if arr.shape != (len(self.actuators),):
            raise ValueError(f'set_commands: expected {len(self.actuators)} pressures '
                             f'(actuators {list(self.actuators)}), got shape {arr.shape}')
        self._b.set_commands(arr)

    @property
    def external_torque(self) -> np.ndarray:
        """External torque in force, N m per joint (positive extends)."""
        return self._b.external_torque[0]

    def set_external_torque(self, torques) -> None:
        """Apply external torques, N m per joint; ValueError (nothing changed) if refused."""
        arr = np.asarray(torques, dtype=float)
        if arr.shape != (len(self.joints),):
            raise ValueError(f'external torque: expected {len(self.joints)} values in N m '
                             f'(joints {list(self.joints)}), got shape {arr.shape}')
        self._b.set_external_torque(arr)

    def advance(self, duration: float) -> None:
        """Integrate ``duration`` seconds with the fixed internal step."""
        self._b.advance(duration)
