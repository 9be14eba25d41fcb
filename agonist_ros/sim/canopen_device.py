"""
Emulated CiA 401 analogue-output modules on a python-can bus, for simulation and tests (no rclpy).

:class:`CanopenRegulatorEmulator` stands where a lab's CANopen I/O modules stand: one
``canopen.LocalNode`` per module node ID, built from the same EDS the driver reads, on one
``canopen.Network`` over the bus. The ``canopen`` package gives the SDO server, the NMT slave
state machine, the producer heartbeat (``0x1017``), PDO reception and transmission and the EMCY
producer; this module adds what a real module does on top of its object dictionary:

* RPDOs mapped to ``0x6411`` set the analogue outputs, only in OPERATIONAL (the PDO
  configuration is taken from the object dictionary, as the driver wrote it, at NMT start);
* the consumer heartbeat ``0x1016``: from the first heartbeat of the watched producer (the
  PC) on, a silence of the consumer time is a communication error: every output whose error
  mode ``0x6443`` is 1 takes its error value ``0x6444`` (vent), an EMCY ``0x8130`` (heartbeat
  error) goes out and the NMT state follows the error behaviour ``0x1029:1``. So the modules
  vent by themselves when the valve driver dies. A timeout and an NMT command are handled
  one after the other, as a module's firmware does: an NMT start that arrives while a
  timeout is handled comes after it (the module ends OPERATIONAL, EMCY ``0x0000`` follows);
* analogue inputs ``0x6401`` (the regulators' measured pressure) by TPDO in OPERATIONAL;
* a receive error (a datagram on the ``udp_multicast`` group that is not a frame) is counted
  (``receive_errors`` of :meth:`~CanopenRegulatorEmulator.stats`) and the modules read and
  send on, as a module's CAN controller drops a bad frame.

Fault injection for tests: :meth:`~CanopenRegulatorEmulator.refuse_write` (an SDO abort with a
given code) and :meth:`~CanopenRegulatorEmulator.stop_heartbeat` (a module that falls silent).
Inspection from the device side: :meth:`~CanopenRegulatorEmulator.read_object`,
:meth:`~CanopenRegulatorEmulator.nmt_state`, :meth:`~CanopenRegulatorEmulator.vent_events`.
"""

import logging
import struct
import threading
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from agonist_ros.devices.canopen_layout import (
    CanopenLayout, COUNTS_MAX, COUNTS_MIN, HeartbeatWatch, OBJ_ANALOG_INPUT_16,
    OBJ_ANALOG_OUTPUT_16, OBJ_CONSUMER_HEARTBEAT, OBJ_ERROR_BEHAVIOUR, OBJ_OUTPUT_ERROR_MODE,
    OBJ_OUTPUT_ERROR_VALUE, OBJ_RPDO_COMM, plan_modules)
from agonist_ros.devices.canopen_valves import ReadingNetwork
from agonist_ros.sim.emulators import DeviceListener, measured_pressures, open_device_bus
import can
import canopen
from canopen.sdo import SdoAbortedError
import numpy as np

#: EMCY error code of a heartbeat consumer timeout (CiA 301: 0x8130 life guard / heartbeat).
EMCY_HEARTBEAT = 0x8130
#: Error register with the generic (bit 0) and communication (bit 4) error bits.
ERROR_REGISTER_COMMUNICATION = 0x11
OPERATIONAL = 'OPERATIONAL'

# canopen logs every SDO transfer and NMT change at INFO; the emulator reports through stats().
logging.getLogger('canopen').setLevel(logging.WARNING)


def _entry(node: canopen.LocalNode, index: int, subindex: int) -> Any:
    """Return the SDO entry ``index:subindex`` (a plain variable has sub-index 0 only)."""
    obj = node.sdo[index]
    if isinstance(obj, canopen.sdo.SdoVariable):
        if subindex:
            raise KeyError(f'0x{index:04X} is a variable: no sub-index {subindex}')
        return obj
    return obj[subindex]


