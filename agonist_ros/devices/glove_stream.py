"""
Glove (ShapeHand) network stream: packet format, filters and a UDP receiver (no rclpy).

Wire format: ``docs/sensor_stream.md``. The pieces a sensor_bridge node composes:

* :func:`encode_packet` / :func:`decode_packet` (pure; :class:`PacketError` with a ``kind``),
* :class:`ChannelMap` (glove channel -> calibrated joint angle in rad),
* :class:`SequenceFilter` (drop duplicates / reordered packets; resync after a sender restart),
* :class:`JumpGuard` (refuse implausible steps; re-acquire after consistent samples),
* :class:`GloveReceiver`, a :class:`SensorBackend` reading the UDP socket in its own thread;
  :class:`GloveSender` for emulators and tests.
"""

import abc
from dataclasses import dataclass, field
import enum
import math
import socket
import struct
import threading
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

MAGIC = b'AGLV'
VERSION = 1
UNIT_CODES = {'rad': 0, 'deg': 1}
UNIT_NAMES = {code: name for name, code in UNIT_CODES.items()}
#: magic (4s), version (B), unit (B), channel count (H), sequence (I), device time (d)
HEADER = struct.Struct('<4sBBHId')
HEADER_SIZE = HEADER.size  # 20 bytes
VALUE = struct.Struct('<f')
MAX_CHANNELS = 1024
SEQ_MOD = 1 << 32
#: degrees -> rad, the factor np.deg2rad multiplies by
_DEG = math.pi / 180.0

# PacketError kinds
KIND_SHORT = 'short'
KIND_MAGIC = 'bad_magic'
KIND_VERSION = 'bad_version'
KIND_UNIT = 'bad_unit'
KIND_COUNT = 'count_mismatch'
KIND_NON_FINITE = 'non_finite'


