"""
Device side of the wire protocols, for simulation and tests (no rclpy).

* :class:`RegulatorEmulator` sits on a python-can bus as the pressure regulators do: it
  decodes the ``raw`` setpoint frames (docs/can_protocol.md), vents a board that hears no
  command frame for ``device_timeout``, and can answer with feedback frames.
* :class:`GloveEmulator` sends the glove stream (docs/sensor_stream.md) the way the glove
  PC's exporter does.

Both speak the real wire formats through the same codecs the drivers use, so a simulated
trial exercises the real driver and bridge code.
"""

import math
import threading
import time
from typing import Any, Callable, Dict, Iterable, Mapping, Optional, Sequence, Tuple, Union

from agonist_ros.devices.can_bus import RECEIVE_ERROR_RATE_LIMIT, set_receive_filter
from agonist_ros.devices.can_codec import KIND_UNKNOWN_ID, ProtocolError, RawCodec, RawLayout
from agonist_ros.devices.checks import require_int
from agonist_ros.devices.glove_sender import GloveSender
from agonist_ros.devices.glove_wire import SEQ_MOD, UNIT_CODES
import can
import numpy as np


def open_device_bus(bus_or_config: Union[can.BusABC, Mapping[str, Any]],
                    receive_ids: Callable[[], Iterable[int]]) -> Tuple[can.BusABC, bool, str]:
    """
    Return ``(bus, owned, receive_filter)`` of an emulated device's ``bus_or_config``.

    An open ``can.BusABC`` is used as given (not owned, no filter: ``''``); a mapping of
    :func:`can.Bus` arguments opens a bus the device owns, filtered to ``receive_ids()`` (as a
    device's acceptance filter does); anything else is a ``ValueError``.
    """
    if isinstance(bus_or_config, can.BusABC):
        return bus_or_config, False, ''
    if not isinstance(bus_or_config, Mapping):
        raise ValueError('bus_or_config must be a can.BusABC or a mapping of can.Bus '
                         f'arguments, got {type(bus_or_config).__name__}')
    bus = can.Bus(**dict(bus_or_config))
    try:
        return bus, True, set_receive_filter(bus, receive_ids())
    except BaseException:
        bus.shutdown()
        raise


def measured_pressures(actual_pressures: Sequence[float], n_channels: int) -> np.ndarray:
    """Return the pressures a device reports as an array; ValueError for a wrong shape or NaN."""
    p = np.asarray(actual_pressures, dtype=float)
    if p.shape != (n_channels,):
        raise ValueError(f'expected {n_channels} pressures, got shape {p.shape}')
    if not np.isfinite(p).all():
        i = int(np.flatnonzero(~np.isfinite(p))[0])
        raise ValueError(f'actual_pressures[{i}] = {p[i]} is not finite')
    return p


class DeviceListener(can.Listener):
    """
    The listener of an emulated device's receive thread: frames to ``on_frame``, errors counted.

    As the valve driver's bus does: a receive error (a datagram on the ``udp_multicast`` group
    that is not a frame, a socket error) goes to ``on_error`` and the thread reads on at once;
    only errors faster than ``RECEIVE_ERROR_RATE_LIMIT`` (a dead socket) make it wait
    ``timeout`` s (or until ``wake`` is set). Without a listener that handles them, python-can's
    Notifier ends its thread at the first one. ``on_frame`` None: frames are left to the other
    listeners of the Notifier (the canopen package's).
    """

    def __init__(self, on_frame: Optional[Callable[[can.Message], None]],
                 on_error: Callable[[Exception], None], wake: threading.Event,
                 timeout: float) -> None:
        self._on_frame, self._on_error = on_frame, on_error
        self._wake, self._timeout = wake, timeout
        self._window_start = -math.inf
        self._window_errors = 0

    def on_message_received(self, msg: can.Message) -> None:
        """Hand a frame to ``on_frame`` (the Notifier thread)."""
        if self._on_frame is not None:
            self._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        """Count a receive error; wait only when they come faster than the rate limit."""
        self._on_error(exc)
        now = time.monotonic()
        if now - self._window_start >= 0.1:
            self._window_start, self._window_errors = now, 0
        self._window_errors += 1
        if self._window_errors > RECEIVE_ERROR_RATE_LIMIT * 0.1:
            self._wake.wait(self._timeout)


