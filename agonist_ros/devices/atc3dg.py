"""
Ascension / NDI 3D Guidance trackers (trakSTAR, driveBAY) through the vendor's ATC3DG C API.

``ctypes`` bindings of the functions this package uses, the record check and a
:class:`~agonist_ros.devices.sensor_backend.SensorBackend` that reads every sensor in its own
thread (no rclpy). The same code loads the vendor's library (``libATC3DG.so`` /
``ATC3DG64.DLL``) and the project's compiled stand-in (``agonist_ros/sim/atc3dg_standin.c``).

Where the ABI comes from
------------------------
Every constant, struct and prototype below is transcribed from the vendor header
``ATC3DG.h`` ("Revision for ATC3DGm 33.0.14.8", 02/10/2010, Ascension Technology Corp.), as
published in public repositories that ship it (e.g. Fontys-engineering/smart-scan on GitHub).
The calls follow the header's remarks and the use in NDI's own VTK tracker class
(``vtkAscension3DGTracker.cxx``, A. Wiles, NDI, in the PLUS toolkit): ``SELECT_TRANSMITTER``
takes a ``short`` (-1 turns the transmitter off), ``MEASUREMENT_RATE`` a ``double``,
``METRIC`` a ``BOOL``; ``GetAsynchronousRecord(ALL_SENSORS, buf, numberSensors *
sizeof(record))`` returns every sensor's record at once.

* ``ULONG`` is ``unsigned long`` in the header, so ``serialNumber`` and ``DEVICE_STATUS`` are
  ``ctypes.c_ulong``: 4 bytes on Windows, 8 on 64-bit Linux. Whether the vendor's Linux build
  uses this typedef unchanged could not be checked (no Linux edition of the header was found);
  the stand-in is compiled from the same declarations, and ``test/test_atc3dg.py`` compares
  every size and offset with the C compiler's.
* C enums (``SYSTEM_PARAMETER_TYPE``, ``DATA_FORMAT_TYPE``, ``DEVICE_TYPES``, ...) are ``int``
  with gcc and MSVC: ``ctypes.c_int``.
* The header declares no calling convention (``__declspec(dllimport)`` only): cdecl,
  ``ctypes.CDLL`` on every platform.

Quaternion convention
---------------------
The record's ``q[4]`` is ``(q0, q1, q2, q3)``, scalar first. What rotation it describes is not
stated in the header. NDI's vtkAscension3DGTracker negates its vector part before building
the sensor-to-tracker matrix ("the quaternion returned is the [conjugate] of the orientation
returned via euler angles"): the record's quaternion turns transmitter-frame vectors into the
sensor frame (**frame to sensor**, as the Flock of Birds' rotation matrix output does), and the
sensor's orientation in the transmitter's frame is its conjugate. That is the default
(``frame_to_sensor``); ``sensor_to_frame`` takes the record as the orientation itself. The
README's check (turn the whole rig without bending the joint: the angle must not change)
tells the two apart on the hardware.

Not covered by a source found: the measurement-rate range of a given unit (the header says
"hardware dependent"; the library refuses a rate outside it with its own error text) and the
scale of the ``quality`` number (0 = no distortion detected; NDI's class shifts it right by
8 bits "due to legacy issues"). ``max_quality`` compares the raw 16-bit value.
"""

import ctypes
from dataclasses import dataclass
import math
import os
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.core.hinge import HingeCalibration, HingeMap, JointSensors
from agonist_ros.devices.checks import require_int, require_positive
from agonist_ros.devices.sensor_backend import BackendStats, OnSample, ThreadedBackend

# -- ATC3DG.h: enumerated constants -------------------------------------------------------
#: enum BIRD_ERROR_CODES (the "Code" field, bits 0-15, of every return value); the codes this
#: package names in messages
BIRD_ERROR_SUCCESS = 0
BIRD_ERROR_NAMES = {
    0: 'SUCCESS', 1: 'PCB_HARDWARE_FAILURE', 6: 'ILLEGAL_COMMAND_PARAMETER',
    7: 'PARAMETER_OUT_OF_RANGE', 9: 'COMMAND_TIME_OUT', 10: 'INCORRECT_PARAMETER_SIZE',
    12: 'OPENING_DRIVER', 14: 'NO_DEVICES_FOUND', 16: 'INVALID_DEVICE_ID',
    24: 'COMMAND_NOT_IMPLEMENTED', 27: 'NO_TRANSMITTER_RUNNING', 28: 'INCORRECT_RECORD_SIZE',
    32: 'SENSOR_DISCONNECTED', 47: 'SYSTEM_UNINITIALIZED', 51: 'NO_TRANSMITTER_ATTACHED',
    52: 'NO_SENSOR_ATTACHED', 54: 'SENSOR_SATURATED', 65: 'LOST_CONNECTION',
    66: 'INVALID_CONFIGURATION'}
