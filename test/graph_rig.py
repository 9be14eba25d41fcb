"""
The rig of the whole-graph tests: installed executables as processes, a bus listener, a node.

Shared by ``test_graph.py`` and the fault suite ``test_faults.py``:

* :class:`Processes` starts the colcon-installed executables with ``--params-file`` and
  node-specific overrides on a ``udp_multicast`` CAN bus (hop limit 0: frames never leave this
  host) with a group and port of its own; it kills, restarts and reports them.
* :class:`BusListener` watches that bus with a socket of its own and decodes every frame from
  ``docs/can_protocol.md`` (the ``raw`` layout with its defaults), not with the package's
  codec: a bug in the codec cannot hide itself. :class:`CanopenBusListener` does the same for
  the ``canopen`` layout with its defaults (RPDO setpoints, TPDO feedback, heartbeats, NMT,
  EMCY; from the doc's "On the wire" table, not with the ``canopen`` package). Frames are
  timed by their kernel receive stamps, so a pause of the test process does not move them.
* :class:`BusInjector` plays a second sender on the bus: frames (marked, so the listener can
  tell them from the driver's) and arbitrary datagrams; :class:`Junk` sends the datagrams
  python-can cannot decode (a receive-side fault, docs/safety.md) at a rate.
* :class:`Observer` is the test-side ROS node: topics, a command publisher, service clients.

Deadlines everywhere; no bare sleep decides an outcome.
"""

import bisect
import math
import random
import re
import signal
import socket
import struct
import subprocess
import threading
import time
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

from agonist_ros.core.params import config_path
import can
from diagnostic_msgs.msg import DiagnosticArray
import domains
import msgpack
from node_harness import Graph, undecodable_datagram
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from waiting import end_processes, wait_until

BEST_EFFORT = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)

# The raw layout of docs/can_protocol.md with its defaults (what the shipped configs use).
COMMAND_BASE_ID = 0x200
FEEDBACK_BASE_ID = 0x280
CHANNELS_PER_FRAME = 4
FULL_SCALE_MPA = 0.2
COUNTS_MAX = 0xFFFF
DATA_LENGTH = 2 * CHANNELS_PER_FRAME
# The canopen layout of docs/can_protocol.md with its defaults (canopen.* unset): one module,
# node 2, the actuators on 0x6411:1, 2 ... in order.
CO_NODE = 2
CO_RPDO1 = 0x200 + CO_NODE
CO_RPDO2 = 0x300 + CO_NODE        # the generic EDS's second RPDO: unused, disabled
CO_TPDO1 = 0x180 + CO_NODE
CO_PC_HEARTBEAT = 0x700 + 127
CO_NMT = 0x000
#: NMT command specifiers (CiA 301): start, stop, pre-operational, reset node, reset comm.
CO_NMT_COMMANDS = frozenset({0x01, 0x02, 0x80, 0x81, 0x82})
CO_COUNTS_PER_MPA = 163835.0
CO_INPUT_COUNTS_PER_MPA = 163835.0
CO_ZERO_COUNTS = 0
CO_OUTPUTS_PER_PDO = 4
#: NMT state in a heartbeat: boot-up, stopped, operational, pre-operational.
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
#: EMCY error code of a heartbeat consumer timeout (CiA 301).
EMCY_HEARTBEAT = 0x8130
#: ``channel`` field of the frames :class:`BusInjector` sends (the driver's frames carry none).
INJECTOR_MARK = 'fault-injector'


def since(entries, t0):
    """Return the (t, ...) entries with t >= t0 of a time-ordered, append-only list."""
    return entries[bisect.bisect_left(entries, t0, key=lambda e: e[0]):]


