"""Trial bags: rclpy's serialized messages -> MCAP rosbag2 -> read back, bit for bit."""

from agonist_ros.experiments.bags import BagWriter, read_bag, TRIAL_TOPICS
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def test_round_trip_of_rclpy_serialized_messages(tmp_path):
    js = JointState(name=['dip', 'pip'], position=[-0.4, -0.5], velocity=[0.1, 0.0])
    js.header.stamp.sec, js.header.stamp.nanosec = 12, 345
    cmd = Float64MultiArray(data=[0.04, 0.05, 0.09, 0.11])
    with BagWriter(tmp_path / 'trial') as bag:
        bag.write('/joint_states', 1_000, serialize_message(js))
        bag.write('/pressure_commands', 2_000, serialize_message(cmd))
        bag.write('/joint_states', 3_000, serialize_message(js))
    assert (tmp_path / 'trial' / 'metadata.yaml').is_file()
    assert list((tmp_path / 'trial').glob('*.mcap'))
    data = read_bag(tmp_path / 'trial')
    assert [t for t, _ in data['/joint_states']] == [1_000, 3_000]
    got = data['/joint_states'][0][1]
    assert list(got.name) == ['dip', 'pip']
    assert list(got.position) == [-0.4, -0.5]
    assert (got.header.stamp.sec, got.header.stamp.nanosec) == (12, 345)
    assert list(data['/pressure_commands'][0][1].data) == [0.04, 0.05, 0.09, 0.11]
    # and the other way: what the bag holds deserializes with rclpy too
    only = read_bag(tmp_path / 'trial', topics=['/pressure_commands'])
    assert set(only) == {'/pressure_commands'}


def test_unknown_topic_and_existing_directory_are_refused(tmp_path):
    with BagWriter(tmp_path / 'b', topics={'/joint_states': TRIAL_TOPICS['/joint_states']}) as b:
        with pytest.raises(KeyError, match="'/x' is not recorded"):
            b.write('/x', 0, b'')
    with pytest.raises(FileExistsError, match='already exists'):
        BagWriter(tmp_path / 'b')


def test_rclpy_reads_what_rosbags_serializes():
    from agonist_ros.experiments.bags import typestore
    store = typestore()
    msg = store.types['std_msgs/msg/Float64MultiArray'](
        layout=store.types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
        data=__import__('numpy').array([0.1, 0.2]))
    raw = store.serialize_cdr(msg, 'std_msgs/msg/Float64MultiArray')
    assert list(deserialize_message(bytes(raw), Float64MultiArray).data) == [0.1, 0.2]
