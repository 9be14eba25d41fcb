"""
bringup: every node of a config in one process (the demo and the tests).

``bringup --config one_dof`` (``--sim``, the default) runs ar_ac_controller, valve_driver,
sensor_bridge and plant_sim in one process, on one executor:

* parameters: the config's YAML (``agonist_ros.core.params.config_path``: a shipped name or
  a path) is given to rclpy as the global ``--params-file``, so every node reads its own
  block and the shared ``/**`` block exactly as with ``ros2 run ... --params-file``; the
  wiring below is added per node as ``parameter_overrides`` (which win over the file);
* CAN: a ``virtual`` python-can bus with a channel name unique to this process
  (valve_driver and plant_sim's regulators meet there; nothing else can see it);
* glove stream: a free UDP port on 127.0.0.1 (plant_sim sends, sensor_bridge listens);
* tracker (a config whose sensor_bridge has ``backend: atc3dg``): the ATC3DG stand-in, built
  with the C compiler into ``~/.cache/agonist_ros`` (once), as sensor_bridge's
  ``tracker.library``, on a free UDP port on 127.0.0.1 that plant_sim sends the sensor poses
  to (``tracker.port``; the stand-in's address is set in this process's environment);
* plant_sim gets ``config`` = the YAML's path, so the plant always matches the topology.

``--hardware`` leaves plant_sim out and adds no wiring: the YAML's ``can.*`` / ``glove.*``
parameters decide (socketcan can0 and the glove PC's stream on the lab PC).

Executor: ``events`` (rclpy.experimental.EventsExecutor, the default; SingleThreaded if
this rclpy lacks it), ``single`` (SingleThreadedExecutor) or ``multi``
(MultiThreadedExecutor); the choice was measured with ``bench/executors.py``
(docs/benchmarks.md, section "executors"): events had the lowest glove-to-CAN latency and
CPU load, multi missed packets at full CPU (rclpy#1452).

Shutdown (SIGINT, SIGTERM, or the end of ``--duration``): spinning stops, the controller
publishes its safe output, valve_driver vents and closes the bus, sensor_bridge releases its
socket, plant_sim stops; the exit code is 0.
"""

import argparse
import os
import signal
import socket
import sys
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence
import uuid

from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.nodes import common
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter

#: ``--executor`` choices -> factory(context).
EXECUTORS: Dict[str, Callable] = common.EXECUTORS
#: The measured choice (docs/benchmarks.md, "executors"): lowest latency and CPU.
DEFAULT_EXECUTOR = 'events'
NODE_ORDER = ('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')


