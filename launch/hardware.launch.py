"""
The lab PC's graph: regulators on the real CAN bus, the real glove or tracker.

    ros2 launch agonist_ros hardware.launch.py config:=squse_hand

Starts ar_ac_controller, valve_driver and sensor_bridge, one process each, with the
config's YAML (share/agonist_ros/config/<config>.yaml). The devices are addressed by the
YAML's own ``can.*`` (valve_driver) and ``glove.*`` (sensor_bridge) parameters; nothing is
overridden here.

"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

CONFIGS = ['one_dof', 'index_finger', 'squse_hand']


def generate_launch_description():
    """Return the hardware graph's launch description."""
    # A list of substitutions is concatenated into one path by launch_ros (any Jazzy).
    params = [FindPackageShare('agonist_ros'), '/config/', LaunchConfiguration('config'), '.yaml']
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='one_dof', choices=CONFIGS,
                              description='Which hand: ' + ' | '.join(CONFIGS)),
        Node(package='agonist_ros', executable='valve_driver', name='valve_driver',
             output='screen', emulate_tty=True, parameters=[params]),
        Node(package='agonist_ros', executable='sensor_bridge', name='sensor_bridge',
             output='screen', emulate_tty=True, parameters=[params]),
        Node(package='agonist_ros', executable='ar_ac_controller', name='ar_ac_controller',
             output='screen', emulate_tty=True, parameters=[params]),
    ])
