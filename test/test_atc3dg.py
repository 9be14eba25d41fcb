"""
ATC3DG tracker: ABI, record check, and the backend against the compiled stand-in.

The ABI against hand-built byte layouts and the C compiler's sizes and offsets; the record
check with fake time; the backend reading the stand-in, with every failure it can be told.
"""

import ctypes
import ctypes.util
import math
import os
import socket
import struct
import threading
import time

from agonist_ros.core import hinge
from agonist_ros.devices import atc3dg
from agonist_ros.devices.atc3dg import RecordFilter, SensorRecord
from agonist_ros.sim.tracker_standin import (ENV_ADDRESS, ENV_OPTIONS, free_udp_port,
                                             StandinLink, TrackerEmulator)
import pytest
from waiting import wait_until

LP64 = ctypes.sizeof(ctypes.c_ulong) == 8


# -- layouts ------------------------------------------------------------------------------
def test_record_parses_a_hand_built_byte_layout():
    # ATC3DG.h: double x, y, z, q[4], time; USHORT quality; padded to 8-byte alignment
    data = struct.pack('<8dH6x', 1.5, -2.0, 3.25, 0.5, -0.5, 0.5, -0.5, 1234.125, 0x1234)
    assert ctypes.sizeof(atc3dg.Record) == len(data) == 72
    r = SensorRecord.from_struct(atc3dg.Record.from_buffer_copy(data))
    assert r == SensorRecord((1.5, -2.0, 3.25), (0.5, -0.5, 0.5, -0.5), 1234.125, 0x1234)
    # ALL_SENSORS fills an array of them back to back
    two = (atc3dg.Record * 2).from_buffer_copy(data + data.replace(struct.pack('<d', 1.5),
                                                                   struct.pack('<d', 9.0)))
    assert (two[0].x, two[1].x) == (1.5, 9.0)


def test_configurations_parse_hand_built_byte_layouts():
    # ULONG is unsigned long: 8 bytes on LP64 (Linux x86-64), 4 on LLP64 (Windows)
    ulong = 'Q' if LP64 else 'I'
    sensor = struct.pack(f'<{ulong}HHii', 123456, 1, 3, 1, 1)
    sensor += b'\0' * (ctypes.sizeof(atc3dg.SensorConfiguration) - len(sensor))
    s = atc3dg.SensorConfiguration.from_buffer_copy(sensor)
    assert (s.serialNumber, s.boardNumber, s.channelNumber, s.type, s.attached) == \
        (123456, 1, 3, 1, 1)
    system = struct.pack('<3d6i', 80.0, 60.0, 36.0, 0, 1, 4, 1, 0, 1)
    assert ctypes.sizeof(atc3dg.SystemConfiguration) == len(system) == 48
    c = atc3dg.SystemConfiguration.from_buffer_copy(system)
    assert (c.measurementRate, c.numberSensors, c.numberTransmitters, c.transmitterIDRunning,
            c.metric) == (80.0, 4, 1, 0, 1)


def test_ctypes_layouts_equal_the_c_compilers(atc3dg_standin):
    layout = ctypes.CDLL(str(atc3dg_standin)).StandinLayout
    layout.restype, layout.argtypes = ctypes.c_long, [ctypes.c_char_p]
    cases = {
        'SYSTEM_CONFIGURATION': ctypes.sizeof(atc3dg.SystemConfiguration),
        'SYSTEM_CONFIGURATION.numberSensors': atc3dg.SystemConfiguration.numberSensors.offset,
        'SYSTEM_CONFIGURATION.metric': atc3dg.SystemConfiguration.metric.offset,
        'SENSOR_CONFIGURATION': ctypes.sizeof(atc3dg.SensorConfiguration),
        'SENSOR_CONFIGURATION.boardNumber': atc3dg.SensorConfiguration.boardNumber.offset,
        'SENSOR_CONFIGURATION.type': atc3dg.SensorConfiguration.type.offset,
        'SENSOR_CONFIGURATION.attached': atc3dg.SensorConfiguration.attached.offset,
        'TRANSMITTER_CONFIGURATION': ctypes.sizeof(atc3dg.TransmitterConfiguration),
        'DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD': ctypes.sizeof(atc3dg.Record),
        'DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.q': atc3dg.Record.q.offset,
        'DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.time': atc3dg.Record.time.offset,
        'DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.quality': atc3dg.Record.quality.offset,
        'DEVICE_STATUS': ctypes.sizeof(atc3dg.PROTOTYPES['GetSensorStatus'][0]),
        'enum': ctypes.sizeof(ctypes.c_int),
    }
    got = {name: layout(name.encode()) for name in cases}
    assert got == cases


