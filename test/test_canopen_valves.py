"""
The canopen layout against emulated CiA 401 modules (canopen LocalNodes from the same EDS).

Driver (:class:`CanopenValveBus`, canopen RemoteNodes) and modules
(:class:`CanopenRegulatorEmulator`) share a python-can ``virtual`` bus in this process; an
independent listener on the same bus sees every frame with the bus's send stamp.
"""

import math
import random
import socket
import threading
import time
import uuid

from agonist_ros.devices.can_bus import BusHealth, ValveBusError
from agonist_ros.devices.canopen_layout import CanopenLayout
from agonist_ros.devices.canopen_valves import CanopenConfigError, CanopenValveBus
from agonist_ros.nodes.bringup import free_udp_port
from agonist_ros.sim.canopen_device import CanopenRegulatorEmulator, EMCY_HEARTBEAT
import can
from node_harness import StallProbe, undecodable_datagram
import numpy as np
import pytest
from waiting import wait_until

HALF_COUNT = 0.5 / 163835.0


class Listener:
    """Every frame on the bus with its send stamp (time.time(), set by the virtual bus)."""

    def __init__(self, channel):
        self.bus = can.Bus(interface='virtual', channel=channel)
        self.frames = []
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while self._run:
            msg = self.bus.recv(timeout=0.02)
            if msg is not None:
                self.frames.append(msg)

    def ids(self, can_id):
        return [m for m in list(self.frames) if m.arbitration_id == can_id]

    def close(self):
        self._run = False
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


class Feeder(threading.Thread):
    """Call ``send`` every 10 ms, as the valve driver's loop does, until stopped."""

    def __init__(self, bus, values):
        super().__init__(daemon=True)
        self.bus, self.values = bus, list(values)
        self.halt = threading.Event()
        self.start()

    def run(self):
        while not self.halt.wait(0.01):
            self.bus.send(self.values)

    def stop(self):
        self.halt.set()
        self.join(timeout=2.0)


@pytest.fixture
def rig():
    """Two modules (IDs 2, 3) driving 10 actuators, the driver, a listener; all closed after."""
    made = []

    def make(n=10, layout=None, start=True, **kwargs):
        channel = f'canopen-{uuid.uuid4().hex}'            # each rig on its own bus
        layout = layout or CanopenLayout(node_ids=(2, 3))
        emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, n,
                                       clock=time.time)
        listener = Listener(channel)
        bus = CanopenValveBus(layout, n, 'virtual', channel, clock=time.time, **kwargs)
        made.extend([bus, listener, emu])
        if start:
            bus.open()
            bus.activate()
            assert emu.wait_for(lambda: all(s == 'OPERATIONAL' for s in
                                            emu.stats()['nmt'].values()), 2.0)
        return bus, emu, listener

    def feed(bus, values):
        feeder = Feeder(bus, values)
        made.insert(0, feeder)
        return feeder
    make.feed = feed

    yield make
    for thing in made:
        (thing.stop if isinstance(thing, Feeder) else thing.close)()


def test_configure_leaves_every_module_exactly_as_planned(rig):
    bus, emu, _ = rig()
    for plan in bus.plans:
        for (index, sub), value in plan.final_values().items():
            assert emu.read_object(plan.node_id, index, sub) == value, \
                f'node {plan.node_id} 0x{index:04X}:{sub:02X}'
    # the device side: heartbeat producer at 20 ms, consumer of the PC (127) at 100 ms
    assert emu.read_object(3, 0x1017, 0) == 20
    assert emu.read_object(3, 0x1016, 1) == 0x007F0064
    assert emu.read_object(2, 0x6443, 8) == 1 and emu.read_object(3, 0x6443, 2) == 1


def test_setpoints_reach_the_outputs_by_rpdo_in_operational_only(rig):
    bus, emu, listener = rig(start=False)
    bus.open()
    p = np.r_[np.linspace(0.0, 0.2, 8), 0.1, 0.2]
    assert bus.send(p)                         # modules pre-operational: not applied
    assert wait_until(lambda: listener.ids(0x203), 2.0)
    time.sleep(0.05)
    assert not emu.commanded()[0].any() and emu.stats()['frames'] == 0
    bus.activate()
    rig.feed(bus, p)
    assert emu.wait_for(lambda: emu.nmt_state(3) == 'OPERATIONAL', 2.0)
    assert emu.wait_for_frames(3, 2.0)
    np.testing.assert_allclose(emu.commanded()[0], p, atol=HALF_COUNT + 1e-12)
    assert emu.outputs(3) == {1: 16384, 2: 32767}
    rpdo = listener.ids(0x203)[-1]
    assert bytes(rpdo.data) == (16384).to_bytes(2, 'little') + (32767).to_bytes(2, 'little')
    assert bus.n_frames == 3 and bus.status().frames_sent >= 6


