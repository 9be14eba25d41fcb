"""
The ``canopen`` layout: CiA 401 analogue-output modules feeding the pressure regulators (pure).

What the driver writes to each module, and what the setpoints look like on the wire, follows
from the parameters alone, so it is computed here without a bus (and without rclpy):

* :class:`CanopenLayout` holds the ``canopen.*`` parameters (node IDs, EDS files, which
  analogue output ``0x6411:<s>`` each actuator drives, the output scaling, heartbeat times);
  :data:`PARAMETERS` is the one table both valve_driver and plant_sim declare them from.
* :func:`plan_modules` turns a layout and the modules' object dictionaries into one
  :class:`ModulePlan` per module: the RPDOs (which ``0x6411`` sub-indices, which actuators),
  the optional TPDOs of the analogue inputs ``0x6401`` (pressure feedback), and the ordered
  list of SDO writes (:class:`SdoWrite`) that configure the device: producer heartbeat
  ``0x1017``, consumer heartbeat ``0x1016`` watching the PC, error behaviour ``0x1029``,
  analogue output error mode ``0x6443`` = 1 and error value ``0x6444`` = vent, and the PDO
  communication and mapping records in the CiA 301 order (disable, clear, map, enable).
* :class:`HeartbeatWatch` is the heartbeat consumer rule (CiA 301): a producer not heard for
  ``timeout`` is lost, reported once, until it is heard again. Time is passed in.

The CANopen services themselves (SDO, NMT, PDO, heartbeat frames, EMCY) are the ``canopen``
package's: :mod:`agonist_ros.devices.canopen_valves` (driver) and
:mod:`agonist_ros.sim.canopen_device` (emulated modules) use it on a python-can bus.
"""

from dataclasses import dataclass
import math
import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.devices.checks import parse_int, require_int

#: The generic CiA 401 analogue I/O module written for this project (config/).
GENERIC_EDS = 'cia401_analog_io.eds'

# CiA 301 / CiA 401 objects the layout uses.
OBJ_CONSUMER_HEARTBEAT = 0x1016
OBJ_PRODUCER_HEARTBEAT = 0x1017
OBJ_ERROR_BEHAVIOUR = 0x1029
OBJ_RPDO_COMM = 0x1400
OBJ_RPDO_MAP = 0x1600
OBJ_TPDO_COMM = 0x1800
OBJ_TPDO_MAP = 0x1A00
OBJ_ANALOG_INPUT_16 = 0x6401
OBJ_ANALOG_OUTPUT_16 = 0x6411
OBJ_OUTPUT_ERROR_MODE = 0x6443
OBJ_OUTPUT_ERROR_VALUE = 0x6444
#: Bit 31 of a PDO COB-ID: the PDO is not valid (disabled).
PDO_DISABLED = 0x80000000
#: Transmission type 255: event-driven (RPDO: applied on reception; TPDO: on the event timer).
TRANSMISSION_EVENT = 255
#: 16-bit entries per PDO (8 data bytes).
ENTRIES_PER_PDO = 4
#: Range of a CiA 401 16-bit analogue value (INTEGER16).
COUNTS_MIN, COUNTS_MAX = -0x8000, 0x7FFF
#: 0x1029:1 values (CiA 301): what a module does on a communication error.
ERROR_BEHAVIOURS = {0: 'pre-operational', 1: 'no state change', 2: 'stopped'}

