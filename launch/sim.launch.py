"""
Simulated graph, one process per node: the real driver and bridge against plant_sim.

    ros2 launch agonist_ros sim.launch.py config:=one_dof
    ros2 launch agonist_ros sim.launch.py config:=$HOME/calibrated_one_dof.yaml
    ros2 launch agonist_ros sim.launch.py config:=one_dof_tracker
    ros2 launch agonist_ros sim.launch.py --show-args

Starts ar_ac_controller, valve_driver, sensor_bridge and plant_sim with one parameters YAML
(``config:=``: a shipped name, share/agonist_ros/config/<name>.yaml, or the path of a
YAML) and, if given, a second one applied after it (``overlay:=``). The CAN bus between
valve_driver and plant_sim is ``udp_multicast`` (python-can); both nodes open it with
hop_limit 0, so no frame leaves this host. Each launch picks its own multicast port and
glove-stream port (free ports, unless given as arguments), so parallel launches never see
each other's frames. A config whose sensor_bridge reads ``backend: atc3dg``
(``one_dof_tracker``) is measured by the simulated 3D Guidance tracker, as ``bringup`` runs
it: the ATC3DG stand-in is built with the C compiler (once, into ~/.cache/agonist_ros),
sensor_bridge loads it and plant_sim sends it the sensor poses.

The wiring goes to the nodes in one parameters file after the config, addressed to each
node by name, so it beats the config's node blocks; the file is removed when the launch
shuts down (agonist_ros.nodes.launch_support says why a ``-p`` would not do).
"""

import os
import random
import socket

from agonist_ros.nodes import launch_support
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnShutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIGS = ['one_dof', 'one_dof_tracker', 'index_finger', 'squse_hand']


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _nodes(context):
    """Create the four nodes once the arguments are known (ports chosen per launch)."""
    share = os.path.join(get_package_share_directory('agonist_ros'), 'config')
    params = launch_support.config_file(LaunchConfiguration('config').perform(context), share)
    overlays = launch_support.overlay_files(LaunchConfiguration('overlay').perform(context))
    can_port = int(LaunchConfiguration('can_port').perform(context))
    if can_port == 0:
        can_port = random.randint(20000, 60000)
    glove_port = int(LaunchConfiguration('glove_port').perform(context))
    if glove_port == 0:
        glove_port = _free_udp_port()
    can_bus = {'can.interface': 'udp_multicast',
               'can.channel': LaunchConfiguration('can_group').perform(context),
               'can.port': can_port}
    glove = {'glove.host': '127.0.0.1', 'glove.port': glove_port}
    tracker_sim, tracker_bridge, tracker_env = launch_support.tracker_wiring(params)
    wiring = launch_support.write_launch_parameters({
        'plant_sim': {'config': params, 'real_time_factor': 1.0, **glove, **can_bus,
                      **tracker_sim},
        'valve_driver': {**can_bus},
        'sensor_bridge': {**glove, **tracker_bridge},
    })
    files = launch_support.parameter_files(params, overlays, wiring)
    env = launch_support.dds_environment(LaunchConfiguration('dds_transport').perform(context))
    return [
        Node(package='agonist_ros', executable='plant_sim', name='plant_sim',
             output='screen', emulate_tty=True, parameters=files, additional_env=env),
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True, parameters=files, additional_env=env),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True, parameters=files,
             additional_env={**env, **tracker_env}),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True, parameters=files, additional_env=env),
        RegisterEventHandler(OnShutdown(
            on_shutdown=lambda event, ctx: launch_support.remove_launch_files(wiring))),
    ]


def generate_launch_description():
    """Return the simulated graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof',
                              description='Which hand: ' + ' | '.join(CONFIGS)
                              + ', or the path of a parameters YAML'),
        DeclareLaunchArgument('overlay', default_value='',
                              description='a parameters YAML applied after config (e.g. '
                                          "calibrate_tracker's output; '' for none)"),
        DeclareLaunchArgument('can_group', default_value='239.74.163.2',
                              description='Multicast group of the simulated CAN bus'),
        DeclareLaunchArgument('can_port', default_value='0',
                              description='UDP port of the simulated CAN bus (0: random, '
                                          'per launch)'),
        DeclareLaunchArgument('glove_port', default_value='0',
                              description='UDP port of the simulated glove stream (0: a '
                                          'free port, per launch)'),
        DeclareLaunchArgument('dds_transport', default_value='udpv4',
                              choices=list(launch_support.DDS_TRANSPORTS),
                              description=launch_support.DDS_TRANSPORT_HELP),
        OpaqueFunction(function=_nodes),
    ])
