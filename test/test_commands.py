"""
The quick commands that README.md, docs/benchmarks.md and the Makefile advertise run as printed.

Each runs in a fresh process with no PYTHONPATH, as from a shell in a fresh clone after
`make venv`: the executables of setup.py from ``.venv/bin`` (where `make venv` installs this
checkout, editable), and the benchmark scripts from the repository root with the venv's python,
in short versions (no number is checked: benchmarks are timed by hand, see
docs/benchmarks.md).
"""

import os
import pathlib
import subprocess
import sys

from conftest import executables, REPO
import pytest

VENV = REPO / '.venv'
IN_VENV = pathlib.Path(sys.prefix).resolve() == VENV.resolve()
needs_venv = pytest.mark.skipif(
    not IN_VENV, reason='runs .venv/bin/<name>, which `make venv` installs; this interpreter '
                        'is not the .venv of the checkout (e.g. `colcon test` on the lab PC)')


def _shell_env():
    """Return the environment of a fresh shell: no PYTHONPATH, the test run's ROS domain."""
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _run(args, cwd, timeout=120):
    proc = subprocess.run(args, cwd=cwd, env=_shell_env(), capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f'{args} failed ({proc.returncode}):\n{proc.stderr}'
    return proc.stdout


@needs_venv
@pytest.mark.parametrize('name', sorted(executables()))
def test_venv_executable_explains_itself(name, tmp_path):
    exe = VENV / 'bin' / name
    assert exe.is_file(), f'{exe} is missing: `make venv` installs the checkout into .venv'
    assert 'usage' in _run([str(exe), '--help'], cwd=tmp_path).lower()


@needs_venv
def test_venv_imports_this_checkout(tmp_path):
    """The editable install points at this checkout, from any directory."""
    out = _run([str(VENV / 'bin' / 'python'), '-c',
                'import agonist_ros; print(agonist_ros.__file__)'], cwd=tmp_path)
    assert pathlib.Path(out.strip()).resolve() == (REPO / 'agonist_ros/__init__.py').resolve()


def test_colcon_install_is_what_its_processes_import(colcon_install, installed_env, tmp_path):
    """With install/ on PYTHONPATH (a sourced workspace) the venv's editable install is unused."""
    code = 'import agonist_ros; print(agonist_ros.__file__)'
    proc = subprocess.run([sys.executable, '-c', code], env=installed_env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert pathlib.Path(proc.stdout.strip()).resolve().is_relative_to(colcon_install.resolve())


def test_make_bench_quick(tmp_path):
    """`make bench`'s two scripts, short: the core step table and the simulator's speed."""
    out = _run([sys.executable, 'bench/core_step.py', '--steps', '200', '--warmup', '20',
                '--rounds', '2', '--markdown'], cwd=REPO)
    assert '| squse_hand | 17 | feedback | PidBank |' in out
    assert '| squse_hand | 17 | feedback | scalar loop |' in out
    assert 'goal squse_hand step <= 50 us median' in out
    out = _run([sys.executable, 'bench/sim_speed.py', '--seconds', '0.1', '--loop-seconds',
                '0.1'], cwd=REPO)
    assert '| squse_hand, one Plant, 2 ms chunks | 1 |' in out
    assert '| Ar sweep, every trial stepped (baseline) | 570 |' in out


@pytest.mark.parametrize('script', ['core_step', 'sim_speed', 'executors', 'bridge_publish',
                                    'latency', 'floor_relay', 'bus_load'])
def test_bench_script_explains_itself(script):
    out = _run([sys.executable, f'bench/{script}.py', '--help'], cwd=REPO)
    assert 'usage' in out.lower()
