"""
The launch files, checked statically (launch/launch_ros are not installed here).

They must compile, start only real executables of setup.py, declare every launch argument
they use, load the config YAML from the package share, and override only parameters the
started node really declares (read from the node's source), so they cannot rot unnoticed.
"""

import ast
import pathlib

from agonist_ros.core.params import CONFIG_NAMES
from conftest import executables, REPO
import pytest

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


def _dict_assignments(tree):
    """Name -> ast.Dict for every ``name = {...}`` in the file."""
    out = {}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name) and isinstance(node.value, ast.Dict)):
            out[node.targets[0].id] = node.value
    return out


def _override_keys(dict_node, assignments):
    keys = set()
    for k, v in zip(dict_node.keys, dict_node.values):
        if k is None:   # **spread
            assert isinstance(v, ast.Name) and v.id in assignments, ast.dump(v)
            keys |= _override_keys(assignments[v.id], assignments)
        else:
            assert isinstance(k, ast.Constant) and isinstance(k.value, str), ast.dump(k)
            keys.add(k.value)
    return keys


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
    assert {'config', 'can_interface', 'can_channel', 'can_bitrate', 'layout_protocol',
            'glove_host', 'glove_port', 'log_level'} <= set(declared)


def _function(name, func, **globals_):
    """Compile one function of a launch file on its own, with the given globals."""
    tree = _tree(name)
    node = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == func)
    scope = dict(globals_)
    exec(compile(ast.Module(body=[node], type_ignores=[]), name, 'exec'), scope)
    return scope[func]


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_config_is_a_shipped_name_or_a_yaml_path(name, tmp_path, monkeypatch):
    import os
    share = tmp_path / 'share'
    config_file = _function(name, 'config_file', os=os, CONFIGS=list(CONFIG_NAMES),
                            get_package_share_directory=lambda pkg: str(share / pkg))
    assert config_file('index_finger') == str(share / 'agonist_ros/config/index_finger.yaml')
    lab = tmp_path / 'calibrated_one_dof.yaml'
    lab.write_text('/**: {ros__parameters: {}}\n')
    assert config_file(str(lab)) == str(lab)
    monkeypatch.setenv('HOME', str(tmp_path))
    assert config_file('~/calibrated_one_dof.yaml') == str(lab)
    monkeypatch.chdir(tmp_path)
    assert config_file('calibrated_one_dof.yaml') == str(lab)
    with pytest.raises(RuntimeError, match='no such parameters file .*one_dof, index_finger'):
        config_file('no_such_hand')


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_no_parameter_file_is_written(name):
    """Only the config's path goes to `parameters`: launch_ros writes dicts to temp files."""
    tree = _tree(name)
    source = ast.unparse(tree)
    assert 'tempfile' not in source and 'NamedTemporaryFile' not in source
    assert not list(_calls(tree, 'open'))
    for call in _calls(tree, 'Node'):
        params = _keyword(call, 'parameters')
        assert isinstance(params, ast.List) and [ast.unparse(e) for e in params.elts] == \
            ['params'], ast.unparse(params)


def _ros_argument_dicts(tree, exe):
    """Yield the dicts given to ``_overrides('<exe>', {...})`` in a Node's ros_arguments."""
    for call in _calls(tree, 'Node'):
        if _const(_keyword(call, 'executable')) != exe:
            continue
        entry = _keyword(call, 'ros_arguments')
        assert isinstance(entry, ast.Call), f'{exe}: no ros_arguments'
        assert _const(entry.args[0]) == exe, \
            f'{exe}: overrides addressed to {_const(entry.args[0])}'
        if entry.func.id == '_overrides':
            yield entry.args[1]


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_overridden_parameters_exist_in_the_nodes(name):
    tree = _tree(name)
    assignments = _dict_assignments(tree)
    for call in _calls(tree, 'Node'):
        exe = _const(_keyword(call, 'executable'))
        declared = declared_parameters(exe)
        for entry in _ros_argument_dicts(tree, exe):
            keys = _override_keys(entry, assignments)
            assert keys <= declared, f'{name}: {exe} does not declare {keys - declared}'
    if name == 'hardware.launch.py':
        for arg, (node, param, _) in _module_value(tree, 'OVERRIDES').items():
            assert param in declared_parameters(node), f'{arg}: {node} has no {param}'


def test_hardware_arguments_become_node_specific_ros_arguments():
    """`-p <node>:<name>:=<value>` for every given argument, nothing for '' (the YAML's)."""
    tree = _tree('hardware.launch.py')
    given = {'log_level': 'warn', 'can_channel': 'can1', 'glove_port': '50001',
             'can_interface': '', 'can_bitrate': '', 'layout_protocol': 'canopen',
             'glove_host': '', 'mode': ''}

    class Config:

        def __init__(self, arg):
            self.arg = arg

        def perform(self, context):
            return given[self.arg]

    ros_arguments = _function('hardware.launch.py', 'ros_arguments', LaunchConfiguration=Config,
                              OVERRIDES=_module_value(tree, 'OVERRIDES'))
    assert ros_arguments('valve_driver', None) == [
        '--log-level', 'warn', '-p', 'valve_driver:can.channel:=can1',
        '-p', 'valve_driver:layout.protocol:=canopen']
    assert ros_arguments('sensor_bridge', None) == [
        '--log-level', 'warn', '-p', 'sensor_bridge:glove.port:=50001']
    assert ros_arguments('ar_ac_controller', None) == ['--log-level', 'warn']


def test_sim_bus_is_multicast_and_shared_by_driver_and_plant():
    tree = _tree('sim.launch.py')
    can_bus = _dict_assignments(tree)['can_bus']
    values = {_const(k): v for k, v in zip(can_bus.keys, can_bus.values)}
    assert _const(values['can.interface']) == 'udp_multicast'
    assert {'can.channel', 'can.port'} <= set(values)
    for call in _calls(tree, 'Node'):
        exe = _const(_keyword(call, 'executable'))
        spreads = {v.id for d in _ros_argument_dicts(tree, exe)
                   for k, v in zip(d.keys, d.values) if k is None}
        assert ('can_bus' in spreads) == (exe in ('valve_driver', 'plant_sim')), exe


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
    import rclpy
    from rclpy.node import Node
    import yaml
    override = tmp_path / 'override.yaml'
    override.write_text(yaml.safe_dump(
        {override_key: {'ros__parameters': {'can.interface': 'udp_multicast'}}}))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file',
                                  str(REPO / 'config' / 'one_dof.yaml'),
                                  '--params-file', str(override)])
    try:
        node = Node('valve_driver', context=ctx,
                    automatically_declare_parameters_from_overrides=True)
        value = node.get_parameter('can.interface').value
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    assert value == ('udp_multicast' if wins else 'socketcan')


@pytest.mark.parametrize('override, wins', [('valve_driver:can.interface:=udp_multicast', True),
                                            ('can.interface:=udp_multicast', False)])
def test_the_precedence_of_a_node_specific_p_over_the_params_file(override, wins):
    """
    A ``-p <node>:<name>:=<value>`` beats the config's ``<node>:`` block; a plain one does not.

    The launch files pass their wiring and arguments this way (no parameter file written),
    and README's override examples rely on it.
    """
    import rclpy
    from rclpy.node import Node
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file',
                                  str(REPO / 'config' / 'one_dof.yaml'), '-p', override])
    try:
        node = Node('valve_driver', context=ctx,
                    automatically_declare_parameters_from_overrides=True)
        value = node.get_parameter('can.interface').value
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    assert value == ('udp_multicast' if wins else 'socketcan')
