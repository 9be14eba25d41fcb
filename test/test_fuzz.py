"""
Fuzzing (hypothesis) of every decoder and core that an input from outside reaches.

One surface per section; each test states the property a user relies on: the input is either
taken (and what comes out is finite and within its bounds) or refused with the surface's own
error type (``ProtocolError``, ``PacketError``, a refusing ``Verdict``, ``ControllerError``,
``TopologyError``), never with any other exception, which would end a node's process.

* CAN frames: ``RawCodec.decode_feedback`` / ``decode_command`` (every field of
  ``can.Message``, several layouts), and the receive path of ``ValveBus`` on a python-can
  ``virtual`` bus (health, counters, feedback after hostile frames).
* Glove datagrams: ``decode_packet`` (random bytes and mutated valid packets), the channel
  map on what decodes, and ``GloveReceiver`` over UDP; tracker records through
  ``RecordFilter`` and ``HingeMap.angles`` (the ATC3DG backend's path to joint angles).
* ``SafetyGate.submit``: what rclpy delivers (``array.array('d')`` of any bit pattern and
  length) and arbitrary Python values, interleaved with output, stop and reset; the valve
  driver's whole policy (``ValveDriverCore``: commands with any age and label, ticks, failed
  sends, stop/reset, deactivate/activate) and its ``DriverConfig`` validation.
* The controller core: ``ArAcController.step`` with hostile targets, measurements and stamps,
  and the controller's target/measurement checks (``ControllerPolicy``: any names, positions
  and stamps, future ones included); sensor_bridge's per-sample rules (``BridgePolicy``).
* Parameter validation of the core: ``HandModel.from_parameters`` / ``with_parameters`` on
  mutated shipped configs, ``ControllerConfig.validate``, ``PidGains.validate``.

How many inputs: every test runs ``AGONIST_FUZZ_EXAMPLES`` examples (default
:data:`EXAMPLES`, chosen to keep a run's time small); hypothesis draws new ones on every run
(its database in ``.hypothesis/`` replays failures first). The counts per surface per run and
the totals are in ``docs/safety.md`` (fuzzing).
"""

import array
import math
import os
import socket
import struct
import threading
import time

from agonist_ros.core.bridge_policy import BridgePolicy, Refusal
from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.controller_policy import ControllerPolicy, Refused
from agonist_ros.core.hand import HandModel, TopologyError
from agonist_ros.core.hinge import HingeCalibration, HingeMap, JointSensors
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.core.pid import PidGains
from agonist_ros.devices.atc3dg import RecordFilter, SensorRecord, TrackerSample
from agonist_ros.devices.can_bus import BusHealth, ValveBus
from agonist_ros.devices.can_codec import COUNTS_MAX, ProtocolError, RawCodec, RawLayout
from agonist_ros.devices.channel_map import ChannelMap, JointChannel, MappingError
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.glove_wire import decode_packet, PacketError
from agonist_ros.devices.jump_guard import JumpGuard
from agonist_ros.devices.valve_driver_core import DriverConfig, NOTHING, ValveDriverCore
from agonist_ros.devices.valve_safety import GateState, SafetyGate
import can
from hypothesis import given, HealthCheck, note, settings
from hypothesis import strategies as st
import numpy as np
import pytest

pytestmark = [pytest.mark.fuzz, pytest.mark.slow]

#: Examples per test and run unless AGONIST_FUZZ_EXAMPLES says otherwise.
EXAMPLES = 200
FUZZ = settings(max_examples=int(os.environ.get('AGONIST_FUZZ_EXAMPLES', EXAMPLES)),
                deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                      HealthCheck.function_scoped_fixture])

#: Any float64, NaN and infinities included (bit patterns, so every NaN payload too).
any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.integers(0, 2 ** 64 - 1).map(
                          lambda b: struct.unpack('<d', b.to_bytes(8, 'little'))[0]))
#: Python values a caller could pass where numbers are expected.
hostile_scalar = st.one_of(any_float, st.integers(-2 ** 70, 2 ** 70), st.booleans(), st.none(),
                           st.text(max_size=4), st.binary(max_size=4))


