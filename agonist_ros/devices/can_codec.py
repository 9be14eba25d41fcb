"""
Pressure regulators on CAN: the ``raw`` frame layout and its codec (pure; no rclpy, no I/O).

:class:`RawLayout` + :class:`RawCodec`: setpoints (MPa) -> ``can.Message`` list, feedback
frames -> :class:`DecodedFrame`. Malformed frames raise :class:`ProtocolError` with a ``kind``
the caller counts. The wire format is specified in ``docs/can_protocol.md``; the bus that
carries it is :mod:`agonist_ros.devices.can_bus`.

Nothing here clamps: encoding refuses values outside ``[0, full_scale_mpa]``. Clamping and the
watchdog belong to :mod:`agonist_ros.devices.valve_safety`, which runs before encoding.
"""

from dataclasses import dataclass
import math
from operator import itemgetter
import struct
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.core.floats import plain_floats
from agonist_ros.core.ratings import RATED_PRESSURE
from agonist_ros.devices.checks import MalformedError, parse_int, require_int, require_positive
import can
import numpy as np

#: Default full scale of the 16-bit setpoint, the encoder's range (docs/can_protocol.md): the
#: muscles' rating, so the counts span exactly the pressures that may be commanded.
DEFAULT_FULL_SCALE_MPA = RATED_PRESSURE
#: Largest count of a 16-bit channel; counts 0..COUNTS_MAX map linearly to 0..full scale.
COUNTS_MAX = 0xFFFF
#: Bytes per channel on the wire (unsigned 16 bit).
BYTES_PER_CHANNEL = 2
#: struct code of one channel (BYTES_PER_CHANNEL bytes, unsigned, 0..COUNTS_MAX).
_COUNT_CODE = 'H'
#: Classic CAN carries 8 data bytes, so at most four 16-bit channels fit in one frame.
MAX_CHANNELS_PER_FRAME = 4
STANDARD_ID_MAX = 0x7FF
EXTENDED_ID_MAX = 0x1FFFFFFF
BYTE_ORDERS = ('little', 'big')

# ProtocolError kinds (stable strings: diagnostics count by them).
KIND_UNKNOWN_ID = 'unknown_id'
KIND_DLC = 'dlc'
KIND_ID_TYPE = 'id_type'
KIND_REMOTE = 'remote_frame'
KIND_ERROR_FRAME = 'error_frame'
KIND_FD = 'fd_frame'


class ProtocolError(MalformedError):
    """A frame that does not fit the layout; ``kind`` says how (one of the ``KIND_*``)."""