#: ``canopen.<name>`` parameters: (name, default, description, low, high). Read-only.
PARAMETERS: Tuple[Tuple[str, Any, str, Any, Any], ...] = (
    ('node_ids', [2], 'Node IDs of the CiA 401 analogue-output modules', 1, 127),
    ('eds', [''], 'EDS file of each module (one entry: all modules); empty = the generic '
     f'{GENERIC_EDS} of config/; a relative path is looked up in config/', None, None),
    ('channel_map', [''], 'Analogue output of each actuator as "<node id>:<0x6411 sub-index>" '
     "(empty = the actuators fill the modules' outputs in order)", None, None),
    ('counts_per_mpa', 163835.0, 'Output counts per MPa (module range x regulator range: '
     '0-10 V = 32767 counts = 0.2 MPa gives 163835)', 1.0, 1e9),
    ('zero_counts', 0, 'Counts of 0 MPa (the vent value written to 0x6444)', COUNTS_MIN,
     COUNTS_MAX),
    ('input_counts_per_mpa', 163835.0, 'Analogue input (0x6401) counts per MPa of the '
     "regulators' monitor outputs; 0 = no TPDO feedback", 0.0, 1e9),
    ('pc_node_id', 127, "Node ID of this PC's heartbeat (0x700 + id), watched by the modules",
     1, 127),
    ('heartbeat_period', 0.02, "Period of this PC's heartbeat, s (sent with the setpoints: "
     'the driver sends at least every 1.5 / rate_hz)', 0.001, 10.0),
    ('consumer_timeout', 0.1, 'Consumer heartbeat time written to 0x1016 of each module, s: '
     'no PC heartbeat for this long and the module vents by itself', 0.002, 65.0),
    ('module_heartbeat_period', 0.02, 'Producer heartbeat time written to 0x1017 of each '
     'module, s', 0.001, 65.0),
    ('module_timeout', 0.1, 'No heartbeat of a module for this long -> bus ERROR and vent, s',
     0.002, 65.0),
    ('feedback_period', 0.01, 'TPDO event timer of the analogue inputs (0x1800:5), s',
     0.001, 65.0),
    ('error_behaviour', 0, '0x1029:1 on a communication error: 0 pre-operational, 1 no '
     'state change, 2 stopped', 0, 2),
    ('boot_timeout', 10.0, 'How long configure waits for a module to answer SDO (modules '
     'that boot after the PC), s', 0.0, 600.0),
)
PARAMETER_DEFAULTS = {name: default for name, default, *_ in PARAMETERS}


def _int(name: str, value: Any, lo: int, hi: int) -> int:
    return require_int(name, parse_int(name, value), lo, hi)


def _seconds(name: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f'{name} = {value!r} must be a number in [{lo}, {hi}]')
    return float(value)


def _ms(seconds: float) -> int:
    return max(1, int(round(seconds * 1000.0)))


def parse_output(text: str) -> Tuple[int, int]:
    """Parse ``"<node id>:<sub-index>"`` (decimal or 0x.. each) into ``(node_id, subindex)``."""
    parts = str(text).split(':')
    if len(parts) != 2:
        raise ValueError(f'channel_map entry {text!r} must be "<node id>:<0x6411 sub-index>"')
    return (_int(f'node id in {text!r}', parts[0].strip(), 1, 127),
            _int(f'sub-index in {text!r}', parts[1].strip(), 1, 254))