# -- CAN frames ------------------------------------------------------------------------------
PROTOCOL_KINDS = {'unknown_id', 'id_type', 'dlc', 'remote_frame', 'error_frame', 'fd_frame'}
LAYOUTS = [
    (RawLayout(), 2),
    (RawLayout(), 25),
    (RawLayout(command_base_id=0x100, feedback_base_id=0x180, channels_per_frame=2,
               full_scale_mpa=0.5, byte_order='big'), 5),
    (RawLayout(command_base_id=0x18FF0000, feedback_base_id=0x18FE0000, is_extended_id=True,
               channels_per_frame=3, channel_map=(7, 0, 3, 1)), 4),
]


@st.composite
def frames_for(draw, layout, n_frames):
    """Draw a can.Message of any shape, its ID mostly near the layout's IDs."""
    near = st.sampled_from([layout.command_base_id, layout.feedback_base_id]).flatmap(
        lambda base: st.integers(base - 2, base + n_frames + 2))
    arbitration_id = draw(st.one_of(near, st.integers(0, 0x1FFFFFFF)).filter(lambda i: i >= 0))
    data = draw(st.binary(max_size=64))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(0, 64)))
    return can.Message(arbitration_id=arbitration_id, data=data, dlc=dlc,
                       is_extended_id=draw(st.booleans()), is_remote_frame=draw(st.booleans()),
                       is_error_frame=draw(st.booleans()), is_fd=draw(st.booleans()),
                       check=False)


@st.composite
def codec_and_frame(draw):
    layout, n = draw(st.sampled_from(LAYOUTS))
    codec = RawCodec(layout, n)
    return codec, draw(frames_for(layout, codec.n_frames))


def _doc_values(layout, data):
    """Return a frame's slot values read as docs/can_protocol.md says (not with the codec)."""
    return [int.from_bytes(data[i:i + 2], layout.byte_order) * layout.full_scale_mpa / COUNTS_MAX
            for i in range(0, 2 * layout.channels_per_frame, 2)]


@FUZZ
@given(codec_and_frame(), st.sampled_from(['feedback', 'command']))
def test_can_frame_decoding_takes_only_what_the_doc_allows(case, which):
    codec, msg = case
    layout = codec.layout
    decode = codec.decode_feedback if which == 'feedback' else codec.decode_command
    base = layout.feedback_base_id if which == 'feedback' else layout.command_base_id
    try:
        frame = decode(msg)
    except ProtocolError as exc:
        assert exc.kind in PROTOCOL_KINDS
        return
    # taken: a data frame of the layout's ID type on one of its IDs, exactly 2 bytes a slot
    assert not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd)
    assert bool(msg.is_extended_id) == layout.is_extended_id
    assert frame.frame_index == msg.arbitration_id - base and 0 <= frame.frame_index < \
        codec.n_frames
    assert msg.dlc == len(msg.data) == 2 * layout.channels_per_frame
    assert list(frame.slot_values) == pytest.approx(_doc_values(layout, bytes(msg.data)),
                                                    rel=0, abs=1e-12)
    assert all(math.isfinite(v) and 0.0 <= v <= layout.full_scale_mpa
               for v in frame.slot_values)
    assert {a for a, _ in frame.channels} <= set(range(codec.n_channels))


class _BusRig:
    """One ValveBus on a virtual bus and a second sender on it, for the receive-path fuzz."""

    def __init__(self):
        channel = f'fuzz-{os.getpid()}-{time.monotonic_ns()}'
        self.layout = RawLayout()
        self.valves = ValveBus(self.layout, 6, 'virtual', channel, notifier_timeout=0.01)
        self.valves.open()
        self.sender = can.Bus(interface='virtual', channel=channel)
        self.sentinel = 0

    def close(self):
        self.sender.shutdown()
        self.valves.close()


@pytest.fixture(scope='module')
def bus_rig():
    rig = _BusRig()
    yield rig
    rig.close()


