"""
send_targets: set joint targets on the running controller and confirm them.

Publishes the targets on /joint_targets and resends them until /ar_ac_controller/state shows
them in force (the state's target column, clamped into theta_min..theta_max as the
controller clamps), then exits 0 and prints how long it took. A target sent this way
cannot be lost: a single `ros2 topic pub --once` from a new participant can reach the
controller before the controller has matched it, and is then dropped.

Joints the command does not name keep their targets. Exit status 1 when the targets were
not applied within --timeout (the message says what the state shows), 2 on a bad argument
or an unknown joint.
"""

import math
import os
import sys
import threading
from typing import Dict, List, Optional

from agonist_ros.core import targets as core
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.nodes import common
from agonist_ros.nodes.target_client import TargetClient, TargetError
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

EPILOG = """Examples (angles in rad, or in deg with the suffix deg):
  send_targets hinge=-30deg
  send_targets hinge=-0.5236 --timeout 10
  send_targets dip=-25deg pip=-30deg mp=-40deg
  send_targets --config index_finger --posture power_grasp
  send_targets --config index_finger --list-postures
Named postures are the posture.<name>.<joint> parameters of the config's send_targets block."""


def _add_arguments(p) -> None:
    p.add_argument('targets', nargs='*', metavar='JOINT=ANGLE',
                   help='targets, e.g. hinge=-30deg or mp=-0.7 (rad)')
    p.add_argument('--config', default=None,
                   help='config with named postures (one_dof | index_finger | squse_hand or '
                        'a YAML path)')
    p.add_argument('--posture', default=None, help='send the named posture of --config')
    p.add_argument('--list-postures', action='store_true',
                   help='print the named postures of --config and exit')
    p.add_argument('--timeout', type=float, default=5.0,
                   help='seconds until the targets must be applied (default 5)')
    p.add_argument('--resend', type=float, default=0.2,
                   help='seconds between resends while not applied (default 0.2)')
    p.add_argument('--controller', default='ar_ac_controller',
                   help='name of the controller node (default ar_ac_controller)')


def resolve(opts) -> Dict[str, float]:
    """Return the targets the arguments ask for (rad); ValueError/FileNotFoundError if bad."""
    values = core.parse_targets(opts.targets)
    if opts.posture or opts.list_postures:
        if not opts.config:
            raise ValueError('--posture and --list-postures need --config')
        named = core.postures(load_parameters(config_path(opts.config), node='send_targets'))
        if opts.list_postures:
            return {'__list__': named}
        if opts.posture not in named:
            raise ValueError(f'--posture {opts.posture!r} is not a posture of {opts.config} '
                             f'(postures: {sorted(named) or "none"})')
        values = {**named[opts.posture], **values}
    if not values:
        raise ValueError('no targets given (e.g. hinge=-30deg, or --posture NAME)')
    if not (opts.timeout > 0.0 and opts.resend > 0.0):
        raise ValueError(f'--timeout {opts.timeout} and --resend {opts.resend} must be > 0 s')
    return values


def send(values: Dict[str, float], timeout: float = 5.0, resend: float = 0.2,
         controller: str = 'ar_ac_controller', context=None, log=print) -> float:
    """
    Send ``values`` (rad) from a node of its own and confirm them; return the seconds taken.

    ``context``: an initialised rclpy context (the default one if None). Raises TargetError.
    """
    node = Node(f'send_targets_{os.getpid()}_{id(values):x}', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and node.context.ok():
            executor.spin_once(timeout_sec=0.02)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        client = TargetClient(node, controller)
        client.connect(timeout)
        took, sends = client.send(values, timeout, resend)
        text = ', '.join(f'{j} = {v:.4f} rad ({math.degrees(v):.2f} deg)'
                         for j, v in values.items())
        log(f'applied: {text} (confirmed from /{controller}/state after {took:.3f} s, '
            f'{sends} send{"s" if sends > 1 else ""})')
        return took
    finally:
        stop.set()
        thread.join(timeout=2.0)
        executor.shutdown()
        node.destroy_node()


def main(args: Optional[List[str]] = None) -> int:
    """Send targets and confirm them (``ros2 run agonist_ros send_targets hinge=-30deg``)."""
    opts = common.parse_cli(args, __doc__.strip(), _add_arguments, epilog=EPILOG)
    try:
        values = resolve(opts)
    except (ValueError, FileNotFoundError) as exc:
        print(f'send_targets: {exc}', file=sys.stderr)
        return 2
    if '__list__' in values:
        for name, posture in sorted(values['__list__'].items()):
            angles = ', '.join(f'{j}={math.degrees(v):.1f}deg' for j, v in posture.items())
            print(f'{name}: {angles}')
        return 0
    common.init(args)
    status = 0
    try:
        send(values, opts.timeout, opts.resend, opts.controller)
    except TargetError as exc:
        print(f'send_targets: {exc}', file=sys.stderr)
        status = 2 if 'unknown joint' in str(exc) else 1
    except KeyboardInterrupt:
        status = 130
    finally:
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