def free_udp_port() -> int:
    """Return a UDP port of 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def free_multicast_port(lo: int = 40000, hi: int = 60000) -> int:
    """
    Return a random UDP port in [lo, hi] that a udp_multicast bus can bind right now.

    python-can binds the group's port with SO_REUSEADDR and SO_REUSEPORT, which fails while
    another socket holds the port without them (an ephemeral port of some other process:
    Linux hands those out from 32768-60999); a probe bound the same way finds such a port.
    """
    for _ in range(50):
        port = random.randint(lo, hi)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:
                probe.bind(('', port))
            except OSError:
                continue
        return port
    raise AssertionError(f'no free UDP port in [{lo}, {hi}] after 50 tries')


def clock_offset(reads: int = 20) -> float:
    """Return time.time() - time.monotonic(), from the tightest of ``reads`` bracketed reads."""
    best = None
    for _ in range(reads):
        m0 = time.monotonic()
        w = time.time()
        m1 = time.monotonic()
        if best is None or m1 - m0 < best[0]:
            best = (m1 - m0, w - 0.5 * (m0 + m1))
    return best[1]


def wait_for(predicate, timeout):
    """
    Poll until ``predicate`` is true or ``timeout`` s passed (see node_harness).

    Every 10 ms: the observer's executor thread shares the GIL with this loop.
    """
    return bool(wait_until(predicate, timeout, period=0.01))


#: plant_sim's log line when its raw regulators vent on their own (device_timeout)
BOARDS_VENT = re.compile(r'\[WARN\] \[(\d+\.\d+)\] \[plant_sim\]: regulators: no command '
                         r'frame for device_timeout')


def boards_vent_logged(procs, listener, after: float) -> Optional[float]:
    """
    Return when plant_sim's raw regulators first vented on their own after ``after``, or None.

    plant_sim's log stamp (wall clock), on the listener's monotonic clock: comparable with
    the kernel stamps of the frames.
    """
    stamps = [float(m[1]) - listener.wall_minus_monotonic
              for m in BOARDS_VENT.finditer(procs.log('plant_sim'))]
    return next((t for t in stamps if t > after), None)


def driver_silence(procs, listener, t_kill, t_vent, bound):
    """
    Return the driver's last frame (time, setpoints) before its late vent at ``t_vent``.

    A vent later than ``bound`` after the controller's kill at ``t_kill`` is not the
    watchdog's fault only if the driver's process stopped (held by the middleware or waiting
    for a core, docs/safety.md "Middleware holds"): no setpoint on the wire after the bound
    before its vent. AssertionError otherwise.
    """
    late = [t for t, _ in listener.since(t_kill + bound) if t < t_vent]
    assert not late, (f'vent after {t_vent - t_kill:.3f} s, and the driver sent setpoints '
                      f'{late[0] - t_kill:.3f}-{late[-1] - t_kill:.3f} s after the kill: its '
                      'watchdog did not act\n' + procs.logs())
    before = [(t, v) for t, v in listener.since(t_kill - 1.0) if t < t_vent]
    assert before, 'no frame of the driver before the kill'
    return before[-1]


def judge_late_vent(procs, listener, t_kill, t_vent, bound, device_timeout, slack=0.05) -> str:
    """
    Judge a vent of the raw driver later than ``bound`` after the controller's kill at t_kill.

    Only as a stop of the driver's process (:func:`driver_silence`), and the boards must
    then have vented on their own within ``device_timeout`` + ``slack`` of its last frame.
    Raises AssertionError otherwise; returns what happened, for the test's output.
    """
    t_last, _ = driver_silence(procs, listener, t_kill, t_vent, bound)
    assert wait_for(lambda: boards_vent_logged(procs, listener, t_last) is not None, 3.0), (
        f'the driver sent nothing {t_last - t_kill:+.3f} to {t_vent - t_kill:.3f} s after the '
        'kill, and the regulators did not vent on their own\n' + procs.logs())
    t_boards = boards_vent_logged(procs, listener, t_last)
    assert t_boards - t_last <= device_timeout + slack, (
        f'the driver stopped {t_last - t_kill:+.3f} s after the kill; the regulators vented '
        f'{t_boards - t_last:.3f} s after its last frame\n' + procs.logs())
    return (f'the driver stopped {t_last - t_kill:+.3f} s after the kill for '
            f'{t_vent - t_last:.3f} s; the regulators vented on their own '
            f'{t_boards - t_kill:.3f} s after the kill')


def graph_domain() -> int:
    """
    Return the ROS domain of this run's graph tests: not the one of the other tests.

    In a domain of their own (test/domains.py), no node another test of the run leaves
    behind can reach these graphs' valve drivers, nor can another run's.
    """
    return domains.domain('graph')


def settled_error(obs, target, window=1.0, joint='hinge'):
    """Return |mean true angle over the last ``window`` s - target| (inf: too few samples)."""
    recent = [s[joint] for t, s in since(obs.truth, time.monotonic() - window)]
    if len(recent) < 20:
        return math.inf
    return abs(sum(recent) / len(recent) - target)


def decode_counts(data: bytes) -> Tuple[int, ...]:
    """Return the four unsigned 16-bit little-endian channels of a raw-layout frame."""
    return struct.unpack('<4H', data)


def counts_to_mpa(counts: Sequence[int]) -> Tuple[float, ...]:
    """Return counts as MPa: ``p = counts x full_scale / 65535`` (docs/can_protocol.md)."""
    return tuple(c * FULL_SCALE_MPA / COUNTS_MAX for c in counts)


def mpa_limit_counts(p_max: float) -> int:
    """Return the largest count that encodes a pressure within ``[0, p_max]``."""
    return int(p_max / FULL_SCALE_MPA * COUNTS_MAX + 0.5)


class Frame(NamedTuple):
    """One CAN frame seen on the bus, as docs/can_protocol.md reads it (``t`` first)."""

    t: float                      # kernel receive stamp on the monotonic clock, s
    arbitration_id: int
    data: bytes
    dlc: int
    extended: bool
    remote: bool
    error: bool
    fd: bool
    injected: bool                # sent by a BusInjector, not by a node of the graph

    @property
    def counts(self) -> Tuple[int, ...]:
        """Return the four channels of a well-formed frame, in counts."""
        return decode_counts(self.data)


class _Listener:
    """
    A socket of its own on the bus's group: every frame with its kernel receive stamp.

    Subclasses decode a layout from ``docs/can_protocol.md`` (:meth:`_take`, under the lock)
    and say what breaks it (:meth:`violations`). ``since(t0)`` is ``(t, MPa of the first
    n_actuators actuators)`` of every setpoint frame a node of the graph sent.
    """

    #: MPa of one count of a setpoint (the listener's resolution)
    mpa_per_count = math.nan

    def __init__(self, group: str, port: int, n_actuators: int):
        self.n_actuators = n_actuators
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self._sock.bind(('', port))
        self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                              socket.inet_aton(group) + struct.pack('@I', socket.INADDR_ANY))
        self._sock.settimeout(0.05)
        self.wall_minus_monotonic = clock_offset()
        self._lock = threading.Lock()
        #: every frame in python-can's udp_multicast encoding, in order of arrival
        self.frames: List[Frame] = []
        #: (t, MPa of the first n_actuators actuators) of the setpoint frames the graph sent
        self.commands: List[Tuple[float, Tuple[float, ...]]] = []
        #: (t, MPa of the first n_actuators actuators) of the feedback frames the graph sent
        self.feedback: List[Tuple[float, Tuple[float, ...]]] = []
        #: how many datagrams on the group were not a frame in that encoding, and when
        self.undecodable = 0
        self.undecodable_times: List[float] = []
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while self._run:
            try:
                data, anc, _, _ = self._sock.recvmsg(65535, socket.CMSG_SPACE(16))
            except socket.timeout:
                continue
            except OSError:
                return
            stamp = None
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack('@qq', payload[:16])
                    stamp = sec + nsec * 1e-9
            # The kernel's receive stamp (wall clock) on the monotonic clock: a frame's time
            # does not depend on when this thread got to read it (the test process's other
            # threads and garbage collections hold the GIL at times). One socket's stamps
            # come in order, so the lists stay sorted for since().
            t = (stamp if stamp is not None else time.time()) - self.wall_minus_monotonic
            frame = _parse_datagram(t, data)
            with self._lock:
                if frame is None:
                    self.undecodable += 1
                    self.undecodable_times.append(t)
                    continue
                self.frames.append(frame)
                if not (frame.injected or frame.remote or frame.error or frame.extended
                        or frame.fd):
                    self._take(frame)

    def _take(self, frame: 'Frame') -> None:
        """Sort a well-flagged frame a node of the graph sent into the lists (lock held)."""

    def violations(self, t0: float, p_max: float) -> List[str]:
        """Return what the graph's frames at t >= t0 do against the doc and ``p_max``."""
        raise NotImplementedError

    def since(self, t0: float):
        """Return (t, MPa per actuator) of the graph's setpoint frames at t >= t0."""
        with self._lock:
            return since(self.commands, t0)

    def feedback_since(self, t0: float):
        """Return (t, MPa per actuator) of the graph's feedback frames at t >= t0."""
        with self._lock:
            return since(self.feedback, t0)

    def frames_since(self, t0: float) -> List['Frame']:
        """Return every frame (the graph's and injected ones) at t >= t0."""
        with self._lock:
            return since(self.frames, t0)

    def close(self):
        """Stop the thread and close the socket."""
        self._run = False
        self._thread.join(timeout=2.0)
        self._sock.close()


