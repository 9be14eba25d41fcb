"""The package as the lab PC builds it: colcon install layout and runnable executables."""

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

from conftest import executables, REPO
import pytest

SHIPPED_CONFIGS = {'one_dof.yaml', 'index_finger.yaml', 'squse_hand.yaml', 'one_dof_tracker.yaml'}


def test_package_xml_declares_runtime_and_test_dependencies():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'agonist_ros'
    exec_deps = {e.text for e in root.findall('exec_depend')}
    assert {'rclpy', 'sensor_msgs', 'std_msgs', 'diagnostic_msgs', 'std_srvs',
            'trajectory_msgs', 'python3-numpy', 'python3-can'} <= exec_deps
    test_deps = {e.text for e in root.findall('test_depend')}
    assert {'ament_flake8', 'ament_pep257', 'python3-pytest'} <= test_deps
    assert root.find('export/build_type').text == 'ament_python'


def test_installed_layout(colcon_install):
    share = colcon_install / 'share'
    assert (share / 'ament_index/resource_index/packages/agonist_ros').is_file()
    assert (share / 'agonist_ros/package.xml').is_file()
    configs = {p.name for p in (share / 'agonist_ros/config').glob('*.yaml')}
    assert SHIPPED_CONFIGS <= configs
    launches = {p.name for p in (REPO / 'launch').glob('*.launch.py')}
    installed = {p.name for p in (share / 'agonist_ros/launch').glob('*.launch.py')}
    assert launches == installed
    # the ATC3DG stand-in's source, which bringup --sim compiles for a tracker config
    assert next((colcon_install / 'lib').glob(
        'python3*/site-packages/agonist_ros/sim/atc3dg_standin.c')).is_file()
    lib = colcon_install / 'lib/agonist_ros'
    for name in executables():
        exe = lib / name
        assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing or not executable'


@pytest.mark.parametrize('name', sorted(executables()))
def test_installed_executable_runs(colcon_install, installed_env, name):
    """Start each installed executable directly, as `ros2 run agonist_ros <name>` does."""
    exe = colcon_install / 'lib/agonist_ros' / name
    proc = subprocess.run([str(exe), '--help'], env=installed_env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert 'usage' in proc.stdout.lower()


def test_installed_configs_are_found_without_the_source_tree(colcon_install, installed_env):
    """The installed core resolves config names to share/agonist_ros/config (not the repo)."""
    code = ('from agonist_ros.core.params import config_path; '
            'print(config_path("index_finger"))')
    proc = subprocess.run([sys.executable, '-c', code], env=installed_env,
                          capture_output=True, text=True, cwd=colcon_install, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(colcon_install / 'share/agonist_ros/config'
                                      / 'index_finger.yaml')


def test_installed_generic_eds_is_found_without_the_source_tree(colcon_install, installed_env):
    """The canopen layout's default EDS resolves to share/agonist_ros/config."""
    code = ('from agonist_ros.devices.canopen_layout import resolve_eds; '
            'print(resolve_eds(""))')
    proc = subprocess.run([sys.executable, '-c', code], env=installed_env,
                          capture_output=True, text=True, cwd=colcon_install, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(colcon_install / 'share/agonist_ros/config'
                                      / 'cia401_analog_io.eds')


def _pins(path):
    """Return {name: version} of a requirements file's ``name==version`` lines."""
    out = {}
    for line in path.read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if '==' in line:
            name, version = line.split('==', 1)
            out[name.strip().lower()] = version.strip()
    return out


#: import name -> the package.xml key of the apt package that provides it
APT_KEYS = {'numpy': 'python3-numpy', 'can': 'python3-can', 'yaml': 'python3-yaml',
            'matplotlib': 'python3-matplotlib'}


def test_every_third_party_import_is_installed_on_the_lab_pc():
    """
    Each module the package imports comes from package.xml (rosdep/apt) or requirements-lab.

    canopen, cantools and rosbags have no Ubuntu package and no rosdep key that installs
    them, so a package.xml key for them stops `rosdep install`; they are in
    requirements-lab.txt, at the versions requirements.txt pins for the venv.
    """
    import ast
    root = ET.parse(REPO / 'package.xml').getroot()
    keys = {e.text for e in root.findall('exec_depend')}
    lab = _pins(REPO / 'requirements-lab.txt')
    imported = set()
    for path in list((REPO / 'agonist_ros').rglob('*.py')) + list((REPO / 'launch').glob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split('.')[0])
    third_party = imported - set(sys.stdlib_module_names) - {'agonist_ros'}
    missing = {m for m in third_party
               if APT_KEYS.get(m, m) not in keys and m not in lab}
    assert not missing, f'imported but installed by neither package.xml nor ' \
        f'requirements-lab.txt: {sorted(missing)}'
    assert not {'python3-canopen', 'python3-cantools', 'python3-rosbags'} & keys
    venv = _pins(REPO / 'requirements.txt')
    assert lab and all(venv.get(name) == version for name, version in lab.items()), \
        f'requirements-lab.txt {lab} differs from requirements.txt'