@FUZZ
@given(st.lists(frames_for(RawLayout(), 2), max_size=12))
def test_hostile_frames_never_break_the_valve_bus(bus_rig, messages):
    """Whatever arrives on the bus: health stays OK, sends go out, feedback stays in range."""
    valves = bus_rig.valves
    for msg in messages:
        bus_rig.sender.send(msg)
    # then a valid feedback frame with a value of its own: once it is seen, all were read
    bus_rig.sentinel = bus_rig.sentinel % 60000 + 1
    counts = struct.pack('<4H', bus_rig.sentinel, 0, 0, 0)
    bus_rig.sender.send(can.Message(arbitration_id=0x280, data=counts, is_extended_id=False))
    expected = bus_rig.sentinel * bus_rig.layout.full_scale_mpa / COUNTS_MAX

    def seen():
        fb = valves.latest_feedback()
        return fb is not None and fb.pressures[0] == pytest.approx(expected, abs=1e-12)
    deadline = time.monotonic() + 5.0
    while not seen() and time.monotonic() < deadline:
        time.sleep(0.0005)
    assert seen(), valves.status()
    status = valves.status()
    assert status.health is BusHealth.OK, status.last_error
    fb = valves.latest_feedback()
    assert all(math.isnan(p) or 0.0 <= p <= bus_rig.layout.full_scale_mpa
               for p in fb.pressures)
    assert valves.send([0.0] * 6)


# -- glove datagrams -------------------------------------------------------------------------
PACKET_KINDS = {'short', 'bad_magic', 'bad_version', 'bad_unit', 'count_mismatch', 'non_finite'}
HEADER = struct.Struct('<4sBBHId')   # docs/sensor_stream.md