@dataclass(frozen=True)
class CanopenLayout:
    """
    The ``canopen.*`` parameters (see :data:`PARAMETERS`), validated.

    ``channel_map[i]`` is ``(node_id, subindex)`` of actuator ``i``'s analogue output
    ``0x6411:<subindex>`` (None: the actuators fill the modules' outputs in order).
    Setpoint counts are ``zero_counts + p * counts_per_mpa`` (INTEGER16).
    """

    node_ids: Tuple[int, ...] = (2,)
    eds: Tuple[str, ...] = ('',)
    channel_map: Optional[Tuple[Tuple[int, int], ...]] = None
    counts_per_mpa: float = 163835.0
    zero_counts: int = 0
    input_counts_per_mpa: float = 163835.0
    pc_node_id: int = 127
    heartbeat_period: float = 0.02
    consumer_timeout: float = 0.1
    module_heartbeat_period: float = 0.02
    module_timeout: float = 0.1
    feedback_period: float = 0.01
    error_behaviour: int = 0
    boot_timeout: float = 10.0

    def __post_init__(self) -> None:
        ids = tuple(_int('canopen.node_ids[]', n, 1, 127) for n in self.node_ids)
        if not ids:
            raise ValueError('canopen.node_ids must name at least one module')
        if len(set(ids)) != len(ids):
            raise ValueError(f'canopen.node_ids lists a node ID twice: {list(ids)}')
        object.__setattr__(self, 'node_ids', ids)
        eds = tuple(str(e) for e in self.eds) or ('',)
        if len(eds) not in (1, len(ids)):
            raise ValueError(f'canopen.eds has {len(eds)} entries: give one for all modules '
                             f'or one per node ID ({len(ids)})')
        object.__setattr__(self, 'eds', eds)
        pc = _int('canopen.pc_node_id', self.pc_node_id, 1, 127)
        if pc in ids:
            raise ValueError(f'canopen.pc_node_id = {pc} is also a module node ID {list(ids)}')
        if self.channel_map is not None:
            cmap = tuple((int(n), int(s)) for n, s in self.channel_map)
            for i, (node, sub) in enumerate(cmap):
                if node not in ids:
                    raise ValueError(f'canopen.channel_map[{i}] = "{node}:{sub}": node {node} '
                                     f'is not in canopen.node_ids {list(ids)}')
            dup = sorted({c for c in cmap if cmap.count(c) > 1})
            if dup:
                raise ValueError(f'canopen.channel_map drives an output twice: '
                                 f'{[f"{n}:{s}" for n, s in dup]}')
            object.__setattr__(self, 'channel_map', cmap)
        for name, lo, hi in (('counts_per_mpa', 1.0, 1e9), ('input_counts_per_mpa', 0.0, 1e9)):
            object.__setattr__(self, name, _seconds(f'canopen.{name}', getattr(self, name),
                                                    lo, hi))
        _int('canopen.zero_counts', self.zero_counts, COUNTS_MIN, COUNTS_MAX)
        for name, _, _, lo, hi in PARAMETERS:
            if name in ('heartbeat_period', 'consumer_timeout', 'module_heartbeat_period',
                        'module_timeout', 'feedback_period'):
                object.__setattr__(self, name, _seconds(f'canopen.{name}',
                                                        getattr(self, name), lo, hi))
        if self.consumer_timeout <= self.heartbeat_period:
            raise ValueError(f'canopen.consumer_timeout = {self.consumer_timeout} s must be > '
                             f'canopen.heartbeat_period = {self.heartbeat_period} s (the '
                             'modules would miss heartbeats that are on time)')
        if self.module_timeout <= self.module_heartbeat_period:
            raise ValueError(f'canopen.module_timeout = {self.module_timeout} s must be > '
                             'canopen.module_heartbeat_period = '
                             f'{self.module_heartbeat_period} s')
        _int('canopen.error_behaviour', self.error_behaviour, 0, 2)
        object.__setattr__(self, 'boot_timeout', _seconds('canopen.boot_timeout',
                                                          self.boot_timeout, 0.0, 600.0))
        if self.full_scale_mpa <= 0.0:
            raise ValueError(f'canopen.zero_counts = {self.zero_counts} leaves no positive '
                             f'output range below {COUNTS_MAX} counts')

    @property
    def full_scale_mpa(self) -> float:
        """Return the largest pressure the 16-bit output can express, MPa."""
        return (COUNTS_MAX - self.zero_counts) / self.counts_per_mpa

    @property
    def feedback(self) -> bool:
        """Return whether the analogue inputs come back by TPDO (input_counts_per_mpa > 0)."""
        return self.input_counts_per_mpa > 0.0

    def eds_of(self, node_id: int) -> str:
        """Return the EDS path of module ``node_id``."""
        eds = self.eds[0] if len(self.eds) == 1 else self.eds[self.node_ids.index(node_id)]
        return resolve_eds(eds)

    def to_counts(self, pressure: float) -> int:
        """Convert MPa to counts; refuse non-finite values and values outside [0, full scale]."""
        if not (isinstance(pressure, (int, float)) and math.isfinite(pressure)) \
                or not 0.0 <= pressure <= self.full_scale_mpa:
            raise ValueError(f'pressure {pressure!r} MPa is outside [0, {self.full_scale_mpa:g}] '
                             'MPa (clamp with the safety gate before encoding)')
        return min(COUNTS_MAX, int(round(self.zero_counts + pressure * self.counts_per_mpa)))

    def from_input_counts(self, counts: int) -> float:
        """Convert analogue input counts to MPa (feedback)."""
        return (counts - self.zero_counts) / self.input_counts_per_mpa

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> 'CanopenLayout':
        """Build from parameter-style values (the keys of :data:`PARAMETERS`)."""
        unknown = sorted(set(d) - set(PARAMETER_DEFAULTS))
        if unknown:
            raise ValueError(f'unknown canopen key(s) {unknown}; allowed: '
                             f'{list(PARAMETER_DEFAULTS)}')
        kwargs: Dict[str, Any] = {}
        for key, value in d.items():
            if key == 'node_ids':
                kwargs[key] = tuple(value)
            elif key == 'eds':
                kwargs[key] = tuple(value) if value else ('',)
            elif key == 'channel_map':
                entries = [e for e in (value or []) if str(e).strip()]
                kwargs[key] = tuple(parse_output(e) for e in entries) if entries else None
            elif key in ('counts_per_mpa', 'input_counts_per_mpa') and isinstance(value, int) \
                    and not isinstance(value, bool):
                kwargs[key] = float(value)
            else:
                kwargs[key] = value
        return cls(**kwargs)


