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


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_launch_arguments_are_declared_with_the_shipped_configs(name):
    tree = _tree(name)
    declared = {}
    for call in _calls(tree, 'DeclareLaunchArgument'):
        declared[_const(call.args[0])] = call
    used = {_const(c.args[0]) for c in _calls(tree, 'LaunchConfiguration')}
    assert used <= set(declared), f'{name} uses undeclared arguments {used - set(declared)}'
    config = declared['config']
    choices = _keyword(config, 'choices')
    if isinstance(choices, ast.Name):   # a module-level list
        choices = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                       and n.targets[0].id == choices.id)
    assert [_const(e) for e in choices.elts] == list(CONFIG_NAMES)
    assert _const(_keyword(config, 'default_value')) in CONFIG_NAMES
    for config_name in CONFIG_NAMES:
        assert (REPO / 'config' / f'{config_name}.yaml').is_file()


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_parameters_come_from_the_package_share(name):
    """The config file is <share>/config/<config>.yaml, as a list launch_ros concatenates."""
    tree = _tree(name)
    assigns = [n for n in ast.walk(tree) if isinstance(n, ast.Assign)
               and isinstance(n.targets[0], ast.Name) and n.targets[0].id == 'params']
    assert len(assigns) == 1, f'{name}: one `params = [...]` expected'
    parts = assigns[0].value.elts
    assert ast.unparse(parts[0]) == "FindPackageShare('agonist_ros')"
    assert _const(parts[1]) == '/config/'
    assert ast.unparse(parts[2]) == "LaunchConfiguration('config')"
    assert _const(parts[3]) == '.yaml'


def _override_dict(entry, exe):
    """Return the ast.Dict of an override: ``_node_specific('<exe>', {...}, context)``."""
    assert isinstance(entry, ast.Call) and entry.func.id == '_node_specific', \
        f'{exe}: overrides must be addressed to the node (_node_specific), got {ast.dump(entry)}'
    assert _const(entry.args[0]) == exe, f'{exe}: override addressed to {_const(entry.args[0])}'
    assert isinstance(entry.args[1], ast.Dict)
    return entry.args[1]


@pytest.mark.parametrize('name', sorted(LAUNCH_FILES))
def test_overridden_parameters_exist_in_the_nodes(name):
    tree = _tree(name)
    assignments = _dict_assignments(tree)
    for call in _calls(tree, 'Node'):
        exe = _const(_keyword(call, 'executable'))
        params = _keyword(call, 'parameters')
        assert isinstance(params, ast.List) and params.elts, f'{exe}: no parameters'
        assert isinstance(params.elts[0], ast.Name)   # the config YAML first
        declared = declared_parameters(exe)
        for entry in params.elts[1:]:
            entry = _override_dict(entry, exe)
            keys = _override_keys(entry, assignments)
            assert keys <= declared, f'{name}: {exe} does not declare {keys - declared}'


def test_sim_bus_is_multicast_and_shared_by_driver_and_plant():
    tree = _tree('sim.launch.py')
    can_bus = _dict_assignments(tree)['can_bus']
    values = {_const(k): v for k, v in zip(can_bus.keys, can_bus.values)}
    assert _const(values['can.interface']) == 'udp_multicast'
    assert {'can.channel', 'can.port'} <= set(values)
    for call in _calls(tree, 'Node'):
        exe = _const(_keyword(call, 'executable'))
        spreads = {v.id for e in _keyword(call, 'parameters').elts[1:]
                   for d in [_override_dict(e, exe)]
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
