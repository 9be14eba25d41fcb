"""Glove stream: packet codec, channel map, sequence filter, jump guard, UDP receiver."""

import math
import struct
import threading
import time

from agonist_ros.devices.glove_stream import (
    ChannelMap, decode_packet, encode_packet, GloveReceiver, GloveSample, GloveSender,
    HEADER_SIZE, JointChannel, JumpGuard, KIND_COUNT, KIND_MAGIC, KIND_NON_FINITE, KIND_SHORT,
    KIND_UNIT, KIND_VERSION, MappingError, PacketError, SensorBackend, SEQ_MOD, SequenceFilter,
    SeqVerdict)
from agonist_ros.sim.emulators import GloveEmulator
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from waiting import wait_until


# -- packet codec ---------------------------------------------------------------------------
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


# -- channel map ----------------------------------------------------------------------------
def _sample(values, unit='rad'):
    return GloveSample(sequence=0, device_time=0.0, unit=unit, values=tuple(values))


def test_channel_map_sign_offset_scale():
    cmap = ChannelMap.from_dict({
        'dip': {'channel': 2, 'sign': -1, 'offset': 0.1, 'scale': 2.0},
        'pip': {'channel': 0},
        'mp': {'channel': 1, 'offset': -0.5},
    })
    assert cmap.joints == ('dip', 'pip', 'mp')
    angles = cmap.apply(_sample([0.3, 0.2, 0.25]))
    assert angles == pytest.approx([-1 * 2.0 * 0.25 + 0.1, 0.3, 0.2 - 0.5])
    assert cmap.required_channels == 3


def test_channel_map_converts_degrees():
    cmap = ChannelMap.from_dict({'mp': {'channel': 0, 'sign': -1.0}})
    assert cmap.apply(_sample([90.0], unit='deg')) == pytest.approx([-math.pi / 2])


def test_channel_map_from_flat_parameters_and_order():
    params = {'glove.mp.channel': 4, 'glove.mp.sign': -1.0, 'glove.dip.channel': 0,
              'glove.dip.scale': 0.5, 'other.param': 1}
    cmap = ChannelMap.from_flat(params, joints=['dip', 'mp'])
    assert cmap.joints == ('dip', 'mp')
    assert cmap.entries == (JointChannel(0, scale=0.5), JointChannel(4, sign=-1.0))
    with pytest.raises(MappingError, match='sample has 3 channels, the channel map needs 5'):
        cmap.apply(_sample([0.0] * 3))


@pytest.mark.parametrize('d, joints, words', [
    ({'mp': {'channel': -1}}, None, ['mp', 'channel', '-1']),
    ({'mp': {'channel': 0, 'sign': 0.5}}, None, ['sign', '0.5']),
    ({'mp': {'channel': 0, 'scale': 0.0}}, None, ['scale', '0.0', '> 0']),
    ({'mp': {'channel': 0, 'offset': math.nan}}, None, ['offset', 'nan']),
    ({'mp': {'sign': 1.0}}, None, ['mp', 'needs a channel']),
    ({'mp': {'channel': 0, 'gain': 1.0}}, None, ['gain', 'allowed']),
    ({'mp': {'channel': 0}}, ['mp', 'pip'], ['pip']),
    ({'mp': {'channel': 0}, 'xx': {'channel': 1}}, ['mp'], ['unknown joint', 'xx']),
    ({'mp': 3}, None, ['mp', 'mapping']),
    ({}, None, ['at least one joint']),
])
def test_channel_map_validation(d, joints, words):
    with pytest.raises(ValueError) as err:
        ChannelMap.from_dict(d, joints)
    for word in words:
        assert word in str(err.value)


# -- sequence filter ------------------------------------------------------------------------
def test_sequence_filter_drops_duplicates_and_out_of_order():
    f = SequenceFilter()
    verdicts = [f.accept(s, 0.01 * i) for i, s in enumerate([5, 6, 6, 4, 8, 7, 9])]
    assert [v.accepted for v in verdicts] == [True, True, False, False, True, False, True]
    assert verdicts[2] is SeqVerdict.DUPLICATE and verdicts[3] is SeqVerdict.OUT_OF_ORDER
    assert (f.accepted, f.duplicates, f.out_of_order, f.lost) == (4, 1, 2, 1)
    assert f.last_sequence == 9


def test_sequence_filter_wraps_around():
    f = SequenceFilter()
    seqs = [SEQ_MOD - 2, SEQ_MOD - 1, 0, 1, SEQ_MOD - 1]
    verdicts = [f.accept(s, 0.01 * i) for i, s in enumerate(seqs)]
    assert [v.accepted for v in verdicts] == [True, True, True, True, False]
    assert f.lost == 0 and f.out_of_order == 1