#: error message flags (ATC3DG.h "error message defines")
ERROR_FLAG = 0x80000000
WARNING_FLAG = 0x40000000
XMTR_ERROR_SOURCE = 0x20000000
RCVR_ERROR_SOURCE = 0x10000000
BIRD_ERROR_SOURCE = 0x08000000

#: DEVICE_STATUS bits (ATC3DG.h "DEVICE STATUS ERROR BIT DEFINITIONS"); VALID_STATUS = 0
VALID_STATUS = 0x0000
STATUS_BITS = {
    0x0001: 'global_error', 0x0002: 'not_attached', 0x0004: 'saturated',
    0x0008: 'bad_eeprom', 0x0010: 'hardware', 0x0020: 'non_existent',
    0x0040: 'uninitialized', 0x0080: 'no_transmitter_running', 0x0100: 'bad_12v',
    0x0200: 'cpu_timeout', 0x0400: 'invalid_device', 0x0800: 'no_transmitter_attached',
    0x1000: 'out_of_motion_box', 0x2000: 'algorithm_initializing'}
NOT_ATTACHED = 0x0002
SATURATED = 0x0004
OUT_OF_MOTIONBOX = 0x1000

#: enum MESSAGE_TYPE
SIMPLE_MESSAGE, VERBOSE_MESSAGE = 0, 1
#: enum SYSTEM_PARAMETER_TYPE (first entries)
SELECT_TRANSMITTER, POWER_LINE_FREQUENCY, AGC_MODE, MEASUREMENT_RATE, MAXIMUM_RANGE, METRIC = \
    range(6)
#: enum SENSOR_PARAMETER_TYPE (first entries)
DATA_FORMAT, ANGLE_ALIGN, HEMISPHERE = range(3)
#: enum DATA_FORMAT_TYPE: NO_FORMAT_SELECTED = 0, 7 SHORT, 7 DOUBLE, 7 *_TIME_STAMP, then the
#: 7 *_TIME_Q formats, of which DOUBLE_POSITION_QUATERNION_TIME_Q is the last (0 + 7*4 = 28)
DOUBLE_POSITION_QUATERNION_TIME_Q = 28
#: Async and Sync sensor id parameter
ALL_SENSORS = 0xFFFF
#: enum DEVICE_TYPES, for diagnostics
DEVICE_TYPES = ('STANDARD_SENSOR', 'TYPE_800_SENSOR', 'STANDARD_TRANSMITTER',
                'MINIBIRD_TRANSMITTER', 'SMALL_TRANSMITTER', 'TYPE_500_SENSOR',
                'TYPE_180_SENSOR', 'TYPE_130_SENSOR', 'TYPE_TEM_SENSOR', 'UNKNOWN_SENSOR',
                'UNKNOWN_TRANSMITTER', 'TYPE_800_BB_SENSOR', 'TYPE_800_BB_STD_TRANSMITTER',
                'TYPE_800_BB_SMALL_TRANSMITTER', 'TYPE_090_BB_SENSOR')
QUATERNION_CONVENTIONS = ('frame_to_sensor', 'sensor_to_frame')
READ_MODES = ('asynchronous', 'synchronous')


# -- ATC3DG.h: structures -----------------------------------------------------------------
class SystemConfiguration(ctypes.Structure):
    """``SYSTEM_CONFIGURATION`` (ATC3DG.h ``tagSYSTEM_CONFIGURATION``): 48 bytes."""

    _fields_ = [('measurementRate', ctypes.c_double),
                ('powerLineFrequency', ctypes.c_double),
                ('maximumRange', ctypes.c_double),
                ('agcMode', ctypes.c_int),             # enum AGC_MODE_TYPE
                ('numberBoards', ctypes.c_int),
                ('numberSensors', ctypes.c_int),
                ('numberTransmitters', ctypes.c_int),
                ('transmitterIDRunning', ctypes.c_int),
                ('metric', ctypes.c_int)]              # BOOL


class SensorConfiguration(ctypes.Structure):
    """``SENSOR_CONFIGURATION`` (ATC3DG.h ``tagSENSOR_CONFIGURATION``); ULONG = c_ulong."""

    _fields_ = [('serialNumber', ctypes.c_ulong),     # ULONG
                ('boardNumber', ctypes.c_ushort),
                ('channelNumber', ctypes.c_ushort),
                ('type', ctypes.c_int),                # enum DEVICE_TYPES
                ('attached', ctypes.c_int)]            # BOOL


