"""
HandModel: joints, actuators, tendon groups and limits, built from the parameter layout.

The parameter layout of docs/architecture.md, section Parameters (flat ROS parameter names)::

    joints: [dip, pip, mp]            # order of /joint_states
    actuators: [p1, p2, p3f, pe]      # order of /pressure_commands
    p_max: 0.2                        # MPa, the valves' and the muscles' limit
    joint.<j>.flexor: p3f             # actuator names
    joint.<j>.extensor: pe            # joints naming the same extensor form a tendon group
    joint.<j>.theta_min / theta_max   # rad; Ar = 0 at theta_min, Ar = 1 at theta_max (eq. 5)
    joint.<j>.ac                      # MPa; given on exactly one joint (the master) per group
    joint.<j>.delay                   # s, activation delay of this joint's pair (default 0)
    joint.<j>.target                  # rad, optional initial/example target
    gains.<j>.p / .i / .d             # PID gains (eq. 6), default 0

Every rule is checked when the model is built, and a violation raises
:class:`TopologyError` naming the joint or actuator and the rule, so a bad YAML never
reaches the valves.
"""

from dataclasses import dataclass, field, replace
import math
import re
from typing import Any, Dict, Mapping, Optional, Tuple

from agonist_ros.core.ratings import RATED_PRESSURE

#: A joint or actuator name, matched whole (``fullmatch``: ``$`` alone would let 'mp\n' in).
_NAME = re.compile(r'[A-Za-z][A-Za-z0-9_]*')
JOINT_KEYS = ('flexor', 'extensor', 'theta_min', 'theta_max', 'ac', 'delay', 'target')
GAIN_KEYS = ('p', 'i', 'd')


class TopologyError(ValueError):
    """A hand description that breaks a rule; the message names the offender and the rule."""


@dataclass(frozen=True)
class Gains:
    """PID gains of one joint (paper eq. 6, Table 5)."""

    p: float = 0.0
    i: float = 0.0
    d: float = 0.0


@dataclass(frozen=True)
class JointSpec:
    """One joint: its antagonistic pair, its range, activity, delay and gains."""

    name: str
    flexor: str
    extensor: str
    theta_min: float
    theta_max: float
    ac: Optional[float] = None
    delay: float = 0.0
    target: Optional[float] = None
    gains: Gains = field(default_factory=Gains)


@dataclass(frozen=True)
class TendonGroup:
    """
    Joints that share one extensor (eq. 13); a lone antagonistic pair is a group of one.

    ``joints`` and ``flexors`` are indices into the model's joints and actuators;
    ``master`` indexes ``joints`` (the joint whose Ac is given).
    """

    extensor: int
    joints: Tuple[int, ...]
    flexors: Tuple[int, ...]
    master: int

    @property
    def master_joint(self) -> int:
        """Index (into the model's joints) of the master joint."""
        return self.joints[self.master]


