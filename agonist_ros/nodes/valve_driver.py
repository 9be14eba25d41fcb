"""
valve_driver: pressure commands -> CAN frames to the regulators (lifecycle node).

A thin shell: :class:`~agonist_ros.devices.valve_driver_core.ValveDriverCore` decides what
goes to the valves when (safety gate, watchdog, one stop latch kept in a file, resend
schedule, what ``/pressure_states`` carries, diagnostics) and a
:class:`~agonist_ros.devices.can_bus.ValveOutput` carries it:
:class:`~agonist_ros.devices.can_bus.ValveBus` (the ``raw`` layout of ``docs/can_protocol.md``,
feedback decoded in python-can's Notifier thread) or, with ``layout.protocol: canopen``,
:class:`~agonist_ros.devices.canopen_valves.CanopenValveBus` (CiA 401 analogue-output modules
configured by SDO at configure, NMT started and fed by RPDO at activate, their heartbeats and
EMCY watched; the modules vent by themselves when this node's heartbeat stops). This node
declares the parameters, wires the subscription, timers and services to core calls, sends
what the core returns and publishes.

Lifecycle: ``on_configure`` builds the core and opens the bus (a configuration it cannot use
fails the transition, and with ``autostart`` ends the process with one line; a bus that
cannot be opened does not: the driver reports ERROR and reopens it with backoff; canopen
modules that refuse their configuration are a configuration error);
``/pressure_states``, ``~/applied_pressures`` and ``/diagnostics`` run from then on, also
while inactive. ``on_activate`` subscribes ``/pressure_commands``; ``on_deactivate``,
``on_shutdown`` and process exit send the safe pressure (vent). With ``autostart`` (default)
the node configures and activates itself.

Stale commands (``reject_stale_commands``): the command callback takes rmw's message info; a
command's age is this host's clock minus its DDS source timestamp (the same clock: with ROS
time active the age is unknown and not checked).

Latency: a valid command is sent on the bus at once, in its subscription callback; the
periodic work runs in that same callback right after the frames, once per period, and the
timer waits 1.5 periods after every command, so no wake-up at a random moment delays one.
"""

import math
import sys
import time
from typing import Optional, Tuple

from agonist_ros.core.params import ParamSpec
from agonist_ros.core.ratings import RATED_PRESSURE
from agonist_ros.devices import can_params
from agonist_ros.devices.can_bus import (
    DeviceConfigError, ValveBus, ValveBusError, ValveOutput)
from agonist_ros.devices.valve_driver_core import (
    default_latch_path, DriverConfig, ERROR, LatchFile, LIVE, ValveDriverCore, WARN)
from agonist_ros.nodes import common
from agonist_ros.nodes.canopen_params import canopen_layout, declare_protocol
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

#: The message info of a command whose executor passes none: no source timestamp, no age.
_NO_INFO = {'source_timestamp': 0, 'publication_sequence_number': 0}
_LEVEL = {'ok': common.OK, WARN: common.WARN, ERROR: common.ERROR}
#: Every parameter of the node (``--help``, README), in declaration order.
PARAMETERS = ('autostart', 'actuators', 'p_max', 'safe_pressure', 'command_timeout',
              'rate_hz', 'reject_stale_commands', 'feedback_timeout', 'feedback_tolerance',
              'stop_latch_file') + tuple(s.name for s in can_params.CAN_PARAMETERS) + (
    'layout.protocol (raw | canopen)', 'layout.* (raw)', 'canopen.* (canopen)')