class TransmitterConfiguration(ctypes.Structure):
    """``TRANSMITTER_CONFIGURATION`` (ATC3DG.h): the same fields as a sensor's."""

    _fields_ = list(SensorConfiguration._fields_)


class Record(ctypes.Structure):
    """
    ``DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD`` (ATC3DG.h ``tagDOUBLE_POSITION_...``).

    x, y, z (double; mm with ``METRIC`` on, else inches), q[4] (double, q0 scalar), time
    (double, s), quality (USHORT): 66 bytes of data, 72 with the padding to a multiple of the
    double's alignment (the compiler's default packing; the header sets no ``#pragma pack``).
    """

    _fields_ = [('x', ctypes.c_double), ('y', ctypes.c_double), ('z', ctypes.c_double),
                ('q', ctypes.c_double * 4),
                ('time', ctypes.c_double),
                ('quality', ctypes.c_ushort)]


# -- the library --------------------------------------------------------------------------
#: name -> (restype, argtypes), from the prototypes in ATC3DG.h
PROTOTYPES = {
    'InitializeBIRDSystem': (ctypes.c_int, []),
    'GetBIRDSystemConfiguration': (ctypes.c_int, [ctypes.POINTER(SystemConfiguration)]),
    'GetSensorConfiguration': (ctypes.c_int, [ctypes.c_ushort,
                                              ctypes.POINTER(SensorConfiguration)]),
    'GetTransmitterConfiguration': (ctypes.c_int, [ctypes.c_ushort,
                                                   ctypes.POINTER(TransmitterConfiguration)]),
    'SetSystemParameter': (ctypes.c_int, [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]),
    'GetSystemParameter': (ctypes.c_int, [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]),
    'SetSensorParameter': (ctypes.c_int, [ctypes.c_ushort, ctypes.c_int, ctypes.c_void_p,
                                          ctypes.c_int]),
    'GetAsynchronousRecord': (ctypes.c_int, [ctypes.c_ushort, ctypes.c_void_p, ctypes.c_int]),
    'GetSynchronousRecord': (ctypes.c_int, [ctypes.c_ushort, ctypes.c_void_p, ctypes.c_int]),
    'GetSensorStatus': (ctypes.c_ulong, [ctypes.c_ushort]),           # DEVICE_STATUS
    'GetErrorText': (ctypes.c_int, [ctypes.c_int, ctypes.c_char_p, ctypes.c_int,
                                    ctypes.c_int]),
    'CloseBIRDSystem': (ctypes.c_int, []),
}


def describe_error(code: int) -> str:
    """Name the fields of an ATC3DG return value (flags, device address, error code)."""
    code &= 0xFFFFFFFF
    number = code & 0xFFFF
    flags = [name for bit, name in ((ERROR_FLAG, 'error'), (WARNING_FLAG, 'warning'),
                                    (XMTR_ERROR_SOURCE, 'transmitter'),
                                    (RCVR_ERROR_SOURCE, 'sensor'),
                                    (BIRD_ERROR_SOURCE, 'board')) if code & bit]
    name = BIRD_ERROR_NAMES.get(number, f'code {number}')
    where = f' at address {(code >> 16) & 0xF}' if code & (XMTR_ERROR_SOURCE | RCVR_ERROR_SOURCE) \
        else ''
    return f'0x{code:08x} (BIRD_ERROR_{name}' + (f', {"/".join(flags)}' if flags else '') + \
        f'{where})'


def status_names(status: int) -> List[str]:
    """Return the names of the set DEVICE_STATUS bits (``unknown_0x...`` for others)."""
    names = [name for bit, name in STATUS_BITS.items() if status & bit]
    unknown = status & ~sum(STATUS_BITS)
    if unknown:
        names.append(f'unknown_0x{unknown:x}')
    return names


class TrackerError(OSError):
    """An ATC3DG call returned an error; the message has the function, code and its text."""

    def __init__(self, message: str, code: int = 0) -> None:
        super().__init__(message)
        self.code = code


