"""
Pressure regulators behind CiA 401 analogue-output modules, through the ``canopen`` package.

:class:`CanopenValveBus` is the driver side of the ``canopen`` layout
(:mod:`agonist_ros.devices.canopen_layout`, ``docs/can_protocol.md``). It offers what the valve
driver uses of an output, :class:`~agonist_ros.devices.can_bus.ValveOutput` (``open``,
``close``, ``send(pressures) -> bool``, ``health``, ``status()``, ``latest_feedback()``,
``maybe_reconnect(now)``, ``hardware_id``, ``describe()``) plus the NMT side of the lifecycle
(``activate``, ``deactivate``):

* ``open()``: the python-can bus, a ``canopen.Network`` with one ``RemoteNode`` per module
  (its EDS), NMT pre-operational, then the configure sequence of the plan by SDO, each write
  read back and compared; an SDO abort, a missing answer or a wrong read-back raises
  :class:`CanopenConfigError` naming the module, index, sub-index and abort code;
* ``activate()``: NMT start of every module and this PC's first heartbeat (``0x700 +
  pc_node_id``, which every module watches through ``0x1016``); ``send()`` puts the setpoints
  into the modules' RPDOs (``0x6411``) as the ``canopen`` package encodes them, and the PC's
  heartbeat with them once ``heartbeat_period`` has passed: the heartbeat stops when the
  driver stops sending (dies, hangs, deactivates, or is in ERROR);
* ``deactivate()``: vent, then NMT pre-operational; ``close()``: vent, NMT stop;
* monitoring in a thread of its own: a module whose heartbeat stops for ``module_timeout``, or
  that reports another NMT state than the one commanded (a reboot, its own error reaction),
  sets the health to ERROR and vents every module at once; EMCY frames are decoded
  (``canopen.emcy.EmcyError``: code, register, vendor bytes) into :meth:`modules`; the
  analogue inputs ``0x6401`` come back by TPDO as :meth:`latest_feedback` (values above
  ``feedback_limit`` counted); a frame on a TPDO's COB-ID that is not that TPDO (another ID
  type, a remote, error or FD frame, another length) is counted as malformed by kind and
  dropped, as on the raw layout;
* foreign senders: a frame on one of this driver's own IDs (the modules' RPDOs, the PC's
  heartbeat) that it did not send is counted (``foreign_sender_frames``), as on the raw
  layout: the modules obey such setpoints, and another producer of the PC's heartbeat keeps
  them from venting when this driver dies.

No rclpy here. Nothing clamps: :meth:`send` refuses values outside ``[0, full_scale_mpa]``
(the safety gate clamps first).
"""

import logging
import math
import threading
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.devices.can_bus import BusHealth, CanBusOutput, DeviceConfigError, \
    ReconnectAborted
from agonist_ros.devices.can_codec import KIND_DLC, KIND_ERROR_FRAME, KIND_FD, KIND_ID_TYPE, \
    KIND_REMOTE
from agonist_ros.devices.canopen_layout import (
    CanopenLayout, HeartbeatWatch, ModulePlan, OBJ_ANALOG_INPUT_16, OBJ_ANALOG_OUTPUT_16,
    PdoPlan, plan_modules, SdoWrite)
from agonist_ros.devices.checks import require_positive
import can
import canopen
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.sdo import SdoAbortedError, SdoCommunicationError

# The canopen package logs every SDO transfer (INFO) and each client-side abort (WARNING) on
# its own; this module turns every failure into an error naming module, index, sub-index and
# abort code, which the node logs. Without a handler of its own, Python's last-resort handler
# would print the library's warnings to stderr beside the node's log.
logging.getLogger('canopen').addHandler(logging.NullHandler())
logging.getLogger('canopen').setLevel(logging.WARNING)

#: NMT state code in the PC's own heartbeat (it is operational while it produces one).
PC_STATE_OPERATIONAL = 0x05
_NMT_CODE = {'OPERATIONAL': 0x01, 'STOPPED': 0x02, 'PRE-OPERATIONAL': 0x80}
_STATE_CODE = {'OPERATIONAL': 5, 'STOPPED': 4, 'PRE-OPERATIONAL': 127}


