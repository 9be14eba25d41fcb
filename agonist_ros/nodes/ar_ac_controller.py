"""
ar_ac_controller: targets + measured angles -> pressures per actuator.

A thin shell over :class:`agonist_ros.core.controller.ArAcController`: it declares the
parameters of docs/architecture.md with descriptors, validates every set against the core
(refusing with the core's reason, all or nothing), and converts messages to core calls.

Topics: subscribes ``/joint_states`` (best effort) and ``/joint_targets``; publishes
``/pressure_commands``, ``~/state`` (see :data:`STATE_FIELDS`) and ``/diagnostics``.
A control cycle runs on every valid measurement (lowest latency) and, as a fallback, from a
timer at ``rate_hz`` whenever no measurement-driven cycle ran within the last period, so
feedforward also runs with no sensor at all. Every cycle that is not the timer's restarts
the timer, so while measurements come faster than ``rate_hz`` it does not fire at all (no
idle wake-ups competing with the measurement callbacks).

Latency: a cycle publishes ``/pressure_commands`` first, from preallocated layouts with the
data as ``array.array`` (no per-element conversion); ``~/state`` follows, at most at
``state_rate_hz`` (the latest cycle's row; 0 = every cycle), because it costs about as much
as the command and nothing waits for it (docs/benchmarks_log.md, latency).
"""

import array
from collections import deque
import math
import sys
import threading
import time
from typing import Dict, List, Optional

from agonist_ros.core.controller import (
    ArAcController, ControllerConfig, MODES, STALE_POLICIES)
from agonist_ros.core.hand import HandModel, RATED_PRESSURE
from agonist_ros.core.pid import ANTIWINDUP_MODES
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

#: Columns of ``~/state`` (std_msgs/Float64MultiArray, row-major, one row per joint in the
#: order of the ``joints`` parameter; dim[0].label = 'joints', dim[1].label = the fields
#: joined by ','). Flags are 0.0/1.0; measured/error are NaN when no measurement was used.
STATE_FIELDS = ('target', 'measured', 'error', 'u', 'ar', 'ac', 'saturated', 'target_clamped',
                'active')

CONFIG_KEYS = ('mode', 'stale_timeout', 'stale_policy', 'antiwindup', 'd_filter_tau')
ANGLE_LIMIT = 2.0 * math.pi
WARN_PERIOD = 2.0   # s between repeated warnings of one kind


def _put(values: list, index, new) -> None:
    """Write ``new`` into ``values`` at ``index`` (a slice or a list of positions)."""
    if type(index) is slice:
        values[index] = new
    else:
        for k, v in zip(index, new):
            values[k] = v


def _stamp(msg_stamp) -> Optional[float]:
    t = msg_stamp.sec + msg_stamp.nanosec * 1e-9
    return t if t > 0.0 else None