class Atc3dgLibrary:
    """
    The ATC3DG library loaded by path, with typed prototypes; failures raise with reasons.

    ``path``: the vendor's ``libATC3DG.so`` / ``ATC3DG64.DLL`` or the compiled stand-in.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self._lib = ctypes.CDLL(path)
        except OSError as exc:
            raise OSError(f'cannot load the ATC3DG library {path!r} (tracker.library): '
                          f'{exc}') from None
        for name, (restype, argtypes) in PROTOTYPES.items():
            try:
                fn = getattr(self._lib, name)
            except AttributeError:
                raise TrackerError(f'{path} has no function {name}: not an ATC3DG '
                                   'library') from None
            fn.restype, fn.argtypes = restype, argtypes
            setattr(self, name, fn)

    def error_text(self, code: int) -> str:
        """Return ``GetErrorText(code, SIMPLE_MESSAGE)`` with the decoded code."""
        buf = ctypes.create_string_buffer(512)
        try:
            self.GetErrorText(ctypes.c_int(code if code < 2 ** 31 else code - 2 ** 32).value,
                              buf, len(buf), SIMPLE_MESSAGE)
            text = buf.value.decode('ascii', 'replace').strip()
        except (OSError, ValueError) as exc:     # a library that cannot describe its error
            text = f'GetErrorText failed: {exc}'
        return f'{text or "no text"} [{describe_error(code)}]'

    def check(self, function: str, code: int) -> None:
        """Raise :class:`TrackerError` naming ``function`` when ``code`` is not success."""
        if code != BIRD_ERROR_SUCCESS:
            raise TrackerError(f'{function} returned {self.error_text(code)}',
                               code & 0xFFFFFFFF)


# -- records ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorRecord:
    """One sensor's record as read: position (x, y, z), quaternion (q0..q3), time, quality."""

    position: Tuple[float, float, float]
    quaternion: Tuple[float, float, float, float]
    time: float
    quality: int

    @classmethod
    def from_struct(cls, r: Record) -> 'SensorRecord':
        """Copy the fields of a :class:`Record`."""
        return cls((r.x, r.y, r.z), (r.q[0], r.q[1], r.q[2], r.q[3]), r.time, r.quality)

    def orientation(self, convention: str = 'frame_to_sensor') -> Tuple[float, ...]:
        """Return the sensor's orientation in the transmitter's frame (sensor -> frame)."""
        w, x, y, z = self.quaternion
        return (w, -x, -y, -z) if convention == 'frame_to_sensor' else (w, x, y, z)


@dataclass(frozen=True)
class TrackerSample:
    """The records of the used sensors from one read; ``device_time`` is the newest record's."""

    device_time: float
    records: Mapping[int, SensorRecord]

    def orientations(self, convention: str = 'frame_to_sensor') -> Dict[int, Tuple[float, ...]]:
        """Return every sensor's orientation (see :meth:`SensorRecord.orientation`)."""
        return {i: r.orientation(convention) for i, r in self.records.items()}


@dataclass(frozen=True)
class RecordVerdict:
    """The outcome of :meth:`RecordFilter.check`."""

    #: the records hold a measurement not seen before
    new: bool
    accepted: bool
    #: the refusal's kinds (empty: accepted, or an old measurement within ``frozen_after``)
    kinds: Tuple[str, ...] = ()
    reason: str = ''


#: s within which the same record on a later read is an early poll, not a frozen device
#: (``frozen_after`` defaults to this many measurement periods)
FROZEN_PERIODS = 3.0
#: |q| may differ from 1 by this much
QUATERNION_NORM_TOLERANCE = 1e-3