def resolve_eds(eds: str) -> str:
    """Path of an EDS: '' = the generic one, a relative name is looked up in config/."""
    from agonist_ros.core.params import config_dir
    name = eds or GENERIC_EDS
    if os.path.isabs(name) or os.path.isfile(name):
        path = name
    else:
        path = os.path.join(config_dir(), name)
    if not os.path.isfile(path):
        raise ValueError(f'canopen.eds: EDS file {name!r} not found (looked in {path!r})')
    return path


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download of the configure sequence (read back and verified after writing)."""

    index: int
    subindex: int
    value: int
    what: str

    @property
    def where(self) -> str:
        """Return ``0xIIII:SS``."""
        return f'0x{self.index:04X}:{self.subindex:02X}'


@dataclass(frozen=True)
class PdoPlan:
    """One PDO: its number (1-based), COB-ID, mapped sub-indices and their actuators."""

    number: int
    cob_id: int
    subindices: Tuple[int, ...]
    actuators: Tuple[int, ...]


@dataclass(frozen=True)
class ModulePlan:
    """Everything the driver configures on one module, and how its PDOs carry actuators."""

    node_id: int
    eds: str
    outputs: Tuple[Tuple[int, int], ...]   # (0x6411 sub-index, actuator), ascending sub-index
    rpdos: Tuple[PdoPlan, ...]
    tpdos: Tuple[PdoPlan, ...]
    writes: Tuple[SdoWrite, ...]

    def final_values(self) -> Dict[Tuple[int, int], int]:
        """Return the value every written object holds once the sequence has run."""
        return {(w.index, w.subindex): w.value for w in self.writes}


def _count(od: Any, index: int) -> int:
    """Highest sub-index of an array/record object of ``od`` (0 if absent)."""
    if index not in od:
        return 0
    obj = od[index]
    try:
        return int(obj[0].default)
    except (KeyError, TypeError, AttributeError):
        return 0


def _pdo_count(od: Any, comm_base: int) -> int:
    n = 0
    while comm_base + n in od:
        n += 1
    return n


def _default_cob_id(od: Any, comm: int, predefined: int) -> int:
    try:
        value = od[comm][1].default
    except (KeyError, TypeError):
        value = None
    if value is None:
        value = predefined
    return int(value) & 0x7FF   # an 11-bit COB-ID (bits 29-31 are flags)


def _pdo_writes(comm: int, mapping: int, obj: int, cob_id: int, subs: Sequence[int],
                extra: Sequence[SdoWrite], what: str) -> List[SdoWrite]:
    writes = [SdoWrite(comm, 1, cob_id | PDO_DISABLED, f'{what}: disable while mapping'),
              SdoWrite(mapping, 0, 0, f'{what}: clear the mapping')]
    for i, sub in enumerate(subs, start=1):
        writes.append(SdoWrite(mapping, i, (obj << 16) | (sub << 8) | 16,
                               f'{what}: entry {i} = 0x{obj:04X}:{sub:02X}, 16 bit'))
    writes.append(SdoWrite(mapping, 0, len(subs), f'{what}: {len(subs)} entries'))
    writes.append(SdoWrite(comm, 2, TRANSMISSION_EVENT, f'{what}: transmission type 255'))
    writes += extra
    writes.append(SdoWrite(comm, 1, cob_id, f'{what}: enable, COB-ID 0x{cob_id:X}'))
    return writes


def plan_modules(layout: CanopenLayout, n_channels: int,
                 ods: Mapping[int, Any]) -> Tuple[ModulePlan, ...]:
    """
    Plan every module: outputs, RPDOs, TPDOs and the SDO configure sequence.

    ``ods`` maps node ID -> its ``canopen.ObjectDictionary`` (from the EDS). Raises
    ``ValueError`` naming the actuator, node and object when the layout does not fit the
    modules (an output sub-index the EDS lacks, too few RPDOs, more actuators than outputs).
    """
    if isinstance(n_channels, bool) or not isinstance(n_channels, int) or n_channels < 1:
        raise ValueError(f'n_channels must be an integer >= 1, got {n_channels!r}')
    n_out = {node: _check_module(node, ods[node]) for node in layout.node_ids}
    cmap = _channel_map(layout, n_channels, n_out)
    return tuple(_plan_module(layout, node, ods[node], cmap) for node in layout.node_ids)


def _check_module(node: int, od) -> int:
    """Return the module's number of analogue outputs; refuse an EDS without the fail-safe."""
    n_out = _count(od, OBJ_ANALOG_OUTPUT_16)
    if n_out == 0:
        raise ValueError(f'module {node}: its EDS has no analogue outputs 0x6411')
    for obj in (OBJ_CONSUMER_HEARTBEAT, OBJ_PRODUCER_HEARTBEAT, OBJ_OUTPUT_ERROR_MODE,
                OBJ_OUTPUT_ERROR_VALUE, OBJ_RPDO_COMM, OBJ_RPDO_MAP):
        if obj not in od:
            raise ValueError(f'module {node}: its EDS lacks object 0x{obj:04X} (needed for '
                             'the fail-safe and the setpoint RPDOs)')
    return n_out


