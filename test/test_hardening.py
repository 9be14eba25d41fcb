"""
What no client or configuration can do to a node: crash it, or start it silently wrong.

The installed executables run as separate processes (as ``ros2 run`` starts them) in a ROS
domain of their own; a test node plays the client: ``ros2 lifecycle set`` and ``ros2 param
set`` send exactly these service requests.
"""

import os
import random
import re
import signal
import socket
import subprocess
import sys
import time

from agonist_ros.core.params import config_path
import can
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import domains
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from node_harness import Graph
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from waiting import stop_process, wait_until

pytestmark = pytest.mark.graph

NODES = ('valve_driver', 'sensor_bridge', 'ar_ac_controller', 'plant_sim')
#: A ROS domain for this module's processes alone (another run's nodes cannot answer).
DOMAIN = domains.domain('hardening')


@pytest.fixture(scope='module')
def env(installed_env):
    return {**installed_env, 'ROS_DOMAIN_ID': str(DOMAIN)}


@pytest.fixture(scope='module')
def client():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    graph = Graph(ctx)
    yield graph
    graph.close()
    rclpy.shutdown(context=ctx)


def _bus_args(name):
    group = f'239.75.{random.randint(1, 254)}.{random.randint(1, 254)}'
    port = random.randint(40000, 60000)
    if name in ('valve_driver', 'plant_sim'):
        return [f'{name}:can.interface:=udp_multicast', f'{name}:can.channel:={group}',
                f'{name}:can.port:={port}']
    if name == 'sensor_bridge':
        return [f'{name}:glove.port:=0']
    return []


def _start(colcon_install, env, name, params_file, extra=()):
    args = [str(colcon_install / 'lib/agonist_ros' / name), '--ros-args']
    if params_file is not None:
        args += ['--params-file', str(params_file)]
    for p in [*_bus_args(name), *extra]:
        args += ['-p', p]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _call(graph, srv_type, name, request, timeout=5.0):
    cli = graph.helper.create_client(srv_type, name)
    try:
        assert cli.wait_for_service(timeout_sec=15.0), f'{name} not available'
        return graph.call(cli, request, timeout)
    finally:
        graph.helper.destroy_client(cli)


def _state(graph, node):
    return _call(graph, GetState, f'/{node}/get_state', GetState.Request()).current_state.id


def _change(graph, node, transition_id=0, label=''):
    request = ChangeState.Request()
    request.transition.id = transition_id
    request.transition.label = label
    return _call(graph, ChangeState, f'/{node}/change_state', request).success


# -- lifecycle requests ----------------------------------------------------------------------
@pytest.mark.parametrize('node', ['valve_driver', 'sensor_bridge'])
def test_an_invalid_lifecycle_request_is_refused_and_the_node_keeps_running(
        colcon_install, env, client, node):
    proc = _start(colcon_install, env, node, config_path('one_dof'))
    try:
        assert wait_until(lambda: _state(client, node) == State.PRIMARY_STATE_ACTIVE, 20.0)
        # `ros2 lifecycle set /<node> activate` on an active node; a made-up id and label
        assert _change(client, node, Transition.TRANSITION_ACTIVATE) is False
        assert _change(client, node, 99) is False
        assert _change(client, node, label='explode') is False
        assert proc.poll() is None, stop_process(proc)
        assert _state(client, node) == State.PRIMARY_STATE_ACTIVE
        # still serving valid requests
        assert _change(client, node, Transition.TRANSITION_DEACTIVATE) is True
        assert _state(client, node) == State.PRIMARY_STATE_INACTIVE
        assert _change(client, node, Transition.TRANSITION_DEACTIVATE) is False
        assert _change(client, node, Transition.TRANSITION_ACTIVATE) is True
    finally:
        out = stop_process(proc)
    assert proc.returncode == 0, out
    assert re.search(r'refused lifecycle transition id 3: not valid from state .active.; '
                     r'valid: .*deactivate \(4\)', out), out
    assert 'Traceback' not in out, out


# -- parameter requests ----------------------------------------------------------------------
def _double(name, value):
    return ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                        double_value=value))


def _get(client, node, name):
    request = GetParameters.Request(names=[name])
    return _call(client, GetParameters, f'/{node}/get_parameters', request).values[0]


