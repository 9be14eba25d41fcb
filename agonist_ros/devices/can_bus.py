"""
The output to the pressure regulators: the interface the valve driver uses, and the CAN bus.

* :class:`ValveOutput` is what the valve driver's core and node use of an output (open,
  close, ``send(pressures) -> bool``, health, :meth:`~ValveOutput.status`,
  :meth:`~ValveOutput.latest_feedback`, :meth:`~ValveOutput.maybe_reconnect`). Every output
  (the raw CAN layout here, a CANopen one next to it) implements it.
* :class:`CanBusOutput` is a ValveOutput on one python-can bus, the part the CAN layouts
  share: the bus opened with a receive filter and a :class:`can.Notifier` thread, receive
  errors counted, health (OK / ERROR + reason), a reopen with exponential backoff that the
  caller drives by passing its clock's time (``maybe_reconnect(now)``) and that runs in a
  worker thread of the output, the status counters and the latest feedback.
* :class:`ValveBus` is the raw layout (:mod:`agonist_ros.devices.can_codec`) on it:
  ``send()`` from the caller's thread, feedback decoded in the Notifier thread. The CANopen
  layout (:mod:`agonist_ros.devices.canopen_valves`) is the other.

Failure rules (docs/can_protocol.md, "Bus behaviour"): only a failing send marks the bus down.
A receive error (an undecodable datagram on ``udp_multicast``, a socket error in the receive
thread) is counted and reported (:attr:`BusStatus.receive_errors`) and never stops a send.
While the bus is down every :meth:`ValveBus.send` still tries (with a zero timeout), and the
first send that goes out brings the bus back up.

The bus also listens on its own IDs (the raw layout's command frames; the canopen layout's
RPDOs and the PC's heartbeat): a frame there that this bus did not send is counted as a
foreign sender (:attr:`BusStatus.foreign_sender_frames`) — CAN has no authentication and the
regulators obey any sender. Interfaces that deliver a bus's own frames back to it
(``udp_multicast``, or ``receive_own_messages``) are matched against a record of the frames
sent (:meth:`CanBusOutput._send_frame`, :meth:`CanBusOutput._on_own_id_frame`).

Nothing here imports rclpy.
"""

import abc
import collections
import contextlib
from dataclasses import dataclass, field
import enum
import math
import threading
import time
from typing import Any, Callable, Dict, Iterable, Mapping, Optional, Sequence, Tuple

from agonist_ros.devices.can_codec import KIND_UNKNOWN_ID, ProtocolError, RawCodec, RawLayout
from agonist_ros.devices.checks import require_int, require_positive
import can
import numpy as np

#: Receive errors faster than this (per second, over a 0.1 s window) are taken as a dead
#: receive path: the receive thread then waits ``notifier_timeout`` before it reads again.
#: Below it (a stray datagram, a flood of them at a few hundred per second) it reads on at once.
RECEIVE_ERROR_RATE_LIMIT = 500.0
#: Frames sent whose loopback is still awaited (udp_multicast): far more than a socket's
#: receive buffer holds, so a frame of ours is never taken for a foreign one.
SENT_RECORD = 4096
#: A frame of ours still awaited this long (s) after a later one of ours came back is lost:
#: one socket delivers in order, so it cannot come any more.
LOOPBACK_LOST_AFTER = 1.0
#: Interfaces that always deliver a bus's own frames back to it (python-can 4.6: the
#: udp_multicast socket joins its group with IP_MULTICAST_LOOP on).
LOOPBACK_INTERFACES = frozenset({'udp_multicast'})


def set_receive_filter(bus: can.BusABC, ids) -> str:
    """
    Let ``bus`` deliver only the arbitration IDs ``ids`` (either ID type); return where.

    python-can's ``set_filters`` with exact IDs: on ``socketcan`` python-can puts them into
    the kernel (``CAN_RAW_FILTER``), elsewhere the receiving thread drops the other frames.
    The result goes into diagnostics (``receive_filter``).
    """
    ids = sorted(set(ids))
    bus.set_filters([{'can_id': i, 'can_mask': 0x1FFFFFFF} for i in ids] or None)
    kernel = type(bus).__name__ == 'SocketcanBus'
    return f'{"kernel (CAN_RAW_FILTER)" if kernel else "receive thread"}: {len(ids)} IDs'


class ValveBusError(RuntimeError):
    """The CAN bus could not be opened (the message names interface, channel and cause)."""