@st.composite
def glove_datagrams(draw):
    """Draw random bytes, or a packet of docs/sensor_stream.md with any field made wrong."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=200))
    n = draw(st.integers(0, 40))
    values = draw(st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True),
                           min_size=n, max_size=n))
    magic = draw(st.sampled_from([b'AGLV', b'AGLV', b'AGLV', b'XGLV', b'\x00\x00\x00\x00']))
    version = draw(st.sampled_from([1, 1, 1, 0, 2, 255]))
    unit = draw(st.sampled_from([0, 1, 0, 1, 2, 255]))
    count = draw(st.one_of(st.just(n), st.integers(0, 2 ** 16 - 1)))
    seq = draw(st.integers(0, 2 ** 32 - 1))
    device_time = draw(st.floats(allow_nan=True, allow_infinity=True))
    data = HEADER.pack(magic, version, unit, count, seq, device_time) + struct.pack(
        f'<{n}f', *values)
    cut = draw(st.one_of(st.just(len(data)), st.integers(0, len(data))))
    return data[:cut] + draw(st.one_of(st.just(b''), st.binary(max_size=8)))


@FUZZ
@given(glove_datagrams())
def test_glove_decoding_takes_only_what_the_doc_allows(datagram):
    try:
        sample = decode_packet(datagram)
    except PacketError as exc:
        assert exc.kind in PACKET_KINDS
        return
    magic, version, unit, count, seq, device_time = HEADER.unpack_from(datagram)
    assert (magic, version) == (b'AGLV', 1) and unit in (0, 1)
    assert 1 <= count <= 1024 and len(datagram) == HEADER.size + 4 * count
    assert sample.sequence == seq and sample.unit == ('rad', 'deg')[unit]
    assert len(sample.values) == count and math.isfinite(sample.device_time)
    assert all(math.isfinite(v) for v in sample.values)


@FUZZ
@given(glove_datagrams(), st.lists(st.integers(0, 40), min_size=1, max_size=5, unique=True),
       st.sampled_from([1.0, -1.0]), st.floats(-6.0, 6.0), st.floats(1e-6, 100.0))
def test_what_decodes_maps_to_finite_angles_or_a_refusal(datagram, channels, sign, offset,
                                                         scale):
    cmap = ChannelMap([f'j{k}' for k in range(len(channels))],
                      {f'j{k}': JointChannel(c, sign, offset, scale)
                       for k, c in enumerate(channels)})
    try:
        sample = decode_packet(datagram)
    except PacketError:
        return
    try:
        angles = cmap.apply_list(sample)
    except MappingError:
        assert len(sample.values) < cmap.required_channels
        return
    assert len(angles) == len(channels) and all(math.isfinite(a) for a in angles)


class _GloveRig:
    """A GloveReceiver on an ephemeral port and a socket that sends to it."""

    def __init__(self):
        self.samples = []
        # as sensor_bridge configures it: the channel map reads channels 0..2
        self.receiver = GloveReceiver('127.0.0.1', 0, self._on_sample, min_channels=3)
        self.receiver.start()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.lock = threading.Lock()

    def _on_sample(self, sample, t):
        with self.lock:
            self.samples.append(sample)

    def close(self):
        self.sock.close()
        self.receiver.close()


@pytest.fixture(scope='module')
def glove_rig():
    rig = _GloveRig()
    yield rig
    rig.close()


@FUZZ
@given(st.lists(glove_datagrams(), min_size=1, max_size=10))
def test_hostile_datagrams_never_break_the_glove_receiver(glove_rig, datagrams):
    """Counted as received; what is passed on has the channels the map reads, all finite."""
    rx = glove_rig.receiver
    before = rx.stats().received
    for d in datagrams:
        glove_rig.sock.sendto(d, rx.address)
    deadline = time.monotonic() + 5.0
    while rx.stats().received < before + len(datagrams) and time.monotonic() < deadline:
        time.sleep(0.0005)
    st_ = rx.stats()
    assert st_.running and st_.received == before + len(datagrams), st_
    assert st_.callback_errors == 0
    with glove_rig.lock:
        passed, glove_rig.samples[:] = list(glove_rig.samples), []
    assert all(len(s.values) >= 3 and all(map(math.isfinite, s.values)) for s in passed)


# -- tracker records ---------------------------------------------------------------------------
HINGES = HingeMap(['mp', 'pip'], {
    'mp': JointSensors(0, 1, HingeCalibration((0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0))),
    'pip': JointSensors(1, 2, HingeCalibration((0.6, 0.8, 0.0), (0.5, 0.5, 0.5, 0.5)))})
unit_quaternion = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-6).map(
        lambda q: tuple(x / math.sqrt(sum(y * y for y in q)) for x in q))
#: What a tracker record carries (atc3dg.py copies a Record's doubles): any values.
quaternion = st.one_of(unit_quaternion, st.tuples(*[any_float] * 4),
                       st.tuples(*[st.floats(-1.2, 1.2)] * 4))
coordinate = st.one_of(st.floats(-500.0, 500.0), any_float)
records = st.builds(SensorRecord, st.tuples(coordinate, coordinate, coordinate), quaternion,
                    st.one_of(st.floats(0.0, 1e6), any_float), st.integers(0, 0xFFFF))
status = st.one_of(st.just(0), st.integers(0, 2 ** 32 - 1))


@FUZZ
@given(st.lists(st.tuples(st.fixed_dictionaries({k: records for k in range(3)}),
                          st.fixed_dictionaries({k: status for k in range(3)})), max_size=4))
def test_tracker_records_give_finite_angles_or_are_refused(reads):
    """
    The ATC3DG backend's path: a read's records -> RecordFilter -> HingeMap joint angles.

    Any doubles in the records and any status bits: a read is refused (counted by kind), or
    every joint angle it gives is finite and within [-pi, pi].
    """
    check = RecordFilter([0, 1, 2])
    for k, (recs, statuses) in enumerate(reads):
        verdict = check.check(0.01 * k, recs, statuses)
        if not verdict.accepted:
            assert verdict.kinds or not verdict.new
            continue
        angles = HINGES.angles(TrackerSample(0.0, recs).orientations())
        assert all(math.isfinite(a) and abs(a) <= math.pi for a in angles), (recs, angles)


# -- SafetyGate.submit -----------------------------------------------------------------------
N_GATE = 4
GATE_P_MAX = 0.15
GATE_SAFE = 0.01


def _float32_array(values):
    with np.errstate(over='ignore', invalid='ignore'):   # large values become inf: fine here
        return np.array(values, dtype=np.float32)


from_ros = st.lists(any_float, max_size=8).map(lambda v: array.array('d', v))
from_code = st.one_of(
    st.lists(hostile_scalar, max_size=8), st.lists(hostile_scalar, max_size=8).map(tuple),
    st.lists(any_float, min_size=N_GATE, max_size=N_GATE).map(np.array),
    st.lists(st.lists(any_float, max_size=4), max_size=4), hostile_scalar,
    st.lists(any_float, min_size=N_GATE, max_size=N_GATE).map(_float32_array),
    st.lists(st.integers(-5, 5), min_size=N_GATE, max_size=N_GATE).map(np.array))
gate_ops = st.lists(st.one_of(
    st.tuples(st.just('submit'), st.floats(0.0, 0.3), st.one_of(from_ros, from_code),
              st.one_of(st.none(), any_float)),
    st.tuples(st.just('output'), st.floats(0.0, 0.3)),
    st.tuples(st.just('stop'), st.floats(0.0, 0.3)),
    st.tuples(st.just('reset'), st.floats(0.0, 0.3))), max_size=25)


@FUZZ
@given(gate_ops)
def test_the_safety_gate_takes_anything_and_outputs_only_safe_values(ops):
    gate = SafetyGate(N_GATE, GATE_P_MAX, safe_pressure=GATE_SAFE, command_timeout=0.1)
    now = 0.0
    for op in ops:
        now += op[1]
        if op[0] == 'submit':
            note(f'submit({now}, {op[2]!r}, age={op[3]!r})')
            before = gate.output_values(now)[0]
            verdict = gate.submit(now, op[2], op[3])
            if not verdict.accepted:
                assert verdict.reason
                assert gate.output_values(now)[0] == before, 'a refusal changed the output'
        elif op[0] == 'stop':
            gate.stop('fuzz')
        elif op[0] == 'reset':
            gate.reset()
        values, state = gate.output_values(now)
        assert len(values) == N_GATE
        assert all(type(x) is float and math.isfinite(x) and 0.0 <= x <= GATE_P_MAX
                   for x in values), values
        if state is not GateState.ACTIVE:
            assert values == (GATE_SAFE,) * N_GATE


# -- the controller core ---------------------------------------------------------------------
CONFIGS = {name: load_parameters(config_path(name)) for name in ('one_dof', 'index_finger')}


@st.composite
def controller_runs(draw):
    name = draw(st.sampled_from(sorted(CONFIGS)))
    model = HandModel.from_parameters(CONFIGS[name])
    n = len(model.joints)
    vector = st.one_of(st.lists(any_float, min_size=n, max_size=n),
                       st.lists(any_float, max_size=n + 2),
                       st.lists(st.floats(-4.0, 4.0), min_size=n, max_size=n))
    steps = draw(st.lists(st.tuples(
        st.floats(0.0, 0.2), st.one_of(st.none(), vector), st.one_of(st.none(), vector),
        st.one_of(st.none(), any_float, st.floats(-1.0, 1.0))), max_size=20))
    config = ControllerConfig(mode=draw(st.sampled_from(['feedforward', 'feedback',
                                                         'feedforward_feedback'])),
                              stale_policy=draw(st.sampled_from(['feedforward', 'hold',
                                                                 'vent'])))
    return model, config, steps


@FUZZ
@given(controller_runs())
def test_the_controller_core_refuses_or_commands_within_0_and_p_max(run):
    model, config, steps = run
    ctl = ArAcController(model, config)
    t = 0.0
    for dt, targets, measured, stamp_offset in steps:
        t += dt
        stamp = None if stamp_offset is None else t + stamp_offset
        try:
            r = ctl.step(t, targets, measured, stamp)
        except ValueError as exc:
            # ControllerError (a ValueError): refused; also PidBank's ValueError for finite
            # inputs so large that the PID overflows (1e308 rad): the node refuses both
            assert str(exc)
            continue
        assert len(r.pressure_values) == len(model.actuators)
        assert all(math.isfinite(p) and 0.0 <= p <= model.p_max for p in r.pressure_values)


# -- parameter validation of the core --------------------------------------------------------
@st.composite
def mutated_parameters(draw):
    """Draw a shipped config's flat parameters with some keys changed, removed or added."""
    params = dict(CONFIGS[draw(st.sampled_from(sorted(CONFIGS)))])
    keys = sorted(params)
    for _ in range(draw(st.integers(1, 4))):
        action = draw(st.sampled_from(['set', 'set', 'delete', 'add', 'names', 'rename']))
        if action == 'rename':   # one joint or actuator renamed everywhere it appears
            which = draw(st.sampled_from(['joints', 'actuators']))
            if not isinstance(params.get(which), list) or not params[which]:
                continue
            old = draw(st.sampled_from(params[which]))
            new = draw(st.one_of(st.text(max_size=6), st.text(max_size=5).map(
                lambda t: 'j' + t), st.just(old + '\n')))
            params = _renamed(params, which, old, new)
        elif action == 'set':
            params[draw(st.sampled_from(keys))] = draw(st.one_of(
                hostile_scalar, st.lists(st.text(max_size=6), max_size=4),
                st.floats(-10.0, 10.0), st.dictionaries(st.text(max_size=3), st.integers(),
                                                        max_size=2)))
        elif action == 'delete':
            params.pop(draw(st.sampled_from(keys)), None)
        elif action == 'add':
            params[draw(st.sampled_from(['joint', 'gains', 'x'])) + '.'
                   + draw(st.text(max_size=6)) + '.' + draw(st.text(max_size=6))] = \
                draw(hostile_scalar)
        else:
            which = draw(st.sampled_from(['joints', 'actuators']))
            names = list(CONFIGS['index_finger'][which]) + list(CONFIGS['one_dof'][which])
            params[which] = draw(st.lists(st.one_of(st.sampled_from(names),
                                                    st.text(max_size=6)), max_size=5))
    return params