def test_parameter_sets_name_the_undeclared_parameter_and_batches_are_all_or_nothing(
        colcon_install, env, client):
    node = 'ar_ac_controller'
    proc = _start(colcon_install, env, node, config_path('one_dof'))
    try:
        assert wait_until(lambda: _get(client, node, 'gains.hinge.p').double_value > 0, 20.0)
        p0 = _get(client, node, 'gains.hinge.p').double_value
        one = _call(client, SetParameters, f'/{node}/set_parameters', SetParameters.Request(
            parameters=[_double('gains.hinge.q', 1.0)])).results
        assert [r.successful for r in one] == [False]
        assert "'gains.hinge.q'" in one[0].reason and 'not declared' in one[0].reason
        # a batch with one refused value (theta_min above theta_max) changes nothing
        batch = _call(client, SetParameters, f'/{node}/set_parameters', SetParameters.Request(
            parameters=[_double('gains.hinge.p', p0 + 0.25),
                        _double('joint.hinge.theta_min', 3.0)])).results
        assert [r.successful for r in batch] == [False, False]
        assert 'theta_min' in batch[1].reason, batch[1].reason
        assert 'not applied' in batch[0].reason and 'theta_min' in batch[0].reason
        assert _get(client, node, 'gains.hinge.p').double_value == p0
        atomic = _call(client, SetParametersAtomically, f'/{node}/set_parameters_atomically',
                       SetParametersAtomically.Request(
                           parameters=[_double('gains.hinge.p', 0.6),
                                       _double('no.such', 1.0)])).result
        assert not atomic.successful and "'no.such'" in atomic.reason
        assert _get(client, node, 'gains.hinge.p').double_value == p0
        # a valid batch applies as a whole
        ok = _call(client, SetParameters, f'/{node}/set_parameters', SetParameters.Request(
            parameters=[_double('gains.hinge.p', 0.6), _double('gains.hinge.i', 1.5)])).results
        assert [r.successful for r in ok] == [True, True]
        assert _get(client, node, 'gains.hinge.i').double_value == 1.5
    finally:
        out = stop_process(proc)
    assert 'Traceback' not in out, out


# -- configuration errors at start -----------------------------------------------------------
def _one_line_exit(proc, timeout=5.0 + 10.0):
    """Return the output of a process that must exit by itself with the config status."""
    t0 = time.monotonic()
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f'still running after {timeout} s:\n{out}')
    return out, time.monotonic() - t0


@pytest.mark.parametrize('case', ['missing', 'empty', 'not_yaml', 'not_a_mapping'])
@pytest.mark.parametrize('node', NODES)
def test_a_params_file_it_cannot_use_ends_the_node_with_one_line(
        colcon_install, env, tmp_path, node, case):
    path = tmp_path / 'config.yaml'
    if case == 'empty':
        path.write_text('')
    elif case == 'not_yaml':
        path.write_text('/**:\n  ros__parameters:\n    joints: hinge: knee\n')
    elif case == 'not_a_mapping':
        path.write_text('- joints\n- actuators\n')
    out, took = _one_line_exit(_start(colcon_install, env, node, path))
    assert 'Traceback' not in out, out
    expected = {'missing': 'cannot read --params-file', 'empty': 'is empty',
                'not_yaml': 'is not valid YAML (line 3', 'not_a_mapping': 'must map node'}
    lines = [line for line in out.splitlines() if 'configuration error' in line]
    assert len(lines) == 1 and expected[case] in lines[0] and str(path) in lines[0], out


@pytest.mark.parametrize('node, line, edited, expected', [
    ('valve_driver', '    p_max: 0.2', '    p_max: 0.5',
     "parameter 'p_max' = 0.5 is outside its range [0.0, 0.2]"),
    ('ar_ac_controller', '    rate_hz: 200.0', '    rate_hz: [200.0]',
     "parameter 'rate_hz' = '[200.0]' has type DOUBLE_ARRAY, expected DOUBLE"),
    ('sensor_bridge', '    stale_timeout: 0.1              # s without a sample',
     '    stale_timeout: fast  # s without a sample',
     "parameter 'stale_timeout' = 'fast' has type STRING, expected DOUBLE"),
    ('plant_sim', '    seed: 0 ', '    seed: -5 ',
     "parameter 'seed' = -5 is outside its range [0, 2147483647]"),
])
def test_a_value_out_of_range_or_of_the_wrong_type_ends_the_node_with_one_line(
        colcon_install, env, tmp_path, node, line, edited, expected):
    text = open(config_path('one_dof')).read()
    assert line in text, f'{line!r} is not in one_dof.yaml'
    path = tmp_path / 'edited.yaml'
    path.write_text(text.replace(line, edited, 1))
    proc = _start(colcon_install, env, node, path)
    out, took = _one_line_exit(proc)
    assert proc.returncode == 2, out
    assert 'Traceback' not in out, out
    lines = [line for line in out.splitlines() if 'configuration error' in line]
    assert len(lines) == 1 and expected in lines[0], out


