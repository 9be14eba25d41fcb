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


NODE_EXECUTABLES = ('valve_driver', 'sensor_bridge', 'ar_ac_controller', 'plant_sim')


def help_example(exe_path, env):
    """Return the `ros2 run ...` example of an executable's --help epilog (one line)."""
    out = subprocess.run([str(exe_path), '--help'], env=env, capture_output=True, text=True,
                         timeout=60).stdout
    text = out.split('e.g. a shipped config and one value of it changed:\n', 1)[1]
    lines = text.splitlines()
    return lines[0].rstrip('\\').strip() + ' ' + lines[1].strip()


def get_parameter(node_name, name, timeout=20.0):
    """Return a parameter's value from a running node (what `ros2 param get` prints)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import parameter_value_to_python
    from rclpy.parameter_client import AsyncParameterClient
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node('test_commands_param_get', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        client = AsyncParameterClient(node, node_name)
        assert client.wait_for_services(timeout_sec=timeout), f'{node_name} did not appear'
        # A request sent before the service matched this client is never answered (the
        # discovery data of a node of that name that just ended can make wait_for_services
        # succeed early): ask again, up to three times.
        for _ in range(3):
            future = client.get_parameters([name])
            executor.spin_until_future_complete(future, timeout_sec=5.0)
            if future.done():
                return parameter_value_to_python(future.result().values[0])
        raise AssertionError(f'{node_name} did not answer get_parameters({name!r})')
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.mark.graph
@pytest.mark.parametrize('name', NODE_EXECUTABLES)
def test_the_help_example_sets_the_value_it_shows(name, colcon_install, installed_env):
    """
    Run the --ros-args example of each node's --help as printed: it sets its value.

    `ros2 run` is the installed executable, `$(ros2 pkg prefix agonist_ros)` the install
    prefix; the node prints no WARN about an override without effect.
    """
    command = help_example(colcon_install / 'lib/agonist_ros' / name, installed_env)
    words = command.replace('$(ros2 pkg prefix agonist_ros)', str(colcon_install)).split()
    assert words[:4] == ['ros2', 'run', 'agonist_ros', name], command
    args = words[4:]
    param, value = args[-1].split(':', 1)[1].split(':=')
    proc = subprocess.Popen([str(colcon_install / 'lib/agonist_ros' / name), *args],
                            env=installed_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        try:
            got = get_parameter(name, param)
        except AssertionError:
            proc.terminate()
            output = proc.communicate(timeout=20)[0]
            if name == 'sensor_bridge' and 'Address already in use' in output:
                pytest.skip("the example binds the config's glove port 50000, in use on this "
                            'machine by another program')
            raise AssertionError(output) from None
        assert float(got) == float(value), (param, got, value)
    finally:
        proc.send_signal(subprocess.signal.SIGINT)
        output = proc.communicate(timeout=20)[0]
    assert 'has no effect' not in output, output


@pytest.mark.graph
def test_a_shadowed_override_is_one_warn_line_with_the_form_that_works(
        colcon_install, installed_env):
    """`-p rate_hz:=500.0` next to the config: one WARN, and its suggested form works."""
    exe = str(colcon_install / 'lib/agonist_ros/ar_ac_controller')
    cfg = str(colcon_install / 'share/agonist_ros/config/one_dof.yaml')

    def start(*extra):
        return subprocess.Popen([exe, '--ros-args', '--params-file', cfg, *extra],
                                env=installed_env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)

    def stop(proc):
        proc.send_signal(subprocess.signal.SIGINT)
        return proc.communicate(timeout=20)[0]

    proc = start('-p', 'rate_hz:=500.0')
    try:
        assert get_parameter('ar_ac_controller', 'rate_hz') == 200.0   # the file's value
    finally:
        output = stop(proc)
    warns = [line for line in output.splitlines() if 'has no effect' in line]
    assert len(warns) == 1 and warns[0].startswith('[WARN]'), output
    assert '-p rate_hz:=500.0 has no effect: rate_hz = 200.0 from --params-file' in warns[0]
    form = warns[0].split('give `-p ', 1)[1].split('`', 1)[0]
    assert form == 'ar_ac_controller:rate_hz:=500.0', warns[0]
    proc = start('-p', 'rate_hz:=500.0', '-p', form)
    try:
        assert get_parameter('ar_ac_controller', 'rate_hz') == 500.0
    finally:
        output = stop(proc)
    assert 'has no effect' not in output, output
