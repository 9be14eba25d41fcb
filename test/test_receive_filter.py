"""Receive filters: only a device's own IDs reach its receive thread (udp_multicast, virtual)."""

import random
import socket
import time
import uuid

from agonist_ros.devices.can_valves import RawLayout, ValveBus
from agonist_ros.devices.receive_filter import (
    apply_receive_filter, attach_socket_filter, id_ranges, udp_multicast_program)
from agonist_ros.nodes.bringup import free_udp_port
from agonist_ros.sim.emulators import RegulatorEmulator
import can
import msgpack
import pytest
from waiting import wait_until

BPF = 'kernel (BPF) + python-can'


@pytest.fixture
def udp():
    """``can.Bus`` arguments of a fresh udp_multicast bus that never leaves the host."""
    return {'interface': 'udp_multicast', 'hop_limit': 0, 'port': free_udp_port(),
            'channel': f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'}


def _frame(arbitration_id, data=b'\x01\x02'):
    return can.Message(arbitration_id=arbitration_id, is_extended_id=arbitration_id > 0x7FF,
                       data=data)


def _drain(bus, settle=0.3):
    """Return the IDs of every frame ``bus`` delivers within ``settle`` s and after."""
    time.sleep(settle)
    got = []
    while (msg := bus.recv(timeout=0.1)) is not None:
        got.append(msg.arbitration_id)
    return got


def test_id_ranges_merge_and_validate():
    assert id_ranges({7, 1, 3, 2}) == [(1, 3), (7, 7)]
    assert id_ranges([]) == []
    for bad in (-1, 0x20000000, '5', 1.0, True):
        with pytest.raises(ValueError, match='arbitration ID') as err:
            id_ranges([bad])
        assert repr(bad) in str(err.value)


# Every msgpack unsigned form the ID can take: fixint, uint8, uint16, uint32.
SENT = [0x10, 0x7F, 0x80, 0xC8, 0x200, 0x27F, 0x280, 0x281, 0x282, 0x283, 0x7FF,
        0x12345, 0x1234566, 0x1234567]
KEEP = {0x7F, 0xC8, 0x280, 0x281, 0x282, 0x1234567}


def test_socket_filter_drops_other_ids_in_the_kernel(udp):
    # Only the BPF program, no python-can filter: what arrives is what the kernel passed.
    with can.Bus(**udp) as sender, can.Bus(**udp) as receiver, can.Bus(**udp) as observer:
        attach_socket_filter(receiver.fileno(), udp_multicast_program(KEEP))
        for arbitration_id in SENT:
            sender.send(_frame(arbitration_id, bytes([arbitration_id & 0xFF, 7])))
        receiver.send(_frame(0x201))   # looped back to everyone but the filtered socket
        assert _drain(receiver) == [i for i in SENT if i in KEEP]
        assert _drain(observer, settle=0.0) == SENT + [0x201]


def test_kept_frames_arrive_intact(udp):
    with can.Bus(**udp) as sender, can.Bus(**udp) as receiver:
        assert apply_receive_filter(receiver, [0x1234567]) == BPF
        sent = can.Message(arbitration_id=0x1234567, is_extended_id=True,
                           data=bytes(range(8)))
        sender.send(sent)
        got = receiver.recv(timeout=1.0)
        assert got is not None and got.equals(sent, timestamp_delta=None)


def test_socket_filter_drops_datagrams_python_can_cannot_decode(udp):
    """A stray datagram on the group would make python-can's recv raise; the filter drops it."""
    fields = {'timestamp': 0, 'arbitration_id': 0x280, 'is_extended_id': False,
              'is_remote_frame': False, 'is_error_frame': False, 'channel': None, 'dlc': 2,
              'data': b'\x01\x02', 'is_fd': False, 'bitrate_switch': False,
              'error_state_indicator': False}   # an int timestamp: not python-can's layout
    with can.Bus(**udp) as sender, can.Bus(**udp) as receiver, can.Bus(**udp) as plain:
        assert apply_receive_filter(receiver, [0x280]) == BPF
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            for datagram in (b'hello', b'', msgpack.packb(fields, use_bin_type=True)):
                raw.sendto(datagram, (udp['channel'], udp['port']))
        sender.send(_frame(0x280))
        assert _drain(receiver) == [0x280]
        with pytest.raises(can.CanOperationError):   # the unfiltered bus trips over them
            plain.recv(timeout=1.0)


def test_empty_id_set(udp):
    with can.Bus(**udp) as sender, can.Bus(**udp) as receiver:
        assert apply_receive_filter(receiver, []) == 'kernel (BPF): no frames'
        sender.send(_frame(0x280))
        assert _drain(receiver) == []
    with can.Bus(interface='virtual', channel=uuid.uuid4().hex) as bus:
        assert apply_receive_filter(bus, []) == 'none'


def test_scattered_ids_fall_back_to_python_can(udp):
    scattered = range(0, 600, 2)   # 300 one-ID ranges: more than 8-bit jumps can span
    with pytest.raises(ValueError, match='too long'):
        udp_multicast_program(scattered)
    with can.Bus(**udp) as sender, can.Bus(**udp) as receiver:
        assert apply_receive_filter(receiver, scattered).startswith('python-can (')
        sender.send(_frame(3))
        sender.send(_frame(4))
        assert _drain(receiver) == [4]


def test_virtual_bus_filters_in_python_can_and_keeps_the_wrong_id_type():
    channel = uuid.uuid4().hex
    with can.Bus(interface='virtual', channel=channel) as sender, \
            can.Bus(interface='virtual', channel=channel) as receiver:
        assert apply_receive_filter(receiver, [0x280]) == 'python-can'
        sender.send(_frame(0x123))
        sender.send(can.Message(arbitration_id=0x280, is_extended_id=True, data=b'\x00'))
        sender.send(_frame(0x280))
        got = [(m.arbitration_id, m.is_extended_id) for m in iter(
            lambda: receiver.recv(timeout=0.2), None)]
        # the extended 0x280 still reaches the decoder, which counts it as id_type
        assert got == [(0x280, True), (0x280, False)]


def test_valve_bus_and_regulators_do_not_receive_their_own_frames(udp):
    """On udp_multicast each side sees only the other's frames (before: all of its own too)."""
    n = 25
    bus_kwargs = {'hop_limit': 0, 'port': udp['port']}
    with ValveBus(RawLayout(), n, 'udp_multicast', udp['channel'],
                  bus_kwargs=bus_kwargs) as valves, \
            RegulatorEmulator(udp, RawLayout(), n) as regulators:
        assert valves.status().receive_filter == BPF
        assert regulators.stats()['receive_filter'] == BPF
        sets = 40
        for _ in range(sets):   # paced like a 500 Hz driver (a burst can overrun a socket)
            assert valves.send([0.1] * n)
            time.sleep(0.002)
        regulators.send_feedback([0.05] * n)
        frames = valves.codec.n_frames
        ok = wait_until(lambda: regulators.stats()['frames'] == sets * frames
                        and valves.status().feedback_frames == frames)
        assert ok, (regulators.stats(), valves.status())
        time.sleep(0.2)
        assert valves.status().foreign_frames == 0
        assert regulators.stats()['foreign'] == 0
        assert regulators.stats()['frames'] == sets * frames


def test_a_stray_datagram_on_the_group_leaves_the_valve_bus_ok(udp):
    """Before the socket filter, python-can's recv raised on it and the bus went to ERROR."""
    with ValveBus(RawLayout(), 4, 'udp_multicast', udp['channel'],
                  bus_kwargs={'hop_limit': 0, 'port': udp['port']}) as valves, \
            RegulatorEmulator(udp, RawLayout(), 4) as regulators:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            raw.sendto(b'not a CAN frame', (udp['channel'], udp['port']))
        regulators.send_feedback([0.1] * 4)
        assert wait_until(lambda: valves.status().feedback_frames == 1)
        status = valves.status()
        assert status.health.value == 'ok' and status.receive_errors == 0, status
        assert regulators.stats()['receive_errors'] == 0