def _flags(f: 'Frame') -> Optional[str]:
    """Return what is wrong with the flags of a frame of the graph (None: a data frame)."""
    if f.extended or f.remote or f.error or f.fd:
        return f'extended={f.extended} remote={f.remote} error={f.error} fd={f.fd}'
    return None


class BusListener(_Listener):
    """
    An independent observer of the raw layout: every frame, decoded from the protocol doc.

    ``since(t0)`` keeps the interface of the graph tests: ``(t, MPa of the first
    n_actuators slots)`` of every command frame 0 a node of the graph sent. ``commands``,
    ``feedback`` and ``frames`` hold more; :meth:`violations` lists what breaks the doc or the
    ``[0, p_max]`` bound.
    """

    layout = 'raw'
    mpa_per_count = FULL_SCALE_MPA / COUNTS_MAX

    def __init__(self, group: str, port: int, n_actuators: int):
        if not 1 <= n_actuators <= CHANNELS_PER_FRAME:
            raise ValueError(f'BusListener decodes one frame: 1..{CHANNELS_PER_FRAME} '
                             f'actuators, got {n_actuators}')
        super().__init__(group, port, n_actuators)

    def _take(self, frame):
        if len(frame.data) != DATA_LENGTH:
            return
        values = counts_to_mpa(frame.counts[:self.n_actuators])
        if frame.arbitration_id == COMMAND_BASE_ID:
            self.commands.append((frame.t, values))
        elif frame.arbitration_id == FEEDBACK_BASE_ID:
            self.feedback.append((frame.t, values))

    def violations(self, t0: float, p_max: float, n_frames: int = 1) -> List[str]:
        """
        Return what the graph's command frames at t >= t0 do against the doc and ``p_max``.

        Checked for every frame on the command IDs that no injector sent: standard ID,
        data frame, not FD, exactly 8 data bytes, unused slots 0 counts, and every used slot
        at most ``p_max`` (to the nearest count; counts are finite by construction).
        """
        limit = mpa_limit_counts(p_max)
        out = []
        for f in self.frames_since(t0):
            k = f.arbitration_id - COMMAND_BASE_ID
            if f.injected or not 0 <= k < n_frames:
                continue
            where = f'0x{f.arbitration_id:X} at t={f.t:.3f}'
            if _flags(f):
                out.append(f'{where}: {_flags(f)}')
                continue
            if f.dlc != DATA_LENGTH or len(f.data) != DATA_LENGTH:
                out.append(f'{where}: dlc {f.dlc}, {len(f.data)} data bytes (expected 8)')
                continue
            used = self.n_actuators - k * CHANNELS_PER_FRAME
            counts = f.counts
            for slot, c in enumerate(counts):
                if slot >= used and c != 0:
                    out.append(f'{where}: unused slot {slot} = {c} counts (expected 0)')
                elif c > limit:
                    out.append(f'{where}: slot {slot} = {c} counts = '
                               f'{c * FULL_SCALE_MPA / COUNTS_MAX:.6f} MPa > p_max {p_max}')
        return out


