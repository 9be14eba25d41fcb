"""Raw regulator protocol: layout, codec, ValveBus and the regulator emulator (virtual CAN)."""

import array
import math
import time
import uuid

from agonist_ros.devices.can_valves import (
    BusHealth, BYTE_ORDERS, COUNTS_MAX, KIND_DLC, KIND_ERROR_FRAME, KIND_ID_TYPE, KIND_REMOTE,
    KIND_UNKNOWN_ID, ProtocolError, RawCodec, RawLayout, ValveBus, ValveBusError)
from agonist_ros.sim.emulators import RegulatorEmulator
import can
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from waiting import wait_until

FS = 0.2


def _channel():
    return f'agonist-test-{uuid.uuid4().hex}'


# -- layout ---------------------------------------------------------------------------------
def test_layout_defaults():
    layout = RawLayout()
    assert layout.command_base_id == 0x200
    assert layout.feedback_base_id == 0x280
    assert layout.channels_per_frame == 4
    assert layout.full_scale_mpa == pytest.approx(0.2)
    assert layout.byte_order == 'little'
    assert layout.is_extended_id is False
    assert layout.channel_map is None
    assert layout.bytes_per_frame == 8


@pytest.mark.parametrize('kwargs, words', [
    ({'byte_order': 'middle'}, ['byte_order', 'middle']),
    ({'channels_per_frame': 0}, ['channels_per_frame', '0', '[1, 4]']),
    ({'channels_per_frame': 5}, ['channels_per_frame', '5', '[1, 4]']),
    ({'full_scale_mpa': 0.0}, ['full_scale_mpa', '0.0']),
    ({'full_scale_mpa': -0.2}, ['full_scale_mpa', '-0.2']),
    ({'full_scale_mpa': math.nan}, ['full_scale_mpa', 'nan']),
    ({'full_scale_mpa': math.inf}, ['full_scale_mpa', 'inf']),
    ({'command_base_id': 0x800}, ['command_base_id', '2048', '2047']),
    ({'command_base_id': -1}, ['command_base_id', '-1']),
    ({'feedback_base_id': 0x800}, ['feedback_base_id', '2048']),
    ({'channel_map': (0, 1, 1)}, ['channel_map', '[1]']),
    ({'channel_map': (0, -1)}, ['channel_map[1]', '-1']),
    ({'channel_map': ()}, ['channel_map']),
    ({'is_extended_id': 1}, ['is_extended_id']),
    ({'command_base_id': True}, ['command_base_id']),
])
def test_layout_validation_names_field_and_value(kwargs, words):
    with pytest.raises(ValueError) as err:
        RawLayout(**kwargs)
    for word in words:
        assert word in str(err.value)


def test_extended_ids_allow_29_bits():
    layout = RawLayout(command_base_id=0x18FF0000, feedback_base_id=0x18FE0000,
                       is_extended_id=True)
    frames = RawCodec(layout, 4).encode_commands([0.0] * 4)
    assert frames[0].arbitration_id == 0x18FF0000 and frames[0].is_extended_id


def test_from_dict_parameter_style():
    layout = RawLayout.from_dict({
        'command_base_id': '0x300', 'feedback_base_id': -1, 'channels_per_frame': 2,
        'full_scale_mpa': 1, 'byte_order': 'big', 'channel_map': []})
    assert layout == RawLayout(command_base_id=0x300, feedback_base_id=None,
                               channels_per_frame=2, full_scale_mpa=1.0, byte_order='big')
    assert RawLayout.from_dict({}) == RawLayout()
    assert RawLayout.from_dict({'channel_map': [3, 2, 1, 0]}).channel_map == (3, 2, 1, 0)


@pytest.mark.parametrize('d, words', [
    ({'command_id': 0x200}, ['command_id', 'allowed']),
    ({'command_base_id': 'x200'}, ['command_base_id', 'x200']),
    ({'channel_map': 'abc'}, ['channel_map']),
])
def test_from_dict_rejects(d, words):
    with pytest.raises(ValueError) as err:
        RawLayout.from_dict(d)
    for word in words:
        assert word in str(err.value)