@dataclass(frozen=True)
class RawLayout:
    """
    Where each regulator channel sits in which CAN frame (the ``raw`` protocol).

    Frame ``k`` (k = 0, 1, ...) carries wire slots ``k*channels_per_frame ...`` as unsigned
    16-bit counts; counts ``0..65535`` map linearly to ``0..full_scale_mpa``. Commands go out
    on ``command_base_id + k``; regulators may report measured pressure on
    ``feedback_base_id + k`` in the same format (``None`` = regulators send no feedback).
    ``channel_map[i]`` is the wire slot of actuator ``i`` (default: slot ``i``).
    """

    command_base_id: int = 0x200
    feedback_base_id: Optional[int] = 0x280
    channels_per_frame: int = 4
    full_scale_mpa: float = DEFAULT_FULL_SCALE_MPA
    byte_order: str = 'little'
    is_extended_id: bool = False
    channel_map: Optional[Tuple[int, ...]] = None

    def __post_init__(self) -> None:
        if not isinstance(self.is_extended_id, bool):
            raise ValueError(f'is_extended_id must be a bool, got {self.is_extended_id!r}')
        id_max = EXTENDED_ID_MAX if self.is_extended_id else STANDARD_ID_MAX
        require_int('command_base_id', self.command_base_id, 0, id_max, show_hex=True)
        if self.feedback_base_id is not None:
            require_int('feedback_base_id', self.feedback_base_id, 0, id_max, show_hex=True)
        require_int('channels_per_frame', self.channels_per_frame, 1, MAX_CHANNELS_PER_FRAME)
        object.__setattr__(self, 'full_scale_mpa',
                           require_positive('full_scale_mpa', self.full_scale_mpa, 'MPa'))
        if self.byte_order not in BYTE_ORDERS:
            raise ValueError(f'byte_order must be one of {BYTE_ORDERS}, got {self.byte_order!r}')
        if self.channel_map is not None:
            slots = tuple(self.channel_map)
            if not slots:
                raise ValueError('channel_map must list one wire slot per actuator, got []')
            slot_max = (id_max - self.command_base_id + 1) * self.channels_per_frame - 1
            for i, slot in enumerate(slots):
                require_int(f'channel_map[{i}]', slot, 0, slot_max)
            if len(set(slots)) != len(slots):
                dup = sorted({s for s in slots if slots.count(s) > 1})
                raise ValueError(f'channel_map uses wire slot(s) {dup} more than once: {slots}')
            object.__setattr__(self, 'channel_map', tuple(int(s) for s in slots))

    @property
    def bytes_per_frame(self) -> int:
        """Return the data length (DLC) of every frame of this layout."""
        return self.channels_per_frame * BYTES_PER_CHANNEL

    @property
    def id_max(self) -> int:
        """Return the largest arbitration ID of the configured ID type."""
        return EXTENDED_ID_MAX if self.is_extended_id else STANDARD_ID_MAX

    def slot_of(self, actuator: int) -> int:
        """Wire slot of actuator index ``actuator``."""
        if self.channel_map is None:
            return actuator
        return self.channel_map[actuator]

    _KEYS = ('command_base_id', 'feedback_base_id', 'channels_per_frame', 'full_scale_mpa',
             'byte_order', 'is_extended_id', 'channel_map')

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> 'RawLayout':
        """
        Build from parameter-style values; missing keys keep their defaults.

        ROS parameters cannot be ``None``: ``feedback_base_id`` < 0 disables feedback and an
        empty ``channel_map`` means the identity map. IDs may be given as strings ('0x200').
        """
        unknown = sorted(set(d) - set(cls._KEYS))
        if unknown:
            raise ValueError(f'unknown raw layout key(s) {unknown}; allowed: {list(cls._KEYS)}')
        kwargs: Dict[str, Any] = {}
        for key in ('command_base_id', 'feedback_base_id', 'channels_per_frame'):
            if key in d:
                kwargs[key] = parse_int(key, d[key])
        fb = kwargs.get('feedback_base_id', 0)
        if fb is None or (isinstance(fb, int) and not isinstance(fb, bool) and fb < 0):
            kwargs['feedback_base_id'] = None
        if 'full_scale_mpa' in d:
            fs = d['full_scale_mpa']
            if isinstance(fs, int) and not isinstance(fs, bool):
                fs = float(fs)
            kwargs['full_scale_mpa'] = fs
        if 'byte_order' in d:
            kwargs['byte_order'] = d['byte_order']
        if 'is_extended_id' in d:
            kwargs['is_extended_id'] = d['is_extended_id']
        if 'channel_map' in d:
            cmap = d['channel_map']
            if cmap is None or (not isinstance(cmap, str) and len(cmap) == 0):
                kwargs['channel_map'] = None
            elif isinstance(cmap, str):
                raise ValueError(f'channel_map must be a list of integers, got {cmap!r}')
            else:
                kwargs['channel_map'] = tuple(parse_int('channel_map', s) for s in cmap)
        return cls(**kwargs)


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded frame: its index, every slot's value, and the actuators it carries."""

    frame_index: int
    slot_values: Tuple[float, ...]
    #: ``(actuator index, MPa)`` for each slot of this frame that maps to an actuator.
    channels: Tuple[Tuple[int, float], ...]


