"""ValveBus and the regulator emulator on real python-can buses (virtual, udp_multicast)."""

import math
import random
import socket
import threading
import time
import uuid

from agonist_ros.devices.can_bus import BusHealth, ValveBus, ValveBusError, ValveOutput
from agonist_ros.devices.can_codec import (
    COUNTS_MAX, KIND_DLC, KIND_ID_TYPE, RawCodec, RawLayout)
from agonist_ros.nodes.bringup import free_udp_port
from agonist_ros.sim.emulators import RegulatorEmulator
import can
from can.interfaces.virtual import VirtualBus
from node_harness import undecodable_datagram
import numpy as np
import pytest
from waiting import wait_until

FS = 0.2


def _channel():
    return f'agonist-test-{uuid.uuid4().hex}'


def _fb(arbitration_id=0x280, data=bytes(8), **kwargs):
    return can.Message(arbitration_id=arbitration_id, data=data,
                       is_extended_id=kwargs.pop('is_extended_id', False), **kwargs)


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
    assert valves.send([0.0] * 6) is False  # every send still tries while in ERROR
    assert valves.status().send_failures == 2
    # the reopen runs in the bus's worker thread: True once, on the first call after it
    assert wait_until(lambda: valves.maybe_reconnect(now=10.0))
    assert valves.maybe_reconnect(now=10.0) is False
    status = valves.status()
    assert status.health is BusHealth.OK and status.last_error == ''
    assert status.reconnects == 1
    assert valves.send([0.05] * 6) is True
    assert emulator.wait_for_frames(2, timeout=2.0)
    np.testing.assert_allclose(emulator.commanded()[0], 0.05, atol=FS / COUNTS_MAX)
    emulator.send_feedback([0.07] * 6)
    assert wait_until(lambda: valves.status().feedback_frames >= 2)


def test_a_receive_thread_failure_is_counted_and_leaves_the_send_path_alone(rig):
    """Only a failing send marks the bus down (on main a receive error did, and sends stopped)."""
    valves, emulator, _ = rig
    valves.bus.shutdown()   # the receive thread now fails on every read
    assert wait_until(lambda: valves.status().receive_errors >= 1)
    status = valves.status()
    assert status.health is BusHealth.OK, status
    assert 'closed' in status.last_receive_error and status.last_error == ''
    assert math.isfinite(status.last_receive_error_time)
    assert valves.send([0.1] * 6) is False   # the send finds the dead bus itself
    assert valves.health is BusHealth.ERROR
    assert wait_until(lambda: valves.maybe_reconnect(now=0.0))
    assert valves.health is BusHealth.OK
    assert valves.send([0.05] * 6) is True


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
            before = valves.status().reconnect_attempts
            assert valves.maybe_reconnect(float(now)) is False
            if valves.status().reconnect_attempts > before:
                tried.append(round(float(now), 1))
                # the attempt runs in the bus's worker thread: let it end before the next
                assert wait_until(lambda: not valves.status().reconnecting)
        # immediately, then after 0.5, 1, 2, 2, 2 s (capped)
        assert tried == [0.0, 0.5, 1.5, 3.5, 5.5, 7.5]
        status = valves.status()
        assert status.reconnect_attempts == 6 and status.health is BusHealth.ERROR
        assert 'no such device' in status.last_error
        fail['on'] = False
        assert valves.maybe_reconnect(7.6) is False  # still waiting for 9.5
        assert valves.maybe_reconnect(9.5) is False  # starts it
        assert wait_until(lambda: valves.maybe_reconnect(9.5))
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


def _receive_threads():
    return [t for t in threading.enumerate() if t.name.startswith('Notifier for bus')]


def test_close_stops_the_receive_thread_promptly():
    before = len(_receive_threads())
    with ValveBus(RawLayout(), 4, 'virtual', _channel(), notifier_timeout=0.05):
        assert len(_receive_threads()) == before + 1
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 1.0
    assert len(_receive_threads()) == before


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


def test_valve_bus_is_a_valve_output():
    valves = ValveBus(RawLayout(), 4, 'virtual', _channel())
    assert isinstance(valves, ValveOutput)
    assert valves.hardware_id.startswith('virtual:') and '0x200' in valves.describe()
    assert valves.full_scale_mpa == FS and valves.n_channels == 4


class FlakyBus(VirtualBus):
    """A python-can virtual bus whose sends fail while ``failing`` is set (TX queue full)."""

    failing = threading.Event()

    def send(self, msg, timeout=None):
        if self.failing.is_set():
            raise can.CanOperationError('Failed to transmit: No buffer space available')
        super().send(msg, timeout)