def test_send_refuses_values_the_gate_must_clamp_first(rig):
    bus, _, _ = rig()
    with pytest.raises(ValueError, match='0.25'):
        bus.send([0.25] + [0.0] * 9)
    with pytest.raises(ValueError, match='expected 10'):
        bus.send([0.0] * 9)


def test_analogue_inputs_come_back_by_tpdo_as_feedback(rig):
    bus, emu, _ = rig()
    rig.feed(bus, [0.0] * 10)
    assert bus.latest_feedback() is None
    actual = np.linspace(0.01, 0.19, 10)
    assert emu.send_feedback(actual) == 3
    assert wait_until(lambda: bus.status().feedback_frames >= 3, 2.0)
    np.testing.assert_allclose(bus.latest_feedback().pressures, actual, atol=HALF_COUNT * 2)


def test_the_modules_vent_by_themselves_when_the_driver_stops_sending(rig):
    """
    The PC's heartbeat rides on the sends: when they stop, the modules vent.

    While the sends run the modules hold; when they stop the modules vent one consumer
    heartbeat time (0.1 s) after the last heartbeat.

    A vent while the sends run is right only after a heartbeat gap of 0.1 s (this process
    waited for a core that long); the run then starts again on fresh modules, up to 3 times.
    """
    for _ in range(3):
        bus, emu, listener = rig()
        feeder = rig.feed(bus, [0.15] * 10)
        assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.14, 2.0)
        time.sleep(0.2)              # heartbeats with the setpoints keep the modules running
        early = emu.vent_events()
        if not early:
            break
        feeder.stop()
        beats = [m.timestamp for m in listener.ids(0x77F)]
        for t, node in early:
            last = max(b for b in beats if b <= t)
            assert t - last >= 0.1 - 0.002, \
                f'node {node} vented {t - last:.3f} s after a heartbeat while the sends ran'
    else:
        pytest.fail('the heartbeat stalled over 0.1 s in each of 3 runs (this process waited '
                    'for a core)')
    beats = [m.timestamp for m in listener.ids(0x77F)]
    gaps = [b - a for a, b in zip(beats, beats[1:])]
    assert gaps and min(gaps) >= 0.02 - 0.001   # at most one per heartbeat_period
    feeder.stop()                    # the driver's loop stops (a hang or a kill -9)
    assert emu.wait_for(lambda: len(emu.vent_events()) == 2, 2.0)
    last_beat = listener.ids(0x77F)[-1].timestamp
    for t, node in emu.vent_events():
        # never early (a heartbeat on time must not trip it); late only by a stall here
        assert t - last_beat >= 0.1 - 0.002, f'node {node} vented {t - last_beat:.3f} s'
        assert t - last_beat <= 0.1 + 0.5
    assert not emu.commanded()[0].any()
    assert emu.read_object(2, 0x6411, 1) == 0                          # 0x6444 applied
    assert emu.nmt_state(2) == emu.nmt_state(3) == 'PRE-OPERATIONAL'   # 0x1029:1 = 0
    assert wait_until(lambda: len(listener.ids(0x82) + listener.ids(0x83)) == 2, 2.0)
    emcy = listener.ids(0x82) + listener.ids(0x83)
    assert [int.from_bytes(m.data[:2], 'little') for m in emcy] == [EMCY_HEARTBEAT] * 2


def test_late_setpoints_after_the_vent_do_not_revive_the_outputs(rig):
    bus, emu, listener = rig()
    feeder = rig.feed(bus, [0.15] * 10)
    assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.14, 2.0)
    feeder.stop()
    assert emu.wait_for(lambda: len(emu.vent_events()) == 2, 2.0)
    frames = emu.stats()['frames']
    late = can.Bus(interface='virtual', channel=bus.channel)   # an RPDO that arrives late
    late.send(can.Message(arbitration_id=0x202, data=(20000).to_bytes(2, 'little') * 4,
                          is_extended_id=False))
    late.shutdown()
    time.sleep(0.05)
    assert emu.stats()['frames'] == frames and not emu.commanded()[0].any()


