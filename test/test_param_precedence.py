"""
rcl's precedence of --params-file and -p, as core/param_precedence models it, against rclpy.

Every case runs twice: through the pure model and through rclpy itself (a node that declares
whatever its overrides give it), and the two must agree, so the WARN a node prints about a
shadowed -p says what rcl really does. The suggested form of each shadowed override is then
given to rclpy too, and must set the value.
"""

from agonist_ros.core.param_precedence import Overrides, value_type
from conftest import REPO
import pytest
import yaml

CFG = str(REPO / 'config' / 'one_dof.yaml')
NAMES = ('rate_hz', 'p_max', 'can.bitrate', 'can.channel', 'reject_stale_commands',
         'actuators', 'startup_grace')


@pytest.fixture
def files(tmp_path):
    """Extra params files with other key orders and key spellings."""
    def write(name, doc, text=None):
        path = tmp_path / name
        path.write_text(text if text is not None else yaml.safe_dump(doc, sort_keys=False))
        return str(path)
    return {
        'node_first': write('node_first.yaml', None, 'valve_driver:\n  ros__parameters:\n'
                            '    rate_hz: 100.0\n/**:\n  ros__parameters:\n    rate_hz: 50.0\n'),
        'slash': write('slash.yaml', {'/valve_driver': {'ros__parameters': {'rate_hz': 70.0}}}),
        'star': write('star.yaml', {'/**': {'ros__parameters': {'rate_hz': 60.0}}}),
        'one_star': write('one_star.yaml', {'/*': {'ros__parameters': {'rate_hz': 65.0}}}),
        'plain_key': write('plain_key.yaml', {'valve_driver': {'ros__parameters': {
            'rate_hz': 80.0}}}),
    }


CASES = {
    'plain -p after the file': ['{cfg}', '-p', 'rate_hz:=500.0'],
    'plain -p before the file': ['-p', 'rate_hz:=500.0', '{cfg}'],
    'node -p after the file': ['{cfg}', '-p', 'valve_driver:rate_hz:=500.0'],
    'node -p before the file': ['-p', 'valve_driver:rate_hz:=500.0', '{cfg}'],
    'node -p before the file, a /** name': ['-p', 'valve_driver:p_max:=0.1', '{cfg}'],
    'plain -p after the file, a /** name': ['{cfg}', '-p', 'p_max:=0.1'],
    'plain -p before the file, a /** name': ['-p', 'p_max:=0.1', '{cfg}'],
    'plain -p, a name the file lacks': ['{cfg}', '-p', 'startup_grace:=3.0'],
    'an integer for a double': ['{cfg}', '-p', 'valve_driver:rate_hz:=500'],
    'a double for an integer': ['{cfg}', '-p', 'valve_driver:can.bitrate:=500000.0'],
    'an integer, then a double': ['{cfg}', '-p', 'valve_driver:rate_hz:=500',
                                  '-p', 'valve_driver:rate_hz:=300.0'],
    'a string for a double': ['{cfg}', '-p', 'valve_driver:rate_hz:=fast'],
    'an integer for a string': ['{cfg}', '-p', 'valve_driver:can.channel:=1'],
    'a string for a bool': ['{cfg}', '-p', 'valve_driver:reject_stale_commands:=maybe'],
    'a bool': ['{cfg}', '-p', 'valve_driver:reject_stale_commands:=false'],
    'integers for strings': ['{cfg}', '-p', 'valve_driver:actuators:=[1, 2]'],
    'node block first, /** after': ['{node_first}'],
    'node block first, then node -p': ['{node_first}', '-p', 'valve_driver:rate_hz:=500.0'],
    'node block first, then plain -p': ['{node_first}', '-p', 'rate_hz:=500.0'],
    '/valve_driver after valve_driver': ['{plain_key}', '{slash}', '-p',
                                         'valve_driver:rate_hz:=500.0'],
    '/valve_driver before valve_driver': ['{slash}', '{plain_key}', '-p',
                                          'valve_driver:rate_hz:=500.0'],
    '/* after the config': ['{cfg}', '{one_star}'],
    '/* before the config': ['{one_star}', '{cfg}'],
    'two --ros-args sections': ['{cfg}', '--', '--ros-args', '-p', 'valve_driver:rate_hz:=9.0'],
}


def _argv(template, files):
    out = ['prog', '--ros-args']
    for a in template:
        if a.startswith('{'):
            out += ['--params-file', CFG if a == '{cfg}' else files[a[1:-1]]]
        else:
            out.append(a)
    return out