def _renamed(params, which, old, new):
    """Return ``params`` with joint or actuator ``old`` called ``new`` in keys and values."""
    out = {}
    for key, value in params.items():
        parts = key.split('.')
        if which == 'joints' and len(parts) == 3 and parts[1] == old:
            key = f'{parts[0]}.{new}.{parts[2]}'
        if value == old and which == 'actuators' and key.endswith(('.flexor', '.extensor')):
            value = new
        out[key] = value
    out[which] = [new if n == old else n for n in params[which]]
    return out


NAME_CHARS = set('abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_')


def _valid_name(name):
    return isinstance(name, str) and name[:1].isascii() and name[:1].isalpha() \
        and set(name) <= NAME_CHARS


@FUZZ
@given(mutated_parameters())
def test_hand_parameters_build_a_valid_model_or_are_refused(params):
    try:
        model = HandModel.from_parameters(params)
    except TopologyError as exc:
        assert str(exc)
        return
    assert all(map(_valid_name, model.joints + model.actuators))
    assert 0.0 < model.p_max <= 0.2
    for s in model.specs:
        assert math.isfinite(s.theta_min) and s.theta_min < s.theta_max
        assert s.ac is None or 0.0 < s.ac <= model.p_max
        assert s.delay >= 0.0 and all(math.isfinite(g) and g >= 0.0
                                      for g in (s.gains.p, s.gains.i, s.gains.d))
    # and it runs: one cycle on the initial targets
    targets = [s.target if s.target is not None else 0.0 for s in model.specs]
    r = ArAcController(model).step(0.0, targets)
    assert all(0.0 <= p <= model.p_max for p in r.pressure_values)