def test_emcy_of_a_module_is_decoded_into_its_diagnostics(rig):
    bus, emu, _ = rig()
    feeder = rig.feed(bus, [0.0] * 10)
    time.sleep(0.05)
    feeder.stop()
    assert wait_until(lambda: bus.modules()[2]['emcy_count'] == 1, 2.0)
    m = bus.modules()[2]
    assert m['last_emcy'] == '0x8130 Monitoring, register 0x11, vendor bytes 7f 00 00 00 00'
    assert m['emcy_active'] is True


def test_a_silent_module_sets_error_and_vents_every_module(rig):
    bus, emu, _ = rig()
    feeder = rig.feed(bus, [0.1] * 10)
    assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.09, 2.0)
    t0 = time.time()
    emu.stop_heartbeat(3)
    assert wait_until(lambda: bus.health is BusHealth.ERROR, 2.0)
    t_error = time.time()
    assert 'module 3 heartbeat lost' in bus.status().last_error
    assert '(timeout 0.1 s)' in bus.status().last_error
    assert t_error - t0 >= 0.1 - 0.021   # the last heartbeat came up to one period earlier
    assert emu.wait_for(lambda: not emu.commanded()[0].any(), 2.0)   # both modules vented
    assert bus.counters()['vents_by_monitor'] >= 1
    assert bus.modules()[3]['lost'] is True and bus.modules()[2]['lost'] is False
    assert bus.send([0.1] * 10) is False      # nothing goes out while in ERROR
    assert emu.wait_for(lambda: len(emu.vent_events()) == 2, 2.0)   # no heartbeat either
    # the module comes back: a reconnect reconfigures and restarts every module
    emu.resume_heartbeat(3)
    assert wait_until(lambda: bus.maybe_reconnect(time.time()), 3.0, period=0.05)
    assert bus.health is BusHealth.OK
    assert emu.wait_for(lambda: emu.nmt_state(2) == emu.nmt_state(3) == 'OPERATIONAL', 2.0)
    assert wait_until(lambda: not bus.modules()[2]['emcy_active'], 2.0)   # EMCY reset
    assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.09, 2.0)
    feeder.stop()


#: A bound on one call of ours that never sleeps nor waits for a device (s).
CALL_BOUND = 0.05
#: The SDO timeout of the reconnect tests: each attempt waits this long for a lost module.
SLOW_SDO = 0.5


def _timed(probe, call, *args):
    """Return (result, s the call took, s this process stalled meanwhile)."""
    t0 = time.monotonic()
    result = call(*args)
    t1 = time.monotonic()
    return result, t1 - t0, probe.max_stall(t0, t1)


def _slow_calls(timings, bound=CALL_BOUND):
    """Return the (s, stall s) of the calls over ``bound`` that no stall of ours explains."""
    return [(round(d, 3), round(s, 3)) for d, s in timings if d > bound and d - s > bound]


def _lose_every_module(rig, **kwargs):
    """Return (bus, listener) of an active bus whose modules are gone (the emulator closed)."""
    bus, emu, listener = rig(sdo_timeout=SLOW_SDO, backoff_initial=0.2, backoff_max=0.4,
                             **kwargs)
    assert bus.send([0.1] * 10)
    emu.close()                                  # the modules lose power
    assert wait_until(lambda: bus.health is BusHealth.ERROR, 2.0)
    assert 'heartbeat lost' in bus.status().last_error
    return bus, listener


def _drive(bus, probe, until, timeout, values):
    """
    Call ``maybe_reconnect`` and ``send`` every 10 ms, as the driver's loop does, ``until()``.

    Returns (every maybe_reconnect result, (s, stall s) of every call, the sends' results,
    whether a call saw an attempt running).
    """
    results, timings, sent, seen = [], [], [], False
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline:
        result, d, stall = _timed(probe, bus.maybe_reconnect, time.time())
        results.append(result)
        timings.append((d, stall))
        seen = seen or bus.status().reconnecting
        ok, d, stall = _timed(probe, bus.send, values)
        sent.append(ok)
        timings.append((d, stall))
        time.sleep(0.01)
    return results, timings, sent, seen


