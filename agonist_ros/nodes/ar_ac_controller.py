"""
ar_ac_controller: targets + measured angles -> pressures per actuator.

A thin shell over :class:`agonist_ros.core.controller.ArAcController` (one control cycle)
and :class:`agonist_ros.core.controller_policy.ControllerPolicy` (the node's rules: message
checks and the JointState index cache, freshness bounded on both sides, which cycle runs
when, the report). The node declares the parameters with descriptors (README, parameters),
validates every set against the cores (refusing with their reason, all or nothing), converts
messages to policy calls and publishes what the policy returns.

Topics: subscribes ``/joint_states`` (best effort), ``/joint_targets`` and
``~/joint_trajectory`` (``trajectory_msgs/JointTrajectory``, joint_trajectory_controller's
topic semantics: time_from_start, partial joint sets, a new trajectory replacing the running
one, header stamp 0 = start on receipt; interpolated each cycle by the policy); publishes
``/pressure_commands``, ``~/state`` (see :data:`STATE_FIELDS`) and ``/diagnostics``.
Service ``~/rearm_delays`` (std_srvs/Trigger): the next target or trajectory starts a new
motion, from which the activation delays (``joint.<j>.delay``) run again.
A control cycle runs on every valid measurement (lowest latency) and, as a fallback, from a
timer at ``rate_hz`` whenever no measurement-driven cycle ran within the last period, so
feedforward also runs with no sensor at all. Every cycle that is not the timer's restarts
the timer, so while measurements come faster than ``rate_hz`` it does not fire at all (no
idle wake-ups competing with the measurement callbacks). A measurement stamped more than
``future_tolerance`` ahead of the node clock is refused and counted; more than one publisher
on ``/joint_states`` is a WARN in ``/diagnostics``.

Latency: a cycle publishes ``/pressure_commands`` first, from preallocated layouts with the
data as ``array.array`` (no per-element conversion); ``~/state`` follows, at most at
``state_rate_hz`` (the latest cycle's row; 0 = every cycle), because it costs about as much
as the command and nothing waits for it (docs/benchmarks_log.md, latency).

Configuration errors at start (a missing or duplicate name, an actuator named by a joint but
absent from ``actuators``, a value out of range or of the wrong type) end the process with
one line naming the parameter, the value and the rule (exit status 2).
"""

import array
import math
import sys
import threading
from typing import Any, Dict, List, Optional

from agonist_ros.core.controller import ArAcController, ControllerConfig, MODES, STALE_POLICIES
from agonist_ros.core.controller_policy import (
    CONFIG_KEYS, ControllerPolicy, Cycle, FUTURE_TOLERANCE)
from agonist_ros.core.hand import HandModel
from agonist_ros.core.node_policy import check_names
from agonist_ros.core.pid import ANTIWINDUP_MODES
from agonist_ros.core.ratings import RATED_PRESSURE
from agonist_ros.core.trajectory import Point
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

#: Columns of ``~/state`` (std_msgs/Float64MultiArray, row-major, one row per joint in the
#: order of the ``joints`` parameter; dim[0].label = 'joints', dim[1].label = the fields
#: joined by ','). Flags are 0.0/1.0; measured/error are NaN when no measurement was used.
#: ``trajectory_active``: a trajectory drives the joint towards its last point;
#: ``trajectory_progress``: elapsed / duration of the latest trajectory naming the joint
#: (1 = at its last point), NaN when none has since the joint's last ``/joint_targets``.
#: Readers find the columns by label (new ones are appended at the end).
STATE_FIELDS = ('target', 'measured', 'error', 'u', 'ar', 'ac', 'saturated', 'target_clamped',
                'active', 'trajectory_active', 'trajectory_progress')

ANGLE_LIMIT = 2.0 * math.pi
#: diagnostics level (core int) -> DiagnosticStatus level
_LEVELS = {0: common.OK, 1: common.WARN, 2: common.ERROR}
STEADY = ClockType.STEADY_TIME