def rclpy_values(argv, names=NAMES):
    """Return what rclpy gives a node named valve_driver from ``argv`` (name -> value)."""
    import rclpy
    from rclpy.node import Node
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=argv)
    try:
        node = Node('valve_driver', context=ctx,
                    automatically_declare_parameters_from_overrides=True)
        values = {n: node.get_parameter(n).value for n in names if node.has_parameter(n)}
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return values


@pytest.mark.parametrize('case', sorted(CASES))
def test_the_model_agrees_with_rclpy(case, files):
    argv = _argv(CASES[case], files)
    model = {n: r.value for n, r in Overrides.from_argv(argv).resolve('/valve_driver').items()
             if n in NAMES}
    real = rclpy_values(argv)
    assert {n: (v, value_type(v)) for n, v in model.items()} == \
        {n: (v, value_type(v)) for n, v in real.items()}


def _shadowed(argv, declared):
    return Overrides.from_argv(argv).shadowed('/valve_driver', declared)


def test_a_plain_p_shadowed_by_the_node_block_says_so_and_names_the_form_that_works(files):
    argv = _argv(CASES['plain -p after the file'], files)
    (line,) = _shadowed(argv, {'rate_hz': 100.0})
    assert line.startswith('-p rate_hz:=500.0 has no effect: rate_hz = 100.0 from '
                           f"--params-file {CFG} (its 'valve_driver:' block)"), line
    assert "'valve_driver' first appears after '/**'" in line, line
    assert line.endswith('give `-p valve_driver:rate_hz:=500.0` after the last --params-file')
    fixed = argv + ['-p', 'valve_driver:rate_hz:=500.0']
    assert rclpy_values(fixed)['rate_hz'] == 500.0
    assert _shadowed(fixed, {'rate_hz': 500.0}) == []   # the value is the one asked for


def test_a_node_p_before_the_file_is_replaced_by_the_file(files):
    (line,) = _shadowed(_argv(CASES['node -p before the file'], files), {'rate_hz': 100.0})
    assert 'a later value for the same node key replaces it' in line, line
    assert 'give `-p valve_driver:rate_hz:=500.0` after the last --params-file' in line


def test_a_double_for_an_integer_parameter_suggests_the_integer(files):
    argv = _argv(CASES['a double for an integer'], files)
    (line,) = _shadowed(argv, {'can.bitrate': 1000000})
    assert 'reads integer before double' in line, line
    assert line.endswith('give `-p valve_driver:can.bitrate:=500000` after the last '
                         '--params-file'), line
    assert rclpy_values(argv + ['-p', 'valve_driver:can.bitrate:=500000'])['can.bitrate'] == \
        500000


def test_where_a_later_key_wins_the_plain_form_is_suggested(files):
    argv = _argv(CASES['node block first, then node -p'], files)
    (line,) = _shadowed(argv, {'rate_hz': 50.0})
    assert "'/**' first appears after 'valve_driver'" in line, line
    assert 'give `-p rate_hz:=500.0` after the last --params-file' in line, line
    assert rclpy_values(argv + ['-p', 'rate_hz:=500.0'])['rate_hz'] == 500.0


def test_a_key_no_p_can_address_is_named(files):
    argv = _argv(['{cfg}', '{one_star}', '-p', 'valve_driver:rate_hz:=500.0'], files)
    (line,) = _shadowed(argv, {'rate_hz': 65.0})
    assert "its '/*:' block" in line and 'no -p form can set it' in line, line


def test_overrides_that_work_or_change_nothing_are_not_reported(files):
    argv = _argv(CASES['node -p after the file'], files)
    assert _shadowed(argv, {'rate_hz': 500.0}) == []
    argv = _argv(['{cfg}', '-p', 'rate_hz:=100.0'], files)     # shadowed, but the same value
    assert _shadowed(argv, {'rate_hz': 100.0}) == []


def test_an_undeclared_name_addressed_to_the_node_is_reported(files):
    argv = _argv(['{cfg}', '-p', 'valve_driver:rate:=5.0', '-p', 'other:=1'], files)
    (line,) = _shadowed(argv, {})
    assert line == ('-p valve_driver:rate:=5.0 has no effect: /valve_driver declares no '
                    "parameter 'rate' (`ros2 param list /valve_driver`)")


def test_a_value_the_process_sets_itself_is_named(files):
    argv = _argv(CASES['node -p after the file'], files)
    (line,) = Overrides.from_argv(argv).shadowed('/valve_driver', {'rate_hz': 100.0},
                                                 local=['rate_hz'])
    assert 'is set by the process itself' in line