class _Module:
    """State of one emulated module beside its LocalNode (guarded by the emulator's lock)."""

    def __init__(self, node: canopen.LocalNode) -> None:
        self.node = node
        self.outputs: Dict[int, int] = {}           # 0x6411 sub-index -> counts
        #: 0x1016 sub-index -> (producer node ID, its watch)
        self.consumers: Dict[int, Tuple[int, HeartbeatWatch]] = {}
        self.in_error = False
        self.silent = False                         # stop_heartbeat() was called
        self.refuse: Dict[Tuple[int, int], int] = {}
        self.pdo_maps_read = False


class CanopenRegulatorEmulator:
    """
    The CiA 401 modules of a :class:`CanopenLayout` on a CAN bus, feeding the regulators.

    ``bus_or_config`` is an open ``can.BusABC`` (not owned) or a mapping of :func:`can.Bus`
    arguments (owned: a receive filter for NMT, the SDO requests, the EDS's RPDO COB-IDs and
    the PC's heartbeat is installed, and :meth:`close` shuts it down). The modules boot at
    construction (boot-up message, PRE-OPERATIONAL, outputs 0 counts) and wait for the
    driver's configuration. ``commanded()`` gives each actuator's setpoint in MPa as the
    wiring of the layout's ``channel_map`` delivers it to the regulators.
    """

    def __init__(self, bus_or_config: Union[can.BusABC, Mapping[str, Any]],
                 layout: CanopenLayout, n_channels: int, *,
                 clock: Callable[[], float] = time.monotonic,
                 notifier_timeout: float = 0.1) -> None:
        self.layout = layout
        self.n_channels = int(n_channels)
        self._ods = {n: canopen.import_od(layout.eds_of(n), n) for n in layout.node_ids}
        self.plans = plan_modules(layout, self.n_channels, self._ods)
        #: actuator -> (node ID, 0x6411 sub-index): the wiring of the regulators
        self.wiring: List[Tuple[int, int]] = [(0, 0)] * self.n_channels
        for plan in self.plans:
            for sub, actuator in plan.outputs:
                self.wiring[actuator] = (plan.node_id, sub)
        self._clock = clock
        self._lock = threading.Condition()
        # A device handles one event after the other: an NMT command and a consumer heartbeat
        # timeout are applied under this lock (taken before _lock), so a start that arrives
        # while a timeout is being handled comes after it, as in a module's firmware.
        self._events_lock = threading.RLock()
        self._stop = threading.Event()
        self._frames = 0
        self._ignored = 0
        self._last_frame_time: Optional[float] = None
        self._events: List[Tuple[float, int]] = []
        self._emcy_sent = 0
        self._sdo_writes = 0
        self._errors: List[str] = []
        self._receive_errors = 0
        self._last_receive_error = ''
        self._wake = threading.Event()
        bus, self._owns_bus, self.receive_filter = open_device_bus(bus_or_config,
                                                                   self._listened_ids)
        self.network = ReadingNetwork(bus)   # with the DeviceListener below
        self.network.NOTIFIER_CYCLE = notifier_timeout
        self._modules: Dict[int, _Module] = {}
        for node_id in layout.node_ids:
            node = canopen.LocalNode(node_id, self._ods[node_id])
            self.network.add_node(node)
            self.network.unsubscribe(0, node.nmt.on_command)   # _on_nmt calls it, serialised
            module = _Module(node)
            node.add_write_callback(self._write_callback(module))
            self._modules[node_id] = module
        self.network.subscribe(0, self._on_nmt)    # the nodes' NMT handlers, then ours
        # receive errors (a datagram on the udp_multicast group that is not a frame) are
        # counted; canopen's own listener handles none, so one would end the receive thread,
        # and ReadingNetwork keeps a handled one from failing every later send
        self.network.listeners.append(DeviceListener(None, self._on_receive_error, self._wake,
                                                     notifier_timeout))
        self.network.connect()
        self._monitor = threading.Thread(target=self._watch, name='canopen_consumer_hb',
                                         daemon=True)
        self._monitor.start()
        for module in self._modules.values():      # power-up: boot-up message, pre-op
            module.node.nmt.send_command(0x81)
            module.node.nmt.send_command(0x80)

    def _listened_ids(self) -> List[int]:
        ids = [0, 0x700 + self.layout.pc_node_id]
        for node_id, od in self._ods.items():
            ids.append(0x600 + node_id)
            k = 0
            while OBJ_RPDO_COMM + k in od:
                default = od[OBJ_RPDO_COMM + k][1].default
                ids.append(int(default if default is not None else 0x200 + 0x100 * k + node_id)
                           & 0x7FF)
                k += 1
        return sorted(set(ids))

    # -- object dictionary hooks (the Notifier thread) ---------------------------------------
    def _write_callback(self, module: _Module) -> Callable[..., None]:
        def on_write(index: int, subindex: int, od: Any, data: bytes) -> None:
            code = module.refuse.get((index, subindex))
            if code is not None:
                raise SdoAbortedError(code)
            value = od.decode_raw(data) if hasattr(od, 'decode_raw') else None
            with self._lock:
                self._sdo_writes += 1
                if index == OBJ_CONSUMER_HEARTBEAT and isinstance(value, int):
                    self._set_consumer(module, subindex, value)
                elif index == OBJ_ANALOG_OUTPUT_16 and isinstance(value, int):
                    module.outputs[subindex] = value
                    self._lock.notify_all()
        return on_write

    def _set_consumer(self, module: _Module, subindex: int, value: int) -> None:
        producer, ms = (value >> 16) & 0x7F, value & 0xFFFF
        module.consumers.pop(subindex, None)
        if producer and ms:   # watched from its first heartbeat on (CiA 301)
            module.consumers[subindex] = (producer, HeartbeatWatch(ms / 1000.0))
            self.network.subscribe(0x700 + producer, self._on_heartbeat)
        self._lock.notify_all()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._events_lock:
            for module in self._modules.values():
                module.node.nmt.on_command(can_id, data, timestamp)
            self._after_nmt()

    def _after_nmt(self) -> None:
        for module in self._modules.values():
            state = module.node.nmt.state
            if state == OPERATIONAL and not module.pdo_maps_read:
                self._start_pdos(module)
            elif state != OPERATIONAL:
                module.pdo_maps_read = False
            if state == OPERATIONAL and module.in_error:
                with self._lock:
                    module.in_error = False
                module.node.emcy.reset(0)   # EMCY 0x0000: the error is gone

    def _start_pdos(self, module: _Module) -> None:
        node = module.node
        for maps, callback in ((node.rpdo, self._on_rpdo), (node.tpdo, None)):
            for pdo_map in maps.map.values():
                try:
                    pdo_map.read()      # from the object dictionary, as the driver wrote it
                except (SdoAbortedError, KeyError, ValueError) as exc:
                    self._record_error(f'node {node.id}: PDO configuration unreadable: {exc}')
                    continue
                if callback is not None and callback not in pdo_map.callbacks:
                    pdo_map.add_callback(callback)
        module.pdo_maps_read = True

    def _on_rpdo(self, pdo_map: Any) -> None:
        node_id = pdo_map.pdo_node.node.id
        module = self._modules[node_id]
        stamp = self._clock()
        with self._lock:
            if module.node.nmt.state != OPERATIONAL:
                self._ignored += 1
                return
            store = module.node.data_store.setdefault(OBJ_ANALOG_OUTPUT_16, {})
            for var in pdo_map.map:
                if var.index == OBJ_ANALOG_OUTPUT_16 and var.length == 16:
                    module.outputs[var.subindex] = var.raw
                    store[var.subindex] = bytes(var.get_data())
            self._frames += 1
            self._last_frame_time = stamp
            self._lock.notify_all()

    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        producer = can_id - 0x700
        state = data[0] & 0x7F if data else None
        now = self._clock()
        with self._lock:
            for module in self._modules.values():
                for watched, watch in module.consumers.values():
                    if watched == producer:
                        watch.beat(producer, now, state)
            self._lock.notify_all()

    # -- the consumer heartbeat monitor thread -----------------------------------------------
    def _watch(self) -> None:
        while not self._stop.is_set():
            lost = []
            with self._events_lock:
                with self._lock:
                    now = self._clock()
                    for node_id, module in self._modules.items():
                        for _, watch in module.consumers.values():
                            for producer, silent in watch.check(now):
                                lost.append((node_id, producer, silent))
                for node_id, producer, silent in lost:
                    self._communication_error(self._modules[node_id], producer, silent)
            if lost:
                continue
            with self._lock:
                # the next deadline as the watches stand now (a heartbeat or a new watch since
                # the check above is in it), so no wake-up between the two is missed
                dues = [due for module in self._modules.values()
                        for _, watch in module.consumers.values()
                        for due in (watch.next_deadline(),) if due is not None]
                wait = 0.5 if not dues else max(0.0, min(dues) - self._clock())
                if not self._stop.is_set():
                    self._lock.wait(min(wait, 0.5))

    def _communication_error(self, module: _Module, producer: int, silent: float) -> None:
        node = module.node
        with self._lock:
            store = node.data_store.setdefault(OBJ_ANALOG_OUTPUT_16, {})
            for sub in sorted(set(module.outputs) | set(range(1, self._n_outputs(node) + 1))):
                if self._read(node, OBJ_OUTPUT_ERROR_MODE, sub, 0) == 1:
                    value = self._read(node, OBJ_OUTPUT_ERROR_VALUE, sub, 0)
                    value = max(COUNTS_MIN, min(COUNTS_MAX, value))
                    module.outputs[sub] = value
                    store[sub] = struct.pack('<h', value)
            module.in_error = True
            self._events.append((self._clock(), node.id))
            self._lock.notify_all()
        try:
            node.emcy.send(EMCY_HEARTBEAT, ERROR_REGISTER_COMMUNICATION,
                           struct.pack('<B', producer))
            with self._lock:
                self._emcy_sent += 1
        except (can.CanError, OSError, RuntimeError) as exc:
            self._record_error(f'node {node.id}: EMCY send failed: {exc}')
        behaviour = self._read(node, OBJ_ERROR_BEHAVIOUR, 1, 1) \
            if OBJ_ERROR_BEHAVIOUR in node.object_dictionary else 1
        try:
            if behaviour == 0 and node.nmt.state == OPERATIONAL:
                node.nmt.state = 'PRE-OPERATIONAL'
            elif behaviour == 2:
                node.nmt.state = 'STOPPED'
        except (can.CanError, OSError, RuntimeError) as exc:
            self._record_error(f'node {node.id}: NMT change failed: {exc}')

    @staticmethod
    def _n_outputs(node: canopen.LocalNode) -> int:
        try:
            return int(node.object_dictionary[OBJ_ANALOG_OUTPUT_16][0].default)
        except (KeyError, TypeError):
            return 0

    @staticmethod
    def _read(node: canopen.LocalNode, index: int, sub: int, default: int) -> int:
        try:
            return int(_entry(node, index, sub).raw)
        except (KeyError, SdoAbortedError, TypeError, ValueError):
            return default

    def _on_receive_error(self, exc: Exception) -> None:
        with self._lock:
            self._receive_errors += 1
            self._last_receive_error = f'receive failed: {type(exc).__name__}: {exc}'

    def _record_error(self, text: str) -> None:
        with self._lock:
            self._errors.append(text)

    # -- the regulators' view ----------------------------------------------------------------
    def commanded(self) -> Tuple[np.ndarray, Optional[float]]:
        """(setpoint of every actuator in MPa, clock time of the last applied RPDO)."""
        layout = self.layout
        with self._lock:
            counts = [self._modules[n].outputs.get(s, 0) for n, s in self.wiring]
            last = self._last_frame_time
        p = (np.asarray(counts, dtype=float) - layout.zero_counts) / layout.counts_per_mpa
        return np.clip(p, 0.0, layout.full_scale_mpa), last

    def send_feedback(self, actual_pressures: Sequence[float]) -> int:
        """
        Report measured pressures (MPa) on the analogue inputs by TPDO; return frames sent.

        Only modules in OPERATIONAL with an enabled TPDO send. Values are clamped into the
        16-bit input range like a saturating sensor; NaN/Inf raise ``ValueError``.
        """
        p = measured_pressures(actual_pressures, self.n_channels)
        if not self.layout.feedback:
            return 0
        by_output = {w: p[i] for i, w in enumerate(self.wiring)}
        sent = 0
        for node_id, module in self._modules.items():
            if module.node.nmt.state != OPERATIONAL or not module.pdo_maps_read:
                continue
            for pdo_map in module.node.tpdo.map.values():
                if not pdo_map.enabled or not pdo_map.map:
                    continue
                for var in pdo_map.map:
                    if var.index != OBJ_ANALOG_INPUT_16:
                        continue
                    value = by_output.get((node_id, var.subindex), 0.0)
                    counts = int(round(self.layout.zero_counts
                                       + value * self.layout.input_counts_per_mpa))
                    var.raw = max(COUNTS_MIN, min(COUNTS_MAX, counts))
                pdo_map.transmit()
                sent += 1
        return sent

    # -- fault injection and device-side inspection ------------------------------------------
    def refuse_write(self, node_id: int, index: int, subindex: int, code: int) -> None:
        """Answer every SDO write of ``index:subindex`` on ``node_id`` with abort ``code``."""
        self._modules[node_id].refuse[(index, subindex)] = int(code)

    def stop_heartbeat(self, node_id: int) -> None:
        """Make module ``node_id`` fall silent (its heartbeat producer stops)."""
        module = self._modules[node_id]
        module.silent = True
        module.node.nmt.stop_heartbeat()

    def resume_heartbeat(self, node_id: int) -> None:
        """Let module ``node_id`` produce its heartbeat again (at its ``0x1017`` time)."""
        module = self._modules[node_id]
        module.silent = False
        module.node.nmt.start_heartbeat(int(module.node.sdo[0x1017].raw))

    def read_object(self, node_id: int, index: int, subindex: int) -> Any:
        """Value of ``index:subindex`` in module ``node_id``'s object dictionary."""
        return _entry(self._modules[node_id].node, index, subindex).raw

    def nmt_state(self, node_id: int) -> str:
        """NMT state of module ``node_id`` (``'OPERATIONAL'``, ``'PRE-OPERATIONAL'``, ...)."""
        return self._modules[node_id].node.nmt.state

    def outputs(self, node_id: int) -> Dict[int, int]:
        """Output counts of module ``node_id`` by ``0x6411`` sub-index."""
        with self._lock:
            return dict(self._modules[node_id].outputs)

    def vent_events(self) -> List[Tuple[float, int]]:
        """``(clock time, node ID)`` of every communication error that applied 0x6444."""
        with self._lock:
            return list(self._events)

    def wait_for_frames(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` RPDOs were applied in total, or ``timeout`` s."""
        with self._lock:
            return self._lock.wait_for(lambda: self._frames >= count, timeout=timeout)

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` (called under the lock at every change) or timeout."""
        with self._lock:
            return self._lock.wait_for(predicate, timeout=timeout)

    def stats(self) -> Dict[str, Any]:
        """Counters: ``frames`` (RPDOs applied), ``ignored_pdos``, ``receive_errors``, ..."""
        with self._lock:
            return {'frames': self._frames, 'ignored_pdos': self._ignored,
                    'sdo_writes': self._sdo_writes, 'emcy_sent': self._emcy_sent,
                    'vent_events': len(self._events), 'errors': list(self._errors[-5:]),
                    'malformed': 0, 'foreign': 0, 'receive_filter': self.receive_filter,
                    'receive_errors': self._receive_errors,
                    'last_receive_error': self._last_receive_error,
                    'nmt': {n: m.node.nmt.state for n, m in self._modules.items()},
                    'last_frame_time': self._last_frame_time}

    def close(self) -> None:
        """Stop the modules' heartbeats and the monitor; shut the bus down if owned."""
        self._stop.set()
        self._wake.set()
        with self._lock:
            self._lock.notify_all()
        self._monitor.join(timeout=2.0)
        for module in self._modules.values():
            module.node.nmt.stop_heartbeat()
        notifier = self.network.notifier
        if notifier is not None:
            notifier.stop(self.network.NOTIFIER_CYCLE * 5 + 1.0)
        if self._owns_bus:
            self.network.bus.shutdown()

    def __enter__(self) -> 'CanopenRegulatorEmulator':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()
