"""
The launch files, checked without launch/launch_ros (not installed here).

They must compile, start only real executables of setup.py and declare every launch argument
they use (read from their source), and, run through ``launch_emulation`` (the launch and
launch_ros classes they use, recorded), give every node the config YAML from the package
share, then the overlay, then their own parameters file addressed to each node by name,
holding only parameters the node really declares (read from the node's source); the file is
removed at shutdown. The precedence rules of rcl they rely on are checked with rclpy.
"""

import ast
import pathlib
import re

from agonist_ros.core.params import CONFIG_NAMES
from agonist_ros.nodes import launch_support
from conftest import executables, REPO
import launch_emulation
import pytest
import yaml

LAUNCH_FILES = {'sim.launch.py': {'ar_ac_controller', 'valve_driver', 'sensor_bridge',
                                  'plant_sim'},
                'hardware.launch.py': {'ar_ac_controller', 'valve_driver', 'sensor_bridge'}}


def _tree(name):
    path = REPO / 'launch' / name
    source = path.read_text()
    compile(source, str(path), 'exec')
    return ast.parse(source)


def _calls(tree, func_name):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else getattr(f, 'attr', None)
            if name == func_name:
                yield node


def _keyword(call, name):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value
    return None


def _const(node):
    return node.value if isinstance(node, ast.Constant) else None


def declared_parameters(executable):
    """Parameter names a node's module declares: literal names and the shared tables it uses."""
    module = executables()[executable].split(':')[0]
    if module == 'agonist_ros.nodes.entry':
        from agonist_ros.nodes.entry import NODE_MODULES
        module = NODE_MODULES[executable]
    source = (REPO / pathlib.Path(*module.split('.'))).with_suffix('.py').read_text()
    names = set()
    for call in ast.walk(ast.parse(source)):
        if not isinstance(call, ast.Call):
            continue
        f = call.func
        fname = f.id if isinstance(f, ast.Name) else getattr(f, 'attr', None)
        if fname in ('declare_parameter', 'ParamSpec') and call.args:
            name = _const(call.args[0])
        elif fname in ('d', 'declare') and len(call.args) >= 2:
            name = _const(call.args[1])
        else:
            continue
        if isinstance(name, str):
            names.add(name)
    # parameter groups declared from a shared table (agonist_ros.devices.can_params)
    from agonist_ros.devices import can_params
    for table in ('CAN_PARAMETERS', 'LAYOUT_PARAMETERS'):
        if f'can_params.{table}' in source:
            names |= {spec.name for spec in getattr(can_params, table)}
    # layout.protocol and canopen.* (agonist_ros.nodes.canopen_params.declare_protocol)
    if 'declare_protocol(self)' in source:
        from agonist_ros.nodes.canopen_params import PARAMETERS
        names |= {'layout.protocol'} | {f'canopen.{p[0]}' for p in PARAMETERS}
    # the atc3dg backend's tracker.* (declared with backend: atc3dg)
    if 'def _declare_atc3dg' in source:
        from agonist_ros.devices import atc3dg
        names |= {f'tracker.{p[0]}' for p in atc3dg.PARAMETERS}
    return names


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_launch_file_starts_the_real_executables(name):
    tree = _tree(name)
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'generate_launch_description'
               for n in tree.body)
    started = set()
    for call in _calls(tree, 'Node'):
        assert _const(_keyword(call, 'package')) == 'agonist_ros'
        exe = _const(_keyword(call, 'executable'))
        assert exe in executables(), f'{name}: {exe!r} is not a console script of setup.py'
        assert _const(_keyword(call, 'name')) == exe   # node names are what the YAML keys
        started.add(exe)
    assert started == LAUNCH_FILES[name]


def _module_value(tree, name):
    """Return the literal value of a module-level ``name = ...`` assignment."""
    node = next(n for n in tree.body if isinstance(n, ast.Assign)
                and isinstance(n.targets[0], ast.Name) and n.targets[0].id == name)
    return ast.literal_eval(node.value)