class ArAcControllerNode(Node):
    """The Ar/Ac controller node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('ar_ac_controller', **kwargs)
        common.harden(self)   # undeclared/batch parameter sets refused with the reason
        self._now = common.clock_seconds(self)   # node clock, s
        self._lock = threading.Lock()
        model, config = self._declare_parameters()
        common.warn_shadowed_overrides(self, local=common.local_names(kwargs))
        self._policy = ControllerPolicy(
            ArAcController(model, config), rate_hz=self.get_parameter('rate_hz').value,
            state_rate_hz=self.get_parameter('state_rate_hz').value,
            future_tolerance=self.get_parameter(FUTURE_TOLERANCE).value)
        n, m = len(model.joints), len(model.actuators)
        self._n_act = m
        self._cmd_msg = Float64MultiArray()
        self._cmd_msg.layout.dim = [MultiArrayDimension(label='actuators', size=m, stride=m)]
        f = len(STATE_FIELDS)
        self._state_dim = [MultiArrayDimension(label='joints', size=n, stride=n * f),
                           MultiArrayDimension(label=','.join(STATE_FIELDS), size=f, stride=f)]
        self._state_rows = np.empty((n, f))

        pub, sub = common.publisher_events, common.subscription_events
        self._pub_cmd = self.create_publisher(Float64MultiArray, '/pressure_commands',
                                              common.COMMAND_QOS, event_callbacks=pub())
        self._pub_state = self.create_publisher(Float64MultiArray, '~/state', 10,
                                                event_callbacks=pub())
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10,
                                               event_callbacks=pub())
        self.create_subscription(JointState, '/joint_states', self._on_measurement,
                                 common.SENSOR_QOS, event_callbacks=sub())
        self.create_subscription(JointState, '/joint_targets', self._on_target,
                                 common.COMMAND_QOS, event_callbacks=sub())
        self.create_subscription(JointTrajectory, '~/joint_trajectory', self._on_trajectory,
                                 common.COMMAND_QOS, event_callbacks=sub())
        self.create_service(Trigger, '~/rearm_delays', self._on_rearm_delays)
        self._fallback_timer = self.create_timer(self._policy.period, self._on_timer)
        # The report runs on the steady clock: it also comes while no /clock is received.
        self.create_timer(1.0, self._publish_diagnostics, clock=Clock(clock_type=STEADY))
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(
            f'{n} joints, {m} actuators, mode {config.mode}, {1.0 / self._policy.period:g} '
            'Hz; ' + ('waiting for /joint_targets (all valves at 0 MPa until then)'
                      if self._policy.waiting_for_target else 'running the configured targets'))

    # -- parameters ------------------------------------------------------------------------
    def _declare_parameters(self):
        """Declare every parameter; return (model, config) or raise a configuration error."""
        d = common.declare
        joints = self._names('joints', 'Joint names, the order of /joint_states and ~/state '
                             'rows')
        actuators = self._names('actuators', 'Actuator names, the order of '
                                '/pressure_commands')
        p_max = d(self, 'p_max', RATED_PRESSURE, 'Largest pressure ever commanded, MPa '
                  '(muscles rated 0.2 MPa)', 0.0, RATED_PRESSURE, read_only=True)
        d(self, 'rate_hz', 200.0, 'Fallback control rate when no measurement drives the '
          'loop, Hz', 1.0, 2000.0, read_only=True)
        d(self, 'state_rate_hz', 100.0, 'Largest rate of ~/state (the latest cycle), Hz; '
          '0 = every cycle', 0.0, 2000.0, read_only=True)
        d(self, 'safe_pressure', 0.0, 'Pressure published on every actuator at shutdown, MPa',
          0.0, p_max, read_only=True)
        d(self, 'mode', 'feedforward', 'Control law: ' + ' | '.join(MODES),
          constraints='one of: ' + ', '.join(MODES))
        d(self, 'stale_timeout', 0.1, 'A measurement older than this is stale, s', 1e-3, 10.0)
        d(self, FUTURE_TOLERANCE, 0.05, 'A measurement stamped further ahead of the node '
          'clock than this is refused and counted, s', 0.0, 10.0)
        d(self, 'stale_policy', 'feedforward', 'What a feedback mode does on stale '
          'measurements: ' + ' | '.join(STALE_POLICIES),
          constraints='one of: ' + ', '.join(STALE_POLICIES))
        d(self, 'antiwindup', 'back_calculation', 'PID anti-windup: '
          + ' | '.join(ANTIWINDUP_MODES), constraints='one of: ' + ', '.join(ANTIWINDUP_MODES))
        d(self, 'd_filter_tau', 0.01, 'Low-pass time constant of the PID derivative, s',
          0.0, 1.0)
        params: Dict[str, Any] = {'joints': joints, 'actuators': actuators, 'p_max': p_max}
        for j in joints:
            params.update(self._declare_joint(j, p_max))
        try:
            model = HandModel.from_parameters(params)   # TopologyError names the parameter
            config = ControllerConfig(**{k: self.get_parameter(k).value for k in CONFIG_KEYS})
            return model, config.validate()
        except ValueError as exc:
            raise common.ConfigError(str(exc)) from None

    def _names(self, name: str, description: str) -> List[str]:
        value = self.declare_parameter(name, Parameter.Type.STRING_ARRAY, common.describe(
            description, read_only=True)).value
        if not value:
            raise common.ConfigError(
                f'parameter {name!r} is not set: start with --ros-args --params-file '
                '<share>/agonist_ros/config/<one_dof|index_finger|squse_hand>.yaml')
        try:
            return check_names(name, value)
        except ValueError as exc:
            raise common.ConfigError(str(exc)) from None

    def _optional(self, name: str, description: str, lo: float, hi: float) -> Optional[float]:
        """Declare a double that exists only where the configuration gives it; its value."""
        value = common.declare_double_tolerant(self, name, Parameter.Type.DOUBLE,
                                               common.describe(description, lo, hi))
        if value is None:
            self.undeclare_parameter(name)
        return value

    def _declare_joint(self, j: str, p_max: float) -> Dict[str, Any]:
        d = common.declare
        o = f'joint.{j}'
        params: Dict[str, Any] = {}
        for role in ('flexor', 'extensor'):
            value = self.declare_parameter(f'{o}.{role}', Parameter.Type.STRING, common.describe(
                f'{role.capitalize()} actuator of joint {j} (topology)', read_only=True)).value
            if not value:
                raise common.ConfigError(f"parameter '{o}.{role}' is not set: every joint "
                                         'names its flexor and extensor (from actuators)')
            params[f'{o}.{role}'] = value
        params[f'{o}.theta_min'] = d(self, f'{o}.theta_min', -math.pi / 2,
                                     f'Angle of {j} at Ar = 0 (eq. 5), rad',
                                     -ANGLE_LIMIT, ANGLE_LIMIT)
        params[f'{o}.theta_max'] = d(self, f'{o}.theta_max', math.pi / 2,
                                     f'Angle of {j} at Ar = 1 (eq. 5), rad',
                                     -ANGLE_LIMIT, ANGLE_LIMIT)
        params[f'{o}.delay'] = d(self, f'{o}.delay', 0.0, f'Activation delay of the pair of '
                                 f'{j} after the first target, s', 0.0, 60.0)
        # Ac exists on the master joint of each tendon group, a target where one is given:
        # declared as typed parameters, kept only where the configuration sets them.
        ac = self._optional(f'{o}.ac', f'Activity Ac = Pe + Pf of {j}, master of its tendon '
                            'group, MPa', 0.0, p_max)
        if ac is not None:
            params[f'{o}.ac'] = ac
        target = self._optional(f'{o}.target', f'Initial target of {j}, rad (later targets '
                                'come on /joint_targets)', -ANGLE_LIMIT, ANGLE_LIMIT)
        if target is not None:
            params[f'{o}.target'] = target
        for k, what in (('p', 'proportional'), ('i', 'integral'), ('d', 'derivative')):
            params[f'gains.{j}.{k}'] = d(self, f'gains.{j}.{k}', 0.0,
                                         f'PID {what} gain of {j} (eq. 6)', 0.0, 100.0)
        return params

    def _changes(self, parameters: List[Parameter]) -> Dict[str, Any]:
        changes = {}
        for p in parameters:
            changes[p.name] = None if p.type_ == Parameter.Type.NOT_SET else p.value
        return changes

    def _validate_parameters(self, parameters: List[Parameter]) -> SetParametersResult:
        """Check a set against the cores; answer success for names this node does not own."""
        try:
            self._policy.check(self._changes(parameters))
        except (ValueError, TypeError) as exc:
            reason = str(exc)
            self.get_logger().warning(f'refused parameter set: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: List[Parameter]) -> None:
        """Apply an accepted set atomically to the cores (takes effect next cycle)."""
        with self._lock:
            self._policy.apply(self._changes(parameters))
        self.get_logger().info('applied ' + ', '.join(f'{p.name}={p.value}'
                                                      for p in parameters))

    # -- inputs, cycles ----------------------------------------------------------------------
    # The clock is read under the lock: cycles see their times in the order they run.
    def _on_target(self, msg: JointState) -> None:
        with self._lock:
            self._act(self._policy.on_target(self._now(), msg.name, msg.position))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        stamp = msg.header.stamp
        points = [Point(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9,
                        tuple(p.positions), tuple(p.velocities) if len(p.velocities) else None)
                  for p in msg.points]
        with self._lock:
            self._act(self._policy.on_trajectory(self._now(), msg.joint_names, points,
                                                 stamp.sec + stamp.nanosec * 1e-9))

    def _on_rearm_delays(self, request: Trigger.Request, response: Trigger.Response):
        with self._lock:
            response.message = self._policy.rearm_delays(self._now())
        response.success = True
        self.get_logger().info(f'~/rearm_delays: {response.message}')
        return response

    def _on_measurement(self, msg: JointState) -> None:
        stamp = msg.header.stamp
        with self._lock:
            self._act(self._policy.on_measurement(self._now(), msg.name, msg.position,
                                                  stamp.sec + stamp.nanosec * 1e-9))

    def _on_timer(self) -> None:
        with self._lock:
            self._act(self._policy.on_tick(self._now()))

    def _act(self, out) -> None:
        """Publish a cycle's command (and state), or log a refusal the policy wants logged."""
        if out is None:
            return
        if type(out) is Cycle:
            msg = self._cmd_msg   # reused: publish() has serialised it when it returns
            msg.data = array.array('d', out.result.pressure_values)
            self._pub_cmd.publish(msg)
            if out.restart_fallback:
                self._fallback_timer.reset()   # the fallback waits a full period from here
            self._policy.published(self._now())
            if out.publish_state:
                self._publish_state(out.result)
            if out.warning:
                self.get_logger().warning(out.warning)
        elif out.log:
            if out.kind in ('core_errors', 'no_clock'):
                self.get_logger().error(out.reason)
            else:
                self.get_logger().warning(out.reason)

    def _publish_state(self, r) -> None:
        rows = self._state_rows
        active, progress = self._policy.trajectory_columns
        for k, column in enumerate((r.target, r.measured, r.error, r.u, r.ar, r.ac,
                                    r.joint_saturated, r.target_clamped, r.active,
                                    active, progress)):
            rows[:, k] = column
        msg = Float64MultiArray()
        msg.layout.dim = self._state_dim
        msg.data = array.array('d', rows.tobytes())
        self._pub_state.publish(msg)

    def _publish_diagnostics(self) -> None:
        publishers = [f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                      for i in self.get_publishers_info_by_topic('/joint_states')]
        with self._lock:
            level, message, pairs = self._policy.diagnostics(self._now(), publishers)
        self._pub_diag.publish(common.diagnostic_array(
            self, [common.status(self, _LEVELS[level], message, pairs)]))

    def publish_safe_output(self) -> None:
        """Publish the configured safe pressure on every actuator (called at shutdown)."""
        safe = self.get_parameter('safe_pressure').value
        self._pub_cmd.publish(common.multiarray([safe] * self._n_act, 'actuators'))
        self._pub_cmd.wait_for_all_acked(Duration(seconds=0.2))
        self.get_logger().info(f'shutdown: published {safe} MPa on every actuator')


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros ar_ac_controller``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters come from --params-file: joints, actuators, p_max, mode, rate_hz, '
        'state_rate_hz, stale_timeout, future_tolerance, stale_policy, antiwindup, '
        'd_filter_tau, safe_pressure, joint.<j>.{flexor, extensor, theta_min, theta_max, ac, '
        'delay, target}, gains.<j>.{p, i, d}. A configuration error ends it with one line '
        'and exit status 2.'),
        epilog=common.params_epilog('ar_ac_controller', 'rate_hz:=500.0'))
    common.init_or_exit('ar_ac_controller', args)
    node = common.build_or_exit('ar_ac_controller', ArAcControllerNode)
    return common.spin_nodes([node], on_shutdown=node.publish_safe_output)


if __name__ == '__main__':
    sys.exit(main())
