"""Test-session setup: an isolated ROS graph per run, and the colcon-built package."""

import ast
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import domains
import pytest

# Set before anything initialises rclpy, so no run ever sees another run's nodes: a block of
# ROS domains reserved for this run alone (test/domains.py), its first for the run's nodes.
if domains.ENV_BLOCK not in os.environ:
    os.environ[domains.ENV_BLOCK] = str(domains.reserve())
os.environ['ROS_DOMAIN_ID'] = str(domains.domain('run'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
# valve_driver keeps a ~/stop latch under $ROS_HOME (honoured at the next start): a test run
# has its own, so no test leaves a latch for the lab's driver or for another run.
os.environ['ROS_HOME'] = tempfile.mkdtemp(prefix='agonist_test_ros_home_')

REPO = pathlib.Path(__file__).resolve().parents[1]


def executables():
    """Return the console scripts declared in setup.py (name -> module:function)."""
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and node.targets[0].id == 'EXECUTABLES':
            return ast.literal_eval(node.value)
    raise AssertionError('setup.py has no EXECUTABLES dict')


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory):
    """
    Build the package with colcon into a temporary workspace, as the lab PC does.

    Returns the install prefix of the package (``<ws>/install/agonist_ros``).
    """
    ws = tmp_path_factory.mktemp('colcon_ws')
    colcon = shutil.which('colcon', path=str(pathlib.Path(sys.executable).parent))
    assert colcon, 'colcon is not installed in the venv (see requirements.txt)'
    proc = subprocess.run(
        [colcon, 'build', '--paths', str(REPO), '--build-base', str(ws / 'build'),
         '--install-base', str(ws / 'install'), '--event-handlers', 'console_direct-'],
        cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    return ws / 'install' / 'agonist_ros'


@pytest.fixture(scope='session')
def installed_env(colcon_install):
    """Environment of a shell that sourced install/setup.bash (what `ros2 run` sees)."""
    env = dict(os.environ)
    site = next((colcon_install / 'lib').glob('python3*/site-packages'))
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(site), env.get('PYTHONPATH')]))
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        filter(None, [str(colcon_install), env.get('AMENT_PREFIX_PATH')]))
    env['PATH'] = os.pathsep.join([str(pathlib.Path(sys.executable).parent), env['PATH']])
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture(scope='session')
def reproduction(tmp_path_factory):
    """
    Run ``reproduce`` with its default seeds, once per test session.

    Returns its results (numbers per seed, the claims, the figures); ``results['out']`` is the
    folder with report.md, the PNGs and the calibrated YAMLs.
    """
    from agonist_ros.experiments import reproduce
    out = tmp_path_factory.mktemp('reproduce')
    results = reproduce.run(str(out), log=lambda *args, **kwargs: None,
                            jobs=reproduce.DEFAULT_JOBS)
    results['out'] = out
    return results


@pytest.fixture(scope='session')
def atc3dg_standin(tmp_path_factory):
    """
    Path of the ATC3DG stand-in, compiled once per run with the system C compiler.

    Skips (with the reason) the tests that need it when this machine has no C compiler.
    """
    from agonist_ros.sim.tracker_standin import build_standin, CompilerMissing
    try:
        return build_standin(tmp_path_factory.mktemp('atc3dg'))
    except CompilerMissing as exc:
        pytest.skip(f'the ATC3DG stand-in cannot be built: {exc}')


def pytest_sessionfinish(session, exitstatus):
    """Remove this run's ROS_HOME (logs, stop latches)."""
    shutil.rmtree(os.environ['ROS_HOME'], ignore_errors=True)