@FUZZ
@given(st.sampled_from(sorted(CONFIGS)),
       st.dictionaries(st.sampled_from(['joint.hinge.theta_min', 'joint.hinge.theta_max',
                                        'joint.hinge.ac', 'gains.hinge.p', 'joint.mp.ac',
                                        'joint.pip.delay', 'gains.dip.d', 'joint.dip.target',
                                        'joint.mp.flexor']),
                       st.one_of(hostile_scalar, st.floats(-4.0, 4.0)), max_size=4))
def test_live_parameter_changes_give_a_valid_model_or_are_refused(name, changes):
    model = HandModel.from_parameters(CONFIGS[name])
    try:
        new = model.with_parameters(changes)
    except TopologyError:
        return
    ArAcController(model).set_model(new)   # what a live set does next: no other error


@FUZZ
@given(st.fixed_dictionaries({
    'mode': st.one_of(st.sampled_from(['feedforward', 'feedback', 'feedforward_feedback']),
                      st.text(max_size=12)),
    'stale_timeout': st.one_of(st.floats(0.001, 10.0), any_float),
    'stale_policy': st.one_of(st.sampled_from(['feedforward', 'hold', 'vent']),
                              st.text(max_size=12)),
    'antiwindup': st.one_of(st.sampled_from(['back_calculation', 'conditional_integration',
                                             'none']), st.text(max_size=12)),
    'd_filter_tau': st.one_of(st.floats(0.0, 1.0), any_float)}))