class ReadingNetwork(canopen.Network):
    """
    A ``canopen.Network`` whose receive thread reads on after an error its listener handled.

    Used with a listener of our own in the network's listeners whose ``on_error`` handles
    every receive error (counts it; python-can's Notifier then reads on). The Notifier keeps
    the last error of its thread in ``exception`` even so, and canopen's ``check()``, which
    ``send_message`` calls after every frame it sends (NMT, SDO, EMCY, PDO), raises it: one
    stray datagram on a ``udp_multicast`` group would fail every later send of the network.
    With every error handled the thread ends only when stopped, so :meth:`check` has
    nothing to raise.
    """

    def check(self) -> None:
        """Raise nothing: no receive error ends the thread (see the class docstring)."""


class CanopenConfigError(DeviceConfigError):
    """A module could not be configured (the message names module, object and cause)."""


def _hex(value: Any) -> str:
    return f'0x{value:X}' if isinstance(value, int) and value >= 0 else repr(value)


def _map_pdo(pdo_map: Any, pdo: PdoPlan, index: int) -> Any:
    """Set ``pdo_map`` (the driver's copy of a module's PDO) to the plan's ``pdo``; return it."""
    pdo_map.clear()
    pdo_map.cob_id, pdo_map.enabled, pdo_map.trans_type = pdo.cob_id, True, 255
    for sub in pdo.subindices:
        pdo_map.add_variable(index, sub, 16)   # one 16-bit analogue value of object ``index``
    return pdo_map


class _ModuleState:

    def __init__(self, plan: ModulePlan) -> None:
        self.plan = plan
        self.node: Optional[canopen.RemoteNode] = None
        self.rpdo_maps: List[Any] = []
        self.emcy_count = 0
        self.last_emcy = ''
        self.emcy_active = False
        self.boot_ups = 0