def _channel_map(layout: CanopenLayout, n_channels: int,
                 n_out: Mapping[int, int]) -> List[Tuple[int, int]]:
    """Return (node, 0x6411 sub-index) per actuator: the layout's map or the outputs in order."""
    if layout.channel_map is None:
        cmap = [(node, sub) for node in layout.node_ids for sub in range(1, n_out[node] + 1)]
        if n_channels > len(cmap):
            raise ValueError(f'{n_channels} actuators but the modules {list(layout.node_ids)} '
                             f'have {len(cmap)} analogue outputs')
        cmap = cmap[:n_channels]
    else:
        cmap = list(layout.channel_map)
        if len(cmap) != n_channels:
            raise ValueError(f'canopen.channel_map has {len(cmap)} entries, expected one per '
                             f'actuator ({n_channels})')
    for i, (node, sub) in enumerate(cmap):
        if sub > n_out[node]:
            raise ValueError(f'actuator {i}: output 0x6411:{sub:02X} does not exist on module '
                             f'{node} (its EDS has sub-indices 1..{n_out[node]})')
    return cmap


def _plan_module(layout: CanopenLayout, node: int, od, cmap) -> ModulePlan:
    """Plan one module: its outputs in RPDOs of ENTRIES_PER_PDO, feedback TPDOs, SDO writes."""
    outputs = tuple(sorted((sub, i) for i, (n, sub) in enumerate(cmap) if n == node))
    groups = [outputs[k:k + ENTRIES_PER_PDO] for k in range(0, len(outputs), ENTRIES_PER_PDO)]
    n_rpdo = _pdo_count(od, OBJ_RPDO_COMM)
    if len(groups) > n_rpdo:
        raise ValueError(f'module {node}: {len(outputs)} outputs need {len(groups)} RPDOs, '
                         f'its EDS has {n_rpdo}')
    writes = _failsafe_writes(layout, od, outputs)
    rpdos = []
    for k in range(n_rpdo):
        cob = _default_cob_id(od, OBJ_RPDO_COMM + k, 0x200 + 0x100 * k + node)
        if k < len(groups):
            subs = tuple(s for s, _ in groups[k])
            rpdos.append(PdoPlan(k + 1, cob, subs, tuple(a for _, a in groups[k])))
            writes += _pdo_writes(OBJ_RPDO_COMM + k, OBJ_RPDO_MAP + k,
                                  OBJ_ANALOG_OUTPUT_16, cob, subs, (), f'RPDO{k + 1}')
        else:
            writes.append(SdoWrite(OBJ_RPDO_COMM + k, 1, cob | PDO_DISABLED,
                                   f'RPDO{k + 1}: unused, disabled'))
    tpdos = []
    n_tpdo = _pdo_count(od, OBJ_TPDO_COMM)
    n_in = _count(od, OBJ_ANALOG_INPUT_16)
    feedback = layout.feedback and n_in > 0 and n_tpdo > 0
    for k in range(n_tpdo):
        cob = _default_cob_id(od, OBJ_TPDO_COMM + k, 0x180 + 0x100 * k + node)
        group = groups[k] if feedback and k < len(groups) else ()
        group = tuple((s, a) for s, a in group if s <= n_in)
        if group:
            subs = tuple(s for s, _ in group)
            tpdos.append(PdoPlan(k + 1, cob, subs, tuple(a for _, a in group)))
            timer = [SdoWrite(OBJ_TPDO_COMM + k, 5, _ms(layout.feedback_period),
                              f'TPDO{k + 1}: event timer, ms')]
            writes += _pdo_writes(OBJ_TPDO_COMM + k, OBJ_TPDO_MAP + k,
                                  OBJ_ANALOG_INPUT_16, cob, subs, timer, f'TPDO{k + 1}')
        else:
            writes.append(SdoWrite(OBJ_TPDO_COMM + k, 1, cob | PDO_DISABLED,
                                   f'TPDO{k + 1}: unused, disabled'))
    return ModulePlan(node, layout.eds_of(node), outputs, tuple(rpdos), tuple(tpdos),
                      tuple(writes))