class DeviceConfigError(ValveBusError):
    """
    The devices answered but refused their configuration (e.g. a CANopen SDO abort).

    Unlike a bus that cannot be opened (retried until it appears), this is a configuration
    error: the valve driver ends with it at start.
    """


class ReconnectAborted(ValveBusError):
    """A reconnect attempt stopped between two of its steps (close, open, (de)activate)."""


class BusHealth(enum.Enum):
    """Health of a :class:`ValveOutput`."""

    CLOSED = 'closed'
    OK = 'ok'
    ERROR = 'error'


@dataclass(frozen=True)
class BusStatus:
    """A consistent snapshot of an output's health and counters."""

    health: BusHealth
    #: why the output is down (the failed send or open); '' while OK
    last_error: str
    frames_sent: int
    send_failures: int
    feedback_frames: int
    malformed_frames: int
    #: frames with other IDs (only on an interface that cannot filter them out)
    foreign_frames: int
    malformed_by_kind: Dict[str, int] = field(default_factory=dict)
    #: errors of the receive thread (undecodable datagrams, socket errors); never stop a send
    receive_errors: int = 0
    last_receive_error: str = ''
    #: clock time of the last receive error (NaN: none yet)
    last_receive_error_time: float = math.nan
    #: frames on this output's command IDs that it did not send
    foreign_sender_frames: int = 0
    #: arbitration ID and clock time of the last of them (None / NaN: none yet)
    last_foreign_sender_id: Optional[int] = None
    last_foreign_sender_time: float = math.nan
    #: feedback values above ``feedback_limit`` (channel samples)
    feedback_over_limit: int = 0
    #: (actuator index, MPa) of the last of them
    last_over_limit: Optional[Tuple[int, float]] = None
    reconnects: int = 0
    reconnect_attempts: int = 0
    #: a reconnect attempt runs (in the output's worker thread); sends are refused meanwhile
    reconnecting: bool = False
    #: sends that went out while the output was down (brought it back up)
    recoveries: int = 0
    next_retry: Optional[float] = None
    #: where frames other than the ones decoded are dropped
    receive_filter: str = ''


@dataclass(frozen=True)
class FeedbackSnapshot:
    """Latest regulator-reported pressures (copies; NaN where a channel never reported)."""

    pressures: np.ndarray
    #: per-channel receive time (the output's clock), NaN if never received
    stamps: np.ndarray
    latest_stamp: float
    #: oldest per-channel stamp; NaN while some channel has never reported
    oldest_stamp: float