# -- codec ----------------------------------------------------------------------------------
def test_frame_count_for_the_hand():
    codec = RawCodec(RawLayout(), 25)
    assert codec.n_frames == 7
    frames = codec.encode_commands([0.1] * 25)
    assert [f.arbitration_id for f in frames] == list(range(0x200, 0x207))
    assert all(f.dlc == 8 and not f.is_extended_id for f in frames)
    # frame 6 carries actuator 24 in slot 0, the three unused slots are 0 counts
    assert frames[6].data[2:] == bytes(6)


@pytest.mark.parametrize('kwargs, n, words', [
    ({'command_base_id': 0x200, 'feedback_base_id': 0x203}, 25, ['overlap', '0x200', '0x203']),
    ({'command_base_id': 0x7FE}, 12, ['command_base_id', '0x7FF']),
    ({'channel_map': (0, 1)}, 3, ['channel_map', '2', 'n_channels = 3']),
])
def test_codec_validation(kwargs, n, words):
    with pytest.raises(ValueError) as err:
        RawCodec(RawLayout(**kwargs), n)
    for word in words:
        assert word in str(err.value)


def test_byte_level_frame_matches_the_documented_layout():
    # docs/can_protocol.md, worked example: counts 0x0000, 0x1234, 0x8000, 0xFFFF
    codec = RawCodec(RawLayout(), 4)
    counts = [0x0000, 0x1234, 0x8000, 0xFFFF]
    pressures = [c * FS / COUNTS_MAX for c in counts]
    (msg,) = codec.encode_commands(pressures)
    assert msg.arbitration_id == 0x200
    assert msg.is_extended_id is False
    assert msg.dlc == 8
    assert bytes(msg.data) == bytes([0x00, 0x00, 0x34, 0x12, 0x00, 0x80, 0xFF, 0xFF])


def test_big_endian_is_a_config_change():
    counts = [0x0000, 0x1234, 0x8000, 0xFFFF]
    pressures = [c * FS / COUNTS_MAX for c in counts]
    codec = RawCodec(RawLayout(byte_order='big'), 4)
    (msg,) = codec.encode_commands(pressures)
    assert bytes(msg.data) == bytes([0x00, 0x00, 0x12, 0x34, 0x80, 0x00, 0xFF, 0xFF])
    (fb,) = codec.encode_feedback(pressures)
    assert fb.arbitration_id == 0x280
    decoded = codec.decode_feedback(fb)
    np.testing.assert_allclose(decoded.slot_values, pressures, atol=1e-15)


def test_quantisation_rounds_to_nearest_count():
    codec = RawCodec(RawLayout(), 4)
    lsb = FS / COUNTS_MAX
    counts = codec.to_counts([0.49 * lsb, 0.51 * lsb, 1000.4 * lsb, FS - 0.4 * lsb])
    assert counts.tolist() == [0, 1, 1000, COUNTS_MAX]


@pytest.mark.parametrize('full_scale, p_max', [(0.2, 0.2), (0.5, 0.2), (1.0, 0.2)])
def test_round_trip_at_boundaries(full_scale, p_max):
    codec = RawCodec(RawLayout(full_scale_mpa=full_scale), 3)
    values = [0.0, p_max, full_scale]
    for encode, decode in ((codec.encode_commands, codec.decode_command),
                           (codec.encode_feedback, codec.decode_feedback)):
        (msg,) = encode(values)
        frame = decode(msg)
        assert frame.frame_index == 0
        got = dict(frame.channels)
        assert got[0] == 0.0
        assert got[2] == full_scale  # full scale is exactly 0xFFFF
        assert abs(got[1] - p_max) <= full_scale / COUNTS_MAX / 2
        assert frame.slot_values[3] == 0.0  # unused slot


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, FS), min_size=1, max_size=25),
       st.sampled_from(['little', 'big']), st.integers(1, 4))