def _failsafe_writes(layout: CanopenLayout, od, outputs) -> List[SdoWrite]:
    """Heartbeats (the module's own and its watch of the PC) and the outputs' error vent."""
    writes = [
        SdoWrite(OBJ_PRODUCER_HEARTBEAT, 0, _ms(layout.module_heartbeat_period),
                 'producer heartbeat time, ms'),
        SdoWrite(OBJ_CONSUMER_HEARTBEAT, 1,
                 (layout.pc_node_id << 16) | _ms(layout.consumer_timeout),
                 f'consumer heartbeat: node {layout.pc_node_id}, ms'),
    ]
    if OBJ_ERROR_BEHAVIOUR in od:
        writes.append(SdoWrite(OBJ_ERROR_BEHAVIOUR, 1, layout.error_behaviour,
                               'error behaviour on a communication error: '
                               + ERROR_BEHAVIOURS[layout.error_behaviour]))
    for sub, _ in outputs:
        writes.append(SdoWrite(OBJ_OUTPUT_ERROR_MODE, sub, 1,
                               f'output {sub}: take the error value on an error'))
        writes.append(SdoWrite(OBJ_OUTPUT_ERROR_VALUE, sub, layout.zero_counts,
                               f'output {sub}: error value = vent'))
    return writes


class HeartbeatWatch:
    """
    Heartbeat consumer (CiA 301): a producer not heard for ``timeout`` s is lost.

    :meth:`arm` starts watching a producer from ``now`` (the driver expects its modules at
    once); :meth:`beat` records a heartbeat (and starts watching an unarmed producer, as a
    device does from the first heartbeat it receives). :meth:`check` returns each producer
    that became lost since the last call once; a lost producer is watched again from its next
    heartbeat. Not thread-safe: the caller holds its lock. Time is always passed in.
    """

    def __init__(self, timeout: float) -> None:
        self.timeout = _seconds('timeout', timeout, 1e-6, 1e6)
        self._last: Dict[int, float] = {}       # producer -> time last heard (or armed)
        self._lost: Dict[int, float] = {}       # producer -> time it became lost
        self._state: Dict[int, Optional[int]] = {}

    def arm(self, key: int, now: float) -> None:
        """Watch ``key`` from ``now``: lost unless heard within ``timeout``."""
        self._last[key] = now
        self._lost.pop(key, None)
        self._state.setdefault(key, None)

    def forget(self, key: int) -> None:
        """Stop watching ``key``."""
        self._last.pop(key, None)
        self._lost.pop(key, None)
        self._state.pop(key, None)

    def beat(self, key: int, now: float, state: Optional[int] = None) -> bool:
        """Record a heartbeat of ``key`` at ``now``; True if ``key`` was lost until now."""
        was_lost = self._lost.pop(key, None) is not None
        self._last[key] = now
        self._state[key] = state
        return was_lost

    def check(self, now: float) -> List[Tuple[int, float]]:
        """Return ``(key, silent for s)`` of every producer lost since the last check."""
        newly = []
        for key, last in self._last.items():
            if key not in self._lost and now - last >= self.timeout:
                self._lost[key] = now
                newly.append((key, now - last))
        return newly

    def next_deadline(self) -> Optional[float]:
        """Earliest time a watched producer that is not lost yet would become lost."""
        due = [t + self.timeout for k, t in self._last.items() if k not in self._lost]
        return min(due) if due else None

    def lost(self) -> Tuple[int, ...]:
        """Return the producers lost now (sorted)."""
        return tuple(sorted(self._lost))

    def watched(self) -> Tuple[int, ...]:
        """Return the producers under watch, sorted."""
        return tuple(sorted(self._last))

    def age(self, key: int, now: float) -> float:
        """Seconds since ``key`` was last heard (or armed); NaN if not watched."""
        last = self._last.get(key)
        return math.nan if last is None else now - last

    def state(self, key: int) -> Optional[int]:
        """NMT state of ``key``'s last heartbeat (None before one)."""
        return self._state.get(key)
