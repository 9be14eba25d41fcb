"""Raw regulator protocol: the layout and the codec (pure; docs/can_protocol.md)."""

import array
import math

from agonist_ros.devices.can_codec import (
    BYTE_ORDERS, COUNTS_MAX, KIND_DLC, KIND_ERROR_FRAME, KIND_ID_TYPE, KIND_REMOTE,
    KIND_UNKNOWN_ID, ProtocolError, RawCodec, RawLayout)
import can
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

FS = 0.2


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


def test_iter_commands_gives_the_encoded_frames_and_refuses_before_the_first():
    codec = RawCodec(RawLayout(), 25)
    values = [k / 200.0 for k in range(25)]
    lazy = list(codec.iter_commands(values))
    eager = codec.encode_commands(values)
    assert [(f.arbitration_id, bytes(f.data)) for f in lazy] == \
        [(f.arbitration_id, bytes(f.data)) for f in eager]
    with pytest.raises(ValueError, match='not finite'):
        codec.iter_commands(values[:-1] + [math.nan])    # raises in the call, not on next()
