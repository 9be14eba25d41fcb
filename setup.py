"""ament_python build script for agonist_ros."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'agonist_ros'

# One console script per executable (docs/architecture.md, section Executables).
EXECUTABLES = {
    # the node executables start through agonist_ros.nodes.entry (a signal during start-up
    # ends them cleanly); each runs the main() of agonist_ros.nodes.<name>
    'valve_driver': 'agonist_ros.nodes.entry:valve_driver',
    'sensor_bridge': 'agonist_ros.nodes.entry:sensor_bridge',
    'ar_ac_controller': 'agonist_ros.nodes.entry:ar_ac_controller',
    'plant_sim': 'agonist_ros.nodes.entry:plant_sim',
    'bringup': 'agonist_ros.nodes.bringup:main',
    'trial_runner': 'agonist_ros.nodes.trial_runner:main',
    'send_targets': 'agonist_ros.nodes.send_targets:main',
    'calibrate_live': 'agonist_ros.nodes.calibrate_live:main',
    'reproduce': 'agonist_ros.experiments.reproduce:main',
    'analyze': 'agonist_ros.experiments.analyze:main',
    'raw_dbc': 'agonist_ros.devices.dbc:main',
    'calibrate_tracker': 'agonist_ros.tools.calibrate_tracker:main',
    'glove_exporter': 'agonist_ros.tools.glove_exporter:main',
}

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # the ATC3DG stand-in's source, compiled where a simulation needs it (sim/tracker_standin)
    package_data={'agonist_ros.sim': ['atc3dg_standin.c']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.eds')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='agonist_ros maintainers',
    maintainer_email='agonist-ros@example.org',
    description='Ar/Ac angle control of pneumatic musculoskeletal robots (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