def test_a_failed_send_marks_the_bus_down_and_the_next_send_that_goes_out_lifts_it():
    channel = _channel()
    FlakyBus.failing.clear()
    with RegulatorEmulator({'interface': 'virtual', 'channel': channel}, RawLayout(), 4) as emu, \
            ValveBus(RawLayout(), 4, 'virtual', channel,
                     bus_factory=lambda **kw: FlakyBus(kw['channel'])) as valves:
        assert valves.send([0.1] * 4)
        FlakyBus.failing.set()
        assert valves.send([0.1] * 4) is False
        status = valves.status()
        assert status.health is BusHealth.ERROR and 'No buffer space' in status.last_error
        assert valves.send([0.0] * 4) is False   # tried again, still failing
        assert valves.status().send_failures == 2
        FlakyBus.failing.clear()
        assert valves.send([0.0] * 4) is True    # goes out: up again, no reopen needed
        status = valves.status()
        assert status.health is BusHealth.OK and status.recoveries == 1
        assert status.reconnect_attempts == 0
        assert emu.wait_for_frames(2, timeout=2.0)
        np.testing.assert_allclose(emu.commanded()[0], 0.0)


@pytest.fixture
def udp():
    """``can.Bus`` arguments of a fresh udp_multicast bus that never leaves the host."""
    return {'interface': 'udp_multicast', 'hop_limit': 0, 'port': free_udp_port(),
            'channel': f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'}


def test_undecodable_datagrams_are_counted_and_never_stop_a_send(udp):
    """Defect 1: on main one such datagram put the bus in ERROR and stopped every send."""
    n = 6
    with ValveBus(RawLayout(), n, 'udp_multicast', udp['channel'],
                  bus_kwargs={'hop_limit': 0, 'port': udp['port']}) as valves, \
            RegulatorEmulator(udp, RawLayout(), n) as regulators, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        junk = [undecodable_datagram(0x280), undecodable_datagram(0x200), b'not a CAN frame']
        sent = 0
        for i in range(60):   # junk at about 300/s between sends at 100/s
            for datagram in junk:
                raw.sendto(datagram, (udp['channel'], udp['port']))
            assert valves.send([0.1] * n), valves.status()
            sent += 1
            if i % 10 == 0:
                regulators.send_feedback([0.05] * n)
            time.sleep(0.01)
        frames = RawCodec(RawLayout(), n).n_frames
        assert wait_until(lambda: regulators.stats()['frames'] == sent * frames, 3.0), \
            regulators.stats()
        status = valves.status()
        assert status.health is BusHealth.OK and status.send_failures == 0, status
        assert status.receive_errors >= 100, status
        assert 'could not unpack' in status.last_receive_error
        assert status.feedback_frames >= 5 * frames     # feedback still decoded
        assert status.foreign_sender_frames == 0        # its own frames looped back
        assert regulators.stats()['receive_errors'] >= 100


@pytest.mark.parametrize('interface', ['udp_multicast', 'virtual'])
def test_a_foreign_sender_on_the_command_ids_is_counted(udp, interface):
    """udp_multicast loops the bus's own frames back to it: those are not foreign."""
    if interface == 'virtual':
        args = {'interface': 'virtual', 'channel': _channel()}
        kwargs = {}
    else:
        args = udp
        kwargs = {'hop_limit': 0, 'port': udp['port']}
    with ValveBus(RawLayout(), 6, interface, args['channel'], bus_kwargs=kwargs) as valves, \
            can.Bus(**args) as intruder:
        for _ in range(50):
            assert valves.send([0.1] * 6)
            time.sleep(0.002)
        time.sleep(0.2)
        assert valves.status().foreign_sender_frames == 0, valves.status()
        intruder.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        assert wait_until(lambda: valves.status().foreign_sender_frames == 1, 2.0)
        status = valves.status()
        assert status.last_foreign_sender_id == 0x201
        assert math.isfinite(status.last_foreign_sender_time)
        assert status.health is BusHealth.OK


class LateLoopbackBus(VirtualBus):
    """A virtual bus that loops its own frames back 50 ms late, as a loaded socket may."""

    LATE = 0.05

    def send(self, msg, timeout=None):
        """Send to the channel; deliver a copy to this bus itself ``LATE`` s later."""
        super().send(msg, timeout)
        copy = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                           is_extended_id=msg.is_extended_id, timestamp=time.time(),
                           channel=self.channel_info)
        timer = threading.Timer(self.LATE, self.queue.put, (copy,))
        timer.daemon = True
        timer.start()


