"""
The lab PC's graph: regulators on the real CAN bus, the real glove or tracker.

    ros2 launch agonist_ros hardware.launch.py config:=index_finger
    ros2 launch agonist_ros hardware.launch.py config:=$HOME/calibrated_one_dof.yaml \
        can_channel:=can1 glove_port:=50001
    ros2 launch agonist_ros hardware.launch.py config:=one_dof_tracker \
        overlay:=hinge_calibration.yaml
    ros2 launch agonist_ros hardware.launch.py --show-args

Starts ar_ac_controller, valve_driver and sensor_bridge, one process each, with one
parameters YAML: ``config:=`` is a shipped name (share/agonist_ros/config/<name>.yaml) or
the path of a YAML (a calibrated or lab-edited copy), and ``overlay:=`` an optional second
YAML applied after it (e.g. the tracker calibration that calibrate_tracker writes). The
devices are the YAML's own ``can.*`` (valve_driver) and ``glove.*`` / ``tracker.*``
(sensor_bridge) parameters unless an argument below gives one. The arguments given go to
the nodes in one parameters file after the config and the overlay, addressed to each node
by name, so they beat the YAML's node blocks; the file is removed when the launch shuts down
(agonist_ros.nodes.launch_support says why a ``-p`` would not do).
"""

import os

from agonist_ros.nodes import launch_support
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnShutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIGS = ['one_dof', 'one_dof_tracker', 'index_finger', 'squse_hand']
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
    'tracker_library': ('sensor_bridge', 'tracker.library',
                        'ATC3DG library of the 3D Guidance tracker (backend atc3dg): a file '
                        'name the loader finds or a path'),
    'mode': ('ar_ac_controller', 'mode',
             'controller mode at start: feedforward | feedback | feedforward_feedback'),
}


def given_values(context) -> dict:
    """Return {node: {parameter: value}} of every non-empty argument, typed as rcl types -p."""
    values = {'valve_driver': {}, 'sensor_bridge': {}, 'ar_ac_controller': {}}
    for arg, (owner, name, _) in OVERRIDES.items():
        text = LaunchConfiguration(arg).perform(context)
        if text != '':
            values[owner][name] = launch_support.argument_value(text)
    return values


def _nodes(context):
    """Create the three nodes once the arguments are known."""
    share = os.path.join(get_package_share_directory('agonist_ros'), 'config')
    params = launch_support.config_file(LaunchConfiguration('config').perform(context), share)
    overlays = launch_support.overlay_files(LaunchConfiguration('overlay').perform(context))
    wiring = launch_support.write_launch_parameters(given_values(context))
    files = launch_support.parameter_files(params, overlays, wiring)
    log_level = ['--log-level', LaunchConfiguration('log_level').perform(context)]
    env = launch_support.dds_environment(LaunchConfiguration('dds_transport').perform(context))
    return [
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True, parameters=files, ros_arguments=log_level,
             additional_env=env),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True, parameters=files, ros_arguments=log_level,
             additional_env=env),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True, parameters=files, ros_arguments=log_level,
             additional_env=env),
        RegisterEventHandler(OnShutdown(
            on_shutdown=lambda event, ctx: launch_support.remove_launch_files(wiring))),
    ]


def generate_launch_description():
    """Return the hardware graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof',
                              description='Which hand: ' + ' | '.join(CONFIGS)
                              + ', or the path of a parameters YAML'),
        DeclareLaunchArgument('overlay', default_value='',
                              description='a parameters YAML applied after config (e.g. '
                                          "calibrate_tracker's output; '' for none)"),
        *[DeclareLaunchArgument(arg, default_value='', description=text
                                + " (default '': the config's value)")
          for arg, (_, _, text) in OVERRIDES.items()],
        DeclareLaunchArgument('log_level', default_value='info',
                              description='log level of every node: debug | info | warn | '
                                          'error'),
        DeclareLaunchArgument('dds_transport', default_value='udpv4',
                              choices=list(launch_support.DDS_TRANSPORTS),
                              description=launch_support.DDS_TRANSPORT_HELP),
        OpaqueFunction(function=_nodes),
    ])
