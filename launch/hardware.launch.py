"""
The lab PC's graph: regulators on the real CAN bus, the real glove or tracker.

    ros2 launch agonist_ros hardware.launch.py config:=index_finger
    ros2 launch agonist_ros hardware.launch.py config:=$HOME/calibrated_one_dof.yaml \
        can_channel:=can1 glove_port:=50001
    ros2 launch agonist_ros hardware.launch.py --show-args

Starts ar_ac_controller, valve_driver and sensor_bridge, one process each, with one
parameters YAML: ``config:=`` is a shipped name (share/agonist_ros/config/<name>.yaml) or
the path of a YAML (a calibrated or lab-edited copy). The devices are the YAML's own
``can.*`` (valve_driver) and ``glove.*`` (sensor_bridge) parameters unless an argument
below gives one; a given argument is passed as ``-p <node>:<parameter>:=<value>``, which
beats the YAML's node block (docs/architecture.md, "Parameter precedence"). No parameter
file is written: launch_ros would write a dict of parameters into a file in the system temp
directory and never remove it.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIGS = ['one_dof', 'index_finger', 'squse_hand']
#: launch argument -> (node, parameter, description); '' (the default) keeps the YAML's value.
OVERRIDES = {
    'can_interface': ('valve_driver', 'can.interface',
                      'python-can interface of the regulators (socketcan on the lab PC)'),
    'can_channel': ('valve_driver', 'can.channel', 'CAN channel, e.g. can0 or can1'),
    'can_bitrate': ('valve_driver', 'can.bitrate',
                    'CAN bit rate, bit/s (socketcan takes it from `ip link`)'),
    'layout_protocol': ('valve_driver', 'layout.protocol',
                        'regulator protocol: raw (the layout.* frames) | canopen (CiA 401 '
                        'modules, the canopen.* block of the config)'),
    'glove_host': ('sensor_bridge', 'glove.host',
                   'address sensor_bridge listens on for the glove stream (0.0.0.0: all)'),
    'glove_port': ('sensor_bridge', 'glove.port', 'UDP port of the glove stream'),
    'mode': ('ar_ac_controller', 'mode',
             'controller mode at start: feedforward | feedback | feedforward_feedback'),
}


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


def ros_arguments(node: str, context) -> list:
    """Return ``-p <node>:<name>:=<value>`` for every non-empty argument of ``node``."""
    args = ['--log-level', LaunchConfiguration('log_level').perform(context)]
    for arg, (owner, name, _) in OVERRIDES.items():
        value = LaunchConfiguration(arg).perform(context)
        if owner == node and value != '':
            args += ['-p', f'{node}:{name}:={value}']
    return args


def _nodes(context):
    """Create the three nodes once the arguments are known."""
    params = config_file(LaunchConfiguration('config').perform(context))
    return [
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=ros_arguments('valve_driver', context)),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=ros_arguments('sensor_bridge', context)),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True, parameters=[params],
             ros_arguments=ros_arguments('ar_ac_controller', context)),
    ]


def generate_launch_description():
    """Return the hardware graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof',
                              description='Which hand: ' + ' | '.join(CONFIGS)
                              + ', or the path of a parameters YAML'),
        *[DeclareLaunchArgument(arg, default_value='', description=text
                                + " (default '': the config's value)")
          for arg, (_, _, text) in OVERRIDES.items()],
        DeclareLaunchArgument('log_level', default_value='info',
                              description='log level of every node: debug | info | warn | '
                                          'error'),
        OpaqueFunction(function=_nodes),
    ])