def _finite(owner: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TopologyError(f'{owner}.{key} = {value!r} must be a number')
    value = float(value)
    if not math.isfinite(value):
        raise TopologyError(f'{owner}.{key} = {value!r} must be finite')
    return value


def _names(kind: str, value: Any) -> Tuple[str, ...]:
    if isinstance(value, str) or not hasattr(value, '__iter__'):
        raise TopologyError(f'{kind} = {value!r} must be a list of names')
    names = tuple(value)
    if not names:
        raise TopologyError(f'{kind} must name at least one entry')
    seen = set()
    for name in names:
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise TopologyError(
                f'{kind}: {name!r} is not a valid name (letter, then letters/digits/_)')
        if name in seen:
            raise TopologyError(f'{kind}: {name!r} is listed twice')
        seen.add(name)
    return names


@dataclass(frozen=True)
class HandModel:
    """A validated hand: build with :meth:`from_parameters` (or the constructor + validate)."""

    joints: Tuple[str, ...]
    actuators: Tuple[str, ...]
    specs: Tuple[JointSpec, ...]
    p_max: float = RATED_PRESSURE
    groups: Tuple[TendonGroup, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, 'groups', self._validate())

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_parameters(cls, params: Mapping[str, Any]) -> 'HandModel':
        """Build from flat ROS-style parameters (``joint.<j>.<key>``, ``gains.<j>.<k>``)."""
        joints = _names('joints', params.get('joints', ()))
        actuators = _names('actuators', params.get('actuators', ()))
        p_max = _finite('hand', 'p_max', params.get('p_max', RATED_PRESSURE))
        for key in params:
            parts = key.split('.')
            if parts[0] in ('joint', 'gains') and len(parts) == 3 and parts[1] not in joints:
                raise TopologyError(f'{key}: unknown joint {parts[1]!r} (joints: {list(joints)})')
            if parts[0] == 'joint' and len(parts) == 3 and parts[2] not in JOINT_KEYS:
                raise TopologyError(f'{key}: unknown joint key {parts[2]!r} '
                                    f'(allowed: {list(JOINT_KEYS)})')
            if parts[0] == 'gains' and len(parts) == 3 and parts[2] not in GAIN_KEYS:
                raise TopologyError(f'{key}: unknown gain {parts[2]!r} (allowed: p, i, d)')
        specs = []
        for j in joints:
            owner = f'joint.{j}'
            for req in ('flexor', 'extensor', 'theta_min', 'theta_max'):
                if f'{owner}.{req}' not in params:
                    raise TopologyError(f'{owner}.{req} is missing')
            ac = params.get(f'{owner}.ac')
            target = params.get(f'{owner}.target')
            gains = Gains(*(_finite(f'gains.{j}', k, params.get(f'gains.{j}.{k}', 0.0))
                            for k in GAIN_KEYS))
            specs.append(JointSpec(
                name=j,
                flexor=str(params[f'{owner}.flexor']),
                extensor=str(params[f'{owner}.extensor']),
                theta_min=_finite(owner, 'theta_min', params[f'{owner}.theta_min']),
                theta_max=_finite(owner, 'theta_max', params[f'{owner}.theta_max']),
                ac=None if ac is None else _finite(owner, 'ac', ac),
                delay=_finite(owner, 'delay', params.get(f'{owner}.delay', 0.0)),
                target=None if target is None else _finite(owner, 'target', target),
                gains=gains))
        return cls(joints=joints, actuators=actuators, specs=tuple(specs), p_max=p_max)

    def to_parameters(self) -> Dict[str, Any]:
        """Return the flat parameter dict this model was (or could have been) built from."""
        out: Dict[str, Any] = {'joints': list(self.joints), 'actuators': list(self.actuators),
                               'p_max': self.p_max}
        for s in self.specs:
            owner = f'joint.{s.name}'
            out[f'{owner}.flexor'] = s.flexor
            out[f'{owner}.extensor'] = s.extensor
            out[f'{owner}.theta_min'] = s.theta_min
            out[f'{owner}.theta_max'] = s.theta_max
            if s.ac is not None:
                out[f'{owner}.ac'] = s.ac
            out[f'{owner}.delay'] = s.delay
            if s.target is not None:
                out[f'{owner}.target'] = s.target
            for k in GAIN_KEYS:
                out[f'gains.{s.name}.{k}'] = getattr(s.gains, k)
        return out

    def with_parameters(self, changes: Mapping[str, Any]) -> 'HandModel':
        """Return a new, fully validated model with ``changes`` applied (all or nothing)."""
        params = self.to_parameters()
        params.update(changes)
        return HandModel.from_parameters(params)

    def with_spec(self, joint: str, **kwargs) -> 'HandModel':
        """Return a new validated model with fields of one joint replaced."""
        k = self.joint_index(joint)
        specs = list(self.specs)
        specs[k] = replace(specs[k], **kwargs)
        return HandModel(self.joints, self.actuators, tuple(specs), self.p_max)

    # -- lookup -------------------------------------------------------------------------
    def joint_index(self, name: str) -> int:
        """Index of a joint by name; unknown names raise with the list of known joints."""
        try:
            return self.joints.index(name)
        except ValueError:
            raise TopologyError(f'unknown joint {name!r} (joints: {list(self.joints)})') from None

    def actuator_index(self, name: str) -> int:
        """Index of an actuator by name; unknown names raise with the known actuators."""
        try:
            return self.actuators.index(name)
        except ValueError:
            raise TopologyError(
                f'unknown actuator {name!r} (actuators: {list(self.actuators)})') from None

    def spec(self, name: str) -> JointSpec:
        """Return the spec of a joint by name."""
        return self.specs[self.joint_index(name)]

    def group_of(self, joint: int) -> TendonGroup:
        """Return the tendon group that holds joint index ``joint``."""
        for g in self.groups:
            if joint in g.joints:
                return g
        raise TopologyError(f'joint index {joint} is in no group')  # unreachable when valid

    def ac_of(self, joint: int) -> Optional[float]:
        """Given Ac of a joint (None for joints whose Ac is derived by eq. 14-15)."""
        return self.specs[joint].ac

    # -- validation ---------------------------------------------------------------------
    def _validate(self) -> Tuple[TendonGroup, ...]:
        """Check every rule (raise TopologyError naming the first broken one); return groups."""
        _names('joints', self.joints)
        _names('actuators', self.actuators)
        if not 0.0 < self.p_max <= RATED_PRESSURE:
            raise TopologyError(f'p_max = {self.p_max!r} MPa must be within (0, '
                                f'{RATED_PRESSURE}] (the rated pressure of the muscles)')
        if len(self.specs) != len(self.joints):
            raise TopologyError(f'{len(self.specs)} joint specs for {len(self.joints)} joints')
        flexor_of: Dict[str, str] = {}          # flexor -> its joint's name
        extensor_users: Dict[str, list] = {}    # extensor -> indices of its joints
        for k, (name, s) in enumerate(zip(self.joints, self.specs)):
            if s.name != name:
                raise TopologyError(f'joint spec {k} is named {s.name!r}, expected {name!r}')
            self._check_pair(s, flexor_of)
            flexor_of[s.flexor] = name
            extensor_users.setdefault(s.extensor, []).append(k)
            self._check_values(s)
        self._check_actuator_use(flexor_of, extensor_users)
        return self._tendon_groups(extensor_users)

    def _check_pair(self, s: JointSpec, flexor_of: Mapping[str, str]) -> None:
        """Check a joint's flexor and extensor: two actuators, its flexor no other joint's."""
        owner = f'joint.{s.name}'
        for role in ('flexor', 'extensor'):
            act = getattr(s, role)
            if act not in self.actuators:
                raise TopologyError(f'{owner}.{role} = {act!r} is not an actuator '
                                    f'(actuators: {list(self.actuators)})')
        if s.flexor == s.extensor:
            raise TopologyError(f'{owner}: flexor and extensor are the same actuator '
                                f'{s.flexor!r}; an antagonistic pair needs two')
        if s.flexor in flexor_of:
            raise TopologyError(f'{owner}.flexor = {s.flexor!r} is already the flexor of '
                                f'joint {flexor_of[s.flexor]!r}; a flexor drives one joint')

    def _check_values(self, s: JointSpec) -> None:
        """Check a joint's numbers: range, Ac within (0, p_max], delay, target, gains."""
        owner = f'joint.{s.name}'
        if not (math.isfinite(s.theta_min) and math.isfinite(s.theta_max)):
            raise TopologyError(f'{owner}: theta_min/theta_max must be finite')
        if not s.theta_min < s.theta_max:
            raise TopologyError(f'{owner}: theta_min = {s.theta_min!r} must be < '
                                f'theta_max = {s.theta_max!r} rad')
        if s.ac is not None and not (math.isfinite(s.ac) and 0.0 < s.ac <= self.p_max):
            raise TopologyError(f'{owner}.ac = {s.ac!r} MPa must be within '
                                f'(0, p_max = {self.p_max}]')
        if not (math.isfinite(s.delay) and s.delay >= 0.0):
            raise TopologyError(f'{owner}.delay = {s.delay!r} s must be >= 0')
        if s.target is not None and not math.isfinite(s.target):
            raise TopologyError(f'{owner}.target = {s.target!r} must be finite')
        for g in GAIN_KEYS:
            v = getattr(s.gains, g)
            if not (math.isfinite(v) and v >= 0.0):
                raise TopologyError(f'gains.{s.name}.{g} = {v!r} must be >= 0 and finite')

    def _check_actuator_use(self, flexor_of: Mapping[str, str],
                            extensor_users: Mapping[str, list]) -> None:
        """Check that every actuator is used, as a flexor or as an extensor, not both."""
        for act in flexor_of:
            if act in extensor_users:
                raise TopologyError(f'actuator {act!r} is the flexor of joint '
                                    f'{flexor_of[act]!r} and the extensor of joint '
                                    f'{self.joints[extensor_users[act][0]]!r}')
        used = set(flexor_of) | set(extensor_users)
        for act in self.actuators:
            if act not in used:
                raise TopologyError(f'actuator {act!r} is not used by any joint')

    def _tendon_groups(self, extensor_users: Mapping[str, list]) -> Tuple[TendonGroup, ...]:
        """Return one group per extensor, with exactly one master joint (the one given Ac)."""
        groups = []
        for ext, members in extensor_users.items():
            masters = [k for k in members if self.specs[k].ac is not None]
            names = [self.joints[k] for k in members]
            if len(masters) != 1:
                given = [self.joints[k] for k in masters]
                raise TopologyError(
                    f'tendon group of extensor {ext!r} (joints {names}) needs exactly one '
                    f'joint with joint.<j>.ac (the master); got {given or "none"}')
            groups.append(TendonGroup(
                extensor=self.actuators.index(ext),
                joints=tuple(members),
                flexors=tuple(self.actuators.index(self.specs[k].flexor) for k in members),
                master=members.index(masters[0])))
        return tuple(groups)