def free_udp_port(host: str = '127.0.0.1') -> int:
    """Return a UDP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def unique_channel() -> str:
    """Return a virtual CAN channel name no other process or run uses."""
    return f'agonist_bringup_{os.getpid()}_{uuid.uuid4().hex[:8]}'


def wiring(path: str, sim: bool, channel: Optional[str] = None,
           glove_port: Optional[int] = None) -> Dict[str, Dict[str, object]]:
    """
    Return the per-node parameter overrides that wire one process together.

    With ``sim``: a virtual CAN bus on ``channel`` between valve_driver and plant_sim, the
    glove stream on 127.0.0.1:``glove_port`` from plant_sim to sensor_bridge, and for an
    ``atc3dg`` sensor_bridge the ATC3DG stand-in (built, and its address set in this
    process's environment; OSError without a C compiler). Without: nothing (the YAML's
    device parameters stand).
    """
    if not sim:
        return {'valve_driver': {}, 'sensor_bridge': {}, 'ar_ac_controller': {}}
    can_bus = {'can.interface': 'virtual', 'can.channel': channel or unique_channel()}
    glove = {'glove.host': '127.0.0.1', 'glove.port': int(glove_port or free_udp_port())}
    plan = {'plant_sim': {'config': os.path.abspath(path), **can_bus, **glove},
            'valve_driver': dict(can_bus),
            'sensor_bridge': dict(glove),
            'ar_ac_controller': {}}
    if load_parameters(path, 'sensor_bridge').get('backend') == 'atc3dg':
        from agonist_ros.sim.tracker_standin import standin_for_simulation
        library, (host, port) = standin_for_simulation()
        plan['plant_sim'].update({'tracker.host': host, 'tracker.port': port})
        plan['sensor_bridge']['tracker.library'] = str(library)
    return plan


def create_nodes(plan: Dict[str, Dict[str, object]], context=None,
                 executor: str = DEFAULT_EXECUTOR) -> List:
    """
    Construct the nodes of ``plan`` (name -> overrides) in :data:`NODE_ORDER`.

    ``executor``: the name of the executor (:data:`EXECUTORS`) that will spin them; it decides
    whether valve_driver gets message info (:data:`common.PASSES_MESSAGE_INFO`).
    """
    from agonist_ros.nodes.ar_ac_controller import ArAcControllerNode
    from agonist_ros.nodes.plant_sim import PlantSimNode
    from agonist_ros.nodes.sensor_bridge import SensorBridgeNode
    from agonist_ros.nodes.valve_driver import ValveDriverNode
    classes = {'plant_sim': PlantSimNode, 'valve_driver': ValveDriverNode,
               'sensor_bridge': SensorBridgeNode, 'ar_ac_controller': ArAcControllerNode}
    nodes = []
    try:
        for name in NODE_ORDER:
            if name in plan:
                overrides = [Parameter(k, value=v) for k, v in plan[name].items()]
                extra = ({'message_info': common.PASSES_MESSAGE_INFO[executor]}
                         if name == 'valve_driver' else {})
                nodes.append(classes[name](context=context, parameter_overrides=overrides,
                                           **extra))
    except BaseException:
        shutdown_nodes(nodes)
        raise
    return nodes


def shutdown_nodes(nodes: Sequence) -> None:
    """Safe outputs first (controller zero, valves vented), then close and destroy all."""
    by_name = {n.get_name(): n for n in nodes}
    steps = [('ar_ac_controller', 'publish_safe_output'), ('valve_driver', 'vent_and_close'),
             ('sensor_bridge', 'close'), ('sensor_bridge', 'release_device')]
    for name, method in steps:
        node = by_name.get(name)
        if node is not None and hasattr(node, method):
            try:
                if method != 'publish_safe_output' or node.context.ok():
                    getattr(node, method)()
            except Exception as exc:   # keep going: every other node still needs its turn
                print(f'bringup: {name}.{method}() failed: {exc}', file=sys.stderr)
    for node in reversed(list(nodes)):
        try:
            node.destroy_node()
        except Exception as exc:
            print(f'bringup: destroying {node.get_name()} failed: {exc}', file=sys.stderr)


def spin(nodes: Sequence, executor, stop: threading.Event,
         duration: Optional[float] = None) -> None:
    """Spin until ``stop`` is set, the context shuts down, or ``duration`` s have passed."""
    for n in nodes:
        executor.add_node(n)
    deadline = None if duration is None else time.monotonic() + duration
    context = nodes[0].context
    orphaned = common.watch_parent()
    try:
        while not stop.is_set() and context.ok() and not orphaned():
            if deadline is not None and time.monotonic() >= deadline:
                break
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    if orphaned():
        print('bringup: parent process is gone: shutting down (safe state first)',
              file=sys.stderr, flush=True)


def _report(nodes: Sequence) -> None:
    for node in nodes:
        if node.get_name() == 'plant_sim':
            frames = node.regulators.stats()['frames']
            angles = ', '.join(f'{a:.3f}' for a in node.plant.angles)
            print(f'bringup: plant_sim received {frames} setpoint frames; simulated '
                  f'{node.plant.t:.2f} s; angles [{angles}] rad', flush=True)


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--config', default='one_dof',
                        help='one_dof | index_finger | squse_hand, or a path to a parameters '
                             'YAML (default: one_dof)')
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument('--sim', dest='sim', action='store_true', default=True,
                      help='run plant_sim as the hardware, on a private virtual CAN bus and '
                           'a free UDP port (default)')
    mode.add_argument('--hardware', dest='sim', action='store_false',
                      help='no plant_sim; the can.* and glove.* parameters of the YAML address '
                           'the real regulators and glove')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='run for S seconds, then shut down cleanly (exit 0)')
    parser.add_argument('--executor', choices=sorted(EXECUTORS), default=DEFAULT_EXECUTOR,
                        help=f'rclpy executor (default {DEFAULT_EXECUTOR}: measured fastest, '
                             'see docs/benchmarks.md, section executors)')


def main(args=None) -> int:
    """Run every node of a config in this process (``ros2 run agonist_ros bringup``)."""
    argv = list(sys.argv if args is None else args)
    opts = common.parse_cli(argv, __doc__.strip(), _add_arguments, epilog=(
            'Examples:\n  bringup --config one_dof --duration 10\n'
            '  bringup --config squse_hand --hardware\n'
            'ROS arguments after --ros-args apply to every node (e.g. --ros-args --log-level '
            'warn).'))
    if opts.duration is not None and opts.duration <= 0.0:
        print('bringup: --duration must be > 0 s', file=sys.stderr)
        return 2
    try:
        path = config_path(opts.config)
    except FileNotFoundError as exc:
        print(f'bringup: {exc}', file=sys.stderr)
        return 2
    user_ros = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    common.init_or_exit('bringup', [argv[0], '--ros-args', '--params-file', path, *user_ros])
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    executor = None
    nodes: List = []
    try:
        nodes = create_nodes(wiring(path, opts.sim), executor=opts.executor)
        executor = EXECUTORS[opts.executor](None)
        names = ', '.join(n.get_name() for n in nodes)
        print(f'bringup: {opts.config} ({"sim" if opts.sim else "hardware"}): {names} on the '
              f'{opts.executor} executor' + (f' for {opts.duration:g} s' if opts.duration
                                             else ''), flush=True)
        spin(nodes, executor, stop, opts.duration)
    except (ValueError, OSError) as exc:
        print(f'bringup: {exc}', file=sys.stderr)
        return 2
    finally:
        _report(nodes)
        shutdown_nodes(nodes)
        if executor is not None:
            executor.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        rclpy.try_shutdown()
    print('bringup: shut down cleanly', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