class CanopenValveBus(CanBusOutput):
    """
    The ``canopen`` layout's modules on one python-can bus (see the module docstring).

    ``interface``/``channel``/``bitrate``/``bus_kwargs`` go to :func:`can.Bus`. ``clock``
    stamps heartbeats, feedback and foreign frames (pass the node clock's seconds, as to
    ``ValveBus``); ``feedback_limit`` and ``loopback`` are ``ValveBus``'s too.
    The bus, its receive thread, receive errors, the backoff of :meth:`maybe_reconnect`, the
    status and the feedback are :class:`~agonist_ros.devices.can_bus.CanBusOutput`'s. Each
    open configures every module by SDO: :meth:`open` asks a module that does not answer yet
    (it boots after the PC) again until the layout's ``boot_timeout``; each reconnect asks
    once (one SDO timeout, ``sdo_timeout``) and runs the whole configure sequence, so a module
    that rebooted or lost its heartbeat comes back configured. A reconnect runs in the
    output's worker thread (``CanBusOutput``): :meth:`maybe_reconnect` returns at once and
    :meth:`send` returns False at once while it runs, so no setpoint reaches a module before
    it is configured again. :meth:`activate`, :meth:`deactivate`, :meth:`open` and
    :meth:`close` stop an attempt in flight (checked before every SDO request) and wait for it
    at most one SDO request's timeout plus the close of its receive thread
    (``notifier_timeout``); past :meth:`_abort_bound` they set the state and return, and the
    attempt ends without bringing the output up. Thread-safe.
    """

    #: the monitor thread waits on the state lock
    _STATE_LOCK = threading.Condition

    def __init__(self, layout: CanopenLayout, n_channels: int, interface: str, channel: Any,
                 bitrate: Optional[int] = None, bus_kwargs: Optional[Mapping[str, Any]] = None,
                 *, send_timeout: float = 0.01, backoff_initial: float = 0.5,
                 backoff_max: float = 8.0, notifier_timeout: float = 0.1,
                 sdo_timeout: float = 0.3, clock: Callable[[], float] = time.monotonic,
                 feedback_limit: Optional[float] = None, loopback: Optional[bool] = None,
                 bus_factory: Optional[Callable[..., can.BusABC]] = None) -> None:
        if not isinstance(layout, CanopenLayout):
            raise ValueError(f'layout must be a CanopenLayout, got {type(layout).__name__}')
        super().__init__(int(n_channels), interface, channel, bitrate, bus_kwargs,
                         send_timeout=send_timeout, backoff_initial=backoff_initial,
                         backoff_max=backoff_max, notifier_timeout=notifier_timeout,
                         clock=clock, feedback_limit=feedback_limit, loopback=loopback,
                         bus_factory=bus_factory)
        self.sdo_timeout = require_positive('sdo_timeout', sdo_timeout)
        self.layout = layout
        try:
            self._ods = {n: canopen.import_od(layout.eds_of(n), n) for n in layout.node_ids}
        except (OSError, KeyError) as exc:
            raise ValueError(f'canopen.eds: cannot read an EDS: {exc}') from exc
        self.plans: Tuple[ModulePlan, ...] = plan_modules(layout, self.n_channels, self._ods)
        #: this driver's own IDs: a frame there that it did not send is a foreign sender
        self._own_ids = frozenset([0x700 + layout.pc_node_id]
                                  + [r.cob_id for p in self.plans for r in p.rpdos])
        #: TPDO COB-ID -> (the driver's copy of the TPDO, its data length); set at configure
        self._tpdo_maps: Dict[int, Tuple[Any, int]] = {}
        self._network: Optional[canopen.Network] = None
        self._last_beat = -math.inf             # time.monotonic() of the last PC heartbeat
        self._active = False
        self._expected = 'PRE-OPERATIONAL'
        self._nmt_time = -math.inf
        self._modules = {p.node_id: _ModuleState(p) for p in self.plans}
        self._watch = HeartbeatWatch(layout.module_timeout)
        #: the counters of this layout beside the shared ones (see :meth:`counters`)
        self._counts = dict.fromkeys(('heartbeat_losses', 'emcy', 'vents_by_monitor',
                                      'heartbeats_sent'), 0)
        self._stop = threading.Event()
        self._monitor: Optional[threading.Thread] = None

    # -- lifecycle ---------------------------------------------------------------------------
    def activate(self) -> None:
        """
        NMT start every module and send the first heartbeat (then :meth:`send` does).

        A reconnect attempt in flight is stopped first; the next one starts the modules.
        """
        self._active = True
        if self._stop_reconnect():
            with self._io_lock:
                if self._network is not None and self.health is BusHealth.OK:
                    self._start_modules()

    def deactivate(self) -> None:
        """
        Vent, then NMT pre-operational; no heartbeat from here until :meth:`activate`.

        A reconnect attempt in flight is stopped first (no module is up to vent then).
        """
        self._active = False
        if self._stop_reconnect():
            with self._io_lock:
                self._vent_now()
                self._nmt_all('PRE-OPERATIONAL')

    def close(self) -> None:
        """Vent, NMT stop, bus shut down (idempotent); see the class docstring."""
        self._active = False
        super().close()

    def _closing(self) -> None:
        if self._network is not None:
            self._vent_now()
            self._nmt_all('STOPPED')

    def _abort_bound(self) -> float:
        return self.sdo_timeout + super()._abort_bound()

    def _receive_ids(self) -> List[int]:
        ids = []
        for plan in self.plans:
            n = plan.node_id
            ids += [0x580 + n, 0x700 + n, 0x80 + n] + [t.cob_id for t in plan.tpdos]
        return ids + sorted(self._own_ids)

    def _start_receiving(self, bus: can.BusABC, listener: can.Listener) -> can.Notifier:
        network = ReadingNetwork(bus)   # the listener counts every receive error
        network.NOTIFIER_CYCLE = self.notifier_timeout
        network.listeners.append(listener)
        for state in self._modules.values():
            node = canopen.RemoteNode(state.plan.node_id, self._ods[state.plan.node_id])
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
            network.add_node(node)
            node.emcy.add_callback(self._emcy_callback(state))
            network.subscribe(0x700 + node.id, self._on_heartbeat)
            state.node = node
        network.connect()
        self._network = network
        return network.notifier

    def _configure_devices(self, reconnect: bool) -> None:
        self._wait_for_modules(0.0 if reconnect else self.layout.boot_timeout)
        self._configure()

    def _started(self) -> None:
        self._start_monitor()
        if self._active:
            self._start_modules()

    def _teardown(self) -> None:
        self._stop_monitor()
        self._network = None
        with self._lock:
            for key in self._watch.watched():
                self._watch.forget(key)
            self._tpdo_maps = {}
        super()._teardown()

    # -- configure (SDO) ---------------------------------------------------------------------
    def _wait_for_modules(self, boot_timeout: float) -> None:
        deadline = time.monotonic() + boot_timeout
        for state in self._modules.values():
            while True:
                self._check_abort()
                try:
                    state.node.sdo.upload(0x1000, 0)   # device type: every module has it
                    break
                except SdoAbortedError:
                    break                              # it answers
                except SdoCommunicationError:
                    if time.monotonic() >= deadline:
                        raise CanopenConfigError(
                            f'module {state.node.id}: no SDO answer (device type 0x1000) '
                            f'within canopen.boot_timeout = {boot_timeout} s; is it powered, '
                            f'on node ID {state.node.id}, at the bus bit rate?') from None
                except (can.CanError, OSError, RuntimeError) as exc:
                    raise CanopenConfigError(f'module {state.node.id}: {exc}') from exc

    def _configure(self) -> None:
        self._nmt_all('PRE-OPERATIONAL')
        tpdo_maps = {}
        for state in self._modules.values():
            node = state.node
            for write in state.plan.writes:
                self._check_abort()
                self._write_verified(node, write)
            state.rpdo_maps = [
                (_map_pdo(node.rpdo[pdo.number], pdo, OBJ_ANALOG_OUTPUT_16), pdo.actuators)
                for pdo in state.plan.rpdos]
            for pdo in state.plan.tpdos:
                pdo_map = _map_pdo(node.tpdo[pdo.number], pdo, OBJ_ANALOG_INPUT_16)
                pdo_map.callbacks = [self._feedback_callback(pdo.actuators)]
                # not subscribed to the network: _on_frame checks each frame first
                tpdo_maps[pdo.cob_id] = (pdo_map, 2 * len(pdo.subindices))
        with self._lock:
            self._tpdo_maps = tpdo_maps
        now = self._clock()
        with self._lock:
            for node_id in self._modules:
                self._watch.arm(node_id, now)

    def _write_verified(self, node: canopen.RemoteNode, write: SdoWrite) -> None:
        where = f'module {node.id}: {write.where} ({write.what})'
        try:
            obj = node.sdo[write.index]
            var = obj if isinstance(obj, canopen.sdo.SdoVariable) else obj[write.subindex]
            var.raw = write.value
            self._check_abort()
            back = var.raw
        except ReconnectAborted:
            raise
        except SdoAbortedError as exc:
            raise CanopenConfigError(
                f'{where}: SDO abort 0x{exc.code:08X} '
                f'({SdoAbortedError.CODES.get(exc.code, "unknown abort code")}) writing '
                f'{_hex(write.value)} to index 0x{write.index:04X} sub-index '
                f'0x{write.subindex:02X}') from exc
        except SdoCommunicationError as exc:
            raise CanopenConfigError(
                f'{where}: no SDO answer within {self.sdo_timeout} s ({exc}); is the module '
                f'powered, on node ID {node.id}, at the bus bit rate?') from exc
        except (KeyError, can.CanError, OSError, RuntimeError) as exc:
            raise CanopenConfigError(f'{where}: {type(exc).__name__}: {exc}') from exc
        if back != write.value:
            raise CanopenConfigError(f'{where}: reads back {_hex(back)} after writing '
                                     f'{_hex(write.value)}')

    # -- NMT, heartbeat ----------------------------------------------------------------------
    def _nmt_all(self, state: str) -> None:
        network = self._network
        if network is None:
            return
        with self._lock:
            self._expected = state
            self._nmt_time = self._clock()
        for node_id in self._modules:
            try:
                network.send_message(0, bytes([_NMT_CODE[state], node_id]))
            except (can.CanError, OSError, RuntimeError) as exc:
                self._set_error(f'NMT {state} to module {node_id} failed: {exc}')

    def _start_modules(self) -> None:
        self._nmt_all('OPERATIONAL')
        self._beat(force=True)

    def _beat(self, force: bool = False) -> None:
        """
        Send this PC's heartbeat if ``heartbeat_period`` has passed (or ``force``).

        The heartbeat goes out with the setpoints, from the caller's thread, not from a timer
        of its own: it proves that the driver's loop runs, so a driver that hangs (not only
        one that dies) falls silent and the modules vent by themselves.
        """
        bus = self._bus
        now = time.monotonic()
        if bus is None or not self._active or (
                not force and now - self._last_beat < self.layout.heartbeat_period - 5e-4):
            return
        msg = can.Message(arbitration_id=0x700 + self.layout.pc_node_id,
                          data=bytes([PC_STATE_OPERATIONAL]), is_extended_id=False)
        try:
            self._send_frame(bus, msg, self.send_timeout)
        except (can.CanError, OSError) as exc:
            self._set_error(f'send of the heartbeat 0x{msg.arbitration_id:X} failed: '
                            f'{type(exc).__name__}: {exc}')
            return
        self._last_beat = now
        with self._lock:
            self._counts['heartbeats_sent'] += 1

    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        node_id = can_id - 0x700
        if node_id not in self._modules or not data:
            return
        state = data[0] & 0x7F
        now = self._clock()
        fault = None
        with self._lock:
            self._watch.beat(node_id, now, state)
            if state == 0:
                module = self._modules[node_id]
                module.boot_ups += 1
                # a module that booted has no active error: it sends no EMCY reset for the
                # errors of its life before (CiA 301), so its last EMCY is history now
                module.emcy_active = False
                fault = f'module {node_id} rebooted (boot-up message): its configuration is lost'
            elif (self._active and now - self._nmt_time > self.layout.module_timeout
                  and state != _STATE_CODE[self._expected]):
                fault = (f'module {node_id} reports NMT {NMT_STATES.get(state, state)}, '
                         f'expected {self._expected}')
        if fault is not None and self.health is BusHealth.OK:
            self._fault(fault)

    def _start_monitor(self) -> None:
        self._stop.clear()
        self._monitor = threading.Thread(target=self._watch_loop, name='canopen_module_hb',
                                         daemon=True)
        self._monitor.start()

    def _stop_monitor(self) -> None:
        thread, self._monitor = self._monitor, None
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)

    def _watch_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = self._clock()
                lost = self._watch.check(now)
                if not lost:
                    due = self._watch.next_deadline()
                    wait = 0.5 if due is None else max(0.0, due - now)
                    self._lock.wait(min(wait, 0.5))
                    continue
                self._counts['heartbeat_losses'] += len(lost)
            text = '; '.join(f'module {n} heartbeat lost: none for {s:.3f} s (timeout '
                             f'{self.layout.module_timeout} s)' for n, s in lost)
            self._fault(text)

    def _fault(self, reason: str) -> None:
        """Health ERROR with ``reason``, and every module vented at once."""
        with self._lock:
            generation = self._generation
            # no reconnect before backoff_initial: the fault stays visible, a flapping module
            # is not reconfigured in a loop
            self._next_retry = self._clock() + self.backoff_initial
        self._set_error(reason)
        # A teardown holding the I/O lock joins this thread: give up once it has begun.
        while not self._io_lock.acquire(timeout=0.02):
            with self._lock:
                if generation != self._generation or self._stop.is_set():
                    return
        try:
            if self._vent_now():
                with self._lock:
                    self._counts['vents_by_monitor'] += 1
        finally:
            self._io_lock.release()

    # -- EMCY, feedback, foreign senders (the Notifier thread) --------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        """Check each frame of the receive filter before canopen's decoding of a TPDO."""
        aid = msg.arbitration_id
        if msg.is_error_frame:
            self._count_malformed(KIND_ERROR_FRAME)
            return
        if aid in self._own_ids:
            self._on_own_id_frame(msg)
            return
        with self._lock:
            tpdo = self._tpdo_maps.get(aid)
        if tpdo is None:
            return   # SDO, heartbeat, EMCY: canopen's listener takes them
        pdo_map, length = tpdo
        kind = (KIND_ID_TYPE if msg.is_extended_id else KIND_REMOTE if msg.is_remote_frame
                else KIND_FD if msg.is_fd else KIND_DLC if len(msg.data) != length else None)
        if kind is not None:
            self._count_malformed(kind)
            return
        pdo_map.on_message(aid, msg.data, msg.timestamp)   # canopen decodes the TPDO

    def _emcy_callback(self, state: _ModuleState) -> Callable[[EmcyError], None]:
        def on_emcy(entry: EmcyError) -> None:
            text = (f'0x{entry.code:04X} {entry.get_desc() or "unknown"}, register '
                    f'0x{entry.register:02X}, vendor bytes {bytes(entry.data).hex(" ")}')
            with self._lock:
                state.emcy_count += 1
                self._counts['emcy'] += 1
                state.last_emcy = text
                state.emcy_active = entry.code & 0xFF00 != 0
        return on_emcy

    def _feedback_callback(self, actuators: Sequence[int]) -> Callable[[Any], None]:
        def on_tpdo(pdo_map: Any) -> None:
            values = [self.layout.from_input_counts(var.raw) for var in pdo_map.map]
            self._store_feedback(zip(actuators, values))
        return on_tpdo

    # -- commands ----------------------------------------------------------------------------
    def send(self, pressures: Sequence[float]) -> bool:
        """
        Put the setpoints (MPa per actuator) into every module's RPDOs; True if all went out.

        Raises ``ValueError`` for values the layout cannot encode (the gate clamps first).
        False at once, without sending, while CLOSED, in ERROR or reconnecting, and False
        (health ERROR) when the bus refuses a frame.
        """
        if len(pressures) != self.n_channels:
            raise ValueError(f'expected {self.n_channels} pressures, got {len(pressures)}')
        counts = [self.layout.to_counts(float(p)) for p in pressures]
        with self._io() as free:
            with self._lock:
                if not free or self._health is not BusHealth.OK or self._bus is None:
                    return False
            if not self._send_counts(counts):
                return False
            self._beat()
            return True

    def _send_counts(self, counts: Sequence[int]) -> bool:
        bus = self._bus
        if bus is None:
            return False
        sent = 0
        for state in self._modules.values():
            for pdo_map, actuators in state.rpdo_maps:
                for var, actuator in zip(pdo_map.map, actuators):
                    var.raw = counts[actuator]
                msg = can.Message(arbitration_id=pdo_map.cob_id, data=bytes(pdo_map.data),
                                  is_extended_id=False)
                try:
                    self._send_frame(bus, msg, self.send_timeout)
                except (can.CanError, OSError) as exc:
                    with self._lock:
                        self._frames_sent += sent
                        self._send_failures += 1
                    self._set_error(f'send of RPDO 0x{msg.arbitration_id:X} failed: '
                                    f'{type(exc).__name__}: {exc}')
                    return False
                sent += 1
        with self._lock:
            self._frames_sent += sent
        return True

    def _vent_now(self) -> bool:
        """Send 0 MPa to every module regardless of health (best effort)."""
        zero = self.layout.to_counts(0.0)
        return self._send_counts([zero] * self.n_channels)

    # -- state -------------------------------------------------------------------------------
    @property
    def full_scale_mpa(self) -> float:
        """Return the largest pressure the modules' outputs encode, MPa."""
        return self.layout.full_scale_mpa

    def describe(self) -> str:
        """Return e.g. ``socketcan 'can0' (canopen: modules [2] configured, ...)``."""
        return (f'{self.interface} {self.channel!r} (canopen: modules '
                f'{list(self.layout.node_ids)} configured, {self.n_frames} RPDOs, PC heartbeat '
                f'node {self.layout.pc_node_id})')

    @property
    def n_frames(self) -> int:
        """Return the RPDOs of one setpoint cycle."""
        return sum(len(p.rpdos) for p in self.plans)

    def counters(self) -> Dict[str, int]:
        """Counters of the canopen layout (heartbeat losses, EMCY, vents by the monitor...)."""
        with self._lock:
            return {'frames_sent': self._frames_sent, 'send_failures': self._send_failures,
                    'feedback_frames': self._feedback_frames,
                    'receive_errors': self._receive_errors, 'reconnects': self._reconnects,
                    'reconnect_attempts': self._reconnect_attempts, **self._counts}

    def modules(self) -> Dict[int, Dict[str, Any]]:
        """Per module: NMT state (last heartbeat), heartbeat age, EMCY count and the last."""
        now = self._clock()
        with self._lock:
            out = {}
            for node_id, state in self._modules.items():
                code = self._watch.state(node_id)
                out[node_id] = {
                    'nmt': 'unknown' if code is None else NMT_STATES.get(code, str(code)),
                    'heartbeat_age_s': self._watch.age(node_id, now),
                    'lost': node_id in self._watch.lost(),
                    'emcy_count': state.emcy_count, 'last_emcy': state.last_emcy,
                    'emcy_active': state.emcy_active, 'boot_ups': state.boot_ups}
            return out
