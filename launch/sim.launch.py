"""
Simulated graph, one process per node: the real driver and bridge against plant_sim.

    ros2 launch agonist_ros sim.launch.py config:=one_dof

Starts ar_ac_controller, valve_driver, sensor_bridge and plant_sim with the config's YAML
(share/agonist_ros/config/<config>.yaml). The CAN bus between valve_driver and plant_sim
is ``udp_multicast`` (python-can); both nodes open it with hop_limit 0, so no frame leaves
this host. Each launch picks its own multicast port and glove-stream port (free ports,
unless given as arguments), so parallel launches never see each other's frames.

"""

import random
import socket
import tempfile

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare
import yaml

CONFIGS = ['one_dof', 'index_finger', 'squse_hand']


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _node_specific(node: str, values: dict, context) -> str:
    """
    Write ``values`` as a parameters file addressed to ``node`` and return its path.

    A ``parameters=[..., {dict}]`` entry would be written by launch_ros under ``/**``, and
    rcl lets the config's own ``<node>:`` block win over a ``/**`` block whenever the config
    names ``/**`` first (docs/architecture.md, "Parameter precedence"). Addressing the
    override to ``/<node>`` in a later file makes it win.
    """
    resolved = {k: (v.perform(context) if hasattr(v, 'perform') else v)
                for k, v in values.items()}
    with tempfile.NamedTemporaryFile('w', prefix=f'agonist_{node}_', suffix='.yaml',
                                     delete=False) as f:
        yaml.safe_dump({f'/{node}': {'ros__parameters': resolved}}, f)
        return f.name


def _nodes(context):
    """Create the four nodes once the arguments are known (ports chosen per launch)."""
    # A list of substitutions is concatenated into one path by launch_ros (any Jazzy).
    params = [FindPackageShare('agonist_ros'), '/config/', LaunchConfiguration('config'), '.yaml']
    can_port = int(LaunchConfiguration('can_port').perform(context))
    if can_port == 0:
        can_port = random.randint(20000, 60000)
    glove_port = int(LaunchConfiguration('glove_port').perform(context))
    if glove_port == 0:
        glove_port = _free_udp_port()
    can_bus = {'can.interface': 'udp_multicast',
               'can.channel': LaunchConfiguration('can_group'),
               'can.port': can_port}
    return [
        Node(package='agonist_ros', executable='plant_sim', name='plant_sim',
             output='screen', emulate_tty=True,
             parameters=[params, _node_specific('plant_sim', {
                 'config': LaunchConfiguration('config'),
                 'real_time_factor': 1.0,
                 'glove.host': '127.0.0.1',
                 'glove.port': glove_port,
                 **can_bus}, context)]),
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True,
             parameters=[params, _node_specific('valve_driver', {**can_bus}, context)]),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True,
             parameters=[params, _node_specific(
                 'sensor_bridge', {'glove.host': '127.0.0.1', 'glove.port': glove_port},
                 context)]),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True,
             parameters=[params]),
    ]


def generate_launch_description():
    """Return the simulated graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof', choices=CONFIGS,
                              description='Which hand: ' + ' | '.join(CONFIGS)),
        DeclareLaunchArgument('can_group', default_value='239.74.163.2',
                              description='Multicast group of the simulated CAN bus'),
        DeclareLaunchArgument('can_port', default_value='0',
                              description='UDP port of the simulated CAN bus (0: random, '
                                          'per launch)'),
        DeclareLaunchArgument('glove_port', default_value='0',
                              description='UDP port of the simulated glove stream (0: a '
                                          'free port, per launch)'),
        OpaqueFunction(function=_nodes),
    ])