class ArAcControllerNode(Node):
    """The Ar/Ac controller node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('ar_ac_controller', **kwargs)
        common.harden(self)   # undeclared/batch parameter sets refused with the reason
        self._now = common.clock_seconds(self)   # node clock, s
        self._lock = threading.Lock()
        model, config = self._declare_parameters()
        self._ctl = ArAcController(model, config)
        self._model = model
        n, m = len(model.joints), len(model.actuators)
        self._index = {name: k for k, name in enumerate(model.joints)}
        self._last_names = {'targets': (None, None), 'measurements': (None, None)}
        # Joint-order state as lists of floats (the core takes lists without conversion).
        self._targets = [float(s.target) if s.target is not None
                         else min(max(0.0, s.theta_min), s.theta_max) for s in model.specs]
        self._have_target = any(s.target is not None for s in model.specs)
        self._measured = [math.nan] * n
        self._measured_stamp = [-math.inf] * n
        self._counts: Dict[str, int] = dict.fromkeys((
            'cycles', 'measurements', 'targets', 'refused_measurements', 'refused_targets',
            'stale_cycles', 'saturated_cycles', 'core_errors'), 0)
        self._last_warn: Dict[str, float] = {}
        self._last_result = None
        self._last_cycle = -math.inf
        self._latency = deque(maxlen=500)   # s, measurement stamp -> command published
        self._n_act = m
        self._measured_complete = False   # every joint measured once (then always finite)
        self._cmd_msg = Float64MultiArray()
        self._cmd_msg.layout.dim = [MultiArrayDimension(label='actuators', size=m, stride=m)]
        f = len(STATE_FIELDS)
        self._state_dim = [MultiArrayDimension(label='joints', size=n, stride=n * f),
                           MultiArrayDimension(label=','.join(STATE_FIELDS), size=f, stride=f)]
        self._state_rows = np.empty((n, f))
        state_rate = self.get_parameter('state_rate_hz').value
        self._state_period = 1.0 / state_rate if state_rate > 0.0 else 0.0
        self._last_state = -math.inf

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
        self._period = 1.0 / self.get_parameter('rate_hz').value
        self._fallback_timer = self.create_timer(self._period, self._on_timer)
        self.create_timer(1.0, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(
            f'{n} joints, {m} actuators, mode {config.mode}, {1.0 / self._period:g} Hz; '
            + ('running the configured targets' if self._have_target
               else 'waiting for /joint_targets (all valves at 0 MPa until then)'))

    # -- parameters ------------------------------------------------------------------------
    def _declare_parameters(self):
        d = common.declare
        overrides = getattr(self, '_parameter_overrides', {})
        joints = self.declare_parameter(
            'joints', Parameter.Type.STRING_ARRAY, common.describe(
                'Joint names, the order of /joint_states and ~/state rows', read_only=True)
        ).value
        actuators = self.declare_parameter(
            'actuators', Parameter.Type.STRING_ARRAY, common.describe(
                'Actuator names, the order of /pressure_commands', read_only=True)).value
        if not joints or not actuators:
            raise ValueError('parameters "joints" and "actuators" are not set: start with '
                             '--ros-args --params-file <share>/agonist_ros/config/'
                             '<one_dof|index_finger|squse_hand>.yaml')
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
        d(self, 'stale_policy', 'feedforward', 'What a feedback mode does on stale '
          'measurements: ' + ' | '.join(STALE_POLICIES),
          constraints='one of: ' + ', '.join(STALE_POLICIES))
        d(self, 'antiwindup', 'back_calculation', 'PID anti-windup: '
          + ' | '.join(ANTIWINDUP_MODES), constraints='one of: ' + ', '.join(ANTIWINDUP_MODES))
        d(self, 'd_filter_tau', 0.01, 'Low-pass time constant of the PID derivative, s',
          0.0, 1.0)
        params = {'joints': list(joints), 'actuators': list(actuators), 'p_max': p_max}
        for j in joints:
            o = f'joint.{j}'
            for role in ('flexor', 'extensor'):
                params[f'{o}.{role}'] = self.declare_parameter(
                    f'{o}.{role}', Parameter.Type.STRING, common.describe(
                        f'{role.capitalize()} actuator of joint {j} (topology)',
                        read_only=True)).value
            params[f'{o}.theta_min'] = d(self, f'{o}.theta_min', -math.pi / 2,
                                         f'Angle of {j} at Ar = 0 (eq. 5), rad',
                                         -ANGLE_LIMIT, ANGLE_LIMIT)
            params[f'{o}.theta_max'] = d(self, f'{o}.theta_max', math.pi / 2,
                                         f'Angle of {j} at Ar = 1 (eq. 5), rad',
                                         -ANGLE_LIMIT, ANGLE_LIMIT)
            params[f'{o}.delay'] = d(self, f'{o}.delay', 0.0, f'Activation delay of the pair '
                                     f'of {j} after the first target, s', 0.0, 60.0)
            if f'{o}.ac' in overrides:
                params[f'{o}.ac'] = d(self, f'{o}.ac', 0.15, f'Activity Ac = Pe + Pf of {j}, '
                                      'master of its tendon group, MPa', 0.0, p_max)
            if f'{o}.target' in overrides:
                params[f'{o}.target'] = d(self, f'{o}.target', 0.0, f'Initial target of {j}, '
                                          'rad (later targets come on /joint_targets)',
                                          -ANGLE_LIMIT, ANGLE_LIMIT)
            for k, what in (('p', 'proportional'), ('i', 'integral'), ('d', 'derivative')):
                params[f'gains.{j}.{k}'] = d(self, f'gains.{j}.{k}', 0.0,
                                             f'PID {what} gain of {j} (eq. 6)', 0.0, 100.0)
        model = HandModel.from_parameters(params)
        config = ControllerConfig(**{k: self.get_parameter(k).value for k in CONFIG_KEYS})
        return model, config.validate()

    def _candidate(self, parameters: List[Parameter]):
        """Return (model, config) with the given changes applied, or raise ValueError."""
        model_changes = {}
        config_changes = {}
        for p in parameters:
            if p.name in CONFIG_KEYS:
                config_changes[p.name] = p.value
            elif p.name.startswith(('joint.', 'gains.')):
                if p.type_ == Parameter.Type.NOT_SET:
                    raise ValueError(f'{p.name} cannot be undeclared')
                model_changes[p.name] = p.value
        model = self._model.with_parameters(model_changes) if model_changes else self._model
        config = self._ctl.config
        if config_changes:
            values = {k: getattr(config, k) for k in CONFIG_KEYS}
            values.update(config_changes)
            config = ControllerConfig(**values).validate()
        return model, config

    def _validate_parameters(self, parameters: List[Parameter]) -> SetParametersResult:
        """Check a set against the core; answer success for names this node does not own."""
        try:
            self._candidate(parameters)
        except (ValueError, TypeError) as exc:
            reason = str(exc)
            self.get_logger().warning(f'refused parameter set: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: List[Parameter]) -> None:
        """Apply an accepted set atomically to the core (takes effect next cycle)."""
        model, config = self._candidate(parameters)
        with self._lock:
            self._ctl.set_model(model)
            self._ctl.set_config(config)
            self._model = model
        self.get_logger().info('applied ' + ', '.join(f'{p.name}={p.value}'
                                                      for p in parameters))

    # -- inputs ------------------------------------------------------------------------------
    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(kind, -math.inf) >= WARN_PERIOD:
            self._last_warn[kind] = now
            self.get_logger().warning(f'{text} ({self._counts["refused_" + kind]} refused '
                                      f'so far)')

    def _parse(self, msg: JointState, kind: str):
        """
        Return ``(index, positions)`` of a valid message, else count, warn and return None.

        ``index`` addresses the joint arrays (a slice when the message names every joint in
        model order). The name list of the last valid message of each kind is kept with its
        index: a message naming the same joints only needs its length and finiteness checked
        (one sum; a sum that overflows on finite values takes the full path and passes).
        """
        names, pos = msg.name, msg.position
        last_names, last_index = self._last_names[kind]
        if names == last_names and len(pos) == len(names) and math.isfinite(sum(pos)):
            return last_index, pos
        names, pos = list(names), list(pos)
        reason = None
        if len(names) != len(pos):
            reason = f'{len(names)} names but {len(pos)} positions'
        elif not names:
            reason = 'no joints named'
        else:
            unknown = [n for n in names if n not in self._index]
            bad = [(n, v) for n, v in zip(names, pos) if not math.isfinite(v)]
            if unknown:
                reason = f'unknown joint names {unknown} (joints: {list(self._index)})'
            elif bad:
                reason = f'non-finite angle {bad[0][0]} = {bad[0][1]}'
            elif len(set(names)) != len(names):
                reason = 'a joint is named twice'
        if reason is not None:
            self._counts['refused_' + kind] += 1
            self._warn(kind, f'refused /joint_{"states" if kind == "measurements" else kind}: '
                       f'{reason}')
            return None
        index = [self._index[n] for n in names]
        if index == list(range(len(self._index))):
            index = slice(None)
        self._last_names[kind] = (names, index)
        return index, [float(v) for v in pos]

    def _on_target(self, msg: JointState) -> None:
        parsed = self._parse(msg, 'targets')
        if parsed is None:
            return
        idx, pos = parsed
        with self._lock:
            _put(self._targets, idx, pos)
            self._have_target = True
        self._counts['targets'] += 1
        if self._ctl.config.mode == 'feedforward':
            self._cycle()

    def _on_measurement(self, msg: JointState) -> None:
        parsed = self._parse(msg, 'measurements')
        if parsed is None:
            return
        idx, pos = parsed
        stamp = _stamp(msg.header.stamp)
        if stamp is None:
            stamp = self._now()
        with self._lock:
            _put(self._measured, idx, pos)
            _put(self._measured_stamp, idx, [stamp] * len(pos))
            if not self._measured_complete:
                self._measured_complete = math.isfinite(sum(self._measured))
        self._counts['measurements'] += 1
        self._cycle(measurement_stamp=stamp)

    def _on_timer(self) -> None:
        if time.monotonic() - self._last_cycle >= 0.9 * self._period:
            self._cycle(from_timer=True)

    # -- the control cycle -------------------------------------------------------------------
    def _cycle(self, measurement_stamp: Optional[float] = None, from_timer: bool = False) -> None:
        t = self._now()
        with self._lock:
            if not self._have_target:
                targets = None
            else:
                targets = list(self._targets)
            measured = None
            stamp = None
            if self._measured_complete:
                measured = list(self._measured)
                stamp = min(self._measured_stamp)
            try:
                r = self._ctl.step(t, targets, measured, stamp)
            except ValueError as exc:
                self._counts['core_errors'] += 1
                self.get_logger().error(f'control cycle refused: {exc}',
                                        throttle_duration_sec=WARN_PERIOD)
                return
        msg = self._cmd_msg   # reused: publish() has serialised it when it returns
        msg.data = array.array('d', r.pressure_values)
        self._pub_cmd.publish(msg)
        if not from_timer:
            self._fallback_timer.reset()   # the fallback waits a full period from here
        if measurement_stamp is not None:
            self._latency.append(self._now() - measurement_stamp)
        now = time.monotonic()
        self._last_cycle = now
        self._counts['cycles'] += 1
        self._counts['stale_cycles'] += int(r.stale)
        self._counts['saturated_cycles'] += r.any_saturated
        self._last_result = r
        if now - self._last_state >= self._state_period:
            self._last_state = now
            self._publish_state(r)

    def _publish_state(self, r) -> None:
        rows = self._state_rows
        for k, column in enumerate((r.target, r.measured, r.error, r.u, r.ar, r.ac,
                                    r.joint_saturated, r.target_clamped, r.active)):
            rows[:, k] = column
        msg = Float64MultiArray()
        msg.layout.dim = self._state_dim
        msg.data = array.array('d', rows.tobytes())
        self._pub_state.publish(msg)

    def _publish_diagnostics(self) -> None:
        r = self._last_result
        c = self._counts
        level, message = common.OK, 'running'
        if r is None or r.waiting:
            level, message = common.OK, 'waiting for a target (all valves at 0 MPa)'
        elif r.stale:
            level, message = common.WARN, (
                f'measurements stale (> {self._ctl.config.stale_timeout:g} s): '
                f'policy {self._ctl.config.stale_policy}')
        elif r.saturated.any():
            sat = [a for a, s in zip(self._model.actuators, r.saturated) if s]
            level, message = common.WARN, f'saturated at p_max: {", ".join(sat)}'
        lat = np.array(self._latency) if self._latency else None
        pairs = [('mode', self._ctl.config.mode)] + list(c.items())
        if lat is not None:
            pairs += [('latency_p50_ms', float(np.percentile(lat, 50) * 1e3)),
                      ('latency_max_ms', float(lat.max() * 1e3))]
        if r is not None and not r.waiting:
            pairs += [(f'saturated.{a}', bool(s))
                      for a, s in zip(self._model.actuators, r.saturated) if s]
        self._pub_diag.publish(common.diagnostic_array(
            self, [common.status(self, level, message, pairs)]))

    def publish_safe_output(self) -> None:
        """Publish the configured safe pressure on every actuator (called at shutdown)."""
        safe = self.get_parameter('safe_pressure').value
        self._pub_cmd.publish(common.multiarray([safe] * self._n_act, 'actuators'))
        self._pub_cmd.wait_for_all_acked(Duration(seconds=0.2))
        self.get_logger().info(f'shutdown: published {safe} MPa on every actuator')


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros ar_ac_controller``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters (docs/architecture.md) come from --params-file: joints, actuators, '
        'p_max, mode, rate_hz, stale_timeout, stale_policy, joint.<j>.{flexor, extensor, '
        'theta_min, theta_max, ac, delay, target}, gains.<j>.{p, i, d}.'),
        epilog=common.PARAMS_EPILOG)
    common.init_or_exit('ar_ac_controller', args)
    node = common.build_or_exit('ar_ac_controller', ArAcControllerNode)
    return common.spin_nodes([node], on_shutdown=node.publish_safe_output)


if __name__ == '__main__':
    sys.exit(main())
