"""
What the launch files compute before they start nodes (no rclpy, no launch).

``launch/sim.launch.py`` and ``launch/hardware.launch.py`` resolve their ``config:=`` and
``overlay:=`` arguments here, write their per-launch parameters here, and, for a
tracker-measured simulation, build the ATC3DG stand-in here. Keeping it in the package lets
the tests run exactly what a launch runs.

Why the per-launch values go into a parameters file: launch_ros puts a Node's
``ros_arguments`` *before* its ``--params-file`` arguments
(``<exe> --ros-args <ros_arguments> --ros-args -r __node:=<name> --params-file <f> ...``),
and rcl lets a later params file's ``<node>:`` block beat an earlier ``-p <node>:<name>``
(docs/architecture.md, "Parameter precedence"), so a ``-p`` in ``ros_arguments`` never
replaces a value the config's node block sets. A file after the config, addressed to each
node by its full name (``/valve_driver:``), does; it is written into a private directory
that :func:`remove_launch_files` deletes when the launch shuts down.
"""

import os
import shutil
import tempfile
from typing import Dict, List, Mapping, Sequence, Tuple

from agonist_ros.core.params import config_dir, CONFIG_NAMES, load_parameters
import yaml

#: where a launch keeps its parameters file (one directory per launch, removed at shutdown)
LAUNCH_DIR_PREFIX = 'agonist_launch_'


def config_file(value: str, share_config_dir: str = '') -> str:
    """
    Return the YAML of ``config:=``: a shipped name's file or an existing path.

    ``share_config_dir``: where the shipped configs are (the package share's ``config/``;
    default: the installed package's, as :func:`agonist_ros.core.params.config_dir` finds it).
    """
    if value in CONFIG_NAMES:
        return os.path.join(share_config_dir or config_dir(), value + '.yaml')
    path = os.path.abspath(os.path.expanduser(value))
    if not os.path.isfile(path):
        raise RuntimeError(f'config:={value}: no such parameters file (shipped configs: '
                           f'{", ".join(CONFIG_NAMES)}, or give the path of a YAML)')
    return path


def overlay_files(value: str) -> List[str]:
    """Return ``[path]`` of ``overlay:=`` (a parameters YAML after the config), [] for ''."""
    if value == '':
        return []
    path = os.path.abspath(os.path.expanduser(value))
    if not os.path.isfile(path):
        raise RuntimeError(f'overlay:={value}: no such parameters file')
    return [path]


def argument_value(text: str):
    """Type a launch argument's text as rcl types ``-p name:=<text>`` (YAML rules)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, (bool, int, float, str, list)) else text


def write_launch_parameters(values: Mapping[str, Mapping[str, object]]) -> str:
    """
    Write ``{node: {name: value}}`` as one parameters YAML addressed ``/<node>``; return it.

    Nodes without values get no block. The file lies in a fresh private directory named
    ``agonist_launch_*`` in the system temp directory; :func:`remove_launch_files` removes it.
    """
    folder = tempfile.mkdtemp(prefix=LAUNCH_DIR_PREFIX)
    path = os.path.join(folder, 'launch_parameters.yaml')
    doc = {f'/{node}': {'ros__parameters': dict(v)} for node, v in values.items() if v}
    with open(path, 'w', encoding='utf-8') as f:
        yaml.safe_dump(doc, f, default_flow_style=False, sort_keys=True)
    return path


def remove_launch_files(path: str) -> None:
    """Remove what :func:`write_launch_parameters` wrote (its directory); missing is fine."""
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.basename(folder).startswith(LAUNCH_DIR_PREFIX):
        shutil.rmtree(folder, ignore_errors=True)


def parameter_files(config: str, overlays: Sequence[str], launch_parameters: str) -> List[str]:
    """Return the ``parameters=`` of every node: the config, the overlays, the launch's own."""
    return [config, *overlays, launch_parameters]


def tracker_wiring(config: str) -> Tuple[Dict[str, object], Dict[str, object], Dict[str, str]]:
    """
    Return the tracker simulation's additions: (plant_sim, sensor_bridge, sensor_bridge env).

    All empty unless ``config``'s sensor_bridge reads the ``atc3dg`` backend; then the ATC3DG
    stand-in is built (cached in ~/.cache/agonist_ros), sensor_bridge loads it as its
    ``tracker.library`` and binds a free UDP port on 127.0.0.1 (named by the environment
    variable the stand-in reads) that plant_sim sends the sensor poses to.
    """
    if load_parameters(config, 'sensor_bridge').get('backend') != 'atc3dg':
        return {}, {}, {}
    from agonist_ros.sim.tracker_standin import (build_standin, cache_dir, ENV_ADDRESS,
                                                 free_udp_port)
    try:
        library = build_standin(cache_dir())
    except (OSError, RuntimeError) as exc:
        raise RuntimeError(f'{config}: the simulated tracker needs the ATC3DG stand-in: '
                           f'{exc}') from exc
    port = free_udp_port('127.0.0.1')
    return ({'tracker.host': '127.0.0.1', 'tracker.port': port},
            {'tracker.library': str(library)},
            {ENV_ADDRESS: f'127.0.0.1:{port}'})


#: ``dds_transport:=`` values -> the environment every node of a launch gets
DDS_TRANSPORTS = {'udpv4': {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}, 'environment': {}}
#: what --show-args prints for ``dds_transport``
DDS_TRANSPORT_HELP = (
    "Fast DDS transports of the nodes: udpv4 (UDP only, no shared memory: a peer killed "
    "with kill -9 cannot hold a node's publish for up to 1 s, docs/safety.md) | environment "
    "(FASTDDS_BUILTIN_TRANSPORTS / the DDS profile of the shell, else Fast DDS's default). "
    "With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps adds shared memory anyway")


def dds_environment(value: str) -> Dict[str, str]:
    """
    Return the environment of ``dds_transport:=`` for every node of the launch.

    ``udpv4`` sets ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: Fast DDS leaves its shared-memory
    transport out, whose port health check can hold ``rcl_publish`` (and with it, through the
    GIL, the whole node) for up to its ``healthy_check_timeout_ms`` of 1 s after a peer dies
    with ``kill -9`` (measured by ``bench/dds_pause.py``). It takes effect with the subnet
    (default) or system-default discovery range; with ``LOCALHOST`` rmw_fastrtps configures
    shared memory itself. ``environment`` adds nothing.
    """
    try:
        return dict(DDS_TRANSPORTS[value])
    except KeyError:
        raise RuntimeError(f'dds_transport:={value}: must be one of '
                           f'{" | ".join(DDS_TRANSPORTS)}') from None


def launch_command(executable: str, name: str, ros_arguments: Sequence[str],
                   parameters: Sequence[str]) -> List[str]:
    """
    Return the command line launch_ros builds for a Node (its ``Node.__init__`` and execute).

    ``<exe> --ros-args <ros_arguments> --ros-args -r __node:=<name> --params-file <f> ...``:
    used by the tests to run the launch files' nodes as ``ros2 launch`` would.
    """
    cmd = [executable]
    if ros_arguments:
        cmd += ['--ros-args', *ros_arguments]
    cmd += ['--ros-args', '-r', f'__node:={name}']
    for path in parameters:
        cmd += ['--params-file', path]
    return cmd