class ValveOutput(abc.ABC):
    """
    What the valve driver needs of an output to the regulators (thread-safe).

    ``n_channels`` actuators, pressures in MPa. The driver calls :meth:`send` from its
    executor thread (commands, resends, the safe output) and :meth:`maybe_reconnect` once per
    period with its clock's time; :meth:`status` and :meth:`latest_feedback` may be called
    from any thread. None of them waits for a reconnect attempt: the attempt runs in a
    thread of the output's own, and :meth:`close` stops it.
    """

    #: number of actuators
    n_channels: int
    #: largest pressure the output can encode, MPa (the driver's p_max must not exceed it)
    full_scale_mpa: float
    #: fed-back values above this are counted (MPa; the driver sets it, also live)
    feedback_limit: float

    @abc.abstractmethod
    def open(self) -> None:  # noqa: A003
        """
        Open the output; raise :class:`ValveBusError` (health ERROR) if it cannot.

        :class:`DeviceConfigError` when the devices refuse their configuration.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """
        Close the output (idempotent); health CLOSED.

        A reconnect attempt in flight is stopped first; the output states how long close
        waits for it (:class:`CanBusOutput`: at most one device request's timeout and the
        close of the attempt's receive thread). An attempt that ends later leaves no bus
        open and the health CLOSED.
        """

    @abc.abstractmethod
    def send(self, pressures: Sequence[float]) -> bool:
        """
        Send one setpoint per actuator; True if all went out.

        Raises ``ValueError`` for values the output cannot encode (the safety gate clamps
        first). A failed send marks the output down (health ERROR, reason in
        :meth:`status`); a receive error never does. While down, a send either tries and,
        when it goes out, brings the output back up (the raw bus), or is refused until
        :meth:`maybe_reconnect` has restored the devices (canopen: modules that lost the
        driver must be configured again). While a reconnect attempt runs, a send returns
        False at once, sending nothing (:attr:`BusStatus.reconnecting`).
        """

    @property
    @abc.abstractmethod
    def health(self) -> BusHealth:
        """Return the current health."""

    @abc.abstractmethod
    def status(self) -> BusStatus:
        """Return a snapshot of health and counters."""

    @abc.abstractmethod
    def latest_feedback(self) -> Optional[FeedbackSnapshot]:
        """Return the latest reported pressures, or None if none was ever received."""

    @abc.abstractmethod
    def maybe_reconnect(self, now: float) -> bool:
        """
        While down, start a reopen when the backoff has elapsed at ``now``; never waits for it.

        Called once per period: it starts the attempt in a worker thread of the output when
        one is due and none runs, and returns at once. It returns True once, on the first
        call after an attempt brought the output back up (the caller logs it), else False.
        """

    @property
    @abc.abstractmethod
    def hardware_id(self) -> str:
        """Return where the output is, for diagnostics (``interface:channel``)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """Return a one-line description for the start-up log."""


class _ReceiveListener(can.Listener):
    """The listener of an output's python-can Notifier: frames to the output, errors counted."""

    def __init__(self, owner: 'CanBusOutput', generation: int, wake: threading.Event) -> None:
        self._owner = owner
        self._generation = generation
        self._wake = wake
        self._window_start = -math.inf
        self._window_errors = 0
        self._window_limit = RECEIVE_ERROR_RATE_LIMIT * 0.1

    def on_message_received(self, msg: can.Message) -> None:
        self._owner._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        # Handled here, so the Notifier thread does not die with a traceback. A dead receive
        # path fails at once on every read: past the rate limit the thread waits (close() and
        # reconnect set ``wake`` to end the wait at once); a stray datagram does not.
        self._owner._on_receive_error(self._generation, exc)
        now = time.monotonic()
        if now - self._window_start >= 0.1:
            self._window_start, self._window_errors = now, 0
        self._window_errors += 1
        if self._window_errors > self._window_limit:
            self._wake.wait(self._owner.notifier_timeout)


class _Attempt:
    """One reconnect attempt of a :class:`CanBusOutput`: its thread and how it is stopped."""

    def __init__(self, cause: str) -> None:
        #: the fault that brought the output down (named in the attempt's error)
        self.cause = cause
        self.thread: Optional[threading.Thread] = None
        #: set to stop the attempt at its next step (:meth:`CanBusOutput._check_abort`)
        self.abort = threading.Event()
        #: close() stopped it: it must leave the output closed
        self.closing = False
        #: it is bringing the output up (past its last check): a stop waits for it
        self.committed = False


class CanBusOutput(ValveOutput):
    """
    A :class:`ValveOutput` on one python-can bus: the part every CAN layout shares.

    It checks and keeps the bus arguments (``interface``/``channel``/``bitrate``/
    ``bus_kwargs`` go to :func:`can.Bus`, or to ``bus_factory``), opens the bus with the
    layout's receive filter and a :class:`can.Notifier` whose receive errors are counted, never
    fatal (:meth:`open`), tears both down (:meth:`close`), reopens with exponential backoff
    (:meth:`maybe_reconnect`) and keeps health, counters and the latest feedback for
    :meth:`status` and :meth:`latest_feedback`. ``clock`` stamps feedback, receive errors and
    foreign frames. ``feedback_limit`` (MPa): feedback values above it are counted
    (:attr:`BusStatus.feedback_over_limit`). ``loopback``: the interface delivers this bus's
    own frames back to it (None: ``udp_multicast``, or ``receive_own_messages`` in
    ``bus_kwargs``); the frames it sends through :meth:`_send_frame` are then recorded, so a
    frame on one of its own IDs is told from another sender's (:meth:`_on_own_id_frame`).

    Reconnects, on every layout alike: :meth:`maybe_reconnect` starts each attempt (close the
    bus, open it again, configure the devices) in a worker thread of the output and returns
    at once; the attempt holds ``_io_lock``, and a send takes it only through :meth:`_io`,
    which refuses at once while an attempt runs. :meth:`close` and :meth:`open` (a layout's
    activate and deactivate too) stop an attempt in flight through :meth:`_stop_reconnect`:
    the attempt checks between two device requests (:meth:`_check_abort`), so they wait at
    most one request's timeout (the raw layout asks its devices nothing: only the bus's close
    and open) plus the close of the attempt's receive thread (``notifier_timeout``); an
    attempt that runs on past :meth:`_abort_bound` ends without bringing the output up.

    A layout supplies the IDs it receives (:meth:`_receive_ids`), how its receive thread
    starts on the open bus (:meth:`_start_receiving`), what it configures on the devices
    before the output is up (:meth:`_configure_devices`, calling :meth:`_check_abort`
    between device requests) and after (:meth:`_started`), the frames it decodes
    (:meth:`_on_frame`) and :meth:`send`. Its send path updates the counters under ``_lock``
    itself.
    """

    #: the lock of state and counters (a layout that waits on it uses a Condition)
    _STATE_LOCK: Callable[[], Any] = threading.Lock

    def __init__(self, n_channels: int, interface: str, channel: Any,
                 bitrate: Optional[int] = None, bus_kwargs: Optional[Mapping[str, Any]] = None,
                 *, send_timeout: float = 0.01, backoff_initial: float = 0.5,
                 backoff_max: float = 8.0, notifier_timeout: float = 0.1,
                 clock: Callable[[], float] = time.monotonic,
                 feedback_limit: Optional[float] = None, loopback: Optional[bool] = None,
                 bus_factory: Optional[Callable[..., can.BusABC]] = None) -> None:
        if not isinstance(interface, str) or not interface:
            raise ValueError(f'interface must be a python-can interface name, got {interface!r}')
        if bitrate is not None:
            bitrate = require_int('bitrate', bitrate, 1, 8_000_000, 'bit/s')
        self.send_timeout = require_positive('send_timeout', send_timeout)
        self.backoff_initial = require_positive('backoff_initial', backoff_initial)
        self.backoff_max = require_positive('backoff_max', backoff_max)
        self.notifier_timeout = require_positive('notifier_timeout', notifier_timeout)
        if backoff_max < backoff_initial:
            raise ValueError(f'backoff_max = {backoff_max} s must be >= backoff_initial = '
                             f'{backoff_initial} s')
        self.n_channels = n_channels
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.bus_kwargs = dict(bus_kwargs or {})
        self._clock = clock
        self._bus_factory = bus_factory or can.Bus

        self._lock = self._STATE_LOCK()     # state and counters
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
        self._malformed_by_kind: Dict[str, int] = {}
        self._receive_errors = 0
        self._last_receive_error = ''
        self._last_receive_error_time = math.nan
        self._foreign_sender = 0
        self._foreign_sender_id: Optional[int] = None
        self._foreign_sender_time = math.nan
        self._over_limit = 0
        self._last_over_limit: Optional[Tuple[int, float]] = None
        self._reconnects = 0
        self._reconnect_attempts = 0
        self._recoveries = 0
        self._next_retry: Optional[float] = None
        self._interval = self.backoff_initial
        self._attempt: Optional[_Attempt] = None   # the reconnect attempt in flight
        self._reopened = False          # an attempt brought the output up: not yet reported
        #: (the last error a failed attempt wrote, the fault it names after "after:")
        self._failed = ('', '')
        self._fb_pressures = np.full(n_channels, np.nan)
        self._fb_stamps = np.full(n_channels, np.nan)
        self._receive_filter = ''
        if feedback_limit is not None and not (isinstance(feedback_limit, (int, float))
                                               and math.isfinite(feedback_limit)):
            raise ValueError(f'feedback_limit must be a finite number (MPa), got '
                             f'{feedback_limit!r}')
        self.feedback_limit = math.inf if feedback_limit is None else float(feedback_limit)
        if loopback is None:
            loopback = (interface in LOOPBACK_INTERFACES
                        or bool(self.bus_kwargs.get('receive_own_messages', False)))
        self.loopback = bool(loopback)
        #: frames sent whose loopback is still awaited (only with ``loopback``)
        self._sent: collections.deque = collections.deque(maxlen=SENT_RECORD)

    # -- what a layout supplies --------------------------------------------------------------
    @abc.abstractmethod
    def _receive_ids(self) -> Iterable[int]:
        """Return the arbitration IDs the layout receives (the receive filter)."""

    def _start_receiving(self, bus: can.BusABC, listener: can.Listener) -> can.Notifier:
        """Start the receive thread on ``bus`` with ``listener``; return its Notifier."""
        return can.Notifier(bus, [listener], timeout=self.notifier_timeout)

    def _configure_devices(self, reconnect: bool) -> None:
        """
        Configure the devices on the open bus (``reconnect``: from maybe_reconnect).

        Call :meth:`_check_abort` before each request that may wait for a device.
        """

    def _closing(self) -> None:
        """Act on the devices before the bus closes (``close``, the I/O lock held)."""

    def _abort_bound(self) -> float:
        """Return how long, at most, a stopped attempt takes to end (s)."""
        return self.notifier_timeout * 5 + 1.0   # the stop of its receive thread

    def _started(self) -> None:
        """Act once the output is up (health OK) after an open or a reconnect."""

    def _on_frame(self, msg: can.Message) -> None:
        """Take a received frame (the Notifier thread)."""

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:  # noqa: A003
        """
        Open the bus and start receiving; raise :class:`ValveBusError` on failure.

        On failure the health is ERROR with the reason, so :meth:`maybe_reconnect` can retry.
        A reconnect attempt in flight is stopped first.
        """
        self._stop_reconnect()
        with self._io_lock:
            with self._lock:
                self._reopened, self._failed = False, ('', '')
            self._reopen(reconnect=False)

    def close(self) -> None:
        """
        Stop the receive thread and shut the bus down (idempotent); health CLOSED.

        A reconnect attempt in flight is stopped first and waited for (see the class
        docstring); one that runs on past :meth:`_abort_bound` closes its own bus when it
        ends.
        """
        if self._stop_reconnect(closing=True):
            with self._io_lock:
                self._closing()
                self._teardown()
                self._set_closed()
        else:
            self._set_closed()

    def _set_closed(self) -> None:
        with self._lock:
            self._health = BusHealth.CLOSED
            self._next_retry = None
            self._reopened = False

    def __enter__(self) -> 'CanBusOutput':
        self.open()
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    @property
    def hardware_id(self) -> str:
        """Return ``interface:channel`` (the diagnostics' hardware_id)."""
        return f'{self.interface}:{self.channel}'

    def _reopen(self, reconnect: bool) -> None:
        self._teardown()
        try:
            self._start(reconnect)
            self._check_abort(commit=True)
        except ValveBusError as exc:
            if not isinstance(exc, ReconnectAborted):
                self._set_error(str(exc))
            self._teardown()
            raise
        with self._lock:
            self._health = BusHealth.OK
            self._last_error = ''
        self._started()

    def _start(self, reconnect: bool) -> None:
        kwargs = dict(self.bus_kwargs)
        if self.bitrate is not None:
            kwargs['bitrate'] = self.bitrate
        try:
            bus = self._bus_factory(interface=self.interface, channel=self.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            cause = exc.__cause__ or exc.__context__
            why = f' ({type(cause).__name__}: {cause})' if cause is not None else ''
            raise ValveBusError(f'cannot open CAN interface {self.interface!r} channel '
                                f'{self.channel!r}: {type(exc).__name__}: {exc}{why}') from exc
        try:
            receive_filter = set_receive_filter(bus, self._receive_ids())
        except (can.CanError, OSError, ValueError) as exc:
            bus.shutdown()
            raise ValveBusError(f'cannot set the receive filter on {self.interface!r} '
                                f'{self.channel!r}: {type(exc).__name__}: {exc}') from exc
        with self._lock:
            self._generation += 1
            generation = self._generation
            self._receive_filter = receive_filter
            self._sent.clear()
        wake = threading.Event()
        try:
            notifier = self._start_receiving(bus, _ReceiveListener(self, generation, wake))
        except (can.CanError, OSError, ValueError, RuntimeError) as exc:
            bus.shutdown()
            raise ValveBusError(f'cannot start the CAN receive thread on {self.interface!r} '
                                f'{self.channel!r}: {exc}') from exc
        self._bus, self._notifier, self._wake = bus, notifier, wake
        self._configure_devices(reconnect)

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

    # -- the layouts' shared send and receive parts -------------------------------------------
    def _send_frame(self, bus: can.BusABC, msg: can.Message, timeout: float) -> None:
        """
        Send ``msg`` on ``bus``, recorded first with ``loopback``; raise what the send raises.

        The record is what :meth:`_on_own_id_frame` matches looped-back frames against (the
        loopback may arrive before ``send`` returns); a frame that did not go out leaves it.
        """
        if not self.loopback:
            bus.send(msg, timeout=timeout)
            return
        with self._lock:
            self._sent.append((time.monotonic(), msg))
        try:
            bus.send(msg, timeout=timeout)
        except BaseException:
            with self._lock:
                if self._sent and self._sent[-1][1] is msg:
                    self._sent.pop()
            raise

    def _on_own_id_frame(self, msg: can.Message) -> None:
        """
        Take a frame on one of this output's own IDs: ours looped back, or another sender's.

        It is ours if it matches a frame of ours still awaited (the oldest such: the socket
        delivers in order); only that record is taken, so a foreign frame identical to one of
        ours in flight (another heartbeat producer) leaves the others to their own loopbacks
        and is counted, once, when the last of the identical ones finds no record. Frames of
        ours sent ``LOOPBACK_LOST_AFTER`` before one that came back are lost on the way.
        """
        with self._lock:
            sent = self._sent
            if self.loopback and sent:
                if _same_frame(sent[0][1], msg):   # the usual case: in the order sent
                    sent.popleft()
                    return
                for i, (stamp, mine) in enumerate(sent):
                    if _same_frame(mine, msg):
                        del sent[i]
                        while sent and sent[0][0] < stamp - LOOPBACK_LOST_AFTER:
                            sent.popleft()
                        return
            self._foreign_sender += 1
            self._foreign_sender_id = msg.arbitration_id
        stamp = self._clock()
        with self._lock:
            self._foreign_sender_time = stamp

    def _count_malformed(self, kind: str) -> None:
        """Count a frame on one of the layout's receive IDs that the layout cannot take."""
        with self._lock:
            self._malformed += 1
            self._malformed_by_kind[kind] = self._malformed_by_kind.get(kind, 0) + 1

    def _store_feedback(self, channels: Iterable[Tuple[int, float]]) -> None:
        """Keep ``(actuator, MPa)`` of a feedback frame, stamped now; count those over limit."""
        stamp = self._clock()
        limit = self.feedback_limit
        with self._lock:
            for actuator, value in channels:
                self._fb_pressures[actuator] = value
                self._fb_stamps[actuator] = stamp
                if value > limit:
                    self._over_limit += 1
                    self._last_over_limit = (actuator, value)
            self._feedback_frames += 1

    # -- recovery ----------------------------------------------------------------------------
    def maybe_reconnect(self, now: float) -> bool:
        """
        If in ERROR and the backoff has elapsed at time ``now``, start a reopen; never waits.

        The attempt runs in a worker thread of this output (see the class docstring); this
        call returns at once. It returns True once, on the first call after an attempt
        brought the output back up, else False. The first attempt after an error is
        immediate (unless the layout set a later retry); after each failed attempt the next
        one waits ``backoff_initial``, then twice that, ... up to ``backoff_max``, counted
        from the ``now`` the attempt started at. After a success the next attempt waits
        ``backoff_initial`` again (a flapping bus cannot spin). A failed attempt's error reads
        ``<why it failed> (after: <the fault that brought the output down>)``.
        """
        with self._lock:
            if self._reopened:
                self._reopened = False
                return True
            if (self._health is not BusHealth.ERROR or self._attempt is not None
                    or (self._next_retry is not None and now < self._next_retry)):
                return False
            self._reconnect_attempts += 1
            text, cause = self._failed
            attempt = _Attempt(cause if self._last_error == text else self._last_error)
            attempt.thread = threading.Thread(target=self._reconnect, args=(attempt, now),
                                              name='can_reconnect', daemon=True)
            self._attempt = attempt
        attempt.thread.start()
        return False

    def _reconnect(self, attempt: _Attempt, now: float) -> None:
        """Run one reconnect attempt (its worker thread), then record how it ended."""
        error: Optional[ValveBusError] = None
        with self._io_lock:
            try:
                if self.health is not BusHealth.ERROR:   # closed, opened or recovered first
                    raise ReconnectAborted('the output is up or closed already')
                self._reopen(reconnect=True)
            except ValveBusError as exc:
                error = exc
        self._end_attempt(attempt, now, error)

    def _end_attempt(self, attempt: _Attempt, now: float,
                     error: Optional[ValveBusError]) -> None:
        with self._lock:
            self._attempt = None
            if attempt.closing:   # close() ran meanwhile: it stays closed
                self._health, self._next_retry = BusHealth.CLOSED, None
            elif isinstance(error, ReconnectAborted):
                return            # stopped by open or (de)activate: the next call retries
            elif error is not None:
                self._last_error = f'{error} (after: {attempt.cause})'
                self._failed = (self._last_error, attempt.cause)
                self._next_retry = now + self._interval
                self._interval = min(self._interval * 2.0, self.backoff_max)
            else:
                self._reconnects += 1
                self._reopened = True
                self._next_retry = now + self.backoff_initial
                self._interval = self.backoff_initial

    def _check_abort(self, commit: bool = False) -> None:
        """
        In a reconnect attempt's worker: raise :class:`ReconnectAborted` once it was stopped.

        ``commit``: the attempt is about to bring the output up; from here on it is not
        stopped any more (a stop waits for it instead). Elsewhere this does nothing.
        """
        with self._lock:
            attempt = self._attempt
            if attempt is None or attempt.thread is not threading.current_thread():
                return
            if attempt.abort.is_set():
                raise ReconnectAborted('reconnect attempt stopped (close, open or a change '
                                       'of the lifecycle state)')
            attempt.committed = commit

    def _stop_reconnect(self, closing: bool = False) -> bool:
        """
        Stop the reconnect attempt in flight and wait for it, at most :meth:`_abort_bound`.

        True once none runs, or it has already brought the output up (it ends in a moment):
        the caller may take ``_io_lock``. False if it runs on: it then ends without bringing
        the output up, and with ``closing`` leaves the health CLOSED.
        """
        with self._lock:
            attempt = self._attempt
            if attempt is None:
                return True
            attempt.abort.set()
            attempt.closing = attempt.closing or closing
        if attempt.thread is not threading.current_thread():
            attempt.thread.join(self._abort_bound())
        with self._lock:
            return self._attempt is not attempt or attempt.committed

    @contextlib.contextmanager
    def _io(self):
        """
        Hold ``_io_lock`` for a send: yield True, or False at once while an attempt runs.

        It waits only for a short holder (another send, the canopen monitor's vent), never
        for a reconnect attempt. ``_attempt`` is read without ``_lock`` (one attribute read;
        it is set by :meth:`maybe_reconnect` in the sending thread itself), so a send does not
        contend with the receive thread for ``_lock`` before its frames go out.
        """
        while True:
            if self._attempt is not None:
                yield False
                return
            if self._io_lock.acquire(timeout=0.005):
                break
        try:
            yield True
        finally:
            self._io_lock.release()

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
                receive_errors=self._receive_errors,
                last_receive_error=self._last_receive_error,
                last_receive_error_time=self._last_receive_error_time,
                foreign_sender_frames=self._foreign_sender,
                last_foreign_sender_id=self._foreign_sender_id,
                last_foreign_sender_time=self._foreign_sender_time,
                feedback_over_limit=self._over_limit, last_over_limit=self._last_over_limit,
                reconnects=self._reconnects, reconnect_attempts=self._reconnect_attempts,
                reconnecting=self._attempt is not None, recoveries=self._recoveries,
                next_retry=self._next_retry, receive_filter=self._receive_filter)

    def latest_feedback(self) -> Optional[FeedbackSnapshot]:
        """Latest reported pressures, or None if no feedback was ever received."""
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

    def _on_receive_error(self, generation: int, exc: Exception) -> None:
        stamp = self._clock()
        cause = exc.__cause__
        text = f'{type(exc).__name__}: {exc}' + (
            f' ({type(cause).__name__}: {cause})' if cause is not None else '')
        with self._lock:
            if generation != self._generation:
                return
            self._receive_errors += 1
            self._last_receive_error = text
            self._last_receive_error_time = stamp


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and a.data == b.data)


