"""
Simulated graph, one process per node: the real driver and bridge against plant_sim.

    ros2 launch agonist_ros sim.launch.py config:=one_dof
    ros2 launch agonist_ros sim.launch.py config:=$HOME/calibrated_one_dof.yaml
    ros2 launch agonist_ros sim.launch.py --show-args

Starts ar_ac_controller, valve_driver, sensor_bridge and plant_sim with one parameters YAML
(``config:=``: a shipped name, share/agonist_ros/config/<name>.yaml, or the path of a
YAML). The CAN bus between valve_driver and plant_sim is ``udp_multicast`` (python-can);
both nodes open it with hop_limit 0, so no frame leaves this host. Each launch picks its
own multicast port and glove-stream port (free ports, unless given as arguments), so
parallel launches never see each other's frames.

The wiring is passed as ``-p <node>:<parameter>:=<value>`` ROS arguments, which beat the
YAML's node block (docs/architecture.md, "Parameter precedence"); no parameter file is
written (launch_ros would write a dict of parameters into a file in the system temp
directory and never remove it).
"""

import os
import random
import socket

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIGS = ['one_dof', 'index_finger', 'squse_hand']


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def config_file(value: str) -> str:
    """Return the YAML of ``config:=``: a shipped name's share file or an existing path."""
    if value in CONFIGS:
        return os.path.join(get_package_share_directory('agonist_ros'), 'config',
                            value + '.yaml')
    path = os.path.abspath(os.path.expanduser(value))
    if not os.path.isfile(path):
        raise RuntimeError(f'config:={value}: no such parameters file (shipped configs: '
                           f'{", ".join(CONFIGS)}, or give the path of a YAML)')
    return path


def _overrides(node: str, values: dict) -> list:
    """Return ``-p <node>:<name>:=<value>`` ROS arguments (node-specific: they win)."""
    args = []
    for name, value in values.items():
        args += ['-p', f'{node}:{name}:={value}']
    return args


def _nodes(context):
    """Create the four nodes once the arguments are known (ports chosen per launch)."""
    params = config_file(LaunchConfiguration('config').perform(context))
    can_port = int(LaunchConfiguration('can_port').perform(context))
    if can_port == 0:
        can_port = random.randint(20000, 60000)
    glove_port = int(LaunchConfiguration('glove_port').perform(context))
    if glove_port == 0:
        glove_port = _free_udp_port()
    can_bus = {'can.interface': 'udp_multicast',
               'can.channel': LaunchConfiguration('can_group').perform(context),
               'can.port': can_port}
    return [
        Node(package='agonist_ros', executable='plant_sim', name='plant_sim',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=_overrides('plant_sim', {
                 'config': params,
                 'real_time_factor': 1.0,
                 'glove.host': '127.0.0.1',
                 'glove.port': glove_port,
                 **can_bus})),
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=_overrides('valve_driver', {**can_bus})),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=_overrides('sensor_bridge', {'glove.host': '127.0.0.1',
                                                        'glove.port': glove_port})),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=_overrides('ar_ac_controller', {})),
    ]


def generate_launch_description():
    """Return the simulated graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof',
                              description='Which hand: ' + ' | '.join(CONFIGS)
                              + ', or the path of a parameters YAML'),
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