class RegulatorEmulator:
    """
    The regulator boards on a CAN bus: latest commanded pressures, optional feedback.

    ``bus_or_config`` is either an open ``can.BusABC`` (not owned: the caller shuts it down)
    or a mapping of :func:`can.Bus` keyword arguments (``{'interface': 'virtual',
    'channel': 'x'}``; owned and shut down by :meth:`close`). On a bus it opens, the emulator
    sets python-can's receive filter to the command IDs (as the boards' acceptance filters
    do), so its own feedback frames, which ``udp_multicast`` loops back, are not decoded; a
    caller's bus is left as given. Before the first frame the commanded pressures are 0.0
    (regulators vent at power-up). ``clock`` stamps frames.

    ``device_timeout`` (s; 0 = none): the boards' setpoint timeout of docs/can_protocol.md.
    Each command frame ID is one board: when no frame arrived on it for ``device_timeout``,
    its channels vent (setpoint 0) until the next frame on that ID. The timeout is applied
    whenever the setpoints are read (:meth:`commanded`), as a board applies it in its own
    control loop; :attr:`device_timeouts` counts the boards that timed out and
    :meth:`stats` says when (``last_device_timeout``, clock time of the reading that vented).
    """

    def __init__(self, bus_or_config: Union[can.BusABC, Mapping[str, Any]],
                 layout: RawLayout, n_channels: int, *, notifier_timeout: float = 0.1,
                 device_timeout: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.codec = RawCodec(layout, n_channels)
        self.layout = layout
        self.n_channels = self.codec.n_channels
        if not (isinstance(device_timeout, (int, float)) and not isinstance(device_timeout, bool)
                and math.isfinite(device_timeout) and device_timeout >= 0.0):
            raise ValueError(f'device_timeout must be a finite number >= 0 s (0 = none), got '
                             f'{device_timeout!r}')
        self.device_timeout = float(device_timeout)
        first = layout.command_base_id
        self.bus, self._owns_bus, receive_filter = open_device_bus(
            bus_or_config, lambda: range(first, first + self.codec.n_frames))
        #: where the bus drops frames other than commands ('' on a caller's bus)
        self.receive_filter = receive_filter
        self._clock = clock
        self._cond = threading.Condition()
        self._commanded = np.zeros(self.n_channels)
        self._last_frame_time: Optional[float] = None
        n_frames = self.codec.n_frames
        #: per command frame (board): clock time of its last frame, None before the first
        self._board_time: list = [None] * n_frames
        self._board_vented = [False] * n_frames
        self._board_channels = [[a for a in range(self.n_channels)
                                 if layout.slot_of(a) // layout.channels_per_frame == k]
                                for k in range(n_frames)]
        self._timeouts = 0
        self._last_timeout: Optional[float] = None
        self._frames = 0
        self._frames_by_index = [0] * n_frames
        self._malformed = 0
        self._foreign = 0
        self._errors = 0
        self._last_error = ''
        self._wake = threading.Event()
        self._timeout = notifier_timeout
        self._notifier = can.Notifier(
            self.bus, [DeviceListener(self._on_frame, self._on_error, self._wake,
                                      notifier_timeout)], timeout=notifier_timeout)

    # -- receive side ------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        try:
            frame = self.codec.decode_command(msg)
        except ProtocolError as exc:
            with self._cond:
                if exc.kind == KIND_UNKNOWN_ID:
                    self._foreign += 1
                else:
                    self._malformed += 1
                    self._last_error = str(exc)
            return
        stamp = self._clock()
        with self._cond:
            for actuator, value in frame.channels:
                self._commanded[actuator] = value
            self._last_frame_time = stamp
            self._board_time[frame.frame_index] = stamp
            self._board_vented[frame.frame_index] = False
            self._frames += 1
            self._frames_by_index[frame.frame_index] += 1
            self._cond.notify_all()

    def _on_error(self, exc: Exception) -> None:
        with self._cond:
            self._errors += 1
            self._last_error = f'receive failed: {type(exc).__name__}: {exc}'

    def commanded(self) -> Tuple[np.ndarray, Optional[float]]:
        """(copy of the pressures the boards apply now, MPa; clock time of the last frame)."""
        with self._cond:
            if self.device_timeout > 0.0:
                self._apply_device_timeout(self._clock())
            return self._commanded.copy(), self._last_frame_time

    def _apply_device_timeout(self, now: float) -> None:
        for k, last in enumerate(self._board_time):
            if last is not None and not self._board_vented[k] \
                    and now - last >= self.device_timeout:
                self._board_vented[k] = True
                self._commanded[self._board_channels[k]] = 0.0
                self._timeouts += 1
                self._last_timeout = now

    def timeout_state(self) -> Tuple[int, int]:
        """Return (device timeouts so far, boards vented now) as of the last reading."""
        with self._cond:
            return self._timeouts, sum(self._board_vented)

    @property
    def device_timeouts(self) -> int:
        """Return how often a board vented for want of command frames (device_timeout)."""
        with self._cond:
            return self._timeouts

    def stats(self) -> Dict[str, Any]:
        """Frame counters: ``frames``, ``frames_by_index``, ``malformed``, ``foreign``, ..."""
        with self._cond:
            return {'frames': self._frames, 'frames_by_index': list(self._frames_by_index),
                    'malformed': self._malformed, 'foreign': self._foreign,
                    'receive_errors': self._errors, 'last_error': self._last_error,
                    'receive_filter': self.receive_filter,
                    'last_frame_time': self._last_frame_time,
                    'device_timeouts': self._timeouts,
                    'last_device_timeout': self._last_timeout,
                    'boards_vented': sum(self._board_vented)}

    def wait_for_frames(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` good frames arrived in total, or ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(lambda: self._frames >= count, timeout=timeout)

    # -- send side ---------------------------------------------------------------------------
    def send_feedback(self, actual_pressures: Sequence[float]) -> None:
        """
        Report measured pressures (MPa) as feedback frames.

        Values are clamped into the encodable ``[0, full_scale]`` like a saturating sensor;
        NaN/Inf raise ``ValueError``. ``can.CanError`` from the bus propagates.
        """
        p = np.clip(measured_pressures(actual_pressures, self.n_channels), 0.0,
                    self.layout.full_scale_mpa)
        for msg in self.codec.encode_feedback(p):
            self.bus.send(msg, timeout=0.1)

    def close(self) -> None:
        """Stop listening; shut the bus down if this emulator opened it."""
        self._wake.set()
        self._notifier.stop(timeout=self._timeout * 5 + 1.0)
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> 'RegulatorEmulator':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


class GloveEmulator:
    """
    The glove PC's exporter: sends joint angles (given in rad) with sequence and time.

    With ``unit='deg'`` the angles are converted and sent in degrees (the receiver converts
    back). ``clock`` gives the device timestamp when :meth:`send_angles` is not given one.
    """

    def __init__(self, host: str, port: int, n_channels: int, *, unit: str = 'rad',
                 start_sequence: int = 0, clock: Callable[[], float] = time.monotonic) -> None:
        if unit not in UNIT_CODES:
            raise ValueError(f'unit must be one of {sorted(UNIT_CODES)}, got {unit!r}')
        self.n_channels = require_int('n_channels', n_channels, 1)
        self.sender = GloveSender(host, port)
        self.unit = unit
        self._clock = clock
        self.restart(start_sequence)

    @property
    def next_sequence(self) -> int:
        """Sequence number the next packet will carry."""
        return self._seq

    def restart(self, sequence: int = 0) -> None:
        """Simulate a sender restart: continue from ``sequence`` (mod 2**32)."""
        self._seq = int(sequence) % SEQ_MOD

    def send_angles(self, angles_rad: Sequence[float],
                    device_time: Optional[float] = None) -> int:
        """Send one packet; returns the sequence number used."""
        a = np.asarray(angles_rad, dtype=float)
        if a.shape != (self.n_channels,):
            raise ValueError(f'expected {self.n_channels} angles, got shape {a.shape}')
        values = np.rad2deg(a) if self.unit == 'deg' else a
        t = self._clock() if device_time is None else float(device_time)
        if not math.isfinite(t):
            raise ValueError(f'device_time must be finite, got {t}')
        seq = self._seq
        self.sender.send(seq, t, values.tolist(), self.unit)
        self._seq = (seq + 1) % SEQ_MOD
        return seq

    def close(self) -> None:
        """Close the socket."""
        self.sender.close()

    def __enter__(self) -> 'GloveEmulator':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()