def test_round_trip_property(values, byte_order, cpf):
    codec = RawCodec(RawLayout(byte_order=byte_order, channels_per_frame=cpf), len(values))
    out = np.full(len(values), np.nan)
    frames = codec.encode_feedback(values)
    assert len(frames) == codec.n_frames == math.ceil(len(values) / cpf)
    for msg in frames:
        assert msg.dlc == 2 * cpf
        for actuator, value in codec.decode_feedback(msg).channels:
            out[actuator] = value
    assert np.all(np.abs(out - values) <= FS / COUNTS_MAX / 2 + 1e-15)


def test_channel_map_places_actuators_in_wire_slots():
    # actuator 0 -> slot 5 (frame 1, position 1), actuator 1 -> slot 0, actuator 2 -> slot 3
    codec = RawCodec(RawLayout(channel_map=(5, 0, 3)), 3)
    lsb = FS / COUNTS_MAX
    frames = codec.encode_commands([1 * lsb, 2 * lsb, 3 * lsb])
    assert len(frames) == 2
    assert bytes(frames[0].data) == bytes([2, 0, 0, 0, 0, 0, 3, 0])
    assert bytes(frames[1].data) == bytes([0, 0, 1, 0, 0, 0, 0, 0])
    assert codec.decode_command(frames[1]).channels == ((0, lsb),)


def _reference_frames(layout, n, pressures, base_id):
    """Encode the raw layout the plain way: numpy rint per actuator, to_bytes per slot."""
    cpf = layout.channels_per_frame
    scale = COUNTS_MAX / layout.full_scale_mpa
    counts = np.minimum(np.rint(np.asarray(pressures, dtype=float) * scale), COUNTS_MAX)
    slots = list(layout.channel_map) if layout.channel_map is not None else list(range(n))
    n_frames = max(slots) // cpf + 1
    wire = [0] * (n_frames * cpf)
    for actuator, slot in enumerate(slots):
        wire[slot] = int(counts[actuator])
    return [(base_id + k, b''.join(c.to_bytes(2, layout.byte_order)
                                   for c in wire[k * cpf:(k + 1) * cpf]), layout.is_extended_id)
            for k in range(n_frames)]


def _frames(msgs):
    for msg in msgs:
        assert type(msg.data) is bytearray and msg.dlc == len(msg.data)
        assert not (msg.is_remote_frame or msg.is_error_frame or msg.is_fd)
    return [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in msgs]


@st.composite
def _layout_and_pressures(draw):
    n = draw(st.integers(1, 25))
    cpf = draw(st.integers(1, 4))
    full_scale = draw(st.sampled_from([FS, 0.5, 1.0, 0.3, 65535.0 / 1024]))
    channel_map = None
    if draw(st.booleans()):   # a permutation of wire slots, maybe with unused ones
        channel_map = tuple(draw(st.permutations(range(n + draw(st.integers(0, 6)))))[:n])
    layout = RawLayout(command_base_id=draw(st.sampled_from([0x0, 0x200, 0x1F0])),
                       feedback_base_id=0x400, channels_per_frame=cpf,
                       full_scale_mpa=full_scale, byte_order=draw(st.sampled_from(BYTE_ORDERS)),
                       is_extended_id=draw(st.booleans()), channel_map=channel_map)
    lsb = full_scale / COUNTS_MAX
    # any value in range, and values on and next to the rounding boundaries (k + 0.5) LSB
    count_value = st.builds(lambda k, f: min(full_scale, (k + f) * lsb),
                            st.integers(0, COUNTS_MAX),
                            st.sampled_from([0.0, 0.5, 0.5 - 1e-9, 0.5 + 1e-9, 1.5]))
    value = st.one_of(st.floats(0.0, full_scale), count_value,
                      st.sampled_from([0.0, -0.0, full_scale, full_scale / 2]))
    return layout, n, draw(st.lists(value, min_size=n, max_size=n))