def test_a_reconnect_to_lost_modules_never_holds_the_caller(rig):
    """
    The modules are gone: each attempt waits SLOW_SDO for an SDO answer, in the bus's thread.

    maybe_reconnect and send return at once all along (a call slower than CALL_BOUND while
    this process stalled that long is the stall's); nothing is sent to the lost modules.
    Once they are back, the bus comes back (True once) and setpoints flow again.
    """
    bus, listener = _lose_every_module(rig)
    t_lost = time.time()
    with StallProbe() as probe:
        results, timings, sent, seen = _drive(
            bus, probe, lambda: bus.status().reconnect_attempts >= 3, 10.0, [0.1] * 10)
        assert not _slow_calls(timings), (len(timings), _slow_calls(timings))
        assert bus.status().reconnect_attempts >= 3, bus.status()
        assert seen and not any(results) and not any(sent), bus.status()
        assert wait_until(lambda: bus.status().reconnect_attempts >= 3
                          and not bus.status().reconnecting, 3.0)
        error = bus.status().last_error
        assert 'no SDO answer' in error and error.count('(after: ') == 1, error
        assert 'heartbeat lost' in error.split('(after: ')[1], error
        t_back = time.time()
        again = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': bus.channel},
                                         bus.layout, 10, clock=time.time)
        try:
            results, more, _, _ = _drive(bus, probe, lambda: bus.health is BusHealth.OK
                                         and not bus.status().reconnecting, 10.0, [0.0] * 10)
            results += [bus.maybe_reconnect(time.time()) for _ in range(3)]
            assert results.count(True) == 1, bus.status()
            assert not _slow_calls(more), _slow_calls(more)
            pressed = [m for m in listener.ids(0x202) + listener.ids(0x203)
                       if t_lost <= m.timestamp <= t_back and any(m.data)]
            assert not pressed, pressed
            assert bus.status().last_error == '' and bus.status().reconnects == 1
            rig.feed(bus, [0.1] * 10)
            assert again.wait_for(lambda: again.commanded()[0].min() > 0.09, 3.0)
        finally:
            again.close()


@pytest.mark.parametrize('stop', ['close', 'deactivate'])
def test_close_or_deactivate_stops_a_reconnect_attempt_in_flight(rig, stop):
    """
    Either returns within one SDO timeout plus the close of the attempt's receive thread.

    close: the bus is CLOSED, none is open, and it stays so. deactivate: still ERROR, and the
    next call tries again. A late return while this process stalled that long is the stall's.
    """
    bus, _ = _lose_every_module(rig)
    assert wait_until(lambda: (bus.maybe_reconnect(time.time()), bus.status().reconnecting)[1],
                      2.0, period=0.01)
    attempts = bus.status().reconnect_attempts
    time.sleep(0.1)                              # the attempt waits for the module's answer
    with StallProbe() as probe:
        _, took, stall = _timed(probe, getattr(bus, stop))
    bound = SLOW_SDO + bus.notifier_timeout + 0.25   # the SDO wait, the receive thread, slack
    assert took <= bound or took - stall <= bound, (took, stall)
    assert not bus.status().reconnecting
    if stop == 'close':
        time.sleep(SLOW_SDO)
        assert bus.health is BusHealth.CLOSED and bus.bus is None
        assert bus.maybe_reconnect(time.time() + 10.0) is False
        assert not bus.status().reconnecting
    else:
        assert bus.health is BusHealth.ERROR
        assert wait_until(lambda: (bus.maybe_reconnect(time.time()),
                                   bus.status().reconnect_attempts > attempts)[1], 2.0)


def test_an_sdo_abort_at_configure_names_module_index_subindex_and_code(rig):
    bus, emu, _ = rig(start=False)
    emu.refuse_write(3, 0x6443, 2, 0x06090030)
    with pytest.raises(CanopenConfigError) as err:
        bus.open()
    text = str(err.value)
    for word in ('module 3', '0x6443:02', 'SDO abort 0x06090030',
                 'Value range of parameter exceeded', 'sub-index 0x02'):
        assert word in text
    assert isinstance(err.value, ValveBusError)
    assert bus.health is BusHealth.ERROR and bus.send([0.0] * 10) is False
    assert emu.nmt_state(3) == 'PRE-OPERATIONAL'