class ValveDriverNode(Node):
    """The valve driver lifecycle node (see the module docstring)."""

    def __init__(self, message_info: bool = True, **kwargs):
        """
        Create (and with ``autostart`` configure and activate) the node.

        ``message_info``: the executor that will spin this node passes rmw message info to
        subscription callbacks (:data:`common.PASSES_MESSAGE_INFO`); without it, commands
        carry no source timestamp and ``reject_stale_commands`` cannot act. With
        ``autostart``, a configuration the node cannot use raises
        :class:`~agonist_ros.nodes.common.ConfigError` (parameter, value, rule).
        """
        super().__init__('valve_driver', **kwargs)
        common.harden(self)   # invalid lifecycle/parameter requests are refused
        self._message_info = bool(message_info)
        self._clock = self.get_clock()
        self._now = common.clock_seconds(self)   # node clock, s: the core's one clock
        self._params = self._declare_parameters()
        common.warn_shadowed_overrides(self, local=common.local_names(kwargs))
        self._latch = LatchFile(self._params['stop_latch_file']
                                or default_latch_path(self.get_fully_qualified_name()))
        self._core: Optional[ValveDriverCore] = None
        self._output: Optional[ValveOutput] = None
        self._check_age = False
        self._sub = self._timer = self._diag_timer = None
        self._pub_states = self._pub_applied = self._pub_diag = None
        self._timer_period = 0.0
        self._last_ok: Optional[bool] = None
        self._config_error: Optional[str] = None
        self._autostarting = False
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        if self._params['autostart']:
            self._autostarting = True
            result = self.trigger_configure()
            self._autostarting = False
            if self._config_error is None and result != TransitionCallbackReturn.SUCCESS:
                self._config_error = f'configure returned {result.name}'
            if self._config_error is not None:
                error = self._config_error
                self.destroy_node()
                raise common.ConfigError(error)
            if result == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # -- parameters --------------------------------------------------------------------------
    def _declare_parameters(self) -> dict:
        d = common.declare
        p = {'autostart': d(self, 'autostart', True, 'Configure and activate at start (so '
                            '`ros2 run` just works); a configuration error then ends the '
                            'process', read_only=True)}
        p.update(common.declare_table(self, (
            ParamSpec('actuators', None, 'Actuator names, the order of /pressure_commands '
                      '(sets the channel count)', array='string_array'),)
            + can_params.CAN_PARAMETERS
            + can_params.LAYOUT_PARAMETERS))
        p['p_max'] = d(self, 'p_max', RATED_PRESSURE, 'Largest pressure ever sent, MPa; '
                       "commands are clamped to [0, p_max]. At most the muscles' rating (this "
                       "range) and layout.full_scale_mpa (the encoder's range, checked at "
                       'configure)', 0.0, RATED_PRESSURE, read_only=True)
        p['safe_pressure'] = d(self, 'safe_pressure', 0.0, 'Pressure of the safe state '
                               '(watchdog, stop, deactivate, exit, a lost bus), MPa; 0 = vent. '
                               'Live: a latched state takes it at once', 0.0, p['p_max'])
        p['command_timeout'] = d(self, 'command_timeout', 0.1, 'No valid command for this '
                                 'long -> safe pressure, s. Live', 0.001, 10.0)
        p['rate_hz'] = d(self, 'rate_hz', 100.0, 'Resend / watchdog / /pressure_states '
                         'rate, Hz. Live: the schedule is re-planned from the change', 1.0,
                         1000.0)
        self._protocol = declare_protocol(self)
        p['reject_stale_commands'] = d(
            self, 'reject_stale_commands', True, 'Refuse a command published command_timeout '
            'or more before it reaches this node (its DDS source timestamp against the clock '
            'of this host), so a late-delivered command cannot end a watchdog vent; a '
            'publisher on another host needs its clock in sync with this one (chrony)',
            read_only=True)
        p['feedback_timeout'] = d(
            self, 'feedback_timeout', 0.2, 'Regulator feedback older than this is not a '
            'measurement: NaN on /pressure_states; while commanding WARN, and ERROR after 5 '
            'times this, s. Live', 0.001, 10.0)
        p['feedback_tolerance'] = d(
            self, 'feedback_tolerance', 0.01, 'Feedback above p_max + this is counted and '
            'reported (WARN), MPa. Live', 0.0, RATED_PRESSURE)
        p['stop_latch_file'] = d(
            self, 'stop_latch_file', '', 'File that keeps a ~/stop latch across a crash or a '
            'restart (exists while latched); empty = $ROS_HOME/agonist_ros/<node>.stop_latch '
            '(ROS_HOME defaults to ~/.ros)', read_only=True)
        return p

    def _live_changes(self, parameters) -> dict:
        return {p.name: p.value for p in parameters if p.name in LIVE}

    def _validate_parameters(self, parameters) -> SetParametersResult:
        """Check a set of live parameters against the core (names it does not own pass)."""
        changes = self._live_changes(parameters)
        if changes and self._core is not None:
            try:
                self._core.check(changes)
            except ValueError as exc:
                self.get_logger().warning(f'refused parameter set: {exc}')
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        """Apply an accepted set: to the core at once, and to the next configure."""
        changes = self._live_changes(parameters)
        if not changes:
            return
        self._params.update(changes)
        core, output = self._core, self._output
        if core is None:
            self.get_logger().info('set ' + ', '.join(f'{k} = {v}' for k, v in changes.items())
                                   + ' (takes effect at configure)')
            return
        core.reconfigure(self._now(), changes)
        if output is not None:
            output.feedback_limit = core.config.feedback_limit
        self._log_events()
        self._arm(reset=False)

    def _configuration(self) -> Tuple[DriverConfig, dict]:
        """Return the core's settings and the bus's arguments; ValueError names the problem."""
        p = self._params
        actuators = p['actuators']
        n = len(actuators) if actuators else None
        if self._protocol == 'canopen':
            layout = canopen_layout(self)
            gap = 1.5 / p['rate_hz']   # the longest gap between two sends while active
            if layout.consumer_timeout <= gap + layout.heartbeat_period:
                raise ValueError(
                    f"parameter 'canopen.consumer_timeout' = {layout.consumer_timeout} s must "
                    f'exceed 1.5 / rate_hz + canopen.heartbeat_period = '
                    f'{gap + layout.heartbeat_period:.3g} s (the heartbeat goes out with the '
                    'setpoints)')
            feedback = layout.feedback
        else:
            layout = can_params.layout_from_parameters(p, n)
            feedback = layout.feedback_base_id is not None
        bus = can_params.bus_arguments(p)
        config = DriverConfig(
            actuators=actuators, p_max=p['p_max'], safe_pressure=p['safe_pressure'],
            command_timeout=p['command_timeout'], rate_hz=p['rate_hz'],
            reject_stale_commands=p['reject_stale_commands'] and self._message_info,
            feedback=feedback, feedback_timeout=p['feedback_timeout'],
            feedback_tolerance=p['feedback_tolerance'], full_scale_mpa=layout.full_scale_mpa)
        return config, {'layout': layout, **bus}

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Build the core and the bus; FAILURE for a configuration it cannot use."""
        self._config_error = None
        try:
            config, bus = self._configuration()
        except ValueError as exc:
            self._config_error = str(exc)
            if not self._autostarting:   # with autostart the constructor says it, once
                self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        try:
            if self._protocol == 'canopen':
                # imported here: the raw layout does not load the canopen package
                from agonist_ros.devices.canopen_valves import CanopenValveBus
                output = CanopenValveBus(bus['layout'], len(config.actuators),
                                         bus['interface'], bus['channel'],
                                         bitrate=bus['bitrate'], bus_kwargs=bus['bus_kwargs'],
                                         clock=self._now, feedback_limit=config.feedback_limit)
            else:
                output = ValveBus(bus['layout'], len(config.actuators), bus['interface'],
                                  bus['channel'], bitrate=bus['bitrate'],
                                  bus_kwargs=bus['bus_kwargs'], clock=self._now,
                                  feedback_limit=config.feedback_limit)
            core = ValveDriverCore(config, self._latch)
        except ValueError as exc:   # a combination the checks above did not catch
            self._config_error = f'{type(exc).__name__}: {exc}'
            if not self._autostarting:
                self.get_logger().error(f'configure failed: {self._config_error}')
            return TransitionCallbackReturn.FAILURE
        try:
            output.open()
        except DeviceConfigError as exc:   # the devices refuse: a configuration error
            output.close()
            self._config_error = str(exc)
            if not self._autostarting:
                self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        except ValveBusError as exc:
            core.output_down(str(exc))   # reported, and reopened with backoff
        self._core, self._output = core, output
        self._check_age = config.reject_stale_commands
        if self._params['reject_stale_commands'] and not self._message_info:
            self.get_logger().info(
                'reject_stale_commands cannot act: this executor passes no message info '
                '(source timestamps) to callbacks; use the single or multi executor for a '
                'valve_driver whose commands come from another process')
        self._pub_states = self.create_publisher(Float64MultiArray, '/pressure_states',
                                                 common.SENSOR_QOS,
                                                 event_callbacks=common.publisher_events())
        self._pub_applied = self.create_publisher(Float64MultiArray, '~/applied_pressures',
                                                  common.SENSOR_QOS,
                                                  event_callbacks=common.publisher_events())
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10,
                                               event_callbacks=common.publisher_events())
        self._timer_period = core.period
        self._timer = self.create_timer(core.period, self._on_timer)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f'{len(config.actuators)} actuators on {output.describe()}, p_max {config.p_max} '
            f'MPa, watchdog {config.command_timeout} s, stop latch file {self._latch.path}'
            + ('' if self._check_age else ', stale commands NOT refused'))
        self._log_events()
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Subscribe to commands; send the gate's output (safe, or the latch) at once."""
        callback = self._on_command if self._message_info else self._on_command_only
        self._sub = self.create_subscription(Float64MultiArray, '/pressure_commands',
                                             callback, common.COMMAND_QOS,
                                             event_callbacks=common.subscription_events())
        now = self._now()
        if self._protocol == 'canopen':
            self._output.activate()   # NMT start, this PC's first heartbeat
        self._send(now, self._core.activate(now))
        self._arm(reset=True)
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop taking commands and vent (the reports keep coming)."""
        self._drop_subscription()
        self.vent('deactivated')
        if self._protocol == 'canopen' and self._output is not None:
            self._output.deactivate()   # vent again, then NMT pre-operational
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Stop the reports and close the bus."""
        self._stop_reports()
        self.release_bus('cleanup')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Vent and close the bus."""
        self.vent_and_close()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: State) -> TransitionCallbackReturn:
        """Vent and close; back to unconfigured."""
        self.vent_and_close()
        return TransitionCallbackReturn.SUCCESS

    def _drop_subscription(self) -> None:
        if self._sub is not None:
            self.destroy_subscription(self._sub)
            self._sub = None

    def vent(self, reason: str) -> bool:
        """Send the safe pressure on every channel now (best effort); True if it went out."""
        core, output = self._core, self._output
        if core is None or output is None:
            return False
        values = core.deactivate(self._now()) if core.active else core.vent()
        ok = self._send(self._now(), values)
        self.get_logger().info(f'{reason}: {"sent" if ok else "could NOT send"} '
                               f'{core.config.safe_pressure} MPa to all {len(values)} valves')
        return ok

    def release_bus(self, reason: str) -> None:
        """Vent and close the bus; needs no ROS context (process exit; idempotent)."""
        self.vent(reason)
        output, self._output, self._core = self._output, None, None
        if output is not None:
            output.close()

    def _stop_reports(self) -> None:
        for timer in (self._timer, self._diag_timer):
            if timer is not None:
                self.destroy_timer(timer)
        for pub in (self._pub_states, self._pub_applied, self._pub_diag):
            if pub is not None:
                self.destroy_publisher(pub)
        self._timer = self._diag_timer = None
        self._pub_states = self._pub_applied = self._pub_diag = None

    def vent_and_close(self) -> None:
        """Stop taking commands and the reports, vent and close the bus (shutdown; idempotent)."""
        self._drop_subscription()
        self._stop_reports()
        self.release_bus('shutdown')

    # -- commands, timer ---------------------------------------------------------------------
    def _on_command_only(self, msg: Float64MultiArray) -> None:
        self._on_command(msg, _NO_INFO)

    def _on_command(self, msg: Float64MultiArray, info: dict) -> None:
        core = self._core
        if core is None:
            return
        age = None
        if self._clock.ros_time_is_active:
            now = self._clock.now().nanoseconds * 1e-9
        else:
            now = time.time()   # the clock of the DDS source timestamp
            stamp = info['source_timestamp']   # ns; 0 = unknown
            if self._check_age and stamp > 0:
                age = now - stamp * 1e-9
        dims = msg.layout.dim
        values = core.on_command(now, msg.data, age, dims[0].label if dims else '')
        if values:
            self._send(now, values)   # at once
        elif core.events:
            self._log_events()
        if core.tick_due(now):
            self._tick(now, from_timer=False)   # after the frames: furthest from the next
        self._arm(reset=True)   # the timer fires only if no command comes for 1.5 periods

    def _on_timer(self) -> None:
        if self._core is not None:
            self._tick(self._now(), from_timer=True)
            self._arm(reset=False)

    def _arm(self, reset: bool) -> None:
        timer, core = self._timer, self._core
        if timer is None or core is None:
            return
        period = core.timer_period
        if period != self._timer_period:
            timer.timer_period_ns = int(period * 1e9)
            self._timer_period = period
            reset = True
        if reset:
            timer.reset()

    def _tick(self, now: float, from_timer: bool) -> None:
        core, output = self._core, self._output
        if core is None or output is None or self._pub_states is None:
            return
        values = core.on_tick(now, from_timer)
        if output.maybe_reconnect(now):   # starts an attempt in its thread when one is due
            self.get_logger().info(f'CAN bus reopened on {output.describe()}')
        if values:
            self._send(now, values)
        states = core.report(now, output.status(), output.latest_feedback())
        self._pub_states.publish(common.multiarray(states, 'actuators'))
        applied = core.applied
        self._pub_applied.publish(common.multiarray(
            applied if applied is not None else [math.nan] * len(states), 'actuators'))
        if core.events:
            self._log_events()
        if core.urgent:
            core.urgent = False
            self._publish_diagnostics()   # a new feedback level or foreign sender: at once

    def _send(self, now: float, values) -> bool:
        core, output = self._core, self._output
        if core is None or output is None:
            return False
        ok = output.send(values)
        core.sent(now, values, ok, '' if ok else output.status().last_error)
        if core.events:
            self._log_events()
        if ok is not self._last_ok:
            self._last_ok = ok
            self._publish_diagnostics()   # a change of the bus's state is reported at once
        return ok

    def _log_events(self) -> None:
        core = self._core
        if core is None:
            return
        logger = self.get_logger()
        for level, text in core.events:   # one call site per level (rclpy requires it)
            if level == ERROR:
                logger.error(text)
            elif level == WARN:
                logger.warning(text)
            else:
                logger.info(text)
        core.events.clear()

    # -- services ----------------------------------------------------------------------------
    def _on_stop(self, request: Trigger.Request, response: Trigger.Response):
        reason = 'stop requested on ~/stop'
        core, output = self._core, self._output
        if core is None:
            problem = self._latch.save(reason)
            response.success = problem is None
            response.message = (
                f'NOT latched: {problem}' if problem else
                f'latched in {self._latch.path} (not configured: the valves are not driven; '
                'they stay at the safe pressure when configured, until ~/reset)')
        else:
            now = self._now()
            ok = self._send(now, core.stop(now, reason))   # the vent first, then the file
            values, problem = core.safe_values, core.keep_latch()
            safe = core.config.safe_pressure
            response.success = ok
            response.message = (
                f'stopped: all {len(values)} valves at {safe} MPa, latched until ~/reset'
                if ok else 'latched, but the CAN bus is down: the vent frames did not go out '
                f'({output.status().last_error})')
            if problem:
                response.message += f'; the latch is NOT kept across a restart: {problem}'
            else:
                response.message += f' (kept in {self._latch.path})'
        self.get_logger().warning(response.message)
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        core = self._core
        if core is None:
            previous, problem = 'unconfigured', self._latch.clear() or ''
        else:
            now = self._now()
            previous, problem = core.reset(now)
            if core.active:
                self._send(now, core.output(now))
        response.success = not problem
        response.message = (f'released (was {previous}); valves stay at the safe pressure '
                            'until the next valid command')
        if problem:
            response.message += f'; but the latch file stays, so it latches again at the next ' \
                f'start: {problem}'
        self.get_logger().info(response.message)
        return response

    # -- diagnostics -------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        pub, core, output = self._pub_diag, self._core, self._output
        if pub is None or core is None or output is None:
            return
        now = self._now()
        level, message, pairs = core.diagnostics(now, output.status(), output.latest_feedback())
        pairs += [('interface', output.interface), ('channel', output.channel),
                  ('protocol', self._protocol)]
        if self._protocol == 'canopen':
            pairs += list(output.counters().items())
            for node_id, m in output.modules().items():
                pairs += [(f'module.{node_id}.{key}', m[key]) for key in (
                    'nmt', 'heartbeat_age_s', 'lost', 'emcy_count', 'last_emcy')]
                if m['emcy_active'] and level == 'ok':
                    level, message = WARN, f'module {node_id} EMCY: {m["last_emcy"]}'
        pub.publish(common.diagnostic_array(self, [common.status(
            self, _LEVEL[level], message, pairs, hardware_id=output.hardware_id)]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros valve_driver``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: ' + ', '.join(PARAMETERS) + '. Topics: /pressure_commands -> CAN; '
        '/pressure_states (measured, NaN without fresh feedback), '
        '~/applied_pressures (the setpoints sent), /diagnostics. Services: ~/stop, ~/reset '
        '(std_srvs/Trigger). A ~/stop latch is kept in stop_latch_file across a crash or a '
        'restart until ~/reset. A configuration error ends the node with one line (exit '
        'status 2); a CAN interface that cannot be opened does not: the driver reports ERROR '
        'and reopens it with backoff.'),
        epilog=common.params_epilog('valve_driver', 'command_timeout:=0.2'))
    common.init_or_exit('valve_driver', args)
    node = common.build_or_exit('valve_driver', lambda: ValveDriverNode(
        message_info=common.PASSES_MESSAGE_INFO[common.executor_name_from_env()]))
    try:
        return common.spin_nodes([node], on_shutdown=node.vent_and_close)
    finally:
        node.release_bus('exit')   # also when the context is gone: the bus needs no ROS


if __name__ == '__main__':
    sys.exit(main())