@settings(max_examples=400, deadline=None)
@given(_layout_and_pressures(), st.sampled_from(['list', 'tuple', 'ndarray', 'array']))
def test_encoding_matches_a_reference_encoder(case, form):
    layout, n, pressures = case
    values = {'list': list, 'tuple': tuple, 'ndarray': np.array,
              'array': lambda v: array.array('d', v)}[form](pressures)
    codec = RawCodec(layout, n)
    assert _frames(codec.encode_commands(values)) == _reference_frames(
        layout, n, pressures, layout.command_base_id)
    assert _frames(codec.encode_feedback(values)) == _reference_frames(
        layout, n, pressures, layout.feedback_base_id)
    counts = codec.to_counts(values)
    assert type(counts) is np.ndarray and counts.dtype == np.int64 and counts.shape == (n,)
    scale = COUNTS_MAX / layout.full_scale_mpa
    expected = np.minimum(np.rint(np.asarray(pressures) * scale), COUNTS_MAX).astype(np.int64)
    assert counts.tolist() == expected.tolist()


def test_odd_inputs_encode_like_their_float_values():
    codec = RawCodec(RawLayout(channel_map=(2, 0, 5)), 3)
    lsb = FS / COUNTS_MAX
    expected = _frames(codec.encode_commands([1.0 * lsb, 0.0, FS]))
    for values in ([1.0 * lsb, 0, FS], [1.0 * lsb, False, FS], np.array([1.0 * lsb, 0.0, FS]),
                   np.array([1.0 * lsb, 0.0, FS])[::1], np.array([[1.0 * lsb, 0.0, FS]])[0],
                   [np.float64(lsb), 0.0, FS], (lsb, 0.0, FS)):
        assert _frames(codec.encode_commands(values)) == expected
    assert codec.to_counts([lsb, 0, FS]).tolist() == [1, 0, COUNTS_MAX]


@pytest.mark.parametrize('value, words', [
    (math.nan, ['pressure[1]', 'nan', 'not finite']),
    (math.inf, ['pressure[1]', 'inf']),
    (-math.inf, ['pressure[1]', '-inf']),
    (-1e-6, ['pressure[1]', '-1e-06', '[0, 0.2]']),
    (FS + 1e-9, ['pressure[1]', '[0, 0.2]']),
])
def test_encode_refuses_values_the_gate_should_have_clamped(value, words):
    codec = RawCodec(RawLayout(), 4)
    with pytest.raises(ValueError) as err:
        codec.encode_commands([0.0, value, 0.0, 0.0])
    for word in words:
        assert word in str(err.value)


def test_encode_refuses_wrong_length():
    with pytest.raises(ValueError, match='expected 4 pressures'):
        RawCodec(RawLayout(), 4).encode_commands([0.0] * 3)


@pytest.mark.parametrize('values, message', [
    (array.array('d', [0.0, -1e-6, 0.0, 0.0]),
     'pressure[1] = np.float64(-1e-06) MPa is outside [0, 0.2] MPa'),
    (np.array([0.0, 0.0, math.nan, 0.0]), 'pressure[2] = nan is not finite'),
    ((0.0, 0.0, 0.0, math.inf), 'pressure[3] = inf is not finite'),
    ([1e308, 1e308, 0.0, 0.0], 'pressure[0] = np.float64(1e+308) MPa is outside'),
    (np.zeros(5), 'expected 4 pressures, got shape (5,)'),
    (array.array('d', [0.0] * 3), 'expected 4 pressures, got shape (3,)'),
    ([[0.0] * 4], 'expected 4 pressures, got shape (1, 4)'),
])
def test_encode_error_messages_for_every_input_form(values, message):
    codec = RawCodec(RawLayout(), 4)
    for call in (codec.encode_commands, codec.encode_feedback, codec.to_counts):
        with pytest.raises(ValueError) as err:
            call(values)
        assert message in str(err.value)


def _fb(arbitration_id=0x280, data=bytes(8), **kwargs):
    kwargs.setdefault('is_extended_id', False)  # can.Message defaults to extended IDs
    return can.Message(arbitration_id=arbitration_id, data=data, **kwargs)