def _declared_arguments(tree):
    """Argument name -> description text, literal or from the OVERRIDES table."""
    declared = {}
    for call in _calls(tree, 'DeclareLaunchArgument'):
        name = _const(call.args[0])
        if name is None:             # DeclareLaunchArgument(arg, ...) for arg in OVERRIDES
            for arg, (_, _, text) in _module_value(tree, 'OVERRIDES').items():
                declared[arg] = text
        else:
            declared[name] = ast.unparse(_keyword(call, 'description'))
    return declared


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_launch_arguments_are_declared_and_described(name):
    """Every argument used is declared with a description (what --show-args prints)."""
    tree = _tree(name)
    declared = _declared_arguments(tree)
    used = {_const(c.args[0]) for c in _calls(tree, 'LaunchConfiguration')}
    if None in used:                 # LaunchConfiguration(arg) for arg in OVERRIDES
        used = (used - {None}) | set(_module_value(tree, 'OVERRIDES'))
    assert used <= set(declared), f'{name} uses undeclared arguments {used - set(declared)}'
    assert all(len(text) > 10 for text in declared.values()), declared
    assert _module_value(tree, 'CONFIGS') == list(CONFIG_NAMES)
    config = next(c for c in _calls(tree, 'DeclareLaunchArgument')
                  if _const(c.args[0]) == 'config')
    assert _const(_keyword(config, 'default_value')) in CONFIG_NAMES
    assert _keyword(config, 'choices') is None     # a path is a valid value too
    assert 'path' in ast.unparse(_keyword(config, 'description'))


def test_hardware_launch_has_the_arguments_a_lab_changes():
    declared = _declared_arguments(_tree('hardware.launch.py'))
    assert {'config', 'overlay', 'can_interface', 'can_channel', 'can_bitrate',
            'layout_protocol', 'glove_host', 'glove_port', 'tracker_library',
            'log_level', 'dds_transport'} <= set(declared)


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_every_node_runs_on_udp_only_unless_the_environment_is_asked_for(name, launched):
    """dds_transport: udpv4 (default) for every node; environment adds nothing; else refused."""
    for run, env in ((launched(name), {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}),
                     (launched(name, dds_transport='environment'), {})):
        for node in run.nodes.values():
            assert {k: v for k, v in node.env().items() if k.startswith('FASTDDS')} == env, \
                (node.name, node.env())
    with pytest.raises(RuntimeError, match="'dds_transport' provided value 'shm' is not valid"):
        launched(name, dds_transport='shm')
    with pytest.raises(RuntimeError, match=re.escape('dds_transport:=shm: must be one of '
                                                     'udpv4 | environment')):
        launch_support.dds_environment('shm')


def _wiring(launched):
    """Return {node: {name: value}} of the launch's own parameters file (addressed /<node>)."""
    files = {tuple(n.kwargs['parameters']) for n in launched.nodes.values()}
    assert len(files) == 1, f'the nodes get different parameter files: {files}'
    path = next(iter(files))[-1]
    doc = yaml.safe_load(pathlib.Path(path).read_text())
    assert all(key.startswith('/') for key in doc), doc    # addressed by full name: it wins
    return path, {key[1:]: block['ros__parameters'] for key, block in doc.items()}


