"""
Run a launch file of this package as ``ros2 launch`` would, where launch/launch_ros are absent.

The launch file is executed with small stand-ins of the launch and launch_ros classes it
uses (``LaunchDescription``, ``DeclareLaunchArgument``, ``OpaqueFunction``,
``LaunchConfiguration``, ``RegisterEventHandler``, ``OnShutdown``, ``Node``) that record what
the file asks for: its declared arguments, the ``OpaqueFunction`` run with the given
arguments, the Nodes' keyword arguments and the shutdown handlers. What launch_ros makes of
a Node is then the command line :func:`agonist_ros.nodes.launch_support.launch_command`
builds, in launch_ros' order (``ros_arguments`` before the node name and the parameter
files), and the Node's ``additional_env``; the tests start the installed executables with
exactly that.
"""

import importlib.util
import pathlib
import subprocess
import sys
import types
from typing import Dict, List

from agonist_ros.nodes.launch_support import launch_command
from waiting import end_processes

REPO = pathlib.Path(__file__).resolve().parents[1]


class DeclareLaunchArgument:
    """A declared argument (name, default, description, the values it accepts)."""

    def __init__(self, name, default_value=None, description='', choices=None, **kwargs):
        self.name, self.default_value, self.description = name, default_value, description
        self.choices = None if choices is None else list(choices)

    def check(self, value: str) -> None:
        """Refuse a value outside ``choices``, as launch's DeclareLaunchArgument.execute does."""
        if self.choices is not None and value not in self.choices:
            raise RuntimeError(f"Argument '{self.name}' provided value '{value}' is not valid. "
                               f'Valid options are: {self.choices}')


class OpaqueFunction:
    """A function run with the launch context once the arguments are known."""

    def __init__(self, function, **kwargs):
        self.function = function


class LaunchConfiguration:
    """An argument's value, read from the context."""

    def __init__(self, name, **kwargs):
        self.name = name

    def perform(self, context):
        """Return the argument's text."""
        return context.launch_configurations[self.name]


class OnShutdown:
    """An event handler run when the launch shuts down."""

    def __init__(self, on_shutdown, **kwargs):
        self.on_shutdown = on_shutdown


class RegisterEventHandler:
    """Registration of an event handler."""

    def __init__(self, event_handler, **kwargs):
        self.event_handler = event_handler


class Node:
    """A node to start: launch_ros.actions.Node's keyword arguments."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs

    @property
    def name(self) -> str:
        """Return the node's name."""
        return self.kwargs['name']

    def command(self, install) -> List[str]:
        """Return the command line launch_ros runs for this node from ``install``."""
        exe = pathlib.Path(install) / 'lib' / self.kwargs['package'] / self.kwargs['executable']
        return launch_command(str(exe), self.kwargs['name'],
                              [str(a) for a in self.kwargs.get('ros_arguments') or []],
                              [str(p) for p in self.kwargs.get('parameters') or []])

    def env(self) -> Dict[str, str]:
        """Return the Node's ``additional_env``."""
        return dict(self.kwargs.get('additional_env') or {})


class Context:
    """The launch context: the arguments' values."""

    def __init__(self, launch_configurations):
        self.launch_configurations = dict(launch_configurations)


def _stand_ins() -> Dict[str, types.ModuleType]:
    modules = {}
    for name, attrs in {
            'launch': {'LaunchDescription': list},
            'launch.actions': {'DeclareLaunchArgument': DeclareLaunchArgument,
                               'OpaqueFunction': OpaqueFunction,
                               'RegisterEventHandler': RegisterEventHandler},
            'launch.event_handlers': {'OnShutdown': OnShutdown},
            'launch.substitutions': {'LaunchConfiguration': LaunchConfiguration},
            'launch_ros': {},
            'launch_ros.actions': {'Node': Node}}.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        modules[name] = module
    return modules


def load(name: str, share_dir=None):
    """
    Import ``launch/<name>`` with the stand-ins; return the module.

    ``share_dir``: the package share the file's ``get_package_share_directory`` returns
    (default: the repository, whose ``config/`` holds the shipped configs).
    """
    saved = {k: sys.modules.get(k) for k in _stand_ins()}
    sys.modules.update(_stand_ins())
    try:
        spec = importlib.util.spec_from_file_location(
            f'launch_file_{name.replace(".", "_")}', REPO / 'launch' / name)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    share = str(share_dir or REPO)
    module.get_package_share_directory = lambda package: share
    return module


class Launched:
    """What one launch asked for: its arguments, nodes and shutdown handlers."""

    def __init__(self, arguments, nodes, shutdown):
        self.arguments: Dict[str, str] = arguments
        self.nodes: Dict[str, Node] = {n.name: n for n in nodes}
        self.shutdown = shutdown

    def shut_down(self) -> None:
        """Run the shutdown handlers, as launch does when it ends."""
        for handler in self.shutdown:
            handler(None, None)


def declared(name: str) -> Dict[str, DeclareLaunchArgument]:
    """Return the declared arguments of ``launch/<name>`` (what --show-args lists)."""
    return {a.name: a for a in load(name).generate_launch_description()
            if isinstance(a, DeclareLaunchArgument)}


def run(name: str, share_dir=None, **arguments) -> Launched:
    """Run ``launch/<name>`` with ``arguments`` (name:=value); unknown names raise KeyError."""
    entities = load(name, share_dir).generate_launch_description()
    args = {a.name: a.default_value for a in entities if isinstance(a, DeclareLaunchArgument)}
    unknown = set(arguments) - set(args)
    if unknown:
        raise KeyError(f'{name} declares no argument {sorted(unknown)}')
    args.update({k: str(v) for k, v in arguments.items()})
    for entity in entities:
        if isinstance(entity, DeclareLaunchArgument):
            entity.check(args[entity.name])
    context = Context(args)
    nodes, shutdown = [], []
    pending = list(entities)
    while pending:
        entity = pending.pop(0)
        if isinstance(entity, OpaqueFunction):
            pending[:0] = list(entity.function(context) or [])
        elif isinstance(entity, Node):
            nodes.append(entity)
        elif isinstance(entity, RegisterEventHandler):
            shutdown.append(entity.event_handler.on_shutdown)
    return Launched(args, nodes, shutdown)


class Processes:
    """The Nodes of a :class:`Launched` started from a colcon install, as launch does."""

    def __init__(self, launched: Launched, install, env, log_dir):
        self.launched, self.log_dir = launched, pathlib.Path(log_dir)
        self.procs = {}
        for name, node in launched.nodes.items():
            log = open(self.log_dir / f'{name}.log', 'w')
            self.procs[name] = (subprocess.Popen(node.command(install),
                                                 env={**env, **node.env()}, stdout=log,
                                                 stderr=subprocess.STDOUT), log)

    def text(self, name=None, tail=None) -> str:
        """Return what the processes (or one) logged so far, each under a header line."""
        out = []
        for n, (_, log) in self.procs.items():
            if name in (None, n):
                log.flush()
                text = (self.log_dir / f'{n}.log').read_text()
                out.append(f'--- {n}\n' + (text[-tail:] if tail else text))
        return '\n'.join(out)

    def running(self) -> bool:
        """Return True while every process runs."""
        return all(p.poll() is None for p, _ in self.procs.values())

    def stop(self) -> None:
        """SIGINT every process (Ctrl-C of ros2 launch), wait, then the shutdown handlers."""
        end_processes(list(self.procs.values()))
        self.launched.shut_down()