def _edited(tmp_path, edits):
    """Write one_dof.yaml with ``edits`` ((old line, new line) pairs) applied; return its path."""
    text = open(config_path('one_dof')).read()
    for old, new in edits:
        assert old in text, f'{old!r} is not in one_dof.yaml'
        text = text.replace(old, new, 1)
    path = tmp_path / 'edited.yaml'
    path.write_text(text)
    return path


_FATAL_STAMP = re.compile(r'\[FATAL\] \[(\d+\.\d+)\] \[[a-z_]+\]: configuration error: (.*)')


@pytest.mark.parametrize('node, edits, extra, expected', [
    ('ar_ac_controller', [('joints: [hinge]', 'joints: [hinge, hinge]')], [],
     "parameter 'joints' = ['hinge', 'hinge'] lists 'hinge' twice"),
    ('sensor_bridge', [('joints: [hinge]', 'joints: [hinge, hinge]')], [],
     "parameter 'joints' = ['hinge', 'hinge'] lists 'hinge' twice"),
    ('ar_ac_controller', [('    joint.hinge.flexor: flexor\n', '')], [],
     "parameter 'joint.hinge.flexor' is not set"),
    ('ar_ac_controller', [('joint.hinge.flexor: flexor', 'joint.hinge.flexor: biceps')], [],
     "joint.hinge.flexor = 'biceps' is not an actuator (actuators: ['flexor', 'extensor'])"),
    ('ar_ac_controller', [('actuators: [flexor, extensor]', 'actuators: [flexor]')], [],
     "joint.hinge.extensor = 'extensor' is not an actuator (actuators: ['flexor'])"),
    ('ar_ac_controller', [], ['ar_ac_controller:future_tolerance:=-1.0'],
     "parameter 'future_tolerance' = -1.0 is outside its range [0.0, 10.0]"),
    ('sensor_bridge', [('map.hinge.sign: 1.0', 'map.hinge.sign: 0.5')], [],
     "parameter 'map.hinge.sign' = 0.5: sign must be +1 or -1"),
    ('sensor_bridge', [('backend: glove_stream', 'backend: tracker')], [],
     "parameter 'backend' = 'tracker' is not one of ['atc3dg', 'glove_stream', 'replay']"),
    ('sensor_bridge', [], ['sensor_bridge:startup_grace:=-2.0'],
     "parameter 'startup_grace' = -2.0 is outside its range [0.0, 600.0]"),
])
def test_a_configuration_error_of_the_bridge_or_the_controller_ends_it_with_one_line(
        colcon_install, env, tmp_path, node, edits, extra, expected):
    """One [FATAL] line naming parameter, value and rule; exit 2 within 5 s of the start."""
    t_start = time.time()
    proc = _start(colcon_install, env, node, _edited(tmp_path, edits), extra)
    out, _ = _one_line_exit(proc)
    assert proc.returncode == 2, out
    assert 'Traceback' not in out and '[ERROR]' not in out, out
    lines = [m for m in map(_FATAL_STAMP.search, out.splitlines()) if m]
    assert len(lines) == 1 and lines[0][2].startswith(expected), out
    # the node's own log stamp: how long it took, whatever this test process was doing
    assert float(lines[0][1]) - t_start <= 5.0, out


def test_the_bridge_exits_when_it_cannot_bind_the_glove_port_at_start(colcon_install, env):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(('127.0.0.1', 0))
        port = blocker.getsockname()[1]
        proc = _start(colcon_install, env, 'sensor_bridge', config_path('one_dof'),
                      ['sensor_bridge:glove.host:=127.0.0.1', f'sensor_bridge:glove.port:={port}'])
        out, _ = _one_line_exit(proc)
    assert proc.returncode == 2, out
    lines = [line for line in out.splitlines() if 'configuration error' in line]
    assert len(lines) == 1, out
    assert f'cannot bind UDP 127.0.0.1:{port}' in lines[0] and 'glove.port' in lines[0], out
    assert 'Traceback' not in out and '[ERROR]' not in out, out