class RawCodec:
    """Encoder/decoder of the raw layout for ``n_channels`` actuators (pure, thread-safe)."""

    def __init__(self, layout: RawLayout, n_channels: int) -> None:
        if not isinstance(layout, RawLayout):
            raise ValueError(f'layout must be a RawLayout, got {type(layout).__name__}')
        require_int('n_channels', n_channels, 1, 4096)
        if layout.channel_map is not None and len(layout.channel_map) != n_channels:
            raise ValueError(f'channel_map has {len(layout.channel_map)} entries, expected one '
                             f'per actuator: n_channels = {n_channels}')
        self.layout = layout
        self.n_channels = int(n_channels)
        cpf = layout.channels_per_frame
        self._slots = [layout.slot_of(i) for i in range(self.n_channels)]
        self.n_frames = max(self._slots) // cpf + 1
        for name, base in (('command_base_id', layout.command_base_id),
                           ('feedback_base_id', layout.feedback_base_id)):
            if base is not None and base + self.n_frames - 1 > layout.id_max:
                raise ValueError(
                    f'{name} 0x{base:X} + {self.n_frames} frames exceeds the largest '
                    f'{"extended" if layout.is_extended_id else "standard"} ID '
                    f'0x{layout.id_max:X}')
        if layout.feedback_base_id is not None:
            c0, f0 = layout.command_base_id, layout.feedback_base_id
            if c0 < f0 + self.n_frames and f0 < c0 + self.n_frames:
                raise ValueError(
                    f'command IDs 0x{c0:X}..0x{c0 + self.n_frames - 1:X} overlap feedback IDs '
                    f'0x{f0:X}..0x{f0 + self.n_frames - 1:X} ({self.n_frames} frames)')
        # slot -> actuator, per frame
        self._frame_channels: List[List[Tuple[int, int]]] = [[] for _ in range(self.n_frames)]
        for actuator, slot in enumerate(self._slots):
            self._frame_channels[slot // cpf].append((slot % cpf, actuator))
        self._scale = COUNTS_MAX / layout.full_scale_mpa
        # Encoding without numpy: the counts of all frames, wire slot by wire slot, are picked
        # from [count of actuator 0, ..., count of actuator n-1, 0] (index n = an unmapped
        # slot, 0 counts) and packed at once; frame k is bytes [k*bpf, (k+1)*bpf).
        n_wire = self.n_frames * cpf
        wire = [self.n_channels] * n_wire
        for actuator, slot in enumerate(self._slots):
            wire[slot] = actuator
        if n_wire > 1:
            self._pick_wire: Callable[[List[int]], Tuple[int, ...]] = itemgetter(*wire)
        else:   # itemgetter of one index returns the item, not a 1-tuple
            self._pick_wire = lambda counts: (counts[wire[0]],)
        order = '<' if layout.byte_order == 'little' else '>'
        self._pack = struct.Struct(order + _COUNT_CODE * n_wire).pack
        self._bytes_per_frame = layout.bytes_per_frame

    # -- ids ---------------------------------------------------------------------------------
    def command_id(self, frame_index: int) -> int:
        """Arbitration ID of command frame ``frame_index``."""
        return self.layout.command_base_id + frame_index

    def feedback_id(self, frame_index: int) -> int:
        """Arbitration ID of feedback frame ``frame_index`` (feedback must be enabled)."""
        if self.layout.feedback_base_id is None:
            raise ValueError('feedback is disabled in this layout (feedback_base_id is None)')
        return self.layout.feedback_base_id + frame_index

    # -- values <-> counts -------------------------------------------------------------------
    def to_counts(self, pressures: Sequence[float]) -> np.ndarray:
        """Validate ``pressures`` (MPa, one per actuator) and quantise them to counts."""
        return np.array(self._counts(pressures), dtype=np.int64)

    def _counts(self, pressures: Sequence[float]) -> List[int]:
        # Fast path without numpy (see agonist_ros.core.floats); anything else, and any
        # value that fails validation, goes through _counts_numpy (which raises the error).
        p = plain_floats(pressures)
        if p is None or len(p) != self.n_channels or not math.isfinite(sum(p)):
            return self._counts_numpy(pressures).tolist()
        hi = max(p)
        if min(p) < 0.0 or hi > self.layout.full_scale_mpa:
            return self._counts_numpy(pressures).tolist()
        # round() is half-to-even like np.rint; x * scale is the same IEEE product. The
        # largest value gives the largest count, so the cap is needed only if that one is over.
        scale = self._scale
        if round(hi * scale) > COUNTS_MAX:
            return [min(round(x * scale), COUNTS_MAX) for x in p]
        return [round(x * scale) for x in p]

    def _counts_numpy(self, pressures: Sequence[float]) -> np.ndarray:
        p = np.asarray(pressures, dtype=float)
        if p.shape != (self.n_channels,):
            raise ValueError(f'expected {self.n_channels} pressures, got shape {p.shape}')
        fs = self.layout.full_scale_mpa
        for i, v in enumerate(p):
            if not math.isfinite(v):
                raise ValueError(f'pressure[{i}] = {v} is not finite')
            if not 0.0 <= v <= fs:
                raise ValueError(f'pressure[{i}] = {v!r} MPa is outside [0, {fs}] MPa '
                                 '(clamp with the safety gate before encoding)')
        return np.minimum(np.rint(p * self._scale), COUNTS_MAX).astype(np.int64)

    def from_counts(self, counts: Sequence[int]) -> np.ndarray:
        """Convert counts to MPa."""
        return np.asarray(counts, dtype=float) * (self.layout.full_scale_mpa / COUNTS_MAX)

    # -- encode ------------------------------------------------------------------------------
    def _encode(self, pressures: Sequence[float], base_id: int) -> List[can.Message]:
        return list(self._frames(pressures, base_id))

    def _frames(self, pressures: Sequence[float], base_id: int) -> Iterator[can.Message]:
        """Validate and pack now (raising before any frame exists), build the frames lazily."""
        counts = self._counts(pressures)
        counts.append(0)  # unmapped slots carry 0 counts (vent)
        data = self._pack(*self._pick_wire(counts))
        bpf = self._bytes_per_frame
        extended = self.layout.is_extended_id
        return (can.Message(arbitration_id=base_id + k, data=data[k * bpf:(k + 1) * bpf],
                            is_extended_id=extended)
                for k in range(self.n_frames))

    def encode_commands(self, pressures: Sequence[float]) -> List[can.Message]:
        """Setpoints (MPa per actuator) -> one command frame per frame index, in order."""
        return self._encode(pressures, self.layout.command_base_id)

    def iter_commands(self, pressures: Sequence[float]) -> Iterator[can.Message]:
        """
        Do :meth:`encode_commands`, each frame built when the iterator reaches it.

        Validation and quantisation happen in this call (a bad value raises before any frame
        exists); a sender can put frame 0 on the bus before frames 1.. are built.
        """
        return self._frames(pressures, self.layout.command_base_id)

    def encode_feedback(self, pressures: Sequence[float]) -> List[can.Message]:
        """Measured pressures -> feedback frames (the regulator side; emulators use it)."""
        return self._encode(pressures, self.feedback_id(0))

    # -- decode ------------------------------------------------------------------------------
    def _decode(self, msg: can.Message, base_id: int, what: str) -> DecodedFrame:
        if msg.is_error_frame:
            raise ProtocolError(KIND_ERROR_FRAME,
                                f'error frame on the bus (id 0x{msg.arbitration_id:X})')
        k = msg.arbitration_id - base_id
        if not 0 <= k < self.n_frames:
            raise ProtocolError(
                KIND_UNKNOWN_ID, f'id 0x{msg.arbitration_id:X} is not a {what} frame '
                f'(0x{base_id:X}..0x{base_id + self.n_frames - 1:X})')
        if bool(msg.is_extended_id) != self.layout.is_extended_id:
            raise ProtocolError(
                KIND_ID_TYPE, f'id 0x{msg.arbitration_id:X} is '
                f'{"extended" if msg.is_extended_id else "standard"}, layout expects '
                f'{"extended" if self.layout.is_extended_id else "standard"}')
        if msg.is_remote_frame:
            raise ProtocolError(KIND_REMOTE, f'remote frame on {what} id 0x{msg.arbitration_id:X}')
        if msg.is_fd:
            raise ProtocolError(KIND_FD, f'CAN FD frame on {what} id 0x{msg.arbitration_id:X}')
        n_bytes = self.layout.bytes_per_frame
        if msg.dlc != n_bytes or len(msg.data) != n_bytes:
            raise ProtocolError(
                KIND_DLC, f'{what} frame 0x{msg.arbitration_id:X} has {len(msg.data)} data '
                f'bytes (dlc {msg.dlc}), expected exactly {n_bytes}')
        order = self.layout.byte_order
        data = bytes(msg.data)
        counts = [int.from_bytes(data[i:i + BYTES_PER_CHANNEL], order)
                  for i in range(0, n_bytes, BYTES_PER_CHANNEL)]
        values = tuple(float(v) for v in self.from_counts(counts))
        channels = tuple((actuator, values[pos]) for pos, actuator in self._frame_channels[k])
        return DecodedFrame(frame_index=k, slot_values=values, channels=channels)

    def decode_command(self, msg: can.Message) -> DecodedFrame:
        """Command frame -> setpoints (the regulator side; emulators use it)."""
        return self._decode(msg, self.layout.command_base_id, 'command')

    def decode_feedback(self, msg: can.Message) -> DecodedFrame:
        """Feedback frame -> measured pressures; raises :class:`ProtocolError` if malformed."""
        if self.layout.feedback_base_id is None:
            raise ProtocolError(KIND_UNKNOWN_ID, 'feedback is disabled in this layout')
        return self._decode(msg, self.layout.feedback_base_id, 'feedback')
