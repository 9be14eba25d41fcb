"""Recorded glove sessions: CSV and bag reading, the replay backend, the glove exporter."""

import math
import os
import subprocess
import sys
import threading

from agonist_ros.devices import glove_replay
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.glove_replay import read_csv, RecordingError, ReplayBackend
from agonist_ros.devices.glove_sender import GloveSender
from agonist_ros.tools import glove_exporter
from conftest import REPO
import pytest
from waiting import wait_until

SESSION = """\
# a recorded ShapeHand session
# unit: deg
time,dip,pip,mp,abd
0.00,1.0,2.0,3.0,4.0
0.01,1.5,2.5,3.5,4.5
0.02,-10.0,20.0,-30.0,0.0
"""


def _csv(tmp_path, text=SESSION, name='session.csv'):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_csv_session_is_read_with_its_unit_and_channels(tmp_path):
    rec = read_csv(_csv(tmp_path))
    assert rec.unit == 'deg' and rec.channels == ('dip', 'pip', 'mp', 'abd')
    assert rec.times == (0.0, 0.01, 0.02)
    assert rec.values[2] == (-10.0, 20.0, -30.0, 0.0)
    assert rec.duration == pytest.approx(0.02)


@pytest.mark.parametrize('text, match', [
    ('t,a\n0,1\n', r'session.csv:1: the header must be "time,"'),
    ('time,a\n0,1\n0.1,x\n', r'session.csv:3: not a number'),
    ('time,a\n0,1\n0.1,nan\n', r'session.csv:3: non-finite value in column\(s\) \[1\]'),
    ('time,a\n0.2,1\n0.1,1\n', r'session.csv:3: time 0.1 goes back \(previous 0.2\)'),
    ('time,a,b\n0,1\n', r'session.csv:2: 2 columns, the header has 3'),
    ('# unit: furlong\ntime,a\n0,1\n', r"session.csv:1: unit 'furlong'"),
    ('time,a\n', r'no samples'),
])
def test_a_bad_csv_names_the_line_and_the_rule(tmp_path, text, match):
    with pytest.raises(RecordingError, match=match):
        read_csv(_csv(tmp_path, text))


def test_a_bag_of_joint_states_is_a_session(tmp_path):
    bag = _write_bag(tmp_path / 'bag', [(1.0, [0.1, -0.2]), (1.02, [0.15, -0.25])])
    rec = glove_replay.load_recording(bag)
    assert rec.channels == ('dip', 'pip') and rec.unit == 'rad'
    assert rec.times == pytest.approx((1.0, 1.02)) and rec.values[1] == (0.15, -0.25)
    with pytest.raises(RecordingError, match='neither a .csv file nor a rosbag2 directory'):
        glove_replay.load_recording(tmp_path / 'missing')


def _write_bag(path, samples, names=('dip', 'pip')):
    from agonist_ros.experiments.bags import BagWriter
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    with BagWriter(path, {'/joint_states': 'sensor_msgs/msg/JointState'}) as bag:
        for t, values in samples:
            msg = JointState(name=list(names), position=list(values))
            msg.header.stamp.sec, ns = divmod(int(round(t * 1e9)), 1_000_000_000)
            msg.header.stamp.nanosec = ns
            bag.write('/joint_states', int(t * 1e9), serialize_message(msg))
    return path


def test_the_replay_backend_plays_every_sample_in_order_and_loops(tmp_path):
    got = []
    player = ReplayBackend(read_csv(_csv(tmp_path)), speed=5.0, loop=True)
    player.start(lambda s, t: got.append(s))
    try:
        assert wait_until(lambda: len(got) >= 7, 5.0)
    finally:
        player.stop()
    assert [s.sequence for s in got[:7]] == list(range(7))
    assert [s.device_time for s in got[:7]] == [0.0, 0.01, 0.02] * 2 + [0.0]
    assert got[2].unit == 'deg' and got[2].values == (-10.0, 20.0, -30.0, 0.0)
    st = player.stats()
    assert st.accepted == st.received >= 7 and not st.running


def test_without_loop_the_replay_ends(tmp_path):
    got = []
    player = ReplayBackend(read_csv(_csv(tmp_path)), speed=10.0)
    player.start(lambda s, t: got.append(s))
    assert wait_until(lambda: player.finished, 5.0)
    assert len(got) == 3
    player.stop()


def test_the_exporter_sends_the_documented_stream(tmp_path):
    received = []
    with GloveReceiver('127.0.0.1', 0, lambda s, t: received.append(s)) as rx:
        rx.start()
        source = glove_exporter.CsvReplaySource(read_csv(_csv(tmp_path)), speed=10.0)
        counts = {'sent': 0, 'skipped': 0}
        with GloveSender(*rx.address) as tx:
            glove_exporter.export(source, tx, counts, start_sequence=2 ** 32 - 1)
        assert wait_until(lambda: len(received) == 3, 2.0)
    assert counts == {'sent': 3, 'skipped': 0}
    assert [s.sequence for s in received] == [2 ** 32 - 1, 0, 1]     # wraps
    assert received[2].values == pytest.approx((-10.0, 20.0, -30.0, 0.0))
    assert received[0].unit == 'deg'
    times = [s.device_time for s in received]    # this PC's clock, at the recorded pace
    assert times == sorted(times) and times[2] - times[0] >= 0.9 * 0.02 / 10.0


def test_the_exporter_does_not_send_non_finite_samples():
    class Glitchy(glove_exporter.GloveSource):
        channels, unit = 2, 'rad'

        def samples(self):
            yield 0.0, [0.1, 0.2]
            yield 0.01, [math.nan, 0.2]
            yield 0.02, [0.3, 0.4]

    received = []
    with GloveReceiver('127.0.0.1', 0, lambda s, t: received.append(s)) as rx:
        rx.start()
        counts = {'sent': 0, 'skipped': 0}
        with GloveSender(*rx.address) as tx:
            glove_exporter.export(Glitchy(), tx, counts, log=lambda text: None)
        assert wait_until(lambda: len(received) == 2, 2.0)
    assert counts == {'sent': 2, 'skipped': 1}
    assert [s.sequence for s in received] == [0, 1]


def test_the_exporter_command_line_replays_a_session(tmp_path):
    received = []
    with GloveReceiver('127.0.0.1', 0, lambda s, t: received.append(s)) as rx:
        rx.start()
        proc = subprocess.run(
            [sys.executable, '-m', 'agonist_ros.tools.glove_exporter', '--csv',
             str(_csv(tmp_path)), '--port', str(rx.address[1]), '--speed', '10'],
            capture_output=True, text=True, timeout=60,
            env=dict(os.environ, PYTHONPATH=str(REPO)))
        assert proc.returncode == 0, proc.stderr
        assert wait_until(lambda: len(received) == 3, 2.0)
    assert 'sent 3 packets' in proc.stdout


def test_the_shapehand_source_says_where_the_sdk_loop_goes():
    proc = subprocess.run([sys.executable, '-m', 'agonist_ros.tools.glove_exporter',
                           '--source', 'shapehand'], capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 2
    assert 'fill in ShapeHandSource in agonist_ros/tools/glove_exporter.py' in proc.stderr


def test_replay_in_a_thread_can_be_stopped_at_once(tmp_path):
    """A long gap in the recording does not delay stop()."""
    player = ReplayBackend(read_csv(_csv(tmp_path, 'time,a\n0,1\n100,2\n')))
    player.start(lambda s, t: None)
    stopper = threading.Thread(target=player.stop)
    stopper.start()
    stopper.join(timeout=2.0)
    assert not stopper.is_alive()