class RecordFilter:
    """
    Decide which reads are new, usable measurements; count the refusals by kind.

    A read is new when the record time of any checked sensor changed. A new read is refused
    when a sensor's DEVICE_STATUS has a bit set (one kind per bit: ``not_attached``,
    ``saturated``, ``out_of_motion_box``, ...), a field is not finite (``non_finite``), its
    quaternion is not a unit one (``bad_quaternion``) or its quality number exceeds
    ``max_quality`` (``quality``). Reads that repeat the last measurement are not refused while
    younger than ``frozen_after`` s; after that the records are frozen: counted once per
    episode (``frozen``) and refused until a new measurement comes. Every method takes the
    time ``now``; nothing here reads a clock.
    """

    def __init__(self, sensors: Sequence[int], max_quality: int = 0xFFFF,
                 frozen_after: float = 0.05) -> None:
        if not sensors:
            raise ValueError('at least one sensor must be checked')
        self.sensors = tuple(sensors)
        self.max_quality = require_int('max_quality', max_quality, 0, 0xFFFF)
        self.frozen_after = require_positive('frozen_after', frozen_after)
        self.refused: Dict[str, int] = {}
        self.accepted = 0
        self.new = 0
        self.repeats = 0
        self._times: Dict[int, float] = {}
        self._t_new: Optional[float] = None
        self._frozen = False

    def check(self, now: float, records: Mapping[int, SensorRecord],
              statuses: Mapping[int, int]) -> RecordVerdict:
        """Classify one read (``records`` and ``statuses`` of at least :attr:`sensors`)."""
        times = {i: records[i].time for i in self.sensors}
        if self._t_new is not None and all(
                times[i] == self._times.get(i) for i in self.sensors):
            age = now - self._t_new
            if age <= self.frozen_after:
                self.repeats += 1
                return RecordVerdict(False, False)
            reason = (f'records frozen: record time {max(times.values())!r} unchanged for '
                      f'{age:.3f} s > {self.frozen_after:.3f} s')
            if not self._frozen:
                self._frozen = True
                self._count(('frozen',))
            return RecordVerdict(False, False, ('frozen',), reason)
        self._times, self._t_new, self._frozen = times, now, False
        self.new += 1
        kinds: List[str] = []
        reasons: List[str] = []
        for i in self.sensors:
            r, status = records[i], int(statuses[i])
            if status != VALID_STATUS:
                names = status_names(status)
                kinds += names
                reasons.append(f'sensor {i}: status 0x{status:04x} ({", ".join(names)})')
                continue
            values = r.position + r.quaternion + (r.time,)
            if not all(math.isfinite(v) for v in values):
                kinds.append('non_finite')
                reasons.append(f'sensor {i}: non-finite record {list(values)}')
                continue
            norm = math.sqrt(sum(v * v for v in r.quaternion))
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                kinds.append('bad_quaternion')
                reasons.append(f'sensor {i}: quaternion {list(r.quaternion)} has norm '
                               f'{norm:.6g}, not 1 (within {QUATERNION_NORM_TOLERANCE})')
                continue
            if r.quality > self.max_quality:
                kinds.append('quality')
                reasons.append(f'sensor {i}: quality {r.quality} > max_quality '
                               f'{self.max_quality}')
        if kinds:
            unique = tuple(dict.fromkeys(kinds))
            self._count(unique)
            return RecordVerdict(True, False, unique, '; '.join(reasons))
        self.accepted += 1
        return RecordVerdict(True, True)

    def _count(self, kinds: Sequence[str]) -> None:
        for k in kinds:
            self.refused[k] = self.refused.get(k, 0) + 1


# -- the backend --------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorInfo:
    """What the tracker reported about one sensor port at start."""

    sensor_id: int
    serial: int
    kind: str
    attached: bool