def test_the_bridge_starts_quietly_without_a_glove(colcon_install, env, client):
    """No sample yet: WARN in /diagnostics after stale_timeout, no ERROR logged before grace."""
    seen = []
    sub = client.helper.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda m: seen.extend(s for s in m.status if s.name.endswith('sensor_bridge')), 10)
    proc = _start(colcon_install, env, 'sensor_bridge', config_path('one_dof'),
                  ['sensor_bridge:startup_grace:=30.0'])
    try:
        assert wait_until(lambda: any(s.level == DiagnosticStatus.WARN
                                      and 'no sample yet' in s.message for s in seen), 20.0), \
            [s.message for s in seen]
        assert proc.poll() is None
    finally:
        client.helper.destroy_subscription(sub)
        out = stop_process(proc)
    assert proc.returncode == 0, out
    assert '[ERROR]' not in out and 'Traceback' not in out, out


# -- parent death ----------------------------------------------------------------------------
PARENT = """
import subprocess, sys
child = subprocess.Popen(sys.argv[1:])
print(child.pid, flush=True)
child.wait()
"""


def test_a_node_whose_parent_dies_shuts_down_with_its_safe_output(colcon_install, env, client,
                                                                  tmp_path):
    """
    Kill -9 the process that started the controller (as if it were `ros2 launch`).

    The controller publishes its safe pressure and exits by itself within 1 s, judged by
    the stamp of its own log line (not by when this test process gets to look).
    """
    seen = []
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    sub = client.helper.create_subscription(
        Float64MultiArray, '/pressure_commands', lambda m: seen.append(list(m.data)), qos)
    log = open(tmp_path / 'node.log', 'w+')
    exe = str(colcon_install / 'lib/agonist_ros/ar_ac_controller')
    parent = subprocess.Popen(
        [sys.executable, '-c', PARENT, exe, '--ros-args', '--params-file',
         config_path('one_dof'), '-p', 'ar_ac_controller:joint.hinge.target:=-0.3'],
        env=env, stdout=subprocess.PIPE, stderr=log, text=True)
    child = int(parent.stdout.readline())
    try:
        assert wait_until(lambda: any(v and max(v) > 0 for v in seen), 20.0), 'no commands'
        t_kill = time.time()
        parent.kill()
        parent.wait()
        assert wait_until(lambda: not os.path.exists(f'/proc/{child}'), 10.0), 'still running'
        assert wait_until(lambda: seen and seen[-1] == [0.0, 0.0], 2.0), seen[-3:]
    finally:
        client.helper.destroy_subscription(sub)
        if os.path.exists(f'/proc/{child}'):
            os.kill(child, signal.SIGKILL)
    log.seek(0)
    out = log.read()
    m = re.search(r'\[WARN\] \[(\d+\.\d+)\] \[ar_ac_controller\]: parent process is gone', out)
    assert m, out
    assert float(m[1]) - t_kill <= 1.0, f'{float(m[1]) - t_kill:.3f} s after the kill\n{out}'
    assert 'shutdown: published 0.0 MPa on every actuator' in out, out
    assert 'Traceback' not in out, out


@pytest.mark.parametrize('node, edit, expected', [
    ('valve_driver', ('    actuators: [flexor, extensor]   # order of /pressure_commands\n', ''),
     "parameter 'actuators' is not set"),
    ('valve_driver', ('    actuators: [flexor, extensor]', '    actuators: [flexor, flexor]'),
     "parameter 'actuators' = ['flexor', 'flexor'] names ['flexor'] more than once"),
    ('valve_driver', ('    layout.full_scale_mpa: 0.2', '    layout.full_scale_mpa: 0.1'),
     "parameter 'p_max' = 0.2 exceeds 'layout.full_scale_mpa' = 0.1"),
    ('valve_driver', ('    layout.byte_order: little', '    layout.byte_order: middle'),
     "parameter 'layout.byte_order' = 'middle': byte_order must be one of"),
    ('valve_driver', ('    layout.channels_per_frame: 4', '    layout.channels_per_frame: 9'),
     "parameter 'layout.channels_per_frame' = 9 is outside its range [1, 4]"),
    ('plant_sim', ('    feedback_rate_hz: 100.0', '    feedback_rate_hz: 100.0\n'
                                                  '    layout.byte_order: middle'),
     "parameter 'layout.byte_order' = 'middle': byte_order must be one of"),
])
def test_a_configuration_the_node_cannot_use_ends_it_with_one_line(
        colcon_install, env, tmp_path, node, edit, expected):
    """With autostart a configure failure ends the node: one line naming the rule, exit 2."""
    text = open(config_path('one_dof')).read()
    assert edit[0] in text, f'{edit[0]!r} is not in one_dof.yaml'
    path = tmp_path / 'edited.yaml'
    path.write_text(text.replace(edit[0], edit[1], 1))
    proc = _start(colcon_install, env, node, path)
    out, took = _one_line_exit(proc)
    assert proc.returncode == 2, out
    assert 'Traceback' not in out, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and 'configuration error' in lines[0] and expected in lines[0], out