def test_controller_config_is_valid_or_refused(values):
    """
    What a parameter set can give (the ROS types: strings, doubles): valid or refused.

    Refused with a ValueError naming the field (ControllerError, or PidGains's for
    ``antiwindup``), which the node's on-set callback returns as the reason.
    """
    try:
        config = ControllerConfig(**values).validate()
    except ValueError as exc:
        assert any(k in str(exc) for k in values), exc
        return
    assert config.stale_timeout > 0.0 and config.d_filter_tau >= 0.0


@FUZZ
@given(st.fixed_dictionaries({k: st.one_of(st.floats(0.0, 10.0), hostile_scalar)
                              for k in ('p', 'i', 'd', 'u_min', 'u_max', 'd_filter_tau')}))
def test_pid_gains_are_valid_or_refused(values):
    try:
        gains = PidGains(**values).validate()
    except ValueError:
        return
    assert gains.u_min < gains.u_max


# -- the node policy cores -------------------------------------------------------------------
driver_ops = st.lists(st.one_of(
    st.tuples(st.just('command'), st.floats(0.0, 0.15), st.one_of(from_ros, from_code),
              st.one_of(st.none(), any_float),
              st.sampled_from(['', 'actuators', 'joints', 'x'])),
    st.tuples(st.just('tick'), st.floats(0.0, 0.15), st.booleans()),
    st.tuples(st.just('sent'), st.floats(0.0, 0.01), st.booleans()),
    st.tuples(st.just('stop'), st.floats(0.0, 0.05)),
    st.tuples(st.just('reset'), st.floats(0.0, 0.05)),
    st.tuples(st.just('deactivate'), st.floats(0.0, 0.05)),
    st.tuples(st.just('activate'), st.floats(0.0, 0.05))), max_size=30)


@FUZZ
@given(driver_ops)
def test_the_valve_driver_core_only_ever_asks_to_send_safe_values(ops):
    """
    The valve driver's core under any commands, ticks, send results, stop/reset, lifecycle.

    Whatever it returns to send is nothing or one finite value in [0, p_max] per actuator;
    from a stop until the reset, only the safe output.
    """
    config = DriverConfig(actuators=tuple(f'a{k}' for k in range(N_GATE)), p_max=GATE_P_MAX,
                          safe_pressure=GATE_SAFE, command_timeout=0.1)
    core = ValveDriverCore(config)
    now = 0.0
    stopped = False
    sends = [core.activate(now)]
    last = None
    for op in ops:
        now += op[1]
        kind = op[0]
        if kind == 'command':
            note(f'on_command({now}, {op[2]!r}, age={op[3]!r}, label={op[4]!r})')
            out = core.on_command(now, op[2], op[3], op[4])
        elif kind == 'tick':
            out = core.on_tick(now, op[2])
        elif kind == 'sent':
            if last:
                core.sent(now, last, op[2], '' if op[2] else 'fuzz: send failed')
            out = NOTHING
        elif kind == 'stop':
            out, stopped = core.stop(now, 'fuzz'), True
        elif kind == 'reset':
            core.reset(now)
            out, stopped = NOTHING, False
        elif kind == 'deactivate':
            out = core.deactivate(now)
        else:
            out = core.activate(now)
        sends.append(out)
        if out:
            last = out
            assert len(out) == N_GATE
            assert all(type(x) is float and math.isfinite(x) and 0.0 <= x <= GATE_P_MAX
                       for x in out), out
            if stopped:
                assert out == (GATE_SAFE,) * N_GATE, f'{out} while stopped'
        core.events.clear()


@FUZZ
@given(st.fixed_dictionaries({
    'actuators': st.one_of(st.lists(st.text(max_size=4), max_size=4).map(tuple),
                           st.just(('a', 'b'))),
    'p_max': st.one_of(st.floats(0.0, 0.3), any_float),
    'safe_pressure': st.one_of(st.floats(0.0, 0.3), any_float),
    'command_timeout': st.one_of(st.floats(0.001, 1.0), any_float),
    'rate_hz': st.one_of(st.floats(1.0, 1000.0), any_float),
    'feedback_timeout': st.one_of(st.floats(0.001, 1.0), any_float),
    'feedback_tolerance': st.one_of(st.floats(0.0, 0.1), any_float),
    'full_scale_mpa': st.one_of(st.just(0.2), st.floats(0.0, 1.0), any_float)}))