class Atc3dgTracker(ThreadedBackend):
    """
    Every used sensor of a 3D Guidance tracker, read in a thread at the measurement rate.

    The constructor loads the library and opens the system (``InitializeBIRDSystem``, sensor
    and transmitter configuration, ``METRIC``, ``MEASUREMENT_RATE``, ``DATA_FORMAT`` =
    ``DOUBLE_POSITION_QUATERNION_TIME_Q`` on every attached sensor, ``SELECT_TRANSMITTER``),
    so a missing library, device or sensor raises (``OSError`` / :class:`TrackerError`, or
    ``ValueError`` for bad arguments) at configure time with the library's error text.

    :meth:`start` reads in a daemon thread: ``asynchronous`` polls
    ``GetAsynchronousRecord(ALL_SENSORS)`` twice per measurement period (the record of the
    last measurement cycle; a new one is recognised by its time), ``synchronous`` blocks in
    ``GetSynchronousRecord(ALL_SENSORS)`` for each new cycle (NDI's VTK class reports that it
    does not work with ALL_SENSORS on their units: the default is asynchronous). Each read's
    ``GetSensorStatus`` of the used sensors and the records go through a
    :class:`RecordFilter`; accepted reads go to ``on_sample(TrackerSample, receive_time)``.
    A non-zero return of a read is counted (``error_return``) with ``GetErrorText``'s text,
    and reading goes on after a pause of one period.

    :meth:`stop` joins the thread, turns the transmitter off (``SELECT_TRANSMITTER`` -1) and
    calls ``CloseBIRDSystem``; :meth:`start` after it opens the system again.
    """

    def __init__(self, library: str, sensors: Sequence[int], *,
                 measurement_rate: float = 80.0, transmitter: int = -1,
                 max_quality: int = 0xFFFF, read: str = 'asynchronous', metric: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 on_sample: Optional[OnSample] = None) -> None:
        if read not in READ_MODES:
            raise ValueError(f'tracker.read {read!r} is not one of {READ_MODES}')
        self.measurement_rate = require_positive('measurement_rate', measurement_rate, 'Hz')
        used = sorted({int(s) for s in sensors})
        if not used:
            raise ValueError('no sensor to read')
        self.sensors = tuple(used)
        self.read_mode = read
        self._requested_transmitter = int(transmitter)
        self._metric = bool(metric)
        self._period = 1.0 / self.measurement_rate
        self._filter = RecordFilter(self.sensors, max_quality,
                                    frozen_after=FROZEN_PERIODS * self._period)
        super().__init__(on_sample, clock=clock, thread_name='atc3dg-rx')
        self._reads = 0
        self._error_returns = 0
        self._last_status: Dict[int, int] = {}
        self._last_quality: Dict[int, int] = {}
        self._problem = ''
        self._open = False
        self.api = Atc3dgLibrary(os.fspath(library))
        self.info: Dict[int, SensorInfo] = {}
        self.transmitter = -1
        self.system = SystemConfiguration()
        self._open_system()

    # -- open / close (executor thread, reader stopped) -------------------------------------
    def _call(self, name: str, *args) -> None:
        self.api.check(name, getattr(self.api, name)(*args))

    def _open_system(self) -> None:
        api = self.api
        try:
            self._call('InitializeBIRDSystem')
            self._open = True
            self._call('GetBIRDSystemConfiguration', ctypes.byref(self.system))
            n = self.system.numberSensors
            info = {}
            for i in range(n):
                cfg = SensorConfiguration()
                self._call('GetSensorConfiguration', i, ctypes.byref(cfg))
                kind = DEVICE_TYPES[cfg.type] if 0 <= cfg.type < len(DEVICE_TYPES) \
                    else f'type {cfg.type}'
                info[i] = SensorInfo(i, int(cfg.serialNumber), kind, bool(cfg.attached))
            self.info = info
            attached = [i for i, s in info.items() if s.attached]
            for i in self.sensors:
                if i >= n:
                    raise ValueError(f'sensor {i} does not exist: the tracker has {n} sensor '
                                     f'ports (0 ... {n - 1})')
                if not info[i].attached:
                    raise ValueError(f'sensor {i} is not attached (attached: {attached})')
            self.transmitter = self._pick_transmitter()
            metric = ctypes.c_int(1 if self._metric else 0)
            self._call('SetSystemParameter', METRIC, ctypes.byref(metric),
                       ctypes.sizeof(metric))
            rate = ctypes.c_double(self.measurement_rate)
            self._call('SetSystemParameter', MEASUREMENT_RATE, ctypes.byref(rate),
                       ctypes.sizeof(rate))
            fmt = ctypes.c_int(DOUBLE_POSITION_QUATERNION_TIME_Q)
            for i in attached:
                self._call('SetSensorParameter', i, DATA_FORMAT, ctypes.byref(fmt),
                           ctypes.sizeof(fmt))
            tx = ctypes.c_short(self.transmitter)
            self._call('SetSystemParameter', SELECT_TRANSMITTER, ctypes.byref(tx),
                       ctypes.sizeof(tx))
            self._call('GetBIRDSystemConfiguration', ctypes.byref(self.system))
        except BaseException:
            self._close_system()
            raise
        self._buffer = (Record * max(1, self.system.numberSensors))()
        self._read = api.GetSynchronousRecord if self.read_mode == 'synchronous' \
            else api.GetAsynchronousRecord

    def _pick_transmitter(self) -> int:
        attached = []
        for t in range(self.system.numberTransmitters):
            cfg = TransmitterConfiguration()
            self._call('GetTransmitterConfiguration', t, ctypes.byref(cfg))
            if cfg.attached:
                attached.append(t)
        wanted = self._requested_transmitter
        if wanted < 0:
            if not attached:
                raise ValueError(f'no transmitter is attached (the tracker has '
                                 f'{self.system.numberTransmitters} transmitter ports)')
            return attached[0]
        if wanted not in attached:
            raise ValueError(f'transmitter {wanted} (tracker.transmitter) is not attached '
                             f'(attached: {attached})')
        return wanted

    def _close_system(self) -> None:
        if not self._open:
            return
        self._open = False
        off = ctypes.c_short(-1)
        for name, args in (('SetSystemParameter', (SELECT_TRANSMITTER, ctypes.byref(off),
                                                   ctypes.sizeof(off))),
                           ('CloseBIRDSystem', ())):
            try:
                self._call(name, *args)
            except TrackerError as exc:   # keep closing; say what failed
                with self._lock:
                    self._last_error = str(exc)

    @property
    def hardware_id(self) -> str:
        """Library file, transmitter and used sensors with their serial numbers."""
        sensors = ','.join(f'{i}#{self.info[i].serial}' for i in self.sensors if i in self.info)
        return f'{os.path.basename(self.api.path)} tx{self.transmitter} sensors {sensors}'

    # -- SensorBackend ----------------------------------------------------------------------
    def _prepare(self) -> None:
        # start() after stop() opens the system again
        if not self._open:
            self._open_system()

    def _stopped(self) -> None:
        # the reader has ended: transmitter off, system closed
        self._close_system()

    def stats(self) -> BackendStats:
        """Return the counters: ``received`` new measurements, refusals by kind (malformed)."""
        f = self._filter
        with self._lock:
            by_kind = dict(f.refused)
            if self._error_returns:
                by_kind['error_return'] = self._error_returns
            return self._stats(received=f.new, accepted=f.accepted,
                               malformed=sum(by_kind.values()), malformed_by_kind=by_kind)

    def problem(self) -> str:
        """Return why the last read was refused ('' while reads are accepted)."""
        with self._lock:
            return self._problem

    def diagnostics(self) -> List[Tuple[str, Any]]:
        """Return the per-sensor state for /diagnostics: the reader's last values, no call."""
        with self._lock:
            status, quality = dict(self._last_status), dict(self._last_quality)
            reads, repeats = self._reads, self._filter.repeats
        pairs: List[Tuple[str, Any]] = [
            ('measurement_rate_hz', self.system.measurementRate),
            ('transmitter', self.transmitter), ('read', self.read_mode), ('reads', reads),
            ('repeated_reads', repeats)]
        for i in self.sensors:
            s = status.get(i)
            names = 'unknown' if s is None else (', '.join(status_names(s)) or 'ok')
            info = self.info.get(i)
            pairs += [(f'sensor.{i}.serial', info.serial if info else ''),
                      (f'sensor.{i}.status', names),
                      (f'sensor.{i}.quality', quality.get(i, ''))]
        return pairs

    # -- the reader thread ------------------------------------------------------------------
    def _run(self) -> None:
        poll = self._period / 2.0 if self.read_mode == 'asynchronous' else 0.0
        buf, size = self._buffer, ctypes.sizeof(self._buffer)
        status_fn = self.api.GetSensorStatus
        next_read = self._clock()
        while not self._stop_event.is_set():
            code = self._read(ALL_SENSORS, ctypes.byref(buf), size)
            now = self._clock()
            if code != BIRD_ERROR_SUCCESS:
                text = f'{self._read.__name__} returned {self.api.error_text(code)}'
                with self._lock:
                    self._reads += 1
                    self._error_returns += 1
                    self._last_error = self._problem = text
                self._stop_event.wait(max(self._period, 0.01))
                next_read = self._clock()
                continue
            statuses = {i: int(status_fn(i)) for i in self.sensors}
            records = {i: SensorRecord.from_struct(buf[i]) for i in self.sensors}
            with self._lock:
                self._reads += 1
                verdict = self._filter.check(now, records, statuses)
                self._last_status = statuses
                self._last_quality = {i: r.quality for i, r in records.items()}
                if verdict.accepted:
                    self._last_sample_time = now
                    self._problem = ''
                elif verdict.kinds:
                    self._last_error = self._problem = verdict.reason
            if verdict.accepted:
                self._deliver(TrackerSample(max(r.time for r in records.values()), records),
                              now)
            if poll:
                next_read += poll
                delay = next_read - self._clock()
                if delay < -self._period:         # fell behind (a stall): re-base
                    next_read, delay = self._clock(), 0.0
                if delay > 0.0:
                    self._stop_event.wait(delay)


