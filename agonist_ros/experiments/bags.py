"""
rosbag2 trial bags (MCAP) without rosbag2: written by ``trial_runner``, read by ``analyze``.

The bags are ordinary rosbag2 bags (metadata version 8, MCAP storage, CDR messages), so
``ros2 bag info`` / ``ros2 bag play`` on the lab PC read them, and :func:`read_bag` reads
bags that ``ros2 bag record`` wrote. Messages arrive as serialized CDR (an rclpy
subscription with ``raw=True`` gives exactly these bytes), so recording costs no conversion.
"""

import pathlib
from typing import Dict, Iterable, List, Mapping, Optional, Tuple, Union

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.serde import SerdeError
from rosbags.typesys import get_typestore, Stores
import yaml

#: The topics a trial records, with their ROS 2 message types.
TRIAL_TOPICS = {
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/joint_targets': 'sensor_msgs/msg/JointState',
    '/pressure_commands': 'std_msgs/msg/Float64MultiArray',
    '/pressure_states': 'std_msgs/msg/Float64MultiArray',
    '/valve_driver/applied_pressures': 'std_msgs/msg/Float64MultiArray',
    '/ar_ac_controller/state': 'std_msgs/msg/Float64MultiArray',
    '/plant_sim/ground_truth': 'sensor_msgs/msg/JointState',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/parameter_events': 'rcl_interfaces/msg/ParameterEvent',
}

_TYPESTORE = None


def typestore():
    """Return the ROS 2 Jazzy type store: the message definitions used to (de)serialize."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


class BagWriter:
    """Write serialized messages of known topics into a new MCAP rosbag2 directory."""

    def __init__(self, path: Union[str, pathlib.Path],
                 topics: Mapping[str, str] = TRIAL_TOPICS):
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f'bag {self.path} already exists; pick a new directory')
        self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {
            topic: self._writer.add_connection(topic, msgtype, typestore=typestore())
            for topic, msgtype in topics.items()}
        self.count = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Append one serialized (CDR) message received at ``stamp_ns``."""
        try:
            conn = self._connections[topic]
        except KeyError:
            raise KeyError(f'topic {topic!r} is not recorded (known: '
                           f'{sorted(self._connections)})') from None
        self._writer.write(conn, int(stamp_ns), bytes(data))
        self.count += 1

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in the bag's metadata (``custom_data``; kept by ``ros2 bag``)."""
        self._writer.set_custom_data(key, value)

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml)."""
        self._writer.close()

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_bag(path: Union[str, pathlib.Path],
             topics: Optional[Iterable[str]] = None) -> Dict[str, List[Tuple[int, object]]]:
    """Return ``{topic: [(receive_time_ns, message), ...]}`` from a rosbag2 directory."""
    wanted = None if topics is None else set(topics)
    out: Dict[str, List[Tuple[int, object]]] = {}
    store = typestore()
    with Reader(pathlib.Path(path)) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for conn, t_ns, raw in reader.messages(connections=conns):
            out.setdefault(conn.topic, []).append(
                (t_ns, deserialize(store, raw, conn.msgtype)))
    return out


def read_custom_data(path: Union[str, pathlib.Path]) -> Dict[str, str]:
    """Return the bag's ``custom_data`` from its metadata.yaml (empty when it has none)."""
    meta = pathlib.Path(path) / 'metadata.yaml'
    if not meta.is_file():
        raise FileNotFoundError(f'{path}: not a rosbag2 directory (no metadata.yaml)')
    info = (yaml.safe_load(meta.read_text()) or {}).get('rosbag2_bagfile_information', {})
    return dict(info.get('custom_data') or {})


def deserialize(store, raw: bytes, msgtype: str):
    """
    Deserialize CDR bytes, tolerating Fast-CDR's end padding.

    Fast-CDR (the rmw of rclpy here and of most lab PCs) may pad the end of a message by 4 or
    more bytes (eProsima/Fast-CDR#299); rosbags accepts at most 3. Trailing padding carries
    no data, so it is trimmed in steps of 4 bytes (at most 8) before giving up.
    """
    try:
        return store.deserialize_cdr(raw, msgtype)
    except SerdeError as first:
        if 'size mismatch' not in str(first):
            raise
        for trim in (4, 8):
            try:
                return store.deserialize_cdr(raw[:len(raw) - trim], msgtype)
            except SerdeError:
                continue
        raise