class PacketError(ValueError):
    """A datagram that is not a valid glove packet; ``kind`` says how (``KIND_*``)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f'{kind}: {detail}')
        self.kind = kind
        self.reason = detail


@dataclass(frozen=True)
class GloveSample:
    """One decoded packet. ``values`` are in ``unit`` ('rad' or 'deg'), one per channel."""

    sequence: int
    device_time: float
    unit: str
    values: Tuple[float, ...]

    def values_rad(self) -> np.ndarray:
        """Channel values converted to radians."""
        v = np.asarray(self.values, dtype=float)
        return np.deg2rad(v) if self.unit == 'deg' else v


def encode_packet(sequence: int, device_time: float, values: Sequence[float],
                  unit: str = 'rad') -> bytes:
    """Build one datagram; raises ValueError naming the offending field."""
    if isinstance(sequence, bool) or not isinstance(sequence, (int, np.integer)) \
            or not 0 <= sequence < SEQ_MOD:
        raise ValueError(f'sequence must be an integer in [0, {SEQ_MOD - 1}], got {sequence!r}')
    if isinstance(device_time, bool) \
            or not isinstance(device_time, (int, float, np.integer, np.floating)) \
            or not math.isfinite(device_time):
        raise ValueError(f'device_time must be a finite number of seconds, got {device_time!r}')
    if unit not in UNIT_CODES:
        raise ValueError(f'unit must be one of {sorted(UNIT_CODES)}, got {unit!r}')
    vals = [float(v) for v in values]
    if not 1 <= len(vals) <= MAX_CHANNELS:
        raise ValueError(f'channel count {len(vals)} is outside [1, {MAX_CHANNELS}]')
    for i, v in enumerate(vals):
        if not math.isfinite(v):
            raise ValueError(f'values[{i}] = {v} is not finite')
        if abs(v) > 3.4e38:
            raise ValueError(f'values[{i}] = {v} does not fit a float32')
    head = HEADER.pack(MAGIC, VERSION, UNIT_CODES[unit], len(vals), int(sequence),
                       float(device_time))
    return head + struct.pack(f'<{len(vals)}f', *vals)


#: count -> the compiled struct of that many little-endian float32 values (filled on use)
_VALUES: Dict[int, struct.Struct] = {}


def _values_struct(count: int) -> struct.Struct:
    packer = _VALUES.get(count)
    if packer is None:
        packer = _VALUES[count] = struct.Struct(f'<{count}f')
    return packer


def decode_packet(data: bytes) -> GloveSample:
    """Parse one datagram; raises :class:`PacketError` for anything malformed."""
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise PacketError(KIND_SHORT, f'{len(data)} bytes, the header alone is {HEADER_SIZE}')
    magic, version, unit_code, count, sequence, device_time = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError(KIND_MAGIC, f'magic {magic!r}, expected {MAGIC!r}')
    if version != VERSION:
        raise PacketError(KIND_VERSION, f'version {version}, this decoder reads {VERSION}')
    if unit_code not in UNIT_NAMES:
        raise PacketError(KIND_UNIT, f'unit code {unit_code}, expected one of '
                          f'{sorted(UNIT_NAMES)} ({UNIT_NAMES})')
    if not 1 <= count <= MAX_CHANNELS:
        raise PacketError(KIND_COUNT, f'channel count {count} is outside [1, {MAX_CHANNELS}]')
    expected = HEADER_SIZE + count * VALUE.size
    if len(data) != expected:
        raise PacketError(KIND_COUNT, f'{len(data)} bytes for {count} channels, expected '
                          f'{expected}')
    if not math.isfinite(device_time):
        raise PacketError(KIND_NON_FINITE, f'device time {device_time} is not finite')
    values = _values_struct(count).unpack_from(data, HEADER_SIZE)
    # float32 values sum to far below the float64 limit, so the sum is finite iff every
    # value is: one check, and the search for the culprit only when it fails.
    if not math.isfinite(sum(values)):
        for i, v in enumerate(values):
            if not math.isfinite(v):
                raise PacketError(KIND_NON_FINITE, f'channel {i} = {v} is not finite')
    return GloveSample(sequence, device_time, UNIT_NAMES[unit_code], values)


# -- calibration ----------------------------------------------------------------------------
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
            raise ValueError(f'channel must be an integer in [0, {MAX_CHANNELS - 1}], '
                             f'got {self.channel!r}')
        if self.sign not in (1, -1):
            raise ValueError(f'sign must be +1 or -1, got {self.sign!r}')
        for name in ('offset', 'scale'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ValueError(f'{name} must be a finite number, got {value!r}')
        if self.scale <= 0.0:
            raise ValueError(f'scale must be > 0 (use sign for direction), got {self.scale}')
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
            except ValueError as exc:
                raise ValueError(f'joint {joint!r}: {exc}') from None
        return cls(list(d) if joints is None else joints, channels)

    @classmethod
    def from_flat(cls, params: Mapping[str, Any], joints: Sequence[str],
                  prefix: str = 'glove') -> 'ChannelMap':
        """From flat ROS parameters ``<prefix>.<joint>.<field>`` (e.g. ``glove.mp.channel``)."""
        nested: Dict[str, Dict[str, Any]] = {}
        for joint in joints:
            for fld in cls.FIELDS:
                key = f'{prefix}.{joint}.{fld}'
                if key in params:
                    nested.setdefault(joint, {})[fld] = params[key]
        return cls.from_dict(nested, joints)

    def apply(self, sample: GloveSample) -> np.ndarray:
        """Joint angles in rad, in ``joints`` order."""
        return np.array(self.apply_list(sample), dtype=float)

    def apply_list(self, sample: GloveSample) -> List[float]:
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


# -- filters --------------------------------------------------------------------------------
class SeqVerdict(enum.Enum):
    """Outcome of :meth:`SequenceFilter.accept`."""

    ACCEPTED = 'accepted'
    RESYNC = 'resync'              # accepted: a sender restart was recognised
    DUPLICATE = 'duplicate'
    OUT_OF_ORDER = 'out_of_order'

    @property
    def accepted(self) -> bool:
        """Return True if the packet should be used."""
        return self in (SeqVerdict.ACCEPTED, SeqVerdict.RESYNC)


class SequenceFilter:
    """
    Keep packets with increasing u32 sequence numbers (modulo 2**32).

    A packet is *newer* if ``(seq - last) mod 2**32`` is in ``[1, 2**31)``: this handles the
    wraparound. Older packets and duplicates are dropped, except when the sender restarted:
    after ``restart_gap`` seconds without an accepted packet any sequence is accepted, and
    ``resync_count`` consecutive packets that follow each other (step ``1..resync_window``)
    are accepted even without a gap.
    """

    def __init__(self, restart_gap: float = 1.0, resync_count: int = 3,
                 resync_window: int = 16) -> None:
        if not (isinstance(restart_gap, (int, float)) and math.isfinite(restart_gap)
                and restart_gap > 0):
            raise ValueError(f'restart_gap must be a finite number > 0 s, got {restart_gap!r}')
        for name, value in (('resync_count', resync_count), ('resync_window', resync_window)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f'{name} must be an integer >= 1, got {value!r}')
        self.restart_gap = float(restart_gap)
        self.resync_count = resync_count
        self.resync_window = resync_window
        self.reset()

    def reset(self) -> None:
        """Forget the stream (the next packet is accepted) and zero the counters."""
        self._last: Optional[int] = None
        self._t_last = -math.inf
        self._cand: Optional[int] = None
        self._cand_n = 0
        self.accepted = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.lost = 0
        self.restarts = 0

    @property
    def last_sequence(self) -> Optional[int]:
        """Sequence number of the last accepted packet."""
        return self._last

    def accept(self, sequence: int, now: float) -> SeqVerdict:
        """Classify a packet with ``sequence`` received at time ``now`` (seconds)."""
        seq = int(sequence) % SEQ_MOD
        if self._last is None:
            return self._take(seq, now, SeqVerdict.ACCEPTED)
        diff = (seq - self._last) % SEQ_MOD
        if 0 < diff < SEQ_MOD // 2:
            self.lost += diff - 1
            return self._take(seq, now, SeqVerdict.ACCEPTED)
        if now - self._t_last >= self.restart_gap:
            self.restarts += 1
            return self._take(seq, now, SeqVerdict.RESYNC)
        # Not newer: a late/duplicated packet, or the first packets of a restarted sender.
        if self._cand is not None and 0 < (seq - self._cand) % SEQ_MOD <= self.resync_window:
            self._cand_n += 1
        else:
            self._cand_n = 1
        self._cand = seq
        if diff != 0 and self._cand_n >= self.resync_count:
            self.restarts += 1
            return self._take(seq, now, SeqVerdict.RESYNC)
        if diff == 0:
            self.duplicates += 1
            return SeqVerdict.DUPLICATE
        self.out_of_order += 1
        return SeqVerdict.OUT_OF_ORDER

    def _take(self, seq: int, now: float, verdict: SeqVerdict) -> SeqVerdict:
        self._last = seq
        self._t_last = now
        self._cand = None
        self._cand_n = 0
        self.accepted += 1
        return verdict


@dataclass(frozen=True)
class JumpVerdict:
    """Outcome of :meth:`JumpGuard.check`."""

    accepted: bool
    #: joints whose step exceeded max_step_rad (the sample is refused if any)
    rejected: Tuple[int, ...] = ()
    #: joints re-acquired at a new level after reacquire_count consistent samples
    reacquired: Tuple[int, ...] = ()
    reason: str = 'ok'


class JumpGuard:
    """
    Refuse samples in which a joint moved more than ``max_step_rad`` since its reference.

    Each joint keeps a reference (its last plausible value). A sample is accepted only if
    every joint is plausible; plausible joints update their reference either way. A joint
    that jumped re-acquires once ``reacquire_count`` consecutive samples agree with each other
    (steps within ``max_step_rad``), so a real fast move or a recalibration cannot lock the
    guard out forever.
    """

    def __init__(self, max_step_rad: float, reacquire_count: int = 3) -> None:
        if not (isinstance(max_step_rad, (int, float)) and not isinstance(max_step_rad, bool)
                and math.isfinite(max_step_rad) and max_step_rad > 0):
            raise ValueError(f'max_step_rad must be a finite number > 0 rad, '
                             f'got {max_step_rad!r}')
        if isinstance(reacquire_count, bool) or not isinstance(reacquire_count, int) \
                or reacquire_count < 1:
            raise ValueError(f'reacquire_count must be an integer >= 1, got {reacquire_count!r}')
        self.max_step_rad = float(max_step_rad)
        self.reacquire_count = reacquire_count
        self.reset()

    def reset(self) -> None:
        """Forget all references (the next sample is accepted as is)."""
        # Plain lists of floats: a sample is a handful of joints, for which numpy's per-call
        # cost is most of the work.
        self._ref: Optional[List[float]] = None
        self._cand: List[float] = []
        self._cand_n: List[int] = []
        self.rejected_samples = 0
        self.reacquisitions = 0

    @staticmethod
    def _floats(angles: Sequence[float]) -> List[float]:
        if isinstance(angles, np.ndarray):
            if angles.ndim != 1 or angles.size == 0:
                raise ValueError(f'angles must be a non-empty 1-D sequence, '
                                 f'got shape {angles.shape}')
            return angles.astype(float).tolist()
        try:
            a = [float(v) for v in angles]
        except TypeError:
            a = None
        if not a:   # empty, or not a flat sequence of numbers: diagnose with numpy
            shape = np.asarray(angles, dtype=float).shape
            raise ValueError(f'angles must be a non-empty 1-D sequence, got shape {shape}')
        return a

    def check(self, angles: Sequence[float]) -> JumpVerdict:
        """Check one sample of joint angles (rad)."""
        a = self._floats(angles)
        isfinite = math.isfinite
        if not isfinite(sum(a)) and not all(isfinite(v) for v in a):
            self.rejected_samples += 1
            bad = tuple(i for i, v in enumerate(a) if not isfinite(v))
            return JumpVerdict(False, bad, (), f'non-finite angle at joint(s) {list(bad)}')
        ref = self._ref
        if ref is None or len(ref) != len(a):
            self._ref = list(a)
            self._cand = list(a)
            self._cand_n = [0] * len(a)
            return _ACCEPTED
        max_step = self.max_step_rad
        cand, cand_n = self._cand, self._cand_n
        if not any(cand_n) and all(abs(v - r) <= max_step for v, r in zip(a, ref)):
            ref[:] = a       # the common case: no candidate pending, every joint within a step
            return _ACCEPTED
        rejected: List[int] = []
        reacquired: List[int] = []
        steps = {}
        for j, v in enumerate(a):
            step = abs(v - ref[j])
            if not step > max_step:
                ref[j] = v
                cand_n[j] = 0
                continue
            steps[j] = step
            if cand_n[j] > 0 and abs(v - cand[j]) <= max_step:
                cand_n[j] += 1
            else:
                cand_n[j] = 1
            cand[j] = v
            if cand_n[j] >= self.reacquire_count:
                reacquired.append(j)
                ref[j] = v
                cand_n[j] = 0
            else:
                rejected.append(j)
        if not steps:
            return _ACCEPTED
        self.reacquisitions += len(reacquired)
        if rejected:
            self.rejected_samples += 1
            detail = ', '.join(f'joint {j}: step {steps[j]:.3f} rad' for j in rejected)
            return JumpVerdict(False, tuple(rejected), tuple(reacquired),
                               f'{detail} > max_step_rad {self.max_step_rad}')
        return JumpVerdict(True, (), tuple(reacquired),
                           f're-acquired joint(s) {reacquired}' if reacquired else 'ok')


_ACCEPTED = JumpVerdict(True)


# -- backends -------------------------------------------------------------------------------
#: ``on_sample(sample, receive_time)``; the sample type is the backend's (GloveSample here)
OnSample = Callable[[Any, float], None]


@dataclass(frozen=True)
class BackendStats:
    """Counters of a :class:`SensorBackend` (a snapshot)."""

    received: int = 0
    accepted: int = 0
    malformed: int = 0
    malformed_by_kind: Dict[str, int] = field(default_factory=dict)
    duplicates: int = 0
    out_of_order: int = 0
    lost: int = 0
    restarts: int = 0
    callback_errors: int = 0
    last_error: str = ''
    #: receive time (backend clock) of the last accepted sample, NaN if none
    last_sample_time: float = math.nan
    running: bool = False


class SensorBackend(abc.ABC):
    """
    A device that delivers samples from its own thread: glove stream, tracker, ...

    ``on_sample(sample, receive_time)`` is called from the backend's thread; it must be quick
    and thread-safe (e.g. store the latest sample under a lock).
    """

    @abc.abstractmethod
    def start(self, on_sample: Optional[OnSample] = None) -> None:
        """Start delivering samples."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop delivering samples and join the thread (prompt, bounded)."""

    @abc.abstractmethod
    def stats(self) -> BackendStats:
        """Counters snapshot."""