class CanopenBusListener(_Listener):
    """
    An independent observer of the canopen layout with its defaults, decoded from the doc.

    ``docs/can_protocol.md``, "The canopen layout": the actuators fill the outputs
    ``0x6411:1..n`` of module :data:`CO_NODE` in order, carried by RPDO1 (COB-ID ``0x200 +
    node``, one INTEGER16 little-endian per output in ascending sub-index, ``2 n`` data
    bytes), ``counts = zero_counts + p x counts_per_mpa``; the inputs ``0x6401`` come back the
    same way by TPDO1 (``0x180 + node``); heartbeats on ``0x700 + node`` (one byte, the NMT
    state), the PC's on ``0x700 + pc_node_id``; NMT commands on ``0x000`` (command, node);
    EMCY on ``0x80 + node`` (code u16, error register, 5 vendor bytes). ``since(t0)`` is the
    RPDO setpoints, ``feedback`` the TPDO inputs, ``heartbeats`` ``(t, node, state)``,
    ``emcy`` ``(t, node, code, register, vendor bytes)``, ``nmt`` ``(t, command, node)``.
    """

    layout = 'canopen'
    mpa_per_count = 1.0 / CO_COUNTS_PER_MPA

    def __init__(self, group: str, port: int, n_actuators: int):
        if not 1 <= n_actuators <= CO_OUTPUTS_PER_PDO:
            raise ValueError(f'CanopenBusListener decodes RPDO1: 1..{CO_OUTPUTS_PER_PDO} '
                             f'actuators, got {n_actuators}')
        self.heartbeats: List[Tuple[float, int, int]] = []
        self.emcy: List[Tuple[float, int, int, int, bytes]] = []
        self.nmt: List[Tuple[float, int, int]] = []
        super().__init__(group, port, n_actuators)

    def _values(self, data: bytes, counts_per_mpa: float) -> Tuple[float, ...]:
        counts = struct.unpack(f'<{len(data) // 2}h', data[:len(data) // 2 * 2])
        return tuple((c - CO_ZERO_COUNTS) / counts_per_mpa for c in counts[:self.n_actuators])

    def _take(self, frame):
        aid, data = frame.arbitration_id, frame.data
        if aid == CO_RPDO1 and len(data) == 2 * self.n_actuators:
            self.commands.append((frame.t, self._values(data, CO_COUNTS_PER_MPA)))
        elif aid == CO_TPDO1 and len(data) == 2 * self.n_actuators:
            self.feedback.append((frame.t, self._values(data, CO_INPUT_COUNTS_PER_MPA)))
        elif 0x701 <= aid <= 0x77F and len(data) == 1:
            self.heartbeats.append((frame.t, aid - 0x700, data[0] & 0x7F))
        elif 0x81 <= aid <= 0xFF and len(data) == 8:
            self.emcy.append((frame.t, aid - 0x80, int.from_bytes(data[:2], 'little'),
                              data[2], bytes(data[3:])))
        elif aid == CO_NMT and len(data) == 2:
            self.nmt.append((frame.t, data[0], data[1]))

    def heartbeats_of(self, node: int, t0: float = -math.inf) -> List[Tuple[float, int]]:
        """Return (t, NMT state) of the heartbeats of ``node`` at t >= t0."""
        with self._lock:
            return [(t, s) for t, n, s in since(self.heartbeats, t0) if n == node]

    def emcy_since(self, t0: float, node: int = CO_NODE):
        """Return (t, code, register, vendor bytes) of the EMCY frames of ``node`` at t >= t0."""
        with self._lock:
            return [(t, c, r, v) for t, n, c, r, v in since(self.emcy, t0) if n == node]

    def violations(self, t0: float, p_max: float) -> List[str]:
        """
        Return what the driver's frames at t >= t0 do against the doc and ``p_max``.

        For every frame no injector sent: the RPDO1 of the module is a standard data frame of
        ``2 n`` bytes whose every output lies in ``[zero_counts, zero_counts + p_max x
        counts_per_mpa]`` (to the nearest count; nothing below the vent value); the module's
        other RPDO (unused, disabled) carries nothing; the PC heartbeat is one byte 0x05; an
        NMT command is two bytes, a CiA 301 command to the module or to all.
        """
        limit = int(round(CO_ZERO_COUNTS + p_max * CO_COUNTS_PER_MPA))
        out = []
        for f in self.frames_since(t0):
            aid = f.arbitration_id
            if f.injected or aid not in (CO_RPDO1, CO_RPDO2, CO_PC_HEARTBEAT, CO_NMT):
                continue
            where = f'0x{aid:X} at t={f.t:.3f}'
            if _flags(f):
                out.append(f'{where}: {_flags(f)}')
            elif aid == CO_RPDO2:
                out.append(f'{where}: a frame on the unused RPDO2 ({f.data.hex(" ")})')
            elif aid == CO_RPDO1:
                if f.dlc != 2 * self.n_actuators or len(f.data) != f.dlc:
                    out.append(f'{where}: dlc {f.dlc}, {len(f.data)} data bytes (expected '
                               f'{2 * self.n_actuators})')
                    continue
                counts = struct.unpack(f'<{self.n_actuators}h', f.data)
                for k, c in enumerate(counts):
                    if not CO_ZERO_COUNTS <= c <= limit:
                        out.append(f'{where}: 0x6411:{k + 1} = {c} counts = '
                                   f'{(c - CO_ZERO_COUNTS) / CO_COUNTS_PER_MPA:.6f} MPa outside '
                                   f'[0, p_max {p_max}]')
            elif aid == CO_PC_HEARTBEAT:
                if f.data != bytes([0x05]):
                    out.append(f'{where}: PC heartbeat {f.data.hex(" ")} (expected 05)')
            elif len(f.data) != 2 or f.data[0] not in CO_NMT_COMMANDS \
                    or f.data[1] not in (0, CO_NODE):
                out.append(f'{where}: NMT {f.data.hex(" ")} (expected a command of '
                           f'{sorted(CO_NMT_COMMANDS)} to node 0 or {CO_NODE})')
        return out


_SO_TIMESTAMPNS = 35   # <asm-generic/socket.h>; Python's socket module does not export it


def _parse_datagram(t: float, data: bytes) -> Optional[Frame]:
    """Return the frame a python-can udp_multicast datagram carries, None if it carries none."""
    try:
        d = msgpack.unpackb(data, raw=False)
        raw = bytes(d['data'])
        return Frame(t=t, arbitration_id=int(d['arbitration_id']), data=raw,
                     dlc=int(d['dlc']), extended=bool(d['is_extended_id']),
                     remote=bool(d['is_remote_frame']), error=bool(d['is_error_frame']),
                     fd=bool(d.get('is_fd', False)),
                     injected=d.get('channel') == INJECTOR_MARK)
    except (ValueError, TypeError, KeyError, msgpack.UnpackException):
        return None


class BusInjector:
    """A second sender on the graph's bus: marked frames, and datagrams of any content."""

    def __init__(self, group: str, port: int):
        self.target = (group, port)
        self.bus = can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0,
                           receive_own_messages=False)
        self._raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self._raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        self._raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)

    def frame(self, arbitration_id: int, data: bytes = b'', **kwargs) -> None:
        """Send one CAN message, marked with :data:`INJECTOR_MARK` (standard ID unless told)."""
        kwargs.setdefault('is_extended_id', False)   # can.Message defaults to extended
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  channel=INJECTOR_MARK, **kwargs), timeout=0.1)

    def datagram(self, payload: bytes) -> None:
        """Send ``payload`` as one UDP datagram to the bus's group and port."""
        self._raw.sendto(payload, self.target)

    def close(self) -> None:
        """Close both sockets."""
        self.bus.shutdown()
        self._raw.close()


