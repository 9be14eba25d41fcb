"""
Pressure regulators on CAN: the ``raw`` frame layout and the bus that carries it (no rclpy).

Two layers, so a ROS node stays a thin shell:

* :class:`RawLayout` + :class:`RawCodec` are pure: setpoints (MPa) -> ``can.Message`` list,
  feedback frames -> :class:`DecodedFrame`. Malformed frames raise :class:`ProtocolError`
  with a ``kind`` the caller counts. The wire format is specified in ``docs/can_protocol.md``.
* :class:`ValveBus` owns one python-can bus: ``send()`` from the caller's thread, feedback
  decoded in python-can's :class:`can.Notifier` thread, health (OK / ERROR + reason) and a
  reconnect with exponential backoff that the caller drives by passing its clock's time
  (``maybe_reconnect(now)``).

Nothing here clamps: encoding refuses values outside ``[0, full_scale_mpa]``. Clamping and the
watchdog belong to :mod:`agonist_ros.devices.valve_safety`, which runs before encoding.
"""

from dataclasses import dataclass, field
import enum
import math
from operator import itemgetter
import struct
import threading
import time
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.core.floats import plain_floats
from agonist_ros.core.ratings import RATED_PRESSURE
from agonist_ros.devices.receive_filter import apply_receive_filter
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


class ProtocolError(ValueError):
    """A frame that does not fit the layout; ``kind`` says how (one of the ``KIND_*``)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f'{kind}: {detail}')
        self.kind = kind
        self.detail = detail


class ValveBusError(RuntimeError):
    """The CAN bus could not be opened (the message names interface, channel and cause)."""


def _require_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{name} must be an integer in [{lo}, {hi}], got {value!r}')
    if not lo <= int(value) <= hi:
        raise ValueError(f'{name} = {int(value)} (0x{int(value):X}) is outside [{lo}, {hi}]')
    return int(value)


def _parse_int(name: str, value: Any) -> Any:
    """Accept ints and integer strings ('0x200', '512') from parameter files."""
    if isinstance(value, str):
        try:
            return int(value, 0)
        except ValueError:
            raise ValueError(f'{name} must be an integer (e.g. 512 or "0x200"), '
                             f'got {value!r}') from None
    return value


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
        _require_int('command_base_id', self.command_base_id, 0, id_max)
        if self.feedback_base_id is not None:
            _require_int('feedback_base_id', self.feedback_base_id, 0, id_max)
        _require_int('channels_per_frame', self.channels_per_frame, 1, MAX_CHANNELS_PER_FRAME)
        fs = self.full_scale_mpa
        if (isinstance(fs, bool) or not isinstance(fs, (int, float, np.floating))
                or not math.isfinite(fs) or fs <= 0.0):
            raise ValueError(f'full_scale_mpa must be a finite number > 0 MPa, got {fs!r}')
        object.__setattr__(self, 'full_scale_mpa', float(fs))
        if self.byte_order not in BYTE_ORDERS:
            raise ValueError(f'byte_order must be one of {BYTE_ORDERS}, got {self.byte_order!r}')
        if self.channel_map is not None:
            slots = tuple(self.channel_map)
            if not slots:
                raise ValueError('channel_map must list one wire slot per actuator, got []')
            slot_max = (id_max - self.command_base_id + 1) * self.channels_per_frame - 1
            for i, slot in enumerate(slots):
                _require_int(f'channel_map[{i}]', slot, 0, slot_max)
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
                kwargs[key] = _parse_int(key, d[key])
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
                kwargs['channel_map'] = tuple(_parse_int('channel_map', s) for s in cmap)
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
        _require_int('n_channels', n_channels, 1, 4096)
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


class BusHealth(enum.Enum):
    """Health of a :class:`ValveBus`."""

    CLOSED = 'closed'
    OK = 'ok'
    ERROR = 'error'


@dataclass(frozen=True)
class BusStatus:
    """A consistent snapshot of a :class:`ValveBus`'s health and counters."""

    health: BusHealth
    last_error: str
    frames_sent: int
    send_failures: int
    feedback_frames: int
    malformed_frames: int
    foreign_frames: int
    malformed_by_kind: Dict[str, int] = field(default_factory=dict)
    receive_errors: int = 0
    reconnects: int = 0
    reconnect_attempts: int = 0
    next_retry: Optional[float] = None
    #: where the bus drops frames other than feedback (receive_filter.apply_receive_filter)
    receive_filter: str = ''