# -- parameters (one table: sensor_bridge declares from it, calibrate_tracker reads it) -----
DEFAULT_LIBRARY = 'ATC3DG64.DLL' if os.name == 'nt' else 'libATC3DG.so'
#: ``tracker.<name>``: (default, description, lo, hi, choices); all read-only in the node
PARAMETERS = (
    ('library', DEFAULT_LIBRARY, "The ATC3DG library: the vendor's (libATC3DG.so on Linux, "
     'ATC3DG64.DLL on Windows; a name or a path) or the compiled stand-in', None, None, ()),
    ('measurement_rate', 80.0, 'Measurement rate of the tracker, Hz (the unit refuses a rate '
     'outside its own range)', 20.0, 255.0, ()),
    ('transmitter', -1, 'Transmitter ID to switch on (-1: the first attached)', -1, 3, ()),
    ('max_quality', 0xFFFF, 'Largest ATC3DG quality number accepted (0 = no distortion '
     'detected; 65535: no check)', 0, 0xFFFF, ()),
    ('read', 'asynchronous', 'asynchronous: GetAsynchronousRecord polled at twice the rate; '
     'synchronous: GetSynchronousRecord per measurement cycle', None, None, READ_MODES),
    ('quaternion_convention', 'frame_to_sensor', "What the record's quaternion turns "
     '(frame_to_sensor: ATC3DG, see the README check)', None, None, QUATERNION_CONVENTIONS),
)
#: ``tracker.<joint>.<name>``: (description, default for joint index k or None)
JOINT_PARAMETERS = (
    ('proximal', 'Sensor ID (0 ... ports - 1) on the proximal link of joint {joint}',
     lambda k: 2 * k),
    ('distal', 'Sensor ID on the distal link of joint {joint}', lambda k: 2 * k + 1),
    ('axis', "Hinge axis of joint {joint} in the proximal sensor's frame, flexion negative "
     'about it (calibrate_tracker writes it)', None),
    ('zero', 'Relative rotation (w, x, y, z) of the sensors of joint {joint} when straight '
     '(calibrate_tracker writes it)', None),
)