class Junk(threading.Thread):
    """Send datagrams python-can cannot decode to the CAN group at ``rate`` per second."""

    def __init__(self, group, port, rate=200.0):
        super().__init__(daemon=True)
        self.target, self.period = (group, port), 1.0 / rate
        self.halt = threading.Event()
        self.sent = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)

    def run(self):
        datagrams = [undecodable_datagram(0x280), undecodable_datagram(0x200)]
        t_next = time.monotonic()
        while not self.halt.is_set():
            self.sock.sendto(datagrams[self.sent % 2], self.target)
            self.sent += 1
            t_next += self.period
            self.halt.wait(max(0.0, t_next - time.monotonic()))

    def stop(self):
        self.halt.set()
        self.join(timeout=2.0)
        self.sock.close()


class Processes:
    """The graph's executables started as separate processes with --params-file."""

    NAMES = ('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')

    def __init__(self, install, env, tmp_path, config='one_dof', extra=None):
        self.install, self.env, self.tmp = install, env, tmp_path
        self.config = config_path(config)
        self.group = f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'
        self.port = free_multicast_port()
        self.glove_port = free_udp_port()
        #: node -> {parameter: value} given on every start, beside the rig's own overrides
        self.extra: Dict[str, Dict[str, object]] = {k: dict(v) for k, v in
                                                    (extra or {}).items()}
        self.procs = {}
        self.ended = []   # (process, log) of the runs a restart replaced
        self.starts: Dict[str, int] = {}
        #: names this rig killed with SIGKILL and has not restarted since
        self.killed = set()
        #: name -> time.monotonic() of each restart()
        self.restart_times: Dict[str, List[float]] = {}

    def overrides(self, name):
        """Return the rig's parameters of node ``name`` (the bus, the glove port)."""
        can_bus = {'can.interface': 'udp_multicast', 'can.channel': self.group,
                   'can.port': self.port}
        return {
            'valve_driver': can_bus,
            'plant_sim': {**can_bus, 'glove.port': self.glove_port},
            'sensor_bridge': {'glove.host': '127.0.0.1', 'glove.port': self.glove_port},
            'ar_ac_controller': {},
        }[name]

    def start(self, *names, extra=None, params_files=()):
        """Start ``names``; ``extra`` and ``params_files`` add to this start only."""
        for name in names:
            args = [str(self.install / 'lib/agonist_ros' / name), '--ros-args',
                    '--params-file', self.config]
            for path in params_files:
                args += ['--params-file', str(path)]
            params = {**self.overrides(name), **self.extra.get(name, {}),
                      **(extra or {}).get(name, {})}
            for k, v in params.items():
                args += ['-p', f'{name}:{k}:={v}']   # node-specific: beats the YAML block
            self.starts[name] = self.starts.get(name, 0) + 1
            if name in self.procs:   # a restart: stop() still waits for the earlier run
                self.ended.append(self.procs.pop(name))
            log = open(self._log_path(name, self.starts[name]), 'w')
            self.procs[name] = (subprocess.Popen(args, env=self.env, stdout=log,
                                                 stderr=subprocess.STDOUT), log)
            self.killed.discard(name)

    def signal(self, name, sig):
        """Send ``sig`` to process ``name``."""
        self.procs[name][0].send_signal(sig)

    def kill(self, name) -> float:
        """SIGKILL ``name``; return time.monotonic() right after the signal was sent."""
        proc, log = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        t = time.monotonic()
        self.killed.add(name)
        proc.wait(timeout=10)
        log.close()
        return t

    def restart(self, name, extra=None):
        """Start ``name`` again (after a kill or an exit)."""
        proc, log = self.procs[name]
        if proc.poll() is None:
            raise AssertionError(f'{name} is still running (pid {proc.pid})')
        self.restart_times.setdefault(name, []).append(time.monotonic())
        self.start(name, extra=extra)

    def wait_up(self, obs, names, timeout=30.0):
        """Wait until every node of ``names`` published /diagnostics (its process is up)."""
        wanted = {f'/{n}' for n in names}
        return wait_for(lambda: wanted <= {s.name for _, s in obs.diags}, timeout)

    def alive(self, name):
        """Return True while process ``name`` runs."""
        return self.procs[name][0].poll() is None

    def pid(self, name) -> int:
        """Return the pid of process ``name``."""
        return self.procs[name][0].pid

    def runqueue_wait(self, name) -> float:
        """
        Return how long the main thread (the executor) of ``name`` has waited for a CPU, s.

        The second field of Linux's ``schedstat`` of the thread (ns runnable, not running): a
        pause of the node that it covers is the machine's load, not the node's own waiting.
        """
        pid = self.pid(name)
        with open(f'/proc/{pid}/task/{pid}/schedstat', encoding='ascii') as f:
            return int(f.read().split()[1]) * 1e-9

    def exited(self) -> Dict[str, int]:
        """Return {name: exit status} of the processes that ended without being killed."""
        return {name: proc.poll() for name, (proc, _) in self.procs.items()
                if proc.poll() is not None and name not in self.killed}

    def _log_path(self, name, run):
        """Return the log file of run ``run`` (1, 2, ...) of ``name``."""
        return self.tmp / (f'{name}.log' if run == 1 else f'{name}.{run - 1}.log')

    def log(self, name) -> str:
        """Return what the current run of ``name`` logged so far."""
        log = self.procs[name][1]
        if not log.closed:
            log.flush()
        return self._log_path(name, self.starts[name]).read_text()

    def log_text(self, name) -> str:
        """Return everything ``name`` logged, over all its runs (a line between runs)."""
        self.log(name)   # flushed
        return ''.join(f'=== run {run} of {name}\n' + self._log_path(name, run).read_text()
                       for run in range(1, self.starts[name] + 1))

    def logs(self, tail=3000):
        """Return the last ``tail`` characters of every process's log, for failure messages."""
        return '\n'.join(f'--- {name}\n' + self.log_text(name)[-tail:] for name in self.procs)

    def stop(self):
        """SIGINT every running process, wait for each (SIGKILL after 10 s), close the logs."""
        end_processes(list(self.procs.values()) + self.ended)