def test_error_codes_are_decoded_into_their_fields():
    assert atc3dg.describe_error(0x80000000 | 7) == \
        '0x80000007 (BIRD_ERROR_PARAMETER_OUT_OF_RANGE, error)'
    assert atc3dg.describe_error(0x80000000 | 0x10000000 | (2 << 16) | 52) == \
        '0x90020034 (BIRD_ERROR_NO_SENSOR_ATTACHED, error/sensor at address 2)'
    assert atc3dg.status_names(0x1006) == ['not_attached', 'saturated', 'out_of_motion_box']
    assert atc3dg.status_names(0x10000) == ['unknown_0x10000']


# -- the record check (fake time) ---------------------------------------------------------
GOOD = SensorRecord((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0, 10)


def _rec(t, **kw):
    fields = {'position': GOOD.position, 'quaternion': GOOD.quaternion, 'time': t,
              'quality': GOOD.quality}
    fields.update(kw)
    return SensorRecord(**fields)


@pytest.mark.parametrize('bad, status, kind, reason', [
    ({}, 0x0002, 'not_attached', 'sensor 1: status 0x0002 (not_attached)'),
    ({}, 0x0004, 'saturated', 'sensor 1: status 0x0004 (saturated)'),
    ({}, 0x1000, 'out_of_motion_box', 'sensor 1: status 0x1000 (out_of_motion_box)'),
    ({'position': (0.0, math.nan, 0.0)}, 0, 'non_finite', 'sensor 1: non-finite record'),
    ({'quaternion': (0.0, 0.0, 0.0, 0.0)}, 0, 'bad_quaternion', 'has norm 0'),
    ({'quality': 301}, 0, 'quality', 'sensor 1: quality 301 > max_quality 300'),
])
def test_a_bad_read_is_refused_and_counted_by_kind(bad, status, kind, reason):
    f = RecordFilter([0, 1], max_quality=300, frozen_after=0.05)
    assert f.check(0.0, {0: _rec(1.0), 1: _rec(1.0)}, {0: 0, 1: 0}).accepted
    v = f.check(0.01, {0: _rec(2.0), 1: _rec(2.0, **bad)}, {0: 0, 1: status})
    assert (v.new, v.accepted, v.kinds) == (True, False, (kind,))
    assert reason in v.reason
    assert f.refused == {kind: 1}
    assert f.check(0.02, {0: _rec(3.0), 1: _rec(3.0)}, {0: 0, 1: 0}).accepted   # recovers


def test_sensors_not_checked_may_be_bad():
    f = RecordFilter([0, 2])
    v = f.check(0.0, {0: _rec(1.0), 1: _rec(1.0, quaternion=(0, 0, 0, 0)), 2: _rec(1.0)},
                {0: 0, 1: 0x0002, 2: 0})
    assert v.accepted


def test_repeated_reads_are_early_polls_until_frozen_after_then_one_frozen_episode():
    f = RecordFilter([0], frozen_after=0.05)
    assert f.check(0.000, {0: _rec(1.0)}, {0: 0}).accepted
    early = f.check(0.040, {0: _rec(1.0)}, {0: 0})
    assert (early.new, early.accepted, early.kinds) == (False, False, ())
    frozen = [f.check(t, {0: _rec(1.0)}, {0: 0}) for t in (0.051, 0.1, 0.5)]
    assert all(v.kinds == ('frozen',) and not v.accepted for v in frozen)
    assert 'record time 1.0 unchanged for 0.051 s > 0.050 s' in frozen[0].reason
    assert f.refused == {'frozen': 1}          # one episode
    assert f.check(0.6, {0: _rec(1.1)}, {0: 0}).accepted
    assert [f.check(t, {0: _rec(1.1)}, {0: 0}).kinds for t in (0.7, 0.8)] == [('frozen',)] * 2
    assert f.refused == {'frozen': 2}
    assert (f.new, f.accepted, f.repeats) == (2, 2, 1)


def test_several_problems_of_one_read_are_each_counted_once():
    f = RecordFilter([0, 1], max_quality=5)
    v = f.check(0.0, {0: _rec(1.0, quality=9), 1: _rec(1.0)}, {0: 0, 1: 0x0006})
    assert v.kinds == ('quality', 'not_attached', 'saturated')
    assert f.refused == {'quality': 1, 'not_attached': 1, 'saturated': 1}


# -- the backend against the stand-in -----------------------------------------------------
class Rig:
    """The stand-in on a free port, fed by a TrackerEmulator from a thread; samples recorded."""

    def __init__(self, library, sensors=(0, 1), options='', **kwargs):
        self.port = free_udp_port()
        os.environ[ENV_ADDRESS] = f'127.0.0.1:{self.port}'
        os.environ[ENV_OPTIONS] = options
        self.link = StandinLink('127.0.0.1', self.port)
        self.emulator = TrackerEmulator(self.link, ['hinge'], {'hinge': sensors},
                                        mountings={sensors[1]: hinge.from_axis_angle(
                                            (1, 0, 0), 0.3)})
        self.angle = -0.4
        self.samples = []
        self.sent = 0
        self.tracker = atc3dg.Atc3dgTracker(library, sensors, **kwargs)
        self._feeding = True
        self._t0 = time.monotonic()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()

    def _feed(self):
        k = 0
        while self._feeding:
            try:
                self.emulator.send(1000.0 + 0.01 * k, [self.angle])
            except OSError:
                return
            k += 1
            self.sent = k
            time.sleep(0.01)

    def start(self):
        assert wait_until(lambda: self.sent >= 3, 2.0)     # the stand-in has poses
        self.tracker.start(lambda s, t: self.samples.append((s, t)))

    def count(self, kind):
        return self.tracker.stats().malformed_by_kind.get(kind, 0)

    def close(self):
        self._feeding = False
        self._feeder.join(timeout=2.0)
        self.tracker.close()
        self.link.close()


@pytest.fixture
def rig(atc3dg_standin):
    rigs = []

    def make(**kwargs):
        r = Rig(str(atc3dg_standin), **kwargs)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()
    os.environ.pop(ENV_ADDRESS, None)
    os.environ.pop(ENV_OPTIONS, None)


@pytest.mark.parametrize('read', ['asynchronous', 'synchronous'])
def test_poses_become_samples_whose_relative_rotation_gives_the_angle(rig, read):
    r = rig(read=read, measurement_rate=100.0)
    r.start()
    assert wait_until(lambda: len(r.samples) >= 20, 5.0), r.tracker.stats()
    sample, t = r.samples[-1]
    assert sorted(sample.records) == [0, 1] and 1000.0 < sample.device_time < 1100.0
    cal = r.emulator.calibration('hinge')
    o = sample.orientations()
    assert cal.angle(hinge.relative_rotation(o[0], o[1])) == pytest.approx(-0.4, abs=1e-9)
    times = [s.device_time for s, _ in r.samples]
    assert len(set(times)) == len(times)         # each measurement delivered once
    st = r.tracker.stats()
    assert st.running and st.accepted == len(r.samples)
    # the only refusals: when this test's feeder thread paused for more than 3 periods
    assert set(st.malformed_by_kind) <= {'frozen', 'error_return'}, st
    d = dict(r.tracker.diagnostics())
    assert d['sensor.0.status'] == 'ok' and d['sensor.1.serial'] == 1001
    assert d['measurement_rate_hz'] == 100.0 and d['read'] == read


@pytest.mark.parametrize('control, kind, text', [
    ({'attached': 0b01}, 'not_attached', 'sensor 1: status 0x0002 (not_attached)'),
    ({'status': {1: atc3dg.SATURATED}}, 'saturated', 'sensor 1: status 0x0004 (saturated)'),
    ({'status': {0: atc3dg.OUT_OF_MOTIONBOX}}, 'out_of_motion_box',
     'sensor 0: status 0x1000 (out_of_motion_box)'),
    ({'record_error': 0x80000000 | 65}, 'error_return',
     'GetAsynchronousRecord returned USB connection has been lost (stand-in: injected '
     'failure) [0x80000041 (BIRD_ERROR_LOST_CONNECTION, error)]'),
    ({'frozen': True}, 'frozen', 'records frozen: record time'),
])
def test_every_failure_of_the_standin_is_refused_counted_and_said(rig, control, kind, text):
    r = rig()
    r.start()
    assert wait_until(lambda: len(r.samples) >= 5, 5.0), r.tracker.stats()
    r.link.send_control(**control)
    assert wait_until(lambda: r.count(kind) >= 1, 3.0), r.tracker.stats()
    n = len(r.samples)
    time.sleep(0.2)
    assert len(r.samples) == n, 'samples delivered during the failure'
    # (a pause of this test's feeder thread can put a 'frozen' reason in between)
    assert wait_until(lambda: text in r.tracker.stats().last_error, 2.0), r.tracker.stats()
    if kind != 'error_return':
        d = dict(r.tracker.diagnostics())
        if kind in ('not_attached', 'saturated'):
            assert kind in d['sensor.1.status']
    r.link.send_control()                       # failure over: samples again
    assert wait_until(lambda: len(r.samples) > n + 5, 3.0), r.tracker.stats()


def test_quality_past_the_threshold_is_refused(rig):
    r = rig(max_quality=100)
    r.start()
    assert wait_until(lambda: len(r.samples) >= 3, 5.0)
    poses = r.emulator.poses([0.0])
    poses[1] = poses[1] + (0, 500)
    for k in range(5):
        r.link.send_poses(2000.0 + k, poses)
        time.sleep(0.02)
    assert wait_until(lambda: r.count('quality') >= 1, 2.0), r.tracker.stats()
    assert 'sensor 1: quality 500 > max_quality 100' in r.tracker.stats().last_error


def test_stop_closes_the_system_and_start_opens_it_again(rig):
    r = rig()
    r.start()
    assert wait_until(lambda: len(r.samples) >= 3, 5.0)
    r.tracker.stop()
    assert not r.tracker.stats().running
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', r.port))           # CloseBIRDSystem released the device
    n = len(r.samples)
    r.start()
    assert wait_until(lambda: len(r.samples) >= n + 3, 5.0), r.tracker.stats()


@pytest.mark.parametrize('env, kwargs, error, match', [
    ({ENV_ADDRESS: None}, {}, atc3dg.TrackerError,
     r'InitializeBIRDSystem returned no BIRDs were found anywhere \(stand-in: '
     r'AGONIST_ATC3DG_STANDIN must be host:port, got \(unset\)\)'),
    ({ENV_OPTIONS: 'init_error=0x8000000c'}, {}, atc3dg.TrackerError,
     r"InitializeBIRDSystem returned couldn't start driver .*BIRD_ERROR_OPENING_DRIVER"),
    ({ENV_OPTIONS: 'attached=1'}, {}, ValueError, r'sensor 1 is not attached \(attached: '
     r'\[0\]\)'),
    ({ENV_OPTIONS: 'sensors=2'}, {'sensors': (0, 3)}, ValueError,
     r'sensor 3 does not exist: the tracker has 2 sensor ports \(0 \.\.\. 1\)'),
    ({}, {'measurement_rate': 300.0}, atc3dg.TrackerError,
     r'SetSystemParameter returned PARAMETER_TYPE legal, but PARAMETER out of range '
     r'\(measurement rate 300 Hz outside 20 \.\.\. 255 Hz\)'),
    ({}, {'transmitter': 2}, ValueError, r'transmitter 2 \(tracker.transmitter\) is not '
     r'attached \(attached: \[0\]\)'),
])
def test_opening_failures_name_the_call_and_the_librarys_text(atc3dg_standin, env, kwargs,
                                                              error, match):
    os.environ[ENV_ADDRESS] = f'127.0.0.1:{free_udp_port()}'
    for k, v in env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    try:
        with pytest.raises(error, match=match):
            atc3dg.Atc3dgTracker(str(atc3dg_standin), kwargs.pop('sensors', (0, 1)), **kwargs)
    finally:
        os.environ.pop(ENV_ADDRESS, None)
        os.environ.pop(ENV_OPTIONS, None)


def test_a_missing_or_foreign_library_is_refused_with_its_path(tmp_path):
    with pytest.raises(OSError, match=r"cannot load the ATC3DG library '/nonexistent/"
                                      r"libATC3DG.so' \(tracker.library\)"):
        atc3dg.Atc3dgLibrary('/nonexistent/libATC3DG.so')
    libm = ctypes.util.find_library('m')
    with pytest.raises(atc3dg.TrackerError, match='has no function InitializeBIRDSystem'):
        atc3dg.Atc3dgLibrary(libm)


def test_without_a_c_compiler_the_build_says_what_to_install(tmp_path, monkeypatch):
    from agonist_ros.sim.tracker_standin import build_standin, CompilerMissing
    monkeypatch.setenv('CC', 'no-such-cc')
    with pytest.raises(CompilerMissing, match=r"no C compiler found \(CC='no-such-cc'.*install "
                                              r'one \(e\.g\. apt install gcc\)'):
        build_standin(tmp_path)