@pytest.mark.parametrize('msg, kind', [
    (_fb(data=bytes(7)), KIND_DLC),
    (_fb(data=bytes(2)), KIND_DLC),
    (_fb(data=b''), KIND_DLC),
    (_fb(arbitration_id=0x282), KIND_UNKNOWN_ID),  # only 2 frames for 5 channels
    (_fb(arbitration_id=0x27F), KIND_UNKNOWN_ID),
    (_fb(arbitration_id=0x200), KIND_UNKNOWN_ID),  # a command frame is not feedback
    (_fb(is_extended_id=True), KIND_ID_TYPE),
    (can.Message(arbitration_id=0x280, is_remote_frame=True, dlc=8, is_extended_id=False),
     KIND_REMOTE),
    (can.Message(arbitration_id=0x280, is_error_frame=True), KIND_ERROR_FRAME),
])
def test_decode_malformed_raises_protocol_error(msg, kind):
    codec = RawCodec(RawLayout(), 5)
    with pytest.raises(ProtocolError) as err:
        codec.decode_feedback(msg)
    assert err.value.kind == kind
    assert err.value.detail


def test_feedback_disabled_layout():
    codec = RawCodec(RawLayout(feedback_base_id=None), 4)
    with pytest.raises(ProtocolError) as err:
        codec.decode_feedback(_fb())
    assert err.value.kind == KIND_UNKNOWN_ID
    with pytest.raises(ValueError, match='feedback is disabled'):
        codec.encode_feedback([0.0] * 4)


# -- ValveBus + RegulatorEmulator on a virtual bus ------------------------------------------
@pytest.fixture
def rig():
    channel = _channel()
    layout = RawLayout()
    emulator = RegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, 6)
    valves = ValveBus(layout, 6, 'virtual', channel, bitrate=500000)
    valves.open()
    yield valves, emulator, channel
    valves.close()
    emulator.close()


def test_send_reaches_the_emulator(rig):
    valves, emulator, _ = rig
    assert valves.health is BusHealth.OK
    target = [0.0, 0.05, 0.1, 0.15, 0.2, 0.2]
    assert valves.send(target) is True
    assert emulator.wait_for_frames(2, timeout=2.0)
    commanded, stamp = emulator.commanded()
    np.testing.assert_allclose(commanded, target, atol=FS / COUNTS_MAX)
    assert stamp is not None
    assert emulator.stats()['frames_by_index'] == [1, 1]
    assert valves.status().frames_sent == 2


def test_emulator_feedback_reaches_valve_bus(rig):
    valves, emulator, _ = rig
    assert valves.latest_feedback() is None
    t0 = time.monotonic()
    actual = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
    emulator.send_feedback(actual)
    assert wait_until(lambda: valves.status().feedback_frames >= 2)
    fb = valves.latest_feedback()
    np.testing.assert_allclose(fb.pressures, actual, atol=FS / COUNTS_MAX)
    assert fb.latest_stamp >= t0 and fb.oldest_stamp >= t0
    assert np.all(np.isfinite(fb.stamps))


def test_partial_feedback_leaves_nan(rig):
    valves, _, channel = rig
    with can.Bus(interface='virtual', channel=channel) as regulator:
        regulator.send(_fb(data=bytes([0, 0x80] * 4)))  # frame 0 only
        assert wait_until(lambda: valves.status().feedback_frames >= 1)
    fb = valves.latest_feedback()
    np.testing.assert_allclose(fb.pressures[:4], 0x8000 * FS / COUNTS_MAX)
    assert np.isnan(fb.pressures[4:]).all() and math.isnan(fb.oldest_stamp)


def test_malformed_feedback_is_counted_not_fatal(rig):
    valves, emulator, channel = rig
    with can.Bus(interface='virtual', channel=channel) as other:
        other.send(_fb(data=bytes(3)))                       # wrong DLC
        other.send(_fb(arbitration_id=0x281, data=bytes(6)))
        other.send(_fb(arbitration_id=0x123))                # foreign device: filtered
        other.send(_fb(is_extended_id=True))                 # wrong id type
        assert wait_until(lambda: valves.status().malformed_frames == 3
                          and valves.status().foreign_frames == 0)
    status = valves.status()
    assert status.malformed_by_kind == {KIND_DLC: 2, KIND_ID_TYPE: 1}
    assert status.health is BusHealth.OK and valves.latest_feedback() is None
    emulator.send_feedback([0.1] * 6)
    assert wait_until(lambda: valves.status().feedback_frames == 2)