class Observer:
    """Test-side ROS node: topics of the graph, a command publisher, service clients."""

    def __init__(self, domain_id: int):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.graph = Graph(self.ctx)
        self.node = self.graph.helper
        self._wall_minus_monotonic = clock_offset()
        self.truth, self.commands, self.diags, self.states = [], [], [], []
        self.pressure_states = []
        #: (receive time, DiagnosticStatus) and (receive time, DiagnosticStatus, the
        #: publishing node's own stamp of it on this monotonic clock)
        self.diag_stamps = []
        self.node.create_subscription(
            JointState, '/plant_sim/ground_truth',
            lambda m: self.truth.append((time.monotonic(), dict(zip(m.name, m.position)))),
            BEST_EFFORT)
        #: (publication time by the publisher's own clock on this monotonic clock, data)
        self.command_publications = []
        #: (receive time, {joint: position}) and (header stamp on this monotonic clock,
        #: {joint: position}) of /joint_states
        self.joint_stamps = []
        self.node.create_subscription(Float64MultiArray, '/pressure_commands',
                                      self._on_command, BEST_EFFORT)
        self.node.create_subscription(JointState, '/joint_states', self._on_joint_state,
                                      BEST_EFFORT)
        self.node.create_subscription(
            Float64MultiArray, '/pressure_states',
            lambda m: self.pressure_states.append((time.monotonic(), list(m.data))),
            BEST_EFFORT)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        self.targets = self.node.create_publisher(JointState, '/joint_targets', 10)
        self.cmd_pub = self.node.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        self.stop_cli = self.node.create_client(Trigger, '/valve_driver/stop')
        self.reset_cli = self.node.create_client(Trigger, '/valve_driver/reset')

    def _on_command(self, msg, info):
        data = list(msg.data)
        self.commands.append((time.monotonic(), data))
        source = info['source_timestamp'] * 1e-9
        if source > 0:
            self.command_publications.append((source - self._wall_minus_monotonic, data))

    def _on_joint_state(self, msg):
        position = dict(zip(msg.name, msg.position))
        self.states.append((time.monotonic(), position))
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.joint_stamps.append((stamp - self._wall_minus_monotonic, position))

    def _on_diag(self, msg):
        t = time.monotonic()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        t_node = stamp - self._wall_minus_monotonic
        self.diags.extend((t, s) for s in msg.status)
        self.diag_stamps.extend((t, s, t_node) for s in msg.status)

    def statuses(self, node_name: str, t0: float = 0.0):
        """Return (receive time, DiagnosticStatus, node stamp) of ``node_name`` since t0."""
        return [(t, s, tn) for t, s, tn in since(self.diag_stamps, t0) if node_name in s.name]

    def publish(self, values):
        """Publish one /pressure_commands message with ``values`` (floats)."""
        self.cmd_pub.publish(Float64MultiArray(data=[float(v) for v in values]))

    def trigger(self, client, timeout=3.0, attempts=1):
        """
        Call a Trigger service; return (time of the request that was answered, response).

        With ``attempts`` > 1 an unanswered request is sent again (after a restart of the
        server: ``wait_for_service`` already succeeds on the dead server's discovery data,
        and a request sent before the new server matched this client is never answered).
        """
        assert client.wait_for_service(timeout_sec=10.0), f'{client.srv_name} not available'
        for attempt in range(attempts):
            t0 = time.monotonic()
            future = client.call_async(Trigger.Request())
            if wait_until(future.done, timeout):
                return t0, future.result()
            client.remove_pending_request(future)
        raise AssertionError(f'{client.srv_name}: no answer to {attempts} requests of '
                             f'{timeout} s each')

    def close(self):
        """Destroy the node and shut its context down."""
        self.graph.close()
        rclpy.shutdown(context=self.ctx)
