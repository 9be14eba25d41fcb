"""ament_python build script for agonist_ros."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'agonist_ros'

# One console script per executable (docs/architecture.md, section 2).
EXECUTABLES = {
    'valve_driver': 'agonist_ros.nodes.valve_driver:main',
    'sensor_bridge': 'agonist_ros.nodes.sensor_bridge:main',
    'ar_ac_controller': 'agonist_ros.nodes.ar_ac_controller:main',
    'plant_sim': 'agonist_ros.nodes.plant_sim:main',
    'bringup': 'agonist_ros.nodes.bringup:main',
    'trial_runner': 'agonist_ros.nodes.trial_runner:main',
    'reproduce': 'agonist_ros.experiments.reproduce:main',
    'analyze': 'agonist_ros.experiments.analyze:main',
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
        ('share/' + package_name + '/config', glob('config/*.yaml')),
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