@pytest.fixture
def launched():
    """Run launch files through the emulation; their shutdown handlers run afterwards."""
    runs = []

    def run(name, **arguments):
        runs.append(launch_emulation.run(name, **arguments))
        return runs[-1]

    yield run
    for r in runs:
        r.shut_down()


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
@pytest.mark.parametrize('config', [c for c in CONFIG_NAMES if c != 'one_dof_tracker'])
def test_every_node_gets_the_config_then_the_launch_parameters(name, config, launched):
    """Give each node [config YAML, the launch's file]; the file is removed at shutdown."""
    run = launched(name, config=config)
    assert set(run.nodes) == LAUNCH_FILES[name]
    path, _ = _wiring(run)
    for node in run.nodes.values():
        assert node.kwargs['parameters'] == [str(REPO / 'config' / f'{config}.yaml'), path]
    assert pathlib.Path(path).is_file()
    run.shut_down()
    assert not pathlib.Path(path).exists() and not pathlib.Path(path).parent.exists()


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_an_overlay_comes_after_the_config(name, launched, tmp_path):
    overlay = tmp_path / 'hinge_calibration.yaml'
    overlay.write_text('sensor_bridge: {ros__parameters: {stale_timeout: 0.2}}\n')
    run = launched(name, config='one_dof', overlay=str(overlay))
    path, _ = _wiring(run)
    for node in run.nodes.values():
        assert node.kwargs['parameters'] == [str(REPO / 'config/one_dof.yaml'), str(overlay),
                                             path]
    with pytest.raises(RuntimeError, match='overlay:=.*no_such.yaml: no such parameters file'):
        launch_emulation.run(name, config='one_dof', overlay=str(tmp_path / 'no_such.yaml'))


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_config_is_a_shipped_name_or_a_yaml_path(name, tmp_path, monkeypatch, launched):
    lab = tmp_path / 'calibrated_one_dof.yaml'
    lab.write_text((REPO / 'config/one_dof.yaml').read_text())
    for value in (str(lab), '~/calibrated_one_dof.yaml', 'calibrated_one_dof.yaml'):
        monkeypatch.setenv('HOME', str(tmp_path))
        monkeypatch.chdir(tmp_path)
        run = launched(name, config=value)
        assert {n.kwargs['parameters'][0] for n in run.nodes.values()} == {str(lab)}
    with pytest.raises(RuntimeError, match='no such parameters file .*one_dof, one_dof_tracker'):
        launch_emulation.run(name, config='no_such_hand')


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_launch_parameters_exist_in_the_nodes(name, launched):
    run = launched(name, config='one_dof')
    _, wiring = _wiring(run)
    for node, values in wiring.items():
        assert node in run.nodes, f'{name}: a block for {node}, which it does not start'
        declared = declared_parameters(node)
        assert set(values) <= declared, f'{name}: {node} does not declare ' \
            f'{set(values) - declared}'
    tree = _tree(name)
    if name == 'hardware.launch.py':
        for arg, (node, param, _) in _module_value(tree, 'OVERRIDES').items():
            assert param in declared_parameters(node), f'{arg}: {node} has no {param}'


def test_hardware_arguments_are_typed_as_rcl_types_a_p(launched):
    """Every given argument lands in its node's block, typed by YAML rules; '' keeps the YAML."""
    run = launched('hardware.launch.py', config='index_finger', log_level='warn',
                   can_channel='can1', glove_port='50001', layout_protocol='canopen',
                   can_bitrate='500000', glove_host='0.0.0.0', mode='')
    _, wiring = _wiring(run)
    assert wiring == {'valve_driver': {'can.channel': 'can1', 'layout.protocol': 'canopen',
                                       'can.bitrate': 500000},
                      'sensor_bridge': {'glove.port': 50001, 'glove.host': '0.0.0.0'}}
    for node in run.nodes.values():
        assert node.kwargs['ros_arguments'] == ['--log-level', 'warn']
    plain = launched('hardware.launch.py')
    _, defaults = _wiring(plain)
    assert defaults == {}     # nothing given: every value is the YAML's
    # and rcl takes the launch's (empty) file: the node gets the config's socketcan
    assert _can_interface(plain.nodes['valve_driver'].command('/nowhere')) == 'socketcan'


