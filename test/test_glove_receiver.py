"""GloveReceiver over UDP on 127.0.0.1 against GloveSender and the glove emulator."""

import math
import socket
import threading
import time

from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.glove_sender import GloveSender
from agonist_ros.devices.glove_wire import (
    encode_packet, KIND_COUNT, KIND_MAGIC, KIND_SHORT, SEQ_MOD)
from agonist_ros.devices.sensor_backend import SensorBackend
from agonist_ros.devices.sequence_filter import SequenceFilter
from agonist_ros.sim.emulators import GloveEmulator
import pytest
from waiting import wait_until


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


class _Udp:
    """A plain UDP socket of its own (its own source port) sending to a receiver."""

    def __init__(self, rx):
        self.rx = rx
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.address = '127.0.0.1:%d' % self.sock.getsockname()[1]

    def send(self, seq, values):
        """Send one packet and wait until the receiver has counted it."""
        n = self.rx.stats().received
        self.sock.sendto(encode_packet(seq, 0.0, values), self.rx.address)
        assert wait_until(lambda: self.rx.stats().received == n + 1, 2.0)

    def close(self):
        self.sock.close()


def test_a_second_sender_cannot_lock_out_the_one_the_stream_is_bound_to():
    """Higher sequence numbers from another address are refused while the first is live."""
    now = [100.0]       # the receiver's clock, stepped by the test (binary fractions: exact)
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got, source_timeout=0.125, clock=lambda: now[0]) as rx:
        rx.start()
        real, stray = _Udp(rx), _Udp(rx)
        try:
            real.send(10, [0.1])                  # binds the stream
            stray.send(1_000_000, [9.0])          # far ahead: would win the sequence filter
            for k in range(11, 15):
                now[0] += 1 / 64
                real.send(k, [0.1])
                stray.send(1_000_000 + k, [9.0])
            stats = rx.stats()
            assert [s.sequence for s, _ in got.samples] == [10, 11, 12, 13, 14]
            assert stats.source == real.address
            assert stats.foreign_packets == 5 and stats.foreign_source == stray.address
            assert stats.received == 10 and stats.accepted == 5
            # the bound sender stops: after source_timeout the stream is stale, and the next
            # valid packet binds it again, with that sender's own sequence numbers
            now[0] += 0.125
            stray.send(3, [7.0])
            stats = rx.stats()
            assert [s.sequence for s, _ in got.samples][-1] == 3
            assert stats.source == stray.address and stats.source_changes == 1
            real.send(15, [0.1])                  # and now the other one is refused
            assert rx.stats().foreign_packets == 6
        finally:
            real.close()
            stray.close()


def test_a_malformed_packet_does_not_bind_the_stream():
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got, source_timeout=10.0) as rx:
        rx.start()
        junk, real = _Udp(rx), _Udp(rx)
        try:
            n = rx.stats().received
            junk.sock.sendto(b'AGLV junk', rx.address)
            assert wait_until(lambda: rx.stats().received == n + 1, 2.0)
            real.send(0, [0.1])
            assert got.wait(1) and rx.stats().source == real.address
        finally:
            junk.close()
            real.close()


def test_fewer_channels_than_the_map_needs_are_a_count_mismatch():
    got = _Collector()
    with GloveReceiver('127.0.0.1', 0, got, min_channels=3) as rx:
        rx.start()
        tx = _Udp(rx)
        try:
            tx.send(0, [0.1, 0.2])
            tx.send(1, [0.1, 0.2, 0.3, 0.4])      # more than needed is fine
            assert got.wait(1)
        finally:
            tx.close()
        stats = rx.stats()
    assert [s.sequence for s, _ in got.samples] == [1]
    assert stats.malformed_by_kind == {KIND_COUNT: 1}
    assert '2 channels' in stats.last_error and 'at least 3' in stats.last_error


@pytest.mark.parametrize('kwargs, words', [
    ({'min_channels': 0}, ['min_channels', '0']),
    ({'min_channels': 2000}, ['min_channels', '2000']),
    ({'source_timeout': 0.0}, ['timeout', '0.0']),
])
def test_receiver_options_are_validated(kwargs, words):
    with pytest.raises(ValueError) as err:
        GloveReceiver('127.0.0.1', 0, **kwargs)
    assert all(w in str(err.value) for w in words)