def test_dead_bus_reports_error_and_reconnect_recovers(rig):
    valves, emulator, _ = rig
    valves.bus.shutdown()  # the interface goes away under the driver
    assert valves.send([0.1] * 6) is False
    status = valves.status()
    assert status.health is BusHealth.ERROR
    assert 'closed' in status.last_error and status.send_failures == 1
    assert valves.send([0.1] * 6) is False  # no further attempts while in ERROR
    assert valves.status().send_failures == 1
    assert valves.maybe_reconnect(now=10.0) is True
    status = valves.status()
    assert status.health is BusHealth.OK and status.last_error == ''
    assert status.reconnects == 1
    assert valves.send([0.05] * 6) is True
    assert emulator.wait_for_frames(2, timeout=2.0)
    np.testing.assert_allclose(emulator.commanded()[0], 0.05, atol=FS / COUNTS_MAX)
    emulator.send_feedback([0.07] * 6)
    assert wait_until(lambda: valves.status().feedback_frames >= 2)


def test_receive_thread_failure_sets_error_without_sending(rig):
    valves, _, _ = rig
    valves.bus.shutdown()
    assert wait_until(lambda: valves.health is BusHealth.ERROR)
    status = valves.status()
    assert status.receive_errors >= 1 and 'receive failed' in status.last_error
    assert valves.maybe_reconnect(now=0.0) is True
    assert valves.health is BusHealth.OK


def test_reconnect_backoff_doubles_up_to_the_cap():
    channel = _channel()
    attempts = []
    fail = {'on': False}

    def factory(**kwargs):
        attempts.append(kwargs)
        if fail['on']:
            raise can.CanInitializationError('no such device')
        return can.Bus(**kwargs)

    valves = ValveBus(RawLayout(), 4, 'virtual', channel, backoff_initial=0.5,
                      backoff_max=2.0, bus_factory=factory)
    try:
        valves.open()
        fail['on'] = True
        valves.bus.shutdown()
        valves.send([0.0] * 4)
        assert valves.health is BusHealth.ERROR
        tried = []
        for now in np.arange(0.0, 8.01, 0.1):
            before = len(attempts)
            assert valves.maybe_reconnect(float(now)) is False
            if len(attempts) > before:
                tried.append(round(float(now), 1))
        # immediately, then after 0.5, 1, 2, 2, 2 s (capped)
        assert tried == [0.0, 0.5, 1.5, 3.5, 5.5, 7.5]
        status = valves.status()
        assert status.reconnect_attempts == 6 and status.health is BusHealth.ERROR
        assert 'no such device' in status.last_error
        fail['on'] = False
        assert valves.maybe_reconnect(7.6) is False  # still waiting for 9.5
        assert valves.maybe_reconnect(9.5) is True
        assert valves.health is BusHealth.OK
        assert valves.maybe_reconnect(9.6) is False  # nothing to do when OK
    finally:
        valves.close()
    assert all(a['channel'] == channel for a in attempts)


def test_open_failure_is_clear():
    valves = ValveBus(RawLayout(), 4, 'no_such_interface', 'can9')
    with pytest.raises(ValveBusError) as err:
        valves.open()
    assert 'no_such_interface' in str(err.value) and 'can9' in str(err.value)
    assert valves.health is BusHealth.ERROR
    assert valves.send([0.0] * 4) is False


def test_closed_bus_send_and_close_idempotent():
    valves = ValveBus(RawLayout(), 4, 'virtual', _channel())
    assert valves.health is BusHealth.CLOSED
    assert valves.send([0.0] * 4) is False
    with pytest.raises(ValueError, match='pressure\\[0\\]'):
        valves.send([math.nan, 0.0, 0.0, 0.0])  # encoding errors raise even when closed
    valves.open()
    valves.close()
    valves.close()
    assert valves.health is BusHealth.CLOSED and valves.bus is None