class GloveReceiver(SensorBackend):
    """
    UDP glove stream receiver: decode + :class:`SequenceFilter` in a daemon thread.

    The socket is bound in the constructor (``port=0`` picks an ephemeral port; see
    :attr:`address`), so bind errors surface at configure time as ``OSError``. Call
    :meth:`start` to begin; :meth:`close` stops the thread (within ``poll_timeout``) and
    closes the socket.
    """

    def __init__(self, host: str = '127.0.0.1', port: int = 0,
                 on_sample: Optional[OnSample] = None, *,
                 expected_channels: Optional[int] = None, poll_timeout: float = 0.05,
                 clock: Callable[[], float] = time.monotonic,
                 sequence_filter: Optional[SequenceFilter] = None) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f'port must be an integer in [0, 65535], got {port!r}')
        if not (isinstance(poll_timeout, (int, float)) and math.isfinite(poll_timeout)
                and poll_timeout > 0):
            raise ValueError(f'poll_timeout must be a finite number > 0 s, got {poll_timeout!r}')
        if expected_channels is not None and not 1 <= expected_channels <= MAX_CHANNELS:
            raise ValueError(f'expected_channels = {expected_channels} is outside '
                             f'[1, {MAX_CHANNELS}]')
        self._on_sample = on_sample
        self._expected = expected_channels
        self._clock = clock
        self._filter = sequence_filter or SequenceFilter()
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._received = 0
        self._malformed = 0
        self._by_kind: Dict[str, int] = {}
        self._callback_errors = 0
        self._last_error = ''
        self._last_sample_time = math.nan
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f'cannot bind UDP {host}:{port}: {exc.strerror}') from exc
        self._sock.settimeout(poll_timeout)

    @property
    def address(self) -> Tuple[str, int]:
        """Bound (host, port)."""
        return self._sock.getsockname()[:2]

    def start(self, on_sample: Optional[OnSample] = None) -> None:
        """Start the receive thread; ``on_sample`` overrides the constructor's callback."""
        if on_sample is not None:
            self._on_sample = on_sample
        if self._on_sample is None:
            raise ValueError('on_sample callback is required (constructor or start())')
        if self._sock.fileno() < 0:
            raise RuntimeError('receiver is closed')
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name=f'glove-rx {self.address}',
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (returns within about ``poll_timeout``)."""
        self._stop_event.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._thread = None

    def close(self) -> None:
        """Stop and close the socket (idempotent)."""
        self.stop()
        self._sock.close()

    def __enter__(self) -> 'GloveReceiver':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    def stats(self) -> BackendStats:
        """Counters snapshot."""
        f = self._filter
        with self._lock:
            return BackendStats(
                received=self._received, accepted=f.accepted, malformed=self._malformed,
                malformed_by_kind=dict(self._by_kind), duplicates=f.duplicates,
                out_of_order=f.out_of_order, lost=f.lost, restarts=f.restarts,
                callback_errors=self._callback_errors, last_error=self._last_error,
                last_sample_time=self._last_sample_time,
                running=self._thread is not None and self._thread.is_alive())

    def _count_malformed(self, kind: str, detail: str, received: bool = False) -> None:
        with self._lock:
            self._received += received
            self._malformed += 1
            self._by_kind[kind] = self._by_kind.get(kind, 0) + 1
            self._last_error = detail

    def _run(self) -> None:
        while not self._stop_event.is_set():
            try:
                data, _ = self._sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError as exc:  # socket closed under us, or a network error
                if self._stop_event.is_set() or self._sock.fileno() < 0:
                    return
                with self._lock:
                    self._last_error = f'recv failed: {exc}'
                self._stop_event.wait(0.05)
                continue
            now = self._clock()
            try:
                sample = decode_packet(data)
            except PacketError as exc:
                self._count_malformed(exc.kind, str(exc), received=True)
                continue
            if self._expected is not None and len(sample.values) != self._expected:
                self._count_malformed(KIND_COUNT, f'{len(sample.values)} channels, expected '
                                      f'{self._expected}', received=True)
                continue
            with self._lock:            # one lock per packet: count, filter, stamp
                self._received += 1
                verdict = self._filter.accept(sample.sequence, now)
                if verdict.accepted:
                    self._last_sample_time = now
            if not verdict.accepted:
                continue
            try:
                self._on_sample(sample, now)
            except Exception as exc:  # the callback's fault: count it, keep receiving
                with self._lock:
                    self._callback_errors += 1
                    self._last_error = f'on_sample raised {type(exc).__name__}: {exc}'


class GloveSender:
    """Send glove packets to ``host:port`` over UDP (emulators and tests)."""

    def __init__(self, host: str = '127.0.0.1', port: int = 0) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f'port must be an integer in [1, 65535], got {port!r}')
        self.target = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, sequence: int, device_time: float, values: Sequence[float],
             unit: str = 'rad') -> None:
        """Encode and send one packet."""
        self.send_raw(encode_packet(sequence, device_time, values, unit))

    def send_raw(self, data: bytes) -> None:
        """Send arbitrary bytes (malformed-packet tests)."""
        self._sock.sendto(bytes(data), self.target)

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self) -> 'GloveSender':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()
