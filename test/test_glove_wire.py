"""Glove stream wire format: encoder, decoder, malformed packets (docs/sensor_stream.md)."""

import math
import struct

from agonist_ros.devices.glove_wire import (
    decode_packet, encode_packet, GloveSample, HEADER_SIZE, KIND_COUNT, KIND_MAGIC,
    KIND_NON_FINITE, KIND_SHORT, KIND_UNIT, KIND_VERSION, PacketError, SEQ_MOD)
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest


def test_round_trip():
    data = encode_packet(42, 12.5, [0.0, -1.25, 0.5], unit='rad')
    assert len(data) == HEADER_SIZE + 3 * 4 == 32
    sample = decode_packet(data)
    assert sample == GloveSample(sequence=42, device_time=12.5, unit='rad',
                                 values=(0.0, -1.25, 0.5))


def test_byte_layout_matches_the_documentation():
    # docs/sensor_stream.md worked example
    data = encode_packet(0x01020304, 1.5, [1.0, -2.0], unit='deg')
    expected = (b'AGLV' + bytes([1, 1]) + bytes([2, 0]) + bytes([4, 3, 2, 1])
                + struct.pack('<d', 1.5) + bytes.fromhex('0000803f') + bytes.fromhex('000000c0'))
    assert data == expected
    assert decode_packet(expected).values_rad() == pytest.approx(np.deg2rad([1.0, -2.0]))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, SEQ_MOD - 1), st.floats(-1e9, 1e9),
       st.lists(st.floats(-10.0, 10.0, width=32), min_size=1, max_size=40),
       st.sampled_from(['rad', 'deg']))
def test_round_trip_property(seq, t, values, unit):
    sample = decode_packet(encode_packet(seq, t, values, unit))
    assert sample.sequence == seq and sample.device_time == t and sample.unit == unit
    assert list(sample.values) == values


def _good():
    return encode_packet(7, 1.0, [0.1, 0.2, 0.3])


@pytest.mark.parametrize('data, kind, words', [
    (b'', KIND_SHORT, ['0 bytes', '20']),
    (_good()[:HEADER_SIZE - 1], KIND_SHORT, ['19 bytes']),
    (b'XGLV' + _good()[4:], KIND_MAGIC, ["b'XGLV'", "b'AGLV'"]),
    (_good()[:4] + bytes([2]) + _good()[5:], KIND_VERSION, ['version 2', 'reads 1']),
    (_good()[:5] + bytes([9]) + _good()[6:], KIND_UNIT, ['unit code 9']),
    (_good()[:-1], KIND_COUNT, ['31 bytes', '3 channels', 'expected 32']),
    (_good() + b'\0\0\0\0', KIND_COUNT, ['36 bytes', 'expected 32']),
    (_good()[:6] + struct.pack('<H', 0) + _good()[8:HEADER_SIZE], KIND_COUNT, ['count 0']),
    (_good()[:6] + struct.pack('<H', 4) + _good()[8:], KIND_COUNT, ['4 channels']),
    (_good()[:HEADER_SIZE + 4] + struct.pack('<f', math.nan) + _good()[-4:],
     KIND_NON_FINITE, ['channel 1', 'nan']),
    (_good()[:HEADER_SIZE] + struct.pack('<f', math.inf) + _good()[HEADER_SIZE + 4:],
     KIND_NON_FINITE, ['channel 0', 'inf']),
    (_good()[:12] + struct.pack('<d', math.nan) + _good()[HEADER_SIZE:],
     KIND_NON_FINITE, ['device time']),
])
def test_malformed_packets(data, kind, words):
    with pytest.raises(PacketError) as err:
        decode_packet(data)
    assert err.value.kind == kind
    for word in words:
        assert word in str(err.value)


@pytest.mark.parametrize('args, words', [
    ((-1, 0.0, [0.0]), ['sequence', '-1']),
    ((SEQ_MOD, 0.0, [0.0]), ['sequence', str(SEQ_MOD)]),
    ((0, math.nan, [0.0]), ['device_time', 'nan']),
    ((0, 0.0, []), ['channel count 0']),
    ((0, 0.0, [0.0, math.inf]), ['values[1]', 'inf']),
    ((0, 0.0, [1e39]), ['values[0]', 'float32']),
])
def test_encode_validation(args, words):
    with pytest.raises(ValueError) as err:
        encode_packet(*args)
    for word in words:
        assert word in str(err.value)
    with pytest.raises(ValueError, match="unit must be one of \\['deg', 'rad'\\]"):
        encode_packet(0, 0.0, [0.0], unit='grad')