def test_a_module_that_never_answers_fails_configure_after_the_boot_timeout(rig):
    bus, emu, _ = rig(start=False)
    stray = CanopenValveBus(CanopenLayout(node_ids=(9,), boot_timeout=0.2), 1, 'virtual',
                            bus.channel, sdo_timeout=0.05)
    t0 = time.monotonic()
    with pytest.raises(CanopenConfigError,
                       match=r'module 9: no SDO answer .* canopen.boot_timeout = 0.2 s'):
        stray.open()
    assert 0.2 <= time.monotonic() - t0 < 2.0
    stray.close()


def test_configure_waits_for_modules_that_boot_after_the_pc():
    channel = f'canopen-{uuid.uuid4().hex}'
    layout = CanopenLayout(boot_timeout=5.0)
    bus = CanopenValveBus(layout, 2, 'virtual', channel, sdo_timeout=0.05)
    opened = threading.Thread(target=bus.open)
    opened.start()
    time.sleep(0.3)                                # the driver asks before the module exists
    emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, 2)
    try:
        opened.join(timeout=5.0)
        assert bus.health is BusHealth.OK
        assert emu.read_object(2, 0x1016, 1) == 0x007F0064
    finally:
        bus.close()
        emu.close()


def test_deactivate_vents_then_pre_operational_and_close_stops_the_modules(rig):
    bus, emu, _ = rig()
    assert bus.send([0.2] * 10)
    assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.19, 2.0)
    bus.deactivate()
    assert bus.send([0.2] * 10)     # not operational: not applied, and no heartbeat
    assert emu.wait_for(lambda: emu.nmt_state(2) == emu.nmt_state(3) == 'PRE-OPERATIONAL',
                        2.0)
    assert not emu.commanded()[0].any()
    bus.activate()
    assert bus.send([0.2] * 10)
    assert emu.wait_for(lambda: emu.commanded()[0].min() > 0.19, 2.0)
    bus.close()
    assert emu.wait_for(lambda: emu.nmt_state(2) == emu.nmt_state(3) == 'STOPPED', 2.0)
    assert not emu.commanded()[0].any() and bus.health is BusHealth.CLOSED


def test_a_receive_thread_failure_is_counted_and_sets_no_error_by_itself(rig):
    """As on the raw layout: a receive error is reported; a failing send marks the bus down."""
    bus, _, _ = rig(layout=CanopenLayout(node_ids=(2, 3), module_timeout=60.0))
    bus.bus.shutdown()   # the receive thread now fails on every read
    assert wait_until(lambda: bus.status().receive_errors >= 1)
    status = bus.status()
    assert status.health is BusHealth.OK, status
    assert 'closed' in status.last_receive_error and status.last_error == ''
    assert math.isfinite(status.last_receive_error_time)
    assert bus.counters()['receive_errors'] >= status.receive_errors
    assert bus.send([0.1] * 10) is False   # the send finds the dead bus itself
    assert bus.health is BusHealth.ERROR and 'RPDO' in bus.status().last_error


def test_an_unknown_interface_is_a_clear_error(rig):
    bus = CanopenValveBus(CanopenLayout(), 2, 'no_such_interface', 'x')
    with pytest.raises(ValveBusError, match='no_such_interface'):
        bus.open()
    bus.close()