@dataclass(frozen=True)
class TrackerConfig:
    """The ``tracker.*`` parameters, checked; the joints' sensor pairs and calibrations."""

    library: str
    measurement_rate: float
    transmitter: int
    max_quality: int
    read: str
    quaternion_convention: str
    joints: Tuple[str, ...]
    pairs: Mapping[str, Tuple[int, int]]
    #: joint -> calibration, None where ``axis`` or ``zero`` is not set
    calibrations: Mapping[str, Optional[HingeCalibration]]

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any], joints: Sequence[str]) -> 'TrackerConfig':
        """
        Read flat parameters (``tracker.library``, ``tracker.<joint>.axis``, ...).

        Missing names take the table's defaults; ValueError names a bad value and its range.
        """
        values = {}
        for name, default, _, lo, hi, choices in PARAMETERS:
            v = params.get(f'tracker.{name}', default)
            if v is None:
                v = default
            if choices and v not in choices:
                raise ValueError(f'tracker.{name} = {v!r} must be one of {list(choices)}')
            if lo is not None and not lo <= v <= hi:
                raise ValueError(f'tracker.{name} = {v!r} is outside [{lo}, {hi}]')
            values[name] = v
        pairs, calibrations = {}, {}
        for k, joint in enumerate(joints):
            p = params.get(f'tracker.{joint}.proximal', 2 * k)
            d = params.get(f'tracker.{joint}.distal', 2 * k + 1)
            JointSensors(p, d, HingeCalibration((0, 0, 1), (1, 0, 0, 0)))  # checks the IDs
            pairs[joint] = (int(p), int(d))
            axis = params.get(f'tracker.{joint}.axis')
            zero = params.get(f'tracker.{joint}.zero')
            if axis is None or zero is None or not len(axis) or not len(zero):
                calibrations[joint] = None
                continue
            try:
                calibrations[joint] = HingeCalibration(tuple(axis), tuple(zero))
            except ValueError as exc:
                raise ValueError(f'tracker.{joint}: {exc}') from None
        used = [s for pair in pairs.values() for s in pair]
        if len(set(used)) != len(used):
            raise ValueError(f'a sensor measures one link: tracker.<joint>.proximal/distal '
                             f'are {pairs}')
        return cls(str(values['library']), float(values['measurement_rate']),
                   int(values['transmitter']), int(values['max_quality']), values['read'],
                   values['quaternion_convention'], tuple(joints), pairs, calibrations)

    @property
    def sensors(self) -> Tuple[int, ...]:
        """Every sensor a joint uses, sorted."""
        return tuple(sorted({s for pair in self.pairs.values() for s in pair}))

    def hinge_map(self) -> HingeMap:
        """Return the joints' map; ValueError names a joint without calibration."""
        missing = [j for j in self.joints if self.calibrations[j] is None]
        if missing:
            raise ValueError(
                f'joint(s) {missing} have no tracker calibration (tracker.<joint>.axis and '
                'tracker.<joint>.zero): run calibrate_tracker and pass the file it writes '
                'with a second --params-file')
        return HingeMap(self.joints, {j: JointSensors(*self.pairs[j], self.calibrations[j])
                                      for j in self.joints})

    def open_tracker(self, clock: Callable[[], float] = time.monotonic) -> Atc3dgTracker:
        """Load the library and open the tracker for every used sensor (see Atc3dgTracker)."""
        return Atc3dgTracker(self.library, self.sensors, measurement_rate=self.measurement_rate,
                             transmitter=self.transmitter, max_quality=self.max_quality,
                             read=self.read, clock=clock)