def test_sim_bus_is_multicast_and_shared_by_driver_and_plant(launched):
    run = launched('sim.launch.py', config='index_finger', can_port='47001')
    _, wiring = _wiring(run)
    bus = {k: v for k, v in wiring['valve_driver'].items() if k.startswith('can.')}
    assert bus == {'can.interface': 'udp_multicast', 'can.channel': '239.74.163.2',
                   'can.port': 47001}
    assert {k: wiring['plant_sim'][k] for k in bus} == bus
    glove = wiring['sensor_bridge']
    assert glove['glove.host'] == '127.0.0.1'
    assert wiring['plant_sim']['glove.port'] == glove['glove.port'] > 0
    assert wiring['plant_sim']['config'] == str(REPO / 'config/index_finger.yaml')
    # each launch its own ports (unless given)
    other = _wiring(launched('sim.launch.py', config='index_finger'))[1]
    assert other['valve_driver']['can.port'] != 47001 or \
        other['sensor_bridge']['glove.port'] != glove['glove.port']


def test_the_launch_parameters_win_in_launch_ros_order(tmp_path, launched):
    """
    In the command line launch_ros builds, the launch's file beats the config's node block.

    A ``-p valve_driver:can.interface:=...`` in ``ros_arguments`` would not: launch_ros puts
    ros_arguments before the parameter files (checked here as the control).
    """
    run = launched('sim.launch.py', config='one_dof')
    node = run.nodes['valve_driver']
    cmd = node.command('/nowhere')
    assert cmd[1:4] == ['--ros-args', '-r', '__node:=valve_driver'] and \
        cmd[4::2] == ['--params-file'] * 2

    assert _can_interface(cmd) == 'udp_multicast'
    files = node.kwargs['parameters'][:1]     # the config alone, the wiring as a -p instead
    with_p = launch_support.launch_command(
        '/nowhere', 'valve_driver', ['-p', 'valve_driver:can.interface:=udp_multicast'], files)
    assert _can_interface(with_p) == 'socketcan'


def test_declared_parameter_reader_sees_the_node_parameters():
    assert {'can.interface', 'can.channel', 'can.port', 'glove.port', 'config'} <= \
        declared_parameters('plant_sim')
    assert {'can.interface', 'can.channel', 'can.port'} <= declared_parameters('valve_driver')
    assert {'glove.host', 'glove.port'} <= declared_parameters('sensor_bridge')


@pytest.mark.parametrize('override_key, wins', [('/valve_driver', True), ('/**', False)])
def test_the_parameter_precedence_the_launch_overrides_rely_on(tmp_path, override_key, wins):
    """
    Check how rcl merges the config YAML with a later override file.

    A later file addressed to ``/<node>`` beats the config's ``<node>:`` block; a later
    ``/**`` block (what launch_ros makes of a plain dict) does not, because the config names
    ``/**`` first. This is why the launch files address their overrides to the node.
    """
    override = tmp_path / 'override.yaml'
    override.write_text(yaml.safe_dump(
        {override_key: {'ros__parameters': {'can.interface': 'udp_multicast'}}}))
    value = _can_interface(['--ros-args', '--params-file', str(REPO / 'config' / 'one_dof.yaml'),
                            '--params-file', str(override)])
    assert value == ('udp_multicast' if wins else 'socketcan')


@pytest.mark.parametrize('override, wins', [('valve_driver:can.interface:=udp_multicast', True),
                                            ('can.interface:=udp_multicast', False)])
def test_the_precedence_of_a_node_specific_p_over_the_params_file(override, wins):
    """
    A ``-p <node>:<name>:=<value>`` after the config beats its ``<node>:`` block; a plain one not.

    README's ``ros2 run ... --params-file $CFG -p valve_driver:...`` examples rely on it (in
    a launch, launch_ros puts ``ros_arguments`` before the files: the test above).
    """
    value = _can_interface(['--ros-args', '--params-file', str(REPO / 'config' / 'one_dof.yaml'),
                            '-p', override])
    assert value == ('udp_multicast' if wins else 'socketcan')


def _can_interface(args):
    """Return the can.interface a node named valve_driver gets from command line ``args``."""
    import rclpy
    from rclpy.node import Node
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=args)
    try:
        node = Node('valve_driver', context=ctx,
                    automatically_declare_parameters_from_overrides=True)
        value = node.get_parameter('can.interface').value
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return value