def test_the_valve_driver_configuration_is_valid_or_refused(values):
    """What the parameters can give (doubles, string lists): a valid DriverConfig or refused."""
    try:
        config = DriverConfig(**values)
    except ValueError as exc:
        assert str(exc)
        return
    assert len(set(config.actuators)) == len(config.actuators) >= 1
    assert 0.0 < config.p_max <= config.full_scale_mpa
    assert 0.0 <= config.safe_pressure <= config.p_max
    assert config.command_timeout > 0.0 and config.rate_hz > 0.0
    ValveDriverCore(config)


@st.composite
def policy_runs(draw):
    name = draw(st.sampled_from(sorted(CONFIGS)))
    model = HandModel.from_parameters(CONFIGS[name])
    joints = list(model.joints)
    names = st.one_of(st.just(joints), st.permutations(joints),
                      st.lists(st.one_of(st.sampled_from(joints), st.text(max_size=4)),
                               max_size=len(joints) + 1))
    positions = st.lists(st.one_of(st.floats(-4.0, 4.0), any_float), max_size=len(joints) + 1)
    ops = draw(st.lists(st.one_of(
        st.tuples(st.just('measurement'), st.floats(0.0, 0.05), names, positions,
                  st.one_of(st.just(0.0), st.floats(-0.5, 0.5), any_float)),
        st.tuples(st.just('target'), st.floats(0.0, 0.05), names, positions),
        st.tuples(st.just('tick'), st.floats(0.0, 0.05))), max_size=25))
    mode = draw(st.sampled_from(['feedforward', 'feedback', 'feedforward_feedback']))
    return model, mode, ops


@FUZZ
@given(policy_runs())
def test_the_controller_policy_parses_anything_and_commands_within_0_and_p_max(run):
    """
    The controller's target/measurement checks (ControllerPolicy): any names, positions, stamps.

    Each message is refused (counted, with a reason) or runs a cycle whose pressures are
    finite and within [0, p_max]; a stamp more than future_tolerance ahead is never taken.
    """
    model, mode, ops = run
    policy = ControllerPolicy(ArAcController(model, ControllerConfig(mode=mode)),
                              rate_hz=200.0, state_rate_hz=100.0)
    now = 1.0
    for op in ops:
        now += op[1]
        if op[0] == 'measurement':
            stamp = op[4] if op[4] == 0.0 or not math.isfinite(op[4]) else now + op[4]
            note(f'on_measurement({now}, {op[2]!r}, {op[3]!r}, {stamp!r})')
            out = policy.on_measurement(now, op[2], op[3], stamp)
            if math.isfinite(stamp) and stamp - now > policy.future_tolerance:
                assert type(out) is Refused
        elif op[0] == 'target':
            out = policy.on_target(now, op[2], op[3])
        else:
            out = policy.on_tick(now)
        if type(out) is Refused:
            assert out.kind and out.reason
        elif out is not None:
            p = out.result.pressure_values
            assert len(p) == len(model.actuators)
            assert all(math.isfinite(x) and 0.0 <= x <= model.p_max for x in p), p


@FUZZ
@given(st.lists(st.tuples(st.floats(0.0, 0.05), glove_datagrams()), max_size=20),
       st.sampled_from([0.0, 0.5]))
def test_the_bridge_policy_publishes_only_finite_angles_of_the_map(datagrams, max_step):
    """
    The bridge's per-sample rules (BridgePolicy: channel map, jump guard, counts).

    Every sample that decodes is published as one finite angle per joint, or refused
    (``mapping`` for too few channels, ``jump`` for a step the guard refuses).
    """
    cmap = ChannelMap(['a', 'b'], {'a': JointChannel(0), 'b': JointChannel(2, -1.0, 0.1)})
    policy = BridgePolicy(['a', 'b'], cmap.apply_list,
                          JumpGuard(max_step) if max_step > 0 else None,
                          stale_timeout=0.1, startup_grace=5.0)
    now = 1.0
    policy.activate(now)
    for dt, datagram in datagrams:
        now += dt
        try:
            sample = decode_packet(datagram)
        except PacketError:
            continue
        out = policy.on_sample(now, sample)
        if isinstance(out, Refusal):
            assert out.kind in ('mapping', 'jump') and out.reason
            continue
        assert len(out) == 2 and all(type(a) is float and math.isfinite(a) for a in out)
        policy.on_tick(now)
