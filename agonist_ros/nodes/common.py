"""
Shared plumbing of the nodes: QoS, parameter descriptors, diagnostics, ``main()``.

Nothing here knows about muscles or protocols; it only keeps the nodes short and alike.
"""

import argparse
import ctypes
import gc
import math
import os
import re
import signal
import sys
import threading
import time
from typing import Callable, Dict, Iterable, List, NoReturn, Optional, Sequence

from agonist_ros.core.param_precedence import Overrides
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from lifecycle_msgs.srv import GetAvailableTransitions, GetState
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterAlreadyDeclaredException, ParameterException,
                              ParameterUninitializedException)
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
import yaml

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
    set again on every wake, about 3 us each per wake here (bench: docs/benchmarks_log.md,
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
    """
    Declare one parameter with a descriptor and return its value.

    A double parameter takes an integer override too (``-p node:rate_hz:=500`` gives 500.0),
    as :func:`accept_integers_for_doubles` makes ``ros2 param set`` do.
    """
    integer = isinstance(default, int) and not isinstance(default, bool)
    desc = describe(description, lo, hi, read_only, integer, constraints)
    return declare_double_tolerant(node, name, default, desc)


def declare_double_tolerant(node, name: str, default, descriptor: ParameterDescriptor):
    """
    Return ``node.declare_parameter(name, default, descriptor).value``, integers as doubles.

    ``default`` is a value or ``Parameter.Type.DOUBLE``. rclpy refuses an integer override
    of a double parameter at declaration (the pre-set callback does not run there); the
    override is then taken as the double of the same value, still checked against the range.
    """
    double = default is Parameter.Type.DOUBLE or type(default) is float
    try:
        return node.declare_parameter(name, default, descriptor).value
    except InvalidParameterTypeException as exc:
        m = _TYPE_RE.search(str(exc))
        if not (double and m and m['got'] == 'INTEGER'):
            raise
        value = float(int(m['value']))
    return node.declare_parameter(name, value, descriptor, ignore_override=True).value


_ARRAY_TYPES = {'integer_array': Parameter.Type.INTEGER_ARRAY,
                'string_array': Parameter.Type.STRING_ARRAY,
                'double_array': Parameter.Type.DOUBLE_ARRAY}


def declare_table(node, specs: Iterable) -> Dict[str, object]:
    """
    Declare every :class:`~agonist_ros.core.params.ParamSpec` of ``specs``; return the values.

    A parameter declared without a default and not given is returned as None.
    """
    values: Dict[str, object] = {}
    for spec in specs:
        if spec.default is None:
            node.declare_parameter(spec.name, _ARRAY_TYPES[spec.array], describe(
                spec.description, spec.lo, spec.hi, spec.read_only))
            try:
                value = node.get_parameter(spec.name).value
            except ParameterUninitializedException:
                value = None
            values[spec.name] = None if value is None else list(value)
        else:
            values[spec.name] = declare(node, spec.name, spec.default, spec.description,
                                        spec.lo, spec.hi, spec.read_only)
    return values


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
    prog = argv[0].rsplit('/', 1)[-1] if argv else None
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    if add_arguments is not None:
        add_arguments(parser)
    check_params_files(prog or 'agonist_ros', argv)
    try:
        own = remove_ros_args(argv)
    except _rclpy.RCLError as exc:
        _fatal(prog or 'agonist_ros', config_error_text(exc))
    return parser.parse_args(own[1:])


def params_epilog(node: str, override: str) -> str:
    """
    Return the ``--help`` epilog of a node executable: ROS arguments with a working override.

    ``override`` is ``name:=value``; the example gives it as ``-p <node>:name:=value`` after
    the ``--params-file``, the one form that beats the file's own ``<node>:`` block
    (:mod:`agonist_ros.core.param_precedence`; test/test_commands.py runs the example).
    """
    return (
        'ROS arguments follow --ros-args, e.g. a shipped config and one value of it changed:\n'
        f'  ros2 run agonist_ros {node} --ros-args --params-file \\\n'
        f'      $(ros2 pkg prefix agonist_ros)/share/agonist_ros/config/one_dof.yaml '
        f'-p {node}:{override}\n'
        f'A plain -p name:=value loses against the file\'s "{node}:" block (the node says so '
        'in a WARN line with the form that works).\n'
        'Parameters are listed with `ros2 param list` / `ros2 param describe <node> <name>`; '
        'README, Parameters, says which are live.')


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
    global _INIT_ARGS
    _INIT_ARGS = list(sys.argv if args is None else args)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


#: The arguments :func:`init` initialised rclpy with (None before it ran).
_INIT_ARGS: Optional[List[str]] = None


def init_args() -> List[str]:
    """Return the arguments rclpy was initialised with by :func:`init` (else ``sys.argv``)."""
    return list(sys.argv if _INIT_ARGS is None else _INIT_ARGS)


def local_names(kwargs) -> List[str]:
    """Return the names a node constructor's ``parameter_overrides`` set (bringup's wiring)."""
    return [p.name for p in kwargs.get('parameter_overrides') or ()]


def warn_shadowed_overrides(node, argv: Optional[Sequence[str]] = None,
                            local: Iterable[str] = ()) -> List[str]:
    """
    Log one WARN line per ``-p`` of the command line that does not set this node's value.

    A ``-p`` that the node's ``--params-file`` shadows (rcl's precedence,
    :mod:`agonist_ros.core.param_precedence`) or that names a parameter the node does not
    declare would otherwise do nothing, silently; each line names the value in force, where
    it came from, why, and a form of the override that works. ``argv``: the command line
    (default :func:`init_args`); ``local``: names the process sets through the node's
    constructor (bringup's wiring). Returns the lines.
    """
    overrides = Overrides.from_argv(init_args() if argv is None else argv)
    fqn = node.get_fully_qualified_name()
    declared = {r.name: node.get_parameter(r.name).value for r in overrides.rules_for(fqn)
                if node.has_parameter(r.name)}
    lines = overrides.shadowed(fqn, declared, local)
    for line in lines:
        node.get_logger().warning(line)
    return lines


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

    The process shuts down the same way when its parent dies (:func:`watch_parent`), so a
    node whose ``ros2 launch`` was killed does not keep its outputs on.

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
    orphaned = watch_parent()
    try:
        while not STOP.is_set() and rclpy.ok() and not orphaned():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        if orphaned():
            rclpy.logging.get_logger(nodes[0].get_name() if nodes else 'agonist_ros').warning(
                'parent process is gone: shutting down (safe state first)')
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


# -- configuration errors at start -----------------------------------------------------------
class ConfigError(ValueError):
    """A configuration that a node cannot start with: the message names parameter, value, rule."""


_RANGE_RE = re.compile(r'Parameter (?P<name>\S+) out of range\.? Min: (?P<lo>[^,]+), '
                       r'Max: (?P<hi>[^,]+), value: (?P<value>[^:]+)')
_TYPE_RE = re.compile(r"Trying to set parameter '(?P<name>[^']+)' to '(?P<value>.*)' of type "
                      r"'(?P<got>\w+)', expecting type '(?P<want>\w+)'")


def config_error_text(exc: BaseException) -> str:
    """
    Return one line that names the parameter, the value and the rule of a start-up error.

    rclpy's own messages for a parameter file that does not fit a node's declarations are
    rephrased (out of range, wrong type, declared twice, not set); ours pass through.
    """
    text = str(exc).strip().replace('\n', ' ')
    if isinstance(exc, InvalidParameterValueException):
        m = _RANGE_RE.search(text)
        if m:
            return (f"parameter '{m['name']}' = {m['value']} is outside its range "
                    f"[{m['lo']}, {m['hi']}]")
    elif isinstance(exc, InvalidParameterTypeException):
        m = _TYPE_RE.search(text)
        if m:
            return (f"parameter '{m['name']}' = {m['value']!r} has type {m['got']}, "
                    f"expected {m['want']}")
    elif isinstance(exc, ParameterAlreadyDeclaredException):
        names = re.findall(r"'([^']+)'", text)
        return (f'parameter(s) {names} would be declared twice: a name is listed twice in '
                'the configuration (a duplicate joint or actuator?)')
    elif isinstance(exc, ParameterUninitializedException):
        names = re.findall(r"'([^']+)'", text) or [text]
        return f"parameter '{names[0]}' is not set (give it in the --params-file)"
    elif isinstance(exc, _rclpy.RCLError) and 'params file' in text:
        m = re.search(r"Couldn't parse params file: '--params-file (?P<path>[^']+)'\. "
                      r'Error: (?P<why>[^,]+)', text)
        if m:
            return f"cannot read --params-file {m['path']}: {m['why'].strip()}"
    return text


#: Exceptions a node's construction raises for a configuration it cannot start with.
CONFIG_ERRORS = (ConfigError, ParameterException, InvalidParameterValueException,
                 InvalidParameterTypeException, ParameterAlreadyDeclaredException,
                 ParameterUninitializedException, ValueError, OSError)
#: Exit status of a node that refused its configuration.
EXIT_CONFIG = 2


def exit_on_config_error(name: str, exc: BaseException) -> NoReturn:
    """Log ``exc`` as one line for node ``name`` and exit with :data:`EXIT_CONFIG`."""
    rclpy.logging.get_logger(name).fatal(f'configuration error: {config_error_text(exc)}')
    rclpy.try_shutdown()
    raise SystemExit(EXIT_CONFIG)


def params_file_problem(path: str) -> Optional[str]:
    """Return why ``path`` cannot be a ``--params-file`` (missing, not YAML, ...), or None."""
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        return f'cannot read --params-file {path}: {exc.strerror}'
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' (line {mark.line + 1}, column {mark.column + 1})' if mark else ''
        return f'--params-file {path} is not valid YAML{where}: {getattr(exc, "problem", exc)}'
    if data is None:
        return f'--params-file {path} is empty'
    if not isinstance(data, dict):
        return (f'--params-file {path} must map node names to "ros__parameters:" blocks, '
                f'got a {type(data).__name__}')
    return None


def init_or_exit(name: str, args: Optional[Sequence[str]] = None) -> None:
    """
    Do :func:`init`, after checking every ``--params-file`` of the ROS arguments.

    A file that is missing, unreadable, empty or not YAML, or any ROS argument rcl refuses,
    ends the process with one line naming the file and the problem (exit status
    :data:`EXIT_CONFIG`).
    """
    check_params_files(name, list(sys.argv if args is None else args))
    try:
        init(args)
    except _rclpy.RCLError as exc:
        _fatal(name, config_error_text(exc))


def _fatal(name: str, text: str) -> NoReturn:
    print(f'[FATAL] [{name}]: configuration error: {text}', file=sys.stderr, flush=True)
    raise SystemExit(EXIT_CONFIG)


def check_params_files(name: str, argv: Sequence[str]) -> None:
    """Exit in one line if a ``--params-file`` of ``argv`` is missing, empty or not YAML."""
    for i, arg in enumerate(argv[:-1]):
        if arg == '--params-file':
            problem = params_file_problem(argv[i + 1])
            if problem:
                _fatal(name, problem)


def build_or_exit(name: str, factory: Callable[[], object]):
    """Return ``factory()``; a configuration error exits in one line (no traceback)."""
    try:
        return factory()
    except CONFIG_ERRORS as exc:
        exit_on_config_error(name, exc)


# -- services no client can break ------------------------------------------------------------
def _service(node, suffix: str):
    name = node.get_fully_qualified_name().rstrip('/') + '/' + suffix
    for srv in node.services:
        if node.resolve_service_name(srv.srv_name) == name:
            return srv
    return None


def harden_lifecycle(node) -> None:
    """
    Make ``<node>/change_state`` answer an invalid transition with ``success: false``.

    rclpy raises ``RCLError: Transition is not registered`` out of the executor for a
    transition that is not valid from the current state, which ends the node's process. Here
    the request is checked against the node's own ``get_available_transitions`` service first;
    an invalid one is refused with a warning naming the transition, the state and the valid
    transitions, and the node keeps its state.
    """
    change = _service(node, 'change_state')
    available = _service(node, 'get_available_transitions')
    get_state = _service(node, 'get_state')
    if change is None or available is None or get_state is None:
        return
    original = change.callback

    def guarded(request, response):
        listing = available.callback(GetAvailableTransitions.Request(),
                                     GetAvailableTransitions.Response())
        valid = {(t.transition.id, t.transition.label) for t in listing.available_transitions}
        wanted = request.transition
        if not any(wanted.id == i if not wanted.label else wanted.label == label
                   for i, label in valid):
            state = get_state.callback(GetState.Request(), GetState.Response()).current_state
            what = f'label {wanted.label!r}' if wanted.label else f'id {wanted.id}'
            node.get_logger().warning(
                f'refused lifecycle transition {what}: not valid from state '
                f'{state.label!r}; valid: '
                + (', '.join(f'{label} ({i})' for i, label in sorted(valid)) or 'none'))
            response.success = False
            return response
        try:
            return original(request, response)
        except _rclpy.RCLError as exc:   # a race with a transition triggered from inside
            node.get_logger().warning(f'refused lifecycle transition: {exc}')
            response.success = False
            return response
    change.callback = guarded


def harden_parameter_services(node) -> None:
    """
    Make parameter sets name an undeclared parameter and apply a batch all or nothing.

    rclpy answers a set of an undeclared name with "Invalid access to undeclared
    parameter(s): []". Here such a set is refused with the name. A batch through plain
    ``set_parameters`` (``ros2 param load``, a script) is applied atomically: when any of its
    parameters is refused, none changes, and each result says why (the refused one its own
    reason, the others that the batch was refused because of it).
    """
    single = _service(node, 'set_parameters')
    atomic = _service(node, 'set_parameters_atomically')

    def undeclared(msgs) -> List[str]:
        return [p.name for p in msgs if not node.has_parameter(p.name)]

    def refusal(names: List[str]) -> str:
        return (f'parameter(s) {names} not declared on {node.get_fully_qualified_name()} '
                f'(`ros2 param list {node.get_fully_qualified_name()}` shows the declared ones)')

    def set_all(msgs) -> SetParametersResult:
        missing = undeclared(msgs)
        if missing:
            return SetParametersResult(successful=False, reason=refusal(missing))
        return node.set_parameters_atomically([Parameter.from_parameter_msg(p) for p in msgs])

    if single is not None:
        def on_set(request, response):
            if len(request.parameters) <= 1:
                response.results = [set_all(request.parameters)] if request.parameters else []
                return response
            result = set_all(request.parameters)
            if result.successful:
                response.results = [SetParametersResult(successful=True)
                                    for _ in request.parameters]
                return response
            # Say which parameter was refused and why; the others were not applied.
            bad = set(undeclared(request.parameters))
            response.results = []
            for p in request.parameters:
                alone = (SetParametersResult(successful=False, reason=refusal([p.name]))
                         if p.name in bad else None)
                response.results.append(alone or SetParametersResult(
                    successful=False, reason=f'not applied: the batch was refused '
                    f'({result.reason})'))
            return response
        single.callback = on_set
    if atomic is not None:
        def on_set_atomically(request, response):
            response.result = set_all(request.parameters)
            return response
        atomic.callback = on_set_atomically


def accept_integers_for_doubles(node) -> None:
    """
    Let a set of a double parameter take an integer (``ros2 param set ... gains.hinge.p -1``).

    ``ros2 param set`` types ``-1`` as an INTEGER, which rclpy refuses as a type error before
    any range or rule is checked. rclpy's pre-set callback runs before that check: there an
    INTEGER (INTEGER_ARRAY) for a parameter declared DOUBLE (DOUBLE_ARRAY) becomes the double
    of the same value, which the range and the node's rules then judge. Other types pass
    unchanged (and a string for a double is still a type error).
    """
    def convert(parameters: List[Parameter]) -> List[Parameter]:
        out = []
        for p in parameters:
            declared = None
            if node.has_parameter(p.name):
                declared = node.describe_parameter(p.name).type
            if p.type_ == Parameter.Type.INTEGER and \
                    declared == ParameterType.PARAMETER_DOUBLE:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            elif p.type_ == Parameter.Type.INTEGER_ARRAY and \
                    declared == ParameterType.PARAMETER_DOUBLE_ARRAY:
                p = Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
            out.append(p)
        return out
    node.add_pre_set_parameters_callback(convert)


def harden(node) -> None:
    """Apply harden_lifecycle, harden_parameter_services, accept_integers_for_doubles."""
    harden_lifecycle(node)
    harden_parameter_services(node)
    accept_integers_for_doubles(node)


# -- parent death ----------------------------------------------------------------------------
_PR_SET_PDEATHSIG = 1


def watch_parent() -> Callable[[], bool]:
    """
    Have this process told when its parent dies; return a check that says it has.

    A node started by ``ros2 launch`` (or ``ros2 run``, or a test) must not outlive it and
    keep the valves pressurised: on Linux the kernel sends SIGTERM at the parent's death
    (``prctl(PR_SET_PDEATHSIG)``), which :func:`spin_nodes` handles as a shutdown (safe state
    first). The returned check (the parent's pid changed) covers systems without prctl and a
    parent that died before the request took effect; :func:`spin_nodes` calls it on every
    wake, at least every :data:`SPIN_TIMEOUT`.
    """
    parent = os.getppid()
    if sys.platform.startswith('linux'):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    return lambda: os.getppid() != parent