def test_sender_restart_after_a_gap_resyncs_at_once():
    f = SequenceFilter(restart_gap=1.0)
    for i in range(1000, 1010):
        assert f.accept(i, i * 0.01).accepted
    assert f.accept(0, 10.09 + 0.5) is SeqVerdict.OUT_OF_ORDER  # no gap yet: a stray packet
    assert f.accept(1, 10.09 + 1.0) is SeqVerdict.RESYNC
    assert f.accept(2, 11.1).accepted and f.restarts == 1 and f.last_sequence == 2


def test_sender_restart_without_a_gap_resyncs_after_consistent_packets():
    f = SequenceFilter(restart_gap=10.0, resync_count=3)
    for i in range(500, 510):
        f.accept(i, 0.0)
    assert f.accept(0, 0.01) is SeqVerdict.OUT_OF_ORDER
    assert f.accept(1, 0.02) is SeqVerdict.OUT_OF_ORDER
    assert f.accept(2, 0.03) is SeqVerdict.RESYNC
    assert f.accept(3, 0.04) is SeqVerdict.ACCEPTED
    assert f.restarts == 1


def test_isolated_late_packets_never_resync():
    f = SequenceFilter(restart_gap=10.0, resync_count=3)
    t = 0.0
    for i in range(100, 200):
        t += 0.01
        assert f.accept(i, t).accepted
        if i % 5 == 0:
            assert not f.accept(i - 3, t).accepted  # a late one
            assert not f.accept(i, t).accepted      # a duplicate
    assert f.restarts == 0 and f.out_of_order == 20 and f.duplicates == 20


def test_repeated_duplicates_never_resync():
    f = SequenceFilter(restart_gap=10.0)
    f.accept(3, 0.0)
    assert all(f.accept(3, 0.0) is SeqVerdict.DUPLICATE for _ in range(10))


# -- jump guard -----------------------------------------------------------------------------
def test_jump_guard_rejects_a_spike():
    g = JumpGuard(max_step_rad=0.2)
    assert g.check([0.0, 0.0]).accepted
    assert g.check([0.1, 0.1]).accepted
    verdict = g.check([0.1, 1.5])
    assert not verdict.accepted and verdict.rejected == (1,)
    assert 'joint 1' in verdict.reason and '0.2' in verdict.reason
    assert g.check([0.15, 0.12]).accepted  # spike gone: back to normal
    assert g.rejected_samples == 1


def test_jump_guard_reacquires_a_real_jump():
    g = JumpGuard(max_step_rad=0.2, reacquire_count=3)
    g.check([0.0, 0.0])
    assert not g.check([0.0, 1.0]).accepted
    assert not g.check([0.05, 1.05]).accepted
    verdict = g.check([0.1, 1.1])
    assert verdict.accepted and verdict.reacquired == (1,)
    assert g.check([0.1, 1.2]).accepted  # tracks from the new level
    assert g.reacquisitions == 1


def test_jump_guard_inconsistent_noise_stays_rejected():
    g = JumpGuard(max_step_rad=0.1, reacquire_count=3)
    g.check([0.0])
    for value in [1.0, -1.0, 1.0, -1.0, 1.0]:
        assert not g.check([value]).accepted
    assert g.check([0.05]).accepted


def test_jump_guard_cannot_lock_out_forever():
    g = JumpGuard(max_step_rad=0.05, reacquire_count=4)
    g.check([0.0, 0.0, 0.0])
    accepted = [g.check([1.0 + 0.01 * k, -1.0, 0.02 * k]).accepted for k in range(10)]
    assert accepted[:3] == [False] * 3 and all(accepted[3:])


def test_jump_guard_validation_and_nan():
    with pytest.raises(ValueError, match='max_step_rad'):
        JumpGuard(0.0)
    with pytest.raises(ValueError, match='reacquire_count'):
        JumpGuard(0.1, reacquire_count=0)
    g = JumpGuard(0.1)
    g.check([0.0])
    verdict = g.check([math.nan])
    assert not verdict.accepted and 'non-finite' in verdict.reason


# -- UDP receiver ---------------------------------------------------------------------------
class _Collector:

    def __init__(self):
        self.samples = []
        self.cond = threading.Condition()

    def __call__(self, sample, t):
        with self.cond:
            self.samples.append((sample, t))
            self.cond.notify_all()

    def wait(self, n, timeout=2.0):
        with self.cond:
            return self.cond.wait_for(lambda: len(self.samples) >= n, timeout=timeout)


def test_receiver_gets_packets_from_sender():
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got) as rx:
        assert isinstance(rx, SensorBackend)
        host, port = rx.address
        assert port > 0
        rx.start()
        t0 = time.monotonic()
        with GloveSender(host, port) as tx:
            for seq in range(5):
                tx.send(seq, 0.01 * seq, [0.1 * seq, -0.1 * seq])
            assert got.wait(5)
        stats = rx.stats()
        assert stats.running and stats.accepted == 5 and stats.received == 5
    assert [s.sequence for s, _ in got.samples] == [0, 1, 2, 3, 4]
    assert all(t >= t0 for _, t in got.samples)
    assert got.samples[3][0].values == pytest.approx((0.3, -0.3))
    assert not rx.stats().running


