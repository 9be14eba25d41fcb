"""
README's "first hour on the lab PC", run as printed against the installed package.

The block after ``<!-- first-hour -->`` is read line by line: ``ros2 run agonist_ros EXE
ARGS`` runs the installed ``lib/agonist_ros/EXE ARGS`` (what ``ros2 run`` executes),
``ros2 param set NODE NAME VALUE`` goes through the node's parameter service with the value
typed as ``ros2 param set`` types it (YAML) and prints what ``ros2 param set`` prints,
``ros2 launch`` runs the launch file through ``launch_emulation`` (its nodes started from the
install with the command lines launch_ros builds), the colcon build is the session's colcon
build.
Every ``# ->`` line must appear in the output of the command before it (numbers may
differ, ``<timestamp>`` is the trial folder printed).
"""

import re
import shlex
import subprocess
import time

from conftest import REPO
import launch_emulation
import pytest
from waiting import stop_process
import yaml

pytestmark = [pytest.mark.graph, pytest.mark.slow]
NUMBER = r'[-+]?\d+(?:\.\d+)?'


def first_hour_block():
    """Return [(command, [expected lines])] of README's first-hour block."""
    text = (REPO / 'README.md').read_text()
    block = text.split('<!-- first-hour -->', 1)[1].split('```bash\n', 1)[1].split('```', 1)[0]
    steps = []
    for line in block.splitlines():
        if line.startswith('# ->'):
            steps[-1][1].append(line[len('# -> '):])
        elif line.strip() and not line.startswith('#'):
            steps.append((line.strip(), []))
    return steps


def pattern(expected: str) -> re.Pattern:
    """Return a regex of an expected line: numbers may differ, '...' ends it."""
    expected = expected.replace('<timestamp>', '\0')
    tail = expected.endswith('...')
    if tail:
        expected = expected[:-3].rstrip()
    parts = re.split(f'({NUMBER})', expected)
    out = ''.join(NUMBER if k % 2 else re.sub(r'\\ +', r'\\s+', re.escape(p))
                  for k, p in enumerate(parts))
    return re.compile(out.replace('\0', r'\d{8}-\d{6}') + ('.*' if tail else ''))


def param_set(node_name, name, value_text):
    """Do what `ros2 param set` does; return what it prints."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node('readme_param_set', context=ctx)
    try:
        client = AsyncParameterClient(node, node_name.lstrip('/'))
        assert client.wait_for_services(timeout_sec=20.0), f'{node_name} not found'
        future = client.set_parameters([Parameter(name, value=yaml.safe_load(value_text))])
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        executor.shutdown()
        result = future.result().results[0]
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if result.successful:
        return 'Set parameter successful'
    return 'Setting parameter failed' + (f': {result.reason}' if result.reason else '')


def test_the_first_hour_runs_as_printed(colcon_install, installed_env, tmp_path):
    steps = first_hour_block()
    assert [c.split()[:2] for c, _ in steps][:3] == [['cd', '~/agonist_ws'],
                                                     ['ros2', 'launch'], ['ros2', 'run']]
    lib = colcon_install / 'lib/agonist_ros'
    graph = None
    timestamp = None
    try:
        for command, expected in steps:
            words = shlex.split(command.replace('<timestamp>', timestamp or '<timestamp>'))
            if words[0] == 'cd':                 # the colcon build: the session's fixture
                assert 'colcon build --packages-select agonist_ros' in command
                continue
            if words[:2] == ['ros2', 'launch']:
                assert words[2] == 'agonist_ros'
                args = dict(w.split(':=', 1) for w in words[4:])
                run = launch_emulation.run(words[3], share_dir=colcon_install
                                           / 'share/agonist_ros', **args)
                (tmp_path / 'launch').mkdir()
                graph = launch_emulation.Processes(run, colcon_install, installed_env,
                                                   tmp_path / 'launch')
                deadline = time.monotonic() + 60.0
                while time.monotonic() < deadline and not all(
                        pattern(e).search(graph.text()) for e in expected):
                    time.sleep(0.2)
                output = graph.text()
            elif words[:3] == ['ros2', 'param', 'set']:
                output = param_set(words[3], words[4], words[5])
            elif words[:3] == ['ros2', 'run', 'agonist_ros']:
                proc = subprocess.run([str(lib / words[3]), *words[4:]], env=installed_env,
                                      cwd=tmp_path, capture_output=True, text=True,
                                      timeout=240)
                output = proc.stdout + proc.stderr
                assert proc.returncode == 0, f'{command}:\n{output}'
                found = re.search(r'trials/(\d{8}-\d{6})/', output)
                if found:
                    timestamp = found.group(1)
            else:
                pytest.fail(f'README first hour: no way to check {command!r}')
            for e in expected:
                assert pattern(e).search(output), f'{command}: expected {e!r} in\n{output}'
        assert timestamp and (tmp_path / 'trials' / timestamp / 'bag_steps.png').is_file()
    finally:
        if graph is not None:
            graph.stop()


def tune_block_param_sets():
    """Return (name, value, comment) of the `ros2 param set` lines of README's tune block."""
    text = (REPO / 'README.md').read_text()
    block = text.split('Tune while it runs', 1)[1].split('```bash\n', 1)[1].split('```', 1)[0]
    out = []
    for line in block.splitlines():
        if line.startswith('ros2 param set /ar_ac_controller'):
            command, _, comment = line.partition('#')
            words = command.split()
            out.append((words[4], words[5], comment.strip()))
    return out


def test_the_tune_examples_do_what_their_comments_say(colcon_install, installed_env):
    """On one_dof (the config the block names): accepted sets succeed, refused ones say why."""
    sets = tune_block_param_sets()
    assert len(sets) >= 4 and any(c.startswith('refused') for _, _, c in sets)
    graph = subprocess.Popen([str(colcon_install / 'lib/agonist_ros/bringup'), '--config',
                              'one_dof'], env=installed_env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        for name, value, comment in sets:
            printed = param_set('/ar_ac_controller', name, value)
            if comment.startswith('refused'):
                assert printed.startswith('Setting parameter failed'), (name, value, printed)
                for part in comment[len('refused:'):].split(','):
                    assert part.strip() in printed, (name, value, comment, printed)
            else:
                assert printed == 'Set parameter successful', (name, value, printed)
    finally:
        stop_process(graph)
