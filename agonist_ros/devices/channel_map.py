"""
Calibration of a sensor's channels into joint angles: ``ChannelMap`` (pure).

Per joint ``angle_rad = sign * scale * value_rad + offset`` (``docs/sensor_stream.md``,
calibration). A sample is anything with ``values`` (one number per channel) and ``unit``
(``'rad'`` or ``'deg'``), e.g. a :class:`~agonist_ros.devices.glove_wire.GloveSample`.
"""

from dataclasses import dataclass
import math
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.devices.glove_wire import MAX_CHANNELS
import numpy as np

#: degrees -> rad, the factor np.deg2rad multiplies by
_DEG = math.pi / 180.0


class ChannelError(ValueError):
    """
    A channel-map entry that breaks a rule: the field, its value and the rule.

    With ``joint`` it names the joint; with ``prefix`` too (:meth:`ChannelMap.from_flat`),
    the flat parameter ``<prefix>.<joint>.<field>``.
    """

    def __init__(self, field: str, value: Any, rule: str, joint: Optional[str] = None,
                 prefix: Optional[str] = None) -> None:
        self.field, self.value, self.rule, self.joint = field, value, rule, joint
        if joint is not None and prefix is not None:
            text = f"parameter '{prefix}.{joint}.{field}' = {value!r}: {field} {rule}"
        else:
            text = f'{field} {rule}, got {value!r}'
            if joint is not None:
                text = f'joint {joint!r}: {text}'
        super().__init__(text)


@dataclass(frozen=True)
class JointChannel:
    """``angle_rad = sign * scale * value_rad + offset`` for one joint."""

    channel: int
    sign: float = 1.0
    offset: float = 0.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.channel, bool) or not isinstance(self.channel, (int, np.integer)) \
                or not 0 <= self.channel < MAX_CHANNELS:
            raise ChannelError('channel', self.channel,
                               f'must be an integer in [0, {MAX_CHANNELS - 1}]')
        if isinstance(self.sign, bool) or self.sign not in (1, -1):
            raise ChannelError('sign', self.sign, 'must be +1 or -1')
        for name in ('offset', 'scale'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ChannelError(name, value, 'must be a finite number')
        if self.scale <= 0.0:
            raise ChannelError('scale', self.scale, 'must be > 0 (use sign for direction)')
        object.__setattr__(self, 'channel', int(self.channel))
        object.__setattr__(self, 'sign', float(self.sign))
        object.__setattr__(self, 'offset', float(self.offset))
        object.__setattr__(self, 'scale', float(self.scale))


class MappingError(ValueError):
    """A sample does not carry a channel the map needs."""


class ChannelMap:
    """Joint name -> :class:`JointChannel`, applied in ``joints`` order."""

    FIELDS = ('channel', 'sign', 'offset', 'scale')

    def __init__(self, joints: Sequence[str], channels: Mapping[str, JointChannel]) -> None:
        joints = list(joints)
        if not joints:
            raise ValueError('joints must name at least one joint')
        for name in joints:
            if not isinstance(name, str) or not name:
                raise ValueError(f'joint names must be non-empty strings, got {name!r}')
        if len(set(joints)) != len(joints):
            raise ValueError(f'joint names must be unique, got {joints}')
        missing = [j for j in joints if j not in channels]
        if missing:
            raise ValueError(f'no glove channel configured for joint(s) {missing}')
        extra = sorted(set(channels) - set(joints))
        if extra:
            raise ValueError(f'glove channels configured for unknown joint(s) {extra}; '
                             f'joints are {joints}')
        self.joints: Tuple[str, ...] = tuple(joints)
        self.entries: Tuple[JointChannel, ...] = tuple(channels[j] for j in joints)
        self._idx = np.array([e.channel for e in self.entries], dtype=int)
        self._gain = np.array([e.sign * e.scale for e in self.entries])
        self._offset = np.array([e.offset for e in self.entries])
        self._terms = tuple((int(e.channel), float(e.sign * e.scale), float(e.offset))
                            for e in self.entries)
        self._required = int(self._idx.max()) + 1

    @property
    def required_channels(self) -> int:
        """Smallest channel count a sample must carry."""
        return int(self._idx.max()) + 1

    @classmethod
    def from_dict(cls, d: Mapping[str, Mapping[str, Any]],
                  joints: Optional[Sequence[str]] = None) -> 'ChannelMap':
        """
        ``{'mp': {'channel': 2, 'sign': -1.0, 'offset': 0.0, 'scale': 1.0}, ...}``.

        Missing sign/offset/scale take 1 / 0 / 1; ``joints`` fixes the order (default:
        the dict's order).
        """
        channels = {}
        for joint, spec in d.items():
            if not isinstance(spec, Mapping):
                raise ValueError(f'channel map entry for {joint!r} must be a mapping with '
                                 f'keys {cls.FIELDS}, got {spec!r}')
            unknown = sorted(set(spec) - set(cls.FIELDS))
            if unknown:
                raise ValueError(f'unknown key(s) {unknown} for joint {joint!r}; '
                                 f'allowed: {list(cls.FIELDS)}')
            if 'channel' not in spec:
                raise ValueError(f'joint {joint!r} needs a channel')
            try:
                channels[joint] = JointChannel(**dict(spec))
            except ChannelError as exc:
                raise ChannelError(exc.field, exc.value, exc.rule, joint) from None
        return cls(list(d) if joints is None else joints, channels)

    @classmethod
    def from_flat(cls, params: Mapping[str, Any], joints: Sequence[str],
                  prefix: str = 'glove') -> 'ChannelMap':
        """
        From flat ROS parameters ``<prefix>.<joint>.<field>`` (e.g. ``glove.mp.channel``).

        A value that breaks a rule raises :class:`ChannelError` naming the flat parameter.
        """
        nested: Dict[str, Dict[str, Any]] = {}
        for joint in joints:
            for fld in cls.FIELDS:
                key = f'{prefix}.{joint}.{fld}'
                if key in params:
                    nested.setdefault(joint, {})[fld] = params[key]
        try:
            return cls.from_dict(nested, joints)
        except ChannelError as exc:
            if exc.joint is None:
                raise
            raise ChannelError(exc.field, exc.value, exc.rule, exc.joint, prefix) from None

    def apply(self, sample) -> np.ndarray:
        """Joint angles in rad, in ``joints`` order."""
        return np.array(self.apply_list(sample), dtype=float)

    def apply_list(self, sample) -> List[float]:
        """
        Return :meth:`apply` as a list of floats (the per-packet path: no numpy).

        The same arithmetic as :meth:`apply` (``gain * value + offset``, degrees times
        ``pi / 180``), so the results are identical.
        """
        values = sample.values
        if len(values) < self._required:
            raise MappingError(f'sample has {len(values)} channels, the channel map '
                               f'needs {self._required}')
        if sample.unit == 'deg':
            return [g * (values[i] * _DEG) + o for i, g, o in self._terms]
        return [g * values[i] + o for i, g, o in self._terms]