@pytest.fixture
def udp():
    """``can.Bus`` arguments of a fresh udp_multicast bus that never leaves the host."""
    return {'interface': 'udp_multicast', 'hop_limit': 0, 'port': free_udp_port(),
            'channel': f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'}


def _on_udp(udp, layout, n):
    """Modules and an active driver on the udp_multicast bus ``udp`` (loops frames back)."""
    emu = CanopenRegulatorEmulator(udp, layout, n)
    bus = CanopenValveBus(layout, n, 'udp_multicast', udp['channel'],
                          bus_kwargs={'hop_limit': 0, 'port': udp['port']})
    try:
        bus.open()
        bus.activate()
        assert emu.wait_for(lambda: all(s == 'OPERATIONAL' for s in emu.stats()['nmt'].values()),
                            3.0)
    except BaseException:
        bus.close()
        emu.close()
        raise
    return bus, emu


@pytest.mark.parametrize('interface', ['udp_multicast', 'virtual'])
def test_a_foreign_sender_on_an_rpdo_or_the_pc_heartbeat_is_counted(rig, udp, interface):
    """
    As on the raw layout: the modules obey another sender's RPDO; the driver tells.

    Another producer of the PC's heartbeat would keep the modules from venting when the
    driver dies: it is counted too. udp_multicast loops the driver's own frames back to it:
    those are not foreign.
    """
    layout = CanopenLayout()
    if interface == 'virtual':
        bus, emu, _ = rig(n=2, layout=layout)
        args = {'interface': 'virtual', 'channel': bus.channel}
    else:
        bus, emu = _on_udp(udp, layout, 2)
        args = udp
    feeder = Feeder(bus, [0.1, 0.05])   # the driver's loop: setpoints and heartbeats
    try:
        time.sleep(0.5)
        assert bus.status().frames_sent >= 20
        assert bus.status().foreign_sender_frames == 0, bus.status()
        with can.Bus(**args) as intruder:
            intruder.send(can.Message(arbitration_id=0x202, data=bytes(4),
                                      is_extended_id=False))
            assert wait_until(lambda: bus.status().foreign_sender_frames == 1, 2.0)
            status = bus.status()
            assert status.last_foreign_sender_id == 0x202
            assert math.isfinite(status.last_foreign_sender_time)
            intruder.send(can.Message(arbitration_id=0x77F, data=b'\x05', is_extended_id=False))
            assert wait_until(lambda: bus.status().last_foreign_sender_id == 0x77F, 2.0)
        assert bus.status().foreign_sender_frames == 2
        assert bus.health is BusHealth.OK
    finally:
        feeder.stop()
        if interface == 'udp_multicast':
            bus.close()
            emu.close()


def test_malformed_tpdos_are_counted_by_kind_and_dropped(rig):
    """Another ID type, a remote, an error frame, another length on a TPDO's COB-ID."""
    bus, emu, _ = rig()
    rig.feed(bus, [0.0] * 10)
    actual = np.linspace(0.01, 0.19, 10)
    assert emu.send_feedback(actual) == 3
    assert wait_until(lambda: bus.status().feedback_frames >= 3, 2.0)
    with can.Bus(interface='virtual', channel=bus.channel) as intruder:
        for kwargs in ({'data': bytes(3)}, {'data': bytes(8), 'is_extended_id': True},
                       {'is_remote_frame': True, 'dlc': 8},
                       {'is_error_frame': True, 'data': bytes(8)}, {'data': bytes(7)}):
            kwargs.setdefault('is_extended_id', False)
            intruder.send(can.Message(arbitration_id=0x182, **kwargs))
        assert wait_until(lambda: bus.status().malformed_frames == 5, 2.0), bus.status()
    status = bus.status()
    assert status.malformed_by_kind == {'dlc': 2, 'id_type': 1, 'remote_frame': 1,
                                        'error_frame': 1}
    assert status.feedback_frames == 3            # none of them taken as feedback
    np.testing.assert_allclose(bus.latest_feedback().pressures, actual, atol=HALF_COUNT * 2)
    assert bus.health is BusHealth.OK


def test_feedback_above_the_limit_is_counted_per_channel(rig):
    bus, emu, _ = rig(feedback_limit=0.16)
    rig.feed(bus, [0.0] * 10)
    actual = [0.1] * 8 + [0.19, 0.1]
    assert emu.send_feedback(actual) == 3
    assert wait_until(lambda: bus.status().feedback_frames >= 3, 2.0)
    status = bus.status()
    assert status.feedback_over_limit == 1
    actuator, value = status.last_over_limit
    assert actuator == 8 and value == pytest.approx(0.19, abs=HALF_COUNT * 2)
    bus.feedback_limit = 0.05                      # the driver sets it live
    assert emu.send_feedback(actual) == 3
    assert wait_until(lambda: bus.status().feedback_over_limit == 11, 2.0)


def test_undecodable_datagrams_leave_both_sides_receiving(udp):
    """
    A datagram on the udp_multicast group that is not a frame: counted on both sides.

    The emulated modules' receive thread (canopen's Notifier) reads on: they keep taking
    setpoints and the PC's heartbeat, so they do not vent; the driver's sends go out.
    """
    bus, emu = _on_udp(udp, CanopenLayout(), 2)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            junk = [undecodable_datagram(0x202), undecodable_datagram(0x77F), b'not a frame']
            for i in range(60):   # junk at about 300/s between sends at 100/s
                for datagram in junk:
                    raw.sendto(datagram, (udp['channel'], udp['port']))
                assert bus.send([0.1 + 0.001 * (i % 2), 0.05]), bus.status()
                time.sleep(0.01)
        assert emu.wait_for(lambda: emu.commanded()[0][1] == pytest.approx(0.05, abs=1e-5),
                            2.0)
        stats = emu.stats()
        assert stats['receive_errors'] >= 100, stats
        assert 'could not unpack' in stats['last_receive_error']
        assert stats['frames'] >= 55 and not emu.vent_events(), stats
        assert stats['nmt'] == {2: 'OPERATIONAL'}
        frames = stats['frames']
        assert bus.send([0.12, 0.05])
        assert emu.wait_for(lambda: emu.stats()['frames'] > frames, 2.0)   # still receiving
        # and both still send through canopen (NMT, SDO, PDO): a handled receive error is no
        # reason to refuse a send
        assert emu.send_feedback([0.07, 0.03]) == 1
        assert wait_until(lambda: bus.latest_feedback() is not None and
                          bus.latest_feedback().pressures[0] == pytest.approx(0.07, abs=1e-4))
        bus.deactivate()
        assert emu.wait_for(lambda: emu.nmt_state(2) == 'PRE-OPERATIONAL', 2.0)
        bus.activate()
        assert emu.wait_for(lambda: emu.nmt_state(2) == 'OPERATIONAL', 2.0), \
            (bus.status(), emu.stats())
        assert emu.read_object(2, 0x1017, 0) == 20
        status = bus.status()
        assert status.health is BusHealth.OK and status.receive_errors >= 100, status
        assert status.foreign_sender_frames == 0
        assert emu.stats()['errors'] == []
    finally:
        bus.close()
        emu.close()


def test_the_frames_of_the_protocol_doc_byte_by_byte(rig):
    """docs/can_protocol.md, "On the wire": the RPDO of 0.1/0.05 MPa and the EMCY 0x8130."""
    bus, emu, listener = rig(n=2, layout=CanopenLayout())
    feeder = rig.feed(bus, [0.1, 0.05])
    assert wait_until(lambda: listener.ids(0x202), 2.0)
    rpdo = listener.ids(0x202)[-1]
    assert (rpdo.dlc, bytes(rpdo.data).hex(' ')) == (4, '00 40 00 20')
    assert bytes(listener.ids(0x77F)[-1].data) == b'\x05'
    feeder.stop()
    assert wait_until(lambda: listener.ids(0x82), 2.0)
    emcy = listener.ids(0x82)[0]
    assert (emcy.dlc, bytes(emcy.data).hex(' ').upper()) == (8, '30 81 11 7F 00 00 00 00')
    assert wait_until(lambda: bytes(listener.ids(0x702)[-1].data) == b'\x7f', 2.0)


def test_a_module_that_reboots_has_no_active_emcy(rig):
    """
    Its EMCY of before the reboot is history: a rebooted module sends no EMCY reset for it.

    (Found by the fault suite: a module that vented on a stall of the driver and was then
    power-cycled kept the driver's diagnostics at WARN "module 2 EMCY" for good.)
    """
    layout = CanopenLayout()
    bus, emu, _ = rig(n=2, layout=layout)
    feeder = rig.feed(bus, [0.1, 0.05])
    time.sleep(0.05)
    feeder.stop()                                # the module misses the PC: EMCY 0x8130
    assert wait_until(lambda: bus.modules()[2]['emcy_active'], 2.0)
    emu.close()                                  # power off, and on again
    again = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': bus.channel}, layout,
                                     2, clock=time.time)
    try:
        assert wait_until(lambda: bus.modules()[2]['boot_ups'] == 1, 2.0)
        assert bus.modules()[2]['emcy_active'] is False
        assert bus.health is BusHealth.ERROR     # (heartbeat lost while it was off)
        assert wait_until(lambda: bus.maybe_reconnect(time.time()), 3.0)   # after backoff
        assert again.wait_for(lambda: again.nmt_state(2) == 'OPERATIONAL', 2.0)
        assert bus.modules()[2]['emcy_active'] is False
    finally:
        again.close()