def test_receiver_counts_malformed_duplicates_and_reordering():
    got = _Collector()
    rx = GloveReceiver('127.0.0.1', 0, expected_channels=2)
    try:
        rx.start(got)
        with GloveSender(*rx.address) as tx:
            tx.send(10, 0.0, [0.0, 0.0])
            tx.send_raw(b'junk')
            tx.send_raw(b'XXXX' + encode_packet(11, 0.0, [0.0, 0.0])[4:])
            tx.send(11, 0.0, [0.0, 0.0, 0.0])      # wrong channel count for this hand
            tx.send(10, 0.0, [0.0, 0.0])           # duplicate
            tx.send(9, 0.0, [0.0, 0.0])            # late
            tx.send(12, 0.0, [1.0, 1.0])
            assert got.wait(2)
            assert wait_until(lambda: rx.stats().received == 7)
        stats = rx.stats()
    finally:
        rx.close()
    assert [s.sequence for s, _ in got.samples] == [10, 12]
    assert stats.malformed == 3
    assert stats.malformed_by_kind == {KIND_SHORT: 1, KIND_MAGIC: 1, KIND_COUNT: 1}
    assert (stats.duplicates, stats.out_of_order, stats.lost) == (1, 1, 1)


def test_receiver_survives_a_failing_callback():
    calls = []

    def bad(sample, t):
        calls.append(sample.sequence)
        if sample.sequence == 0:
            raise RuntimeError('boom')

    with GloveReceiver('127.0.0.1', 0, bad) as rx:
        rx.start()
        with GloveSender(*rx.address) as tx:
            tx.send(0, 0.0, [0.0])
            tx.send(1, 0.0, [0.0])
            assert wait_until(lambda: len(calls) == 2)
        stats = rx.stats()
        assert stats.callback_errors == 1 and 'boom' in stats.last_error


def test_receiver_close_is_prompt_and_idempotent():
    rx = GloveReceiver('127.0.0.1', 0, lambda s, t: None, poll_timeout=0.05)
    rx.start()
    t0 = time.monotonic()
    rx.close()
    assert time.monotonic() - t0 < 1.0
    rx.close()
    assert not rx.stats().running
    with pytest.raises(RuntimeError, match='closed'):
        rx.start()


def test_receiver_bind_error_names_the_address():
    with GloveReceiver('127.0.0.1', 0) as first:
        port = first.address[1]
        with pytest.raises(OSError, match=f'127.0.0.1:{port}'):
            GloveReceiver('127.0.0.1', port)
    with GloveReceiver('127.0.0.1', 0) as rx, pytest.raises(ValueError, match='on_sample'):
        rx.start()


def test_glove_emulator_sequences_units_and_wraparound():
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got) as rx:
        rx.start()
        with GloveEmulator(*rx.address, n_channels=2, unit='deg',
                           start_sequence=SEQ_MOD - 1) as emu:
            assert emu.send_angles([math.pi / 2, -0.5], device_time=1.0) == SEQ_MOD - 1
            assert emu.send_angles([0.0, 0.1]) == 0  # wraps
            assert emu.next_sequence == 1
            assert got.wait(2)
    first, _ = got.samples[0]
    assert first.unit == 'deg' and first.device_time == 1.0
    assert first.values_rad() == pytest.approx([math.pi / 2, -0.5], abs=1e-6)
    assert [s.sequence for s, _ in got.samples] == [SEQ_MOD - 1, 0]


def test_glove_emulator_restart_is_resynced_by_the_receiver():
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got,
                       sequence_filter=SequenceFilter(restart_gap=10.0, resync_count=3)) as rx:
        rx.start()
        with GloveEmulator(*rx.address, n_channels=1, start_sequence=1000) as emu:
            for _ in range(3):
                emu.send_angles([0.1])
            assert got.wait(3)
            emu.restart(0)  # the exporter restarted: 0, 1 are dropped, 2 resyncs
            for _ in range(4):
                emu.send_angles([0.2])
            assert got.wait(5)
        assert wait_until(lambda: rx.stats().received == 7)
        stats = rx.stats()
    assert [s.sequence for s, _ in got.samples] == [1000, 1001, 1002, 2, 3]
    assert stats.restarts == 1 and stats.out_of_order == 2


def test_glove_emulator_validation():
    with pytest.raises(ValueError, match='unit'):
        GloveEmulator('127.0.0.1', 9, 2, unit='grad')
    with GloveEmulator('127.0.0.1', 9, 2) as emu:
        with pytest.raises(ValueError, match='expected 2 angles'):
            emu.send_angles([0.0])
