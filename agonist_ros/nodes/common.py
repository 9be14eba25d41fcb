"""
Shared plumbing of the nodes: QoS, parameter descriptors, diagnostics, ``main()``.

Nothing here knows about muscles or protocols; it only keeps the nodes short and alike.
"""

import argparse
import gc
import math
import os
import signal
import sys
import threading
import time
from typing import Callable, Dict, Iterable, List, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

#: Sensor data: best effort, shallow (a best-effort subscriber accepts either publisher).
SENSOR_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                        history=HistoryPolicy.KEEP_LAST)
#: Commands: reliable, depth 10.
COMMAND_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)


def publisher_events() -> PublisherEventCallbacks:
    """
    Return QoS-event callbacks for a publisher of a node woken every control cycle: none.

    rclpy gives every publisher and subscription two default QoS-event handlers (incompatible
    QoS, incompatible type), each a waitable that the SingleThreadedExecutor adds to its wait
    set again on every wake, about 3 us each per wake here (bench: docs/benchmarks.md,
    latency). The controller and the valve driver wake for every measurement, and sensor
    bridge's executor thread shares the GIL with its receive thread, so their publishers and
    subscriptions go without; a peer with incompatible QoS is still reported by the peer's own
    default handler (``ros2 topic echo`` warns on its side).
    """
    return PublisherEventCallbacks(use_default_callbacks=False)


def subscription_events() -> SubscriptionEventCallbacks:
    """Return QoS-event callbacks for a per-cycle node's subscription: none (see above)."""
    return SubscriptionEventCallbacks(use_default_callbacks=False)


OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE


def float_range(lo: float, hi: float) -> List[FloatingPointRange]:
    """Return a descriptor range ``[lo, hi]`` with step 0 (continuous)."""
    return [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]


def describe(description: str, lo: Optional[float] = None, hi: Optional[float] = None,
             read_only: bool = False, integer: bool = False,
             constraints: str = '') -> ParameterDescriptor:
    """Build a ParameterDescriptor (what `ros2 param describe` shows)."""
    d = ParameterDescriptor(description=description, read_only=read_only,
                            additional_constraints=constraints)
    if lo is not None and hi is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = float_range(lo, hi)
    return d


def declare(node, name: str, default, description: str, lo=None, hi=None,
            read_only: bool = False, constraints: str = ''):
    """Declare one parameter with a descriptor and return its value."""
    integer = isinstance(default, int) and not isinstance(default, bool)
    desc = describe(description, lo, hi, read_only, integer, constraints)
    return node.declare_parameter(name, default, desc).value


def multiarray(values: Sequence[float], label: str) -> Float64MultiArray:
    """Return a 1-D Float64MultiArray whose dim[0] carries ``label`` and the size."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    msg.data = [float(v) for v in values]
    return msg


def clock_seconds(node) -> Callable[[], float]:
    """
    Return a function that reads ``node``'s clock in seconds, at a fraction of its cost.

    The node clock is ROS time: the ``/clock`` topic's time with ``use_sim_time``, else the
    system time. ``Clock.now()`` builds a ``Time`` through rcl on every call (some 10 us per
    call in a running graph); this reads ``time.time()`` (the same system clock) unless ROS
    time is active, checked on every call, so switching ``use_sim_time`` at run time works.
    """
    clock = node.get_clock()

    def now() -> float:
        if clock.ros_time_is_active:
            return clock.now().nanoseconds * 1e-9
        return time.time()
    return now


def key_values(pairs: Iterable) -> List[KeyValue]:
    """Format ``(key, value)`` pairs for a DiagnosticStatus."""
    out = []
    for k, v in pairs:
        if isinstance(v, float):
            v = f'{v:.6g}' if math.isfinite(v) else str(v)
        out.append(KeyValue(key=str(k), value=str(v)))
    return out


def diagnostic_array(node, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """Wrap statuses into a stamped DiagnosticArray."""
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status = list(statuses)
    return msg


def status(node, level: int, message: str, pairs: Iterable = (),
           hardware_id: str = '') -> DiagnosticStatus:
    """Build one DiagnosticStatus named after the node."""
    return DiagnosticStatus(level=level, name=node.get_fully_qualified_name(),
                            message=message, hardware_id=hardware_id,
                            values=key_values(pairs))


def parse_cli(argv: Optional[Sequence[str]], description: str,
              add_arguments: Optional[Callable[[argparse.ArgumentParser], None]] = None,
              epilog: str = '') -> argparse.Namespace:
    """Parse our own options (``--help`` and friends); ROS arguments are left to rclpy."""
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=argv[0].rsplit('/', 1)[-1] if argv else None, description=description,
        epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    if add_arguments is not None:
        add_arguments(parser)
    return parser.parse_args(remove_ros_args(argv)[1:])


PARAMS_EPILOG = (
    'ROS arguments follow --ros-args, e.g.\n'
    '  --ros-args --params-file $(ros2 pkg prefix agonist_ros)/share/agonist_ros/config/'
    'one_dof.yaml\n'
    '  --ros-args -p rate_hz:=500.0\n'
    'Parameters are listed with `ros2 param list` / `ros2 param describe <node> <name>`.')


#: Set by SIGINT/SIGTERM once :func:`init` ran; :func:`spin_nodes` stops on it.
STOP = threading.Event()


def _request_stop(signum, frame):
    STOP.set()


def init(args: Optional[Sequence[str]] = None) -> None:
    """
    Initialise rclpy with our own SIGINT/SIGTERM handling.

    rclpy's handlers shut the context down inside the signal, after which no node can
    publish its safe output any more. Here a signal only sets :data:`STOP` (also while a
    node is still being constructed); :func:`spin_nodes` then stops spinning, runs the nodes'
    shutdown actions (vent, publish zero pressures) while the context is alive, and only
    then shuts down.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _request_stop)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