def test_close_stops_the_notifier_thread_promptly():
    with ValveBus(RawLayout(), 4, 'virtual', _channel(), notifier_timeout=0.05) as valves:
        notifier = valves._notifier
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 1.0
    assert notifier.stopped


@pytest.mark.parametrize('kwargs, words', [
    ({'backoff_initial': 0.0}, ['backoff_initial', '0.0']),
    ({'backoff_initial': 2.0, 'backoff_max': 1.0}, ['backoff_max', 'backoff_initial']),
    ({'send_timeout': math.nan}, ['send_timeout']),
    ({'bitrate': 0}, ['bitrate', '0']),
])
def test_valve_bus_validation(kwargs, words):
    with pytest.raises(ValueError) as err:
        ValveBus(RawLayout(), 4, 'virtual', 'x', **kwargs)
    for word in words:
        assert word in str(err.value)


def test_emulator_on_a_caller_owned_bus_and_malformed_commands():
    channel = _channel()
    with can.Bus(interface='virtual', channel=channel) as bus, \
            can.Bus(interface='virtual', channel=channel) as driver:
        emulator = RegulatorEmulator(bus, RawLayout(), 4)
        driver.send(can.Message(arbitration_id=0x200, data=bytes(5), is_extended_id=False))
        driver.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
        for msg in RawCodec(RawLayout(), 4).encode_commands([0.2, 0.0, 0.1, 0.0]):
            driver.send(msg)
        assert emulator.wait_for_frames(1, timeout=2.0)
        assert wait_until(lambda: emulator.stats()['malformed'] == 1)
        stats = emulator.stats()
        assert stats['foreign'] == 1 and 'dlc' in stats['last_error']
        np.testing.assert_allclose(emulator.commanded()[0], [0.2, 0.0, 0.1, 0.0],
                                   atol=FS / COUNTS_MAX)
        emulator.close()
        driver.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
    # the caller's bus was not shut down by the emulator
    assert emulator.stats()['frames'] == 1


def test_emulator_feedback_clamps_like_a_sensor_and_refuses_nan(rig):
    valves, emulator, _ = rig
    emulator.send_feedback([-0.01, 0.3, 0.1, 0.1, 0.1, 0.1])
    assert wait_until(lambda: valves.status().feedback_frames >= 2)
    assert valves.latest_feedback().pressures[:2].tolist() == [0.0, FS]
    with pytest.raises(ValueError, match='actual_pressures\\[2\\]'):
        emulator.send_feedback([0.0, 0.0, math.nan, 0.0, 0.0, 0.0])


def test_hand_sized_layout_end_to_end():
    channel = _channel()
    layout = RawLayout(byte_order='big', channel_map=tuple(reversed(range(25))))
    with RegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, 25) as emu, \
            ValveBus(layout, 25, 'virtual', channel) as valves:
        target = np.linspace(0.0, FS, 25)
        assert valves.send(target)
        assert emu.wait_for_frames(7, timeout=2.0)
        np.testing.assert_allclose(emu.commanded()[0], target, atol=FS / COUNTS_MAX)
        emu.send_feedback(target[::-1])
        assert wait_until(lambda: valves.status().feedback_frames >= 7)
        np.testing.assert_allclose(valves.latest_feedback().pressures, target[::-1],
                                   atol=FS / COUNTS_MAX)


def test_iter_commands_gives_the_encoded_frames_and_refuses_before_the_first():
    codec = RawCodec(RawLayout(), 25)
    values = [k / 200.0 for k in range(25)]
    lazy = list(codec.iter_commands(values))
    eager = codec.encode_commands(values)
    assert [(f.arbitration_id, bytes(f.data)) for f in lazy] == \
        [(f.arbitration_id, bytes(f.data)) for f in eager]
    with pytest.raises(ValueError, match='not finite'):
        codec.iter_commands(values[:-1] + [math.nan])    # raises in the call, not on next()