def _loaded(pid, library):
    """Return whether process ``pid`` has mapped a shared object whose path has ``library``."""
    try:
        with open(f'/proc/{pid}/maps') as maps:
            return any(library in line for line in maps)
    except OSError:
        return False


@pytest.mark.parametrize('phase', ['numpy', '_rclpy_pybind11', 'rcl_lifecycle'])
def test_a_sigint_during_start_up_ends_the_process_cleanly(colcon_install, env, phase):
    """
    A SIGINT while the modules import (or the node is built): exit 0, no traceback.

    The signal goes out once the process has loaded ``phase`` (numpy: early in the imports;
    rclpy's extension: later; rcl_lifecycle: the node is being built), read from its memory
    map, so the phase does not depend on how fast this machine is.
    """
    proc = _start(colcon_install, env, 'valve_driver', config_path('one_dof'))
    assert wait_until(lambda: _loaded(proc.pid, phase) or proc.poll() is not None, 30.0,
                      period=0.001)
    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=20.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f'still running 20 s after SIGINT:\n{out}')
    assert proc.returncode == 0, out
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out


def test_a_valve_driver_whose_parent_dies_vents_and_exits_within_1s(colcon_install, env, client):
    """
    Kill -9 the process that started valve_driver while commands keep coming.

    The driver's last frames are the vent (0 counts on every channel), sent within 1 s of the
    kill by their kernel receive stamps on an independent listener of the bus, and the driver
    exits by itself.
    """
    group = f'239.76.{random.randint(1, 254)}.{random.randint(1, 254)}'
    port = random.randint(40000, 60000)
    listener = can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0)
    frames = []
    pub = client.helper.create_publisher(Float64MultiArray, '/pressure_commands', 10)
    timer = client.helper.create_timer(0.01, lambda: pub.publish(
        Float64MultiArray(data=[0.1, 0.05])))
    exe = str(colcon_install / 'lib/agonist_ros/valve_driver')
    parent = subprocess.Popen(
        [sys.executable, '-c', PARENT, exe, '--ros-args', '--params-file',
         config_path('one_dof'), '-p', 'valve_driver:can.interface:=udp_multicast',
         '-p', f'valve_driver:can.channel:={group}', '-p', f'valve_driver:can.port:={port}'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    child = int(parent.stdout.readline())

    def read_until(predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = listener.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == 0x200:
                frames.append((msg.timestamp, bytes(msg.data)))
                if predicate():
                    return True
        return False
    try:
        assert read_until(lambda: frames[-1][1][:2] != bytes(2), 20.0), 'never pressurised'
        t_kill = time.time()
        parent.kill()
        parent.wait()
        assert wait_until(lambda: not os.path.exists(f'/proc/{child}'), 10.0), 'still running'
        read_until(lambda: False, 0.3)   # the frames still in the socket
    finally:
        client.helper.destroy_timer(timer)
        client.helper.destroy_publisher(pub)
        listener.shutdown()
        if os.path.exists(f'/proc/{child}'):
            os.kill(child, signal.SIGKILL)
    t_last, data = frames[-1]
    assert data == bytes(len(data)), f'the last frame is not the vent: {data.hex()}'
    vent = next(t for t, d in frames if t >= t_kill and d == bytes(len(d)))
    assert vent - t_kill <= 1.0, f'vent {vent - t_kill:.3f} s after the kill'