def events_executor(context=None):
    """Return rclpy's EventsExecutor, or a SingleThreadedExecutor before rclpy 7.1.4."""
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:     # Jazzy before the April 2025 sync: no EventsExecutor yet
        print('rclpy has no EventsExecutor; using SingleThreadedExecutor', file=sys.stderr)
        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


#: Executor names (``bringup --executor``, :data:`EXECUTOR_ENV`) -> factory(context).
EXECUTORS: Dict[str, Callable] = {
    'single': lambda context: SingleThreadedExecutor(context=context),
    'multi': lambda context: MultiThreadedExecutor(context=context),
    'events': events_executor,
}
#: s: the longest one ``spin_once`` of :func:`spin_nodes` waits when no callback is ready, so
#: the longest a SIGINT/SIGTERM waits to be acted on (every node's own timers fire sooner). An
#: executor wake-up holds the GIL, which sensor_bridge's receive thread needs for each packet.
SPIN_TIMEOUT = 0.25
#: Environment variable naming the executor of the single-node processes (default single).
EXECUTOR_ENV = 'AGONIST_EXECUTOR'


#: Executors that pass a subscription callback taking two arguments its rmw message info
#: (source timestamp, sequence numbers). rclpy's EventsExecutor (Jazzy 7.1.5) fails on such a
#: callback ("SystemError: null argument to internal routine"), so nodes that use the message
#: info (valve_driver's stale-command check) are told whether they may.
PASSES_MESSAGE_INFO: Dict[str, bool] = {'single': True, 'multi': True, 'events': False}


def executor_name_from_env() -> str:
    """Return the executor name :data:`EXECUTOR_ENV` gives (``single`` if unset)."""
    name = os.environ.get(EXECUTOR_ENV, '') or 'single'
    if name not in EXECUTORS:
        raise ValueError(f'{EXECUTOR_ENV}={name!r} is not one of {sorted(EXECUTORS)}')
    return name


def executor_from_env(context=None):
    """Return the executor :data:`EXECUTOR_ENV` names (SingleThreadedExecutor if unset)."""
    return EXECUTORS[executor_name_from_env()](context)


def spin_nodes(nodes: Sequence, executor=None,
               on_shutdown: Optional[Callable[[], None]] = None) -> int:
    """
    Spin until SIGINT/SIGTERM or external shutdown, then shut down safely (Jazzy pattern).

    Without ``executor``: the one named by the environment variable :data:`EXECUTOR_ENV`
    (``single``, the default, ``events`` or ``multi``).

    Before spinning, everything built at start-up is collected once and frozen
    (:func:`gc.freeze`): the garbage collector's full passes then no longer walk the
    nodes, messages types and modules, which shortens the pauses they put into the tail
    of the control loop's latency.
    """
    executor = executor or executor_from_env()
    for n in nodes:
        executor.add_node(n)
    gc.collect()
    gc.freeze()
    for sig in (signal.SIGINT, signal.SIGTERM):   # in case init() was not ours
        signal.signal(sig, _request_stop)
    try:
        while not STOP.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            if on_shutdown is not None and rclpy.ok():
                on_shutdown()
        finally:
            for n in nodes:
                n.destroy_node()
            executor.shutdown()
            rclpy.try_shutdown()
    return 0