def test_a_foreign_frame_identical_to_one_in_flight_is_counted_once():
    """
    Another sender repeats one of our frames while ours are still looping back: one count.

    Ours: a frame set at 0.1 MPa, then one at 0.05 MPa; before either comes back, another
    sender puts the 0.05 MPa frame on the bus. Each of our frames is matched by its own
    loopback; only the one frame too many is foreign.
    """
    channel = _channel()
    with ValveBus(RawLayout(), 4, 'virtual', channel, loopback=True,
                  bus_factory=LateLoopbackBus) as valves, \
            can.Bus(interface='virtual', channel=channel) as intruder:
        assert valves.send([0.1] * 4) and valves.send([0.05] * 4)
        copy = RawCodec(RawLayout(), 4).iter_commands([0.05] * 4)
        intruder.send(next(iter(copy)))
        time.sleep(5 * LateLoopbackBus.LATE)
        status = valves.status()
        assert status.foreign_sender_frames == 1, status
        assert status.last_foreign_sender_id == 0x200


def test_feedback_above_the_limit_is_counted():
    channel = _channel()
    with RegulatorEmulator({'interface': 'virtual', 'channel': channel}, RawLayout(), 4) as emu, \
            ValveBus(RawLayout(), 4, 'virtual', channel, feedback_limit=0.15) as valves:
        emu.send_feedback([0.1, 0.16, 0.15, 0.2])
        assert wait_until(lambda: valves.status().feedback_frames == 1)
        status = valves.status()
        assert status.feedback_over_limit == 2
        assert status.last_over_limit == (3, pytest.approx(0.2))


class FakeClock:
    """A clock the test advances by hand."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_the_emulated_boards_vent_after_device_timeout_each_on_its_own_frame():
    channel = _channel()
    clock = FakeClock()
    codec = RawCodec(RawLayout(), 6)   # two boards: 0x200 (actuators 0-3), 0x201 (4-5)
    with can.Bus(interface='virtual', channel=channel) as driver, \
            RegulatorEmulator({'interface': 'virtual', 'channel': channel}, RawLayout(), 6,
                              device_timeout=0.25, clock=clock) as emu:
        assert emu.commanded()[0].tolist() == [0.0] * 6   # vented at power-up
        for msg in codec.encode_commands([0.1] * 6):
            driver.send(msg)
        assert emu.wait_for_frames(2, timeout=2.0)
        clock.t += 0.249
        assert emu.commanded()[0] == pytest.approx([0.1] * 6, abs=1e-5)
        driver.send(codec.encode_commands([0.12] * 6)[1])   # board 0x201 fed, 0x200 not
        assert emu.wait_for_frames(3, timeout=2.0)
        clock.t += 0.001
        assert emu.commanded()[0] == pytest.approx([0.0] * 4 + [0.12] * 2, abs=1e-5)
        assert emu.device_timeouts == 1 and emu.timeout_state() == (1, 1)
        stats = emu.stats()
        assert stats['boards_vented'] == 1 and stats['last_device_timeout'] == clock.t
        clock.t += 0.25
        assert emu.commanded()[0].tolist() == [0.0] * 6
        assert emu.timeout_state() == (2, 2)
        for msg in codec.encode_commands([0.05] * 6):   # the next frames set them again
            driver.send(msg)
        assert emu.wait_for_frames(5, timeout=2.0)
        assert emu.commanded()[0] == pytest.approx([0.05] * 6, abs=1e-5)
        assert emu.timeout_state() == (2, 0)


def test_without_device_timeout_the_boards_hold_the_last_setpoint():
    channel = _channel()
    clock = FakeClock()
    with can.Bus(interface='virtual', channel=channel) as driver, \
            RegulatorEmulator({'interface': 'virtual', 'channel': channel}, RawLayout(), 4,
                              clock=clock) as emu:
        driver.send(RawCodec(RawLayout(), 4).encode_commands([0.1] * 4)[0])
        assert emu.wait_for_frames(1, timeout=2.0)
        clock.t += 1e6
        assert emu.commanded()[0] == pytest.approx([0.1] * 4, abs=1e-5)
        assert emu.device_timeouts == 0


@pytest.mark.parametrize('bad', [-0.1, math.nan, math.inf, True, '0.25'])
def test_device_timeout_validation(bad):
    with pytest.raises(ValueError, match='device_timeout'):
        RegulatorEmulator({'interface': 'virtual', 'channel': _channel()}, RawLayout(), 4,
                          device_timeout=bad)