@dataclass(frozen=True)
class FeedbackSnapshot:
    """Latest regulator-reported pressures (copies; NaN where a channel never reported)."""

    pressures: np.ndarray
    #: per-channel receive time (the ValveBus clock), NaN if never received
    stamps: np.ndarray
    latest_stamp: float
    #: oldest per-channel stamp; NaN while some channel has never reported
    oldest_stamp: float


class _Listener(can.Listener):

    def __init__(self, owner: 'ValveBus', generation: int, wake: threading.Event) -> None:
        self._owner = owner
        self._generation = generation
        self._wake = wake

    def on_message_received(self, msg: can.Message) -> None:
        self._owner._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        # Handled here (so the Notifier thread does not die with a traceback); throttled so a
        # dead bus does not spin the thread; close()/reconnect set ``wake`` to end it at once.
        self._owner._on_receive_error(self._generation, exc)
        self._wake.wait(self._owner.notifier_timeout)


class ValveBus:
    """
    One python-can bus to the regulators: send setpoints, collect feedback, track health.

    ``interface``/``channel``/``bitrate``/``bus_kwargs`` go to :func:`can.Bus` (``socketcan``
    ``can0`` on the lab PC; ``virtual`` or ``udp_multicast`` here). ``clock`` stamps received
    feedback; pass the node clock's seconds to compare with ``now`` values given to
    :meth:`maybe_reconnect`. All public methods are thread-safe.
    """

    def __init__(self, layout: RawLayout, n_channels: int, interface: str, channel: Any,
                 bitrate: Optional[int] = None, bus_kwargs: Optional[Mapping[str, Any]] = None,
                 *, send_timeout: float = 0.01, backoff_initial: float = 0.5,
                 backoff_max: float = 8.0, notifier_timeout: float = 0.1,
                 clock: Callable[[], float] = time.monotonic,
                 bus_factory: Optional[Callable[..., can.BusABC]] = None) -> None:
        self.codec = RawCodec(layout, n_channels)
        self.layout = layout
        self.n_channels = self.codec.n_channels
        if not isinstance(interface, str) or not interface:
            raise ValueError(f'interface must be a python-can interface name, got {interface!r}')
        if bitrate is not None:
            _require_int('bitrate', bitrate, 1, 8_000_000)
        for name, value in (('send_timeout', send_timeout), ('backoff_initial', backoff_initial),
                            ('backoff_max', backoff_max), ('notifier_timeout', notifier_timeout)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be a finite number > 0 s, got {value!r}')
        if backoff_max < backoff_initial:
            raise ValueError(f'backoff_max = {backoff_max} s must be >= backoff_initial = '
                             f'{backoff_initial} s')
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.bus_kwargs = dict(bus_kwargs or {})
        self.send_timeout = float(send_timeout)
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self.notifier_timeout = float(notifier_timeout)
        self._clock = clock
        self._bus_factory = bus_factory or can.Bus

        self._lock = threading.Lock()       # state and counters
        self._io_lock = threading.RLock()   # bus object lifetime vs send
        self._bus: Optional[can.BusABC] = None
        self._notifier: Optional[can.Notifier] = None
        self._wake: Optional[threading.Event] = None
        self._generation = 0
        self._health = BusHealth.CLOSED
        self._last_error = ''
        self._frames_sent = 0
        self._send_failures = 0
        self._feedback_frames = 0
        self._malformed = 0
        self._foreign = 0
        self._receive_filter = ''
        fb0 = self.codec.layout.feedback_base_id
        #: arbitration IDs the feedback decoder accepts (empty: feedback disabled)
        self._feedback_ids = frozenset(() if fb0 is None else
                                       range(fb0, fb0 + self.codec.n_frames))
        self._malformed_by_kind: Dict[str, int] = {}
        self._receive_errors = 0
        self._reconnects = 0
        self._reconnect_attempts = 0
        self._next_retry: Optional[float] = None
        self._interval = self.backoff_initial
        self._fb_pressures = np.full(self.n_channels, np.nan)
        self._fb_stamps = np.full(self.n_channels, np.nan)

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:  # noqa: A003
        """
        Open the bus and start the feedback Notifier; raise :class:`ValveBusError` on failure.

        On failure the health is ERROR with the reason, so :meth:`maybe_reconnect` can retry.
        """
        with self._io_lock:
            self._teardown()
            try:
                self._start()
            except ValveBusError as exc:
                self._set_error(str(exc))
                raise
            with self._lock:
                self._health = BusHealth.OK
                self._last_error = ''

    def close(self) -> None:
        """Stop the Notifier and shut the bus down (idempotent)."""
        with self._io_lock:
            self._teardown()
            with self._lock:
                self._health = BusHealth.CLOSED
                self._next_retry = None

    def __enter__(self) -> 'ValveBus':
        self.open()
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    def _start(self) -> None:
        kwargs = dict(self.bus_kwargs)
        if self.bitrate is not None:
            kwargs['bitrate'] = self.bitrate
        try:
            bus = self._bus_factory(interface=self.interface, channel=self.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ValveBusError(f'cannot open CAN interface {self.interface!r} channel '
                                f'{self.channel!r}: {type(exc).__name__}: {exc}') from exc
        try:
            receive_filter = apply_receive_filter(bus, self._feedback_ids)
        except (can.CanError, OSError, ValueError) as exc:
            bus.shutdown()
            raise ValveBusError(f'cannot set the receive filter on {self.interface!r} '
                                f'{self.channel!r}: {type(exc).__name__}: {exc}') from exc
        with self._lock:
            self._generation += 1
            generation = self._generation
            self._receive_filter = receive_filter
        wake = threading.Event()
        try:
            notifier = can.Notifier(bus, [_Listener(self, generation, wake)],
                                    timeout=self.notifier_timeout)
        except (ValueError, RuntimeError) as exc:
            bus.shutdown()
            raise ValveBusError(f'cannot start the CAN receive thread on {self.interface!r} '
                                f'{self.channel!r}: {exc}') from exc
        self._bus, self._notifier, self._wake = bus, notifier, wake

    def _teardown(self) -> None:
        bus, notifier, wake = self._bus, self._notifier, self._wake
        self._bus = self._notifier = self._wake = None
        with self._lock:
            self._generation += 1  # late errors from the old thread are ignored
        if wake is not None:
            wake.set()
        if notifier is not None:
            notifier.stop(timeout=self.notifier_timeout * 5 + 1.0)
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError) as exc:
                with self._lock:
                    self._last_error = self._last_error or f'shutdown: {exc}'

    # -- commands ----------------------------------------------------------------------------
    def send(self, pressures: Sequence[float]) -> bool:
        """
        Send one command frame set; True if every frame went out.

        Raises ``ValueError`` for pressures the layout cannot encode (non-finite, outside
        ``[0, full_scale_mpa]``, wrong length): the safety gate must clamp first. Returns False
        without sending when the bus is CLOSED or in ERROR, and False (health -> ERROR, reason
        in :meth:`status`) when python-can raises ``CanError`` / ``CanOperationError``.
        """
        frames = self.codec.iter_commands(pressures)   # raises here if it cannot encode
        with self._io_lock:
            bus = self._bus
            with self._lock:
                if self._health is not BusHealth.OK or bus is None:
                    return False
            for i, msg in enumerate(frames):
                try:
                    bus.send(msg, timeout=self.send_timeout)
                except (can.CanError, OSError) as exc:
                    with self._lock:
                        self._frames_sent += i
                        self._send_failures += 1
                    self._set_error(f'send of frame 0x{msg.arbitration_id:X} failed: '
                                    f'{type(exc).__name__}: {exc}')
                    return False
            with self._lock:
                self._frames_sent += self.codec.n_frames
            return True

    # -- recovery ----------------------------------------------------------------------------
    def maybe_reconnect(self, now: float) -> bool:
        """
        If in ERROR and the backoff has elapsed at time ``now``, reopen; True on success.

        The first attempt after an error is immediate; after each failed attempt the next one
        waits ``backoff_initial``, then twice that, ... up to ``backoff_max``. After a success
        the next attempt waits ``backoff_initial`` again (a flapping bus cannot spin).
        """
        with self._io_lock:
            with self._lock:
                if self._health is not BusHealth.ERROR:
                    return False
                if self._next_retry is not None and now < self._next_retry:
                    return False
                self._reconnect_attempts += 1
                reason = self._last_error
            self._teardown()
            try:
                self._start()
            except ValveBusError as exc:
                with self._lock:
                    self._last_error = f'{exc} (after: {reason})'
                    self._next_retry = now + self._interval
                    self._interval = min(self._interval * 2.0, self.backoff_max)
                return False
            with self._lock:
                self._health = BusHealth.OK
                self._last_error = ''
                self._reconnects += 1
                self._next_retry = now + self.backoff_initial
                self._interval = self.backoff_initial
            return True

    # -- state -------------------------------------------------------------------------------
    @property
    def health(self) -> BusHealth:
        """Return the current health."""
        with self._lock:
            return self._health

    @property
    def bus(self) -> Optional[can.BusABC]:
        """Return the python-can BusABC in use (None while closed); for tests, diagnostics."""
        return self._bus

    def status(self) -> BusStatus:
        """Snapshot of health, last error and counters."""
        with self._lock:
            return BusStatus(
                health=self._health, last_error=self._last_error,
                frames_sent=self._frames_sent, send_failures=self._send_failures,
                feedback_frames=self._feedback_frames, malformed_frames=self._malformed,
                foreign_frames=self._foreign, malformed_by_kind=dict(self._malformed_by_kind),
                receive_errors=self._receive_errors, reconnects=self._reconnects,
                reconnect_attempts=self._reconnect_attempts, next_retry=self._next_retry,
                receive_filter=self._receive_filter)

    def latest_feedback(self) -> Optional[FeedbackSnapshot]:
        """Latest reported pressures, or None if no feedback frame was ever decoded."""
        with self._lock:
            if self._feedback_frames == 0:
                return None
            stamps = self._fb_stamps.copy()
            pressures = self._fb_pressures.copy()
        oldest = float('nan') if np.isnan(stamps).any() else float(stamps.min())
        return FeedbackSnapshot(pressures=pressures, stamps=stamps,
                                latest_stamp=float(np.nanmax(stamps)), oldest_stamp=oldest)

    def _set_error(self, reason: str) -> None:
        with self._lock:
            self._health = BusHealth.ERROR
            self._last_error = reason

    # -- Notifier thread ---------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        # The receive filter passes feedback IDs only; what else arrives (a bus that cannot
        # filter) is counted without building a ProtocolError.
        if not msg.is_error_frame and msg.arbitration_id not in self._feedback_ids:
            with self._lock:
                self._foreign += 1
            return
        try:
            frame = self.codec.decode_feedback(msg)
        except ProtocolError as exc:
            with self._lock:
                if exc.kind == KIND_UNKNOWN_ID:
                    self._foreign += 1
                else:
                    self._malformed += 1
                    kinds = self._malformed_by_kind
                    kinds[exc.kind] = kinds.get(exc.kind, 0) + 1
            return
        stamp = self._clock()
        with self._lock:
            for actuator, value in frame.channels:
                self._fb_pressures[actuator] = value
                self._fb_stamps[actuator] = stamp
            self._feedback_frames += 1

    def _on_receive_error(self, generation: int, exc: Exception) -> None:
        with self._lock:
            if generation != self._generation:
                return
            self._receive_errors += 1
            self._health = BusHealth.ERROR
            self._last_error = f'receive failed: {type(exc).__name__}: {exc}'