class ValveBus(CanBusOutput):
    """
    One python-can bus to the regulators: send setpoints, collect feedback, track health.

    ``interface``/``channel``/``bitrate``/``bus_kwargs`` go to :func:`can.Bus` (``socketcan``
    ``can0`` on the lab PC; ``virtual`` or ``udp_multicast`` here). ``clock`` stamps received
    feedback, receive errors and foreign frames; pass the node clock's seconds to compare
    with the ``now`` values given to :meth:`maybe_reconnect`. ``feedback_limit`` (MPa): feedback
    values above it are counted (:attr:`BusStatus.feedback_over_limit`). ``loopback``: the
    interface delivers this bus's own frames back to it (None: ``udp_multicast``, or
    ``receive_own_messages`` in ``bus_kwargs``). All public methods are thread-safe.
    """

    def __init__(self, layout: RawLayout, n_channels: int, interface: str, channel: Any,
                 bitrate: Optional[int] = None, bus_kwargs: Optional[Mapping[str, Any]] = None,
                 *, send_timeout: float = 0.01, backoff_initial: float = 0.5,
                 backoff_max: float = 8.0, notifier_timeout: float = 0.1,
                 clock: Callable[[], float] = time.monotonic,
                 feedback_limit: Optional[float] = None, loopback: Optional[bool] = None,
                 bus_factory: Optional[Callable[..., can.BusABC]] = None) -> None:
        self.codec = RawCodec(layout, n_channels)
        self.layout = layout
        self.full_scale_mpa = layout.full_scale_mpa
        super().__init__(self.codec.n_channels, interface, channel, bitrate, bus_kwargs,
                         send_timeout=send_timeout, backoff_initial=backoff_initial,
                         backoff_max=backoff_max, notifier_timeout=notifier_timeout,
                         clock=clock, feedback_limit=feedback_limit, loopback=loopback,
                         bus_factory=bus_factory)
        n = self.codec.n_frames
        fb0 = self.codec.layout.feedback_base_id
        #: arbitration IDs the feedback decoder accepts (empty: feedback disabled)
        self._feedback_ids = frozenset(() if fb0 is None else range(fb0, fb0 + n))
        c0 = self.codec.layout.command_base_id
        #: this bus's command IDs: a frame there that it did not send is a foreign sender
        self._command_ids = frozenset(range(c0, c0 + n))

    def describe(self) -> str:
        """Return e.g. ``socketcan 'can0' (7 frames from 0x200)``."""
        return (f'{self.interface} {self.channel!r} ({self.codec.n_frames} frames from '
                f'0x{self.layout.command_base_id:X})')

    def _receive_ids(self) -> Iterable[int]:
        # Exact IDs, standard and extended alike: a wrong ID type still reaches the decoder
        # and is counted.
        return self._feedback_ids | self._command_ids

    # -- commands ----------------------------------------------------------------------------
    def send(self, pressures: Sequence[float]) -> bool:
        """
        Send one command frame set; True if every frame went out.

        Raises ``ValueError`` for pressures the layout cannot encode (non-finite, outside
        ``[0, full_scale_mpa]``, wrong length): the safety gate must clamp first. Returns False
        at once, without sending, while no bus is open (CLOSED, or an open that failed) and
        while a reconnect attempt runs. Otherwise it
        sends, also while in ERROR (then with a zero timeout): python-can's ``CanError`` /
        ``CanOperationError`` / ``OSError`` return False with health ERROR (reason in
        :meth:`status`); a frame set that goes out while in ERROR returns the health to OK.
        """
        frames = self.codec.iter_commands(pressures)   # raises here if it cannot encode
        with self._io() as free:
            bus = self._bus
            if not free or bus is None:
                return False
            down = self._health is not BusHealth.OK
            timeout = 0.0 if down else self.send_timeout
            lock = self._lock
            for i, msg in enumerate(frames):
                try:
                    self._send_frame(bus, msg, timeout)
                except (can.CanError, OSError) as exc:
                    with lock:
                        self._frames_sent += i
                        self._send_failures += 1
                    self._set_error(f'send of frame 0x{msg.arbitration_id:X} failed: '
                                    f'{type(exc).__name__}: {exc}')
                    return False
            with lock:
                self._frames_sent += self.codec.n_frames
                if down:
                    self._health = BusHealth.OK
                    self._recoveries += 1
                    self._next_retry = None
                    self._interval = self.backoff_initial
            return True

    # -- Notifier thread ---------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        aid = msg.arbitration_id
        if not msg.is_error_frame and aid not in self._feedback_ids:
            if aid in self._command_ids:
                self._on_own_id_frame(msg)
            else:   # other traffic (an interface that cannot filter)
                with self._lock:
                    self._foreign += 1
            return
        try:
            frame = self.codec.decode_feedback(msg)
        except ProtocolError as exc:
            if exc.kind == KIND_UNKNOWN_ID:
                with self._lock:
                    self._foreign += 1
            else:
                self._count_malformed(exc.kind)
            return
        self._store_feedback(frame.channels)
