"""
valve_driver: pressure commands -> CAN frames to the regulators (lifecycle node).

A thin shell over :mod:`agonist_ros.devices`: every command passes
:class:`~agonist_ros.devices.valve_safety.SafetyGate` (refuse malformed or stale, clamp to
``[0, p_max]``, watchdog, stop latch) and goes out through
:class:`~agonist_ros.devices.can_valves.ValveBus` (the ``raw`` layout of
``docs/can_protocol.md``, feedback decoded in python-can's Notifier thread).

Lifecycle: ``on_configure`` opens the bus (FAILURE with the reason if it cannot);
``on_activate`` subscribes ``/pressure_commands`` and starts the resend timer;
``on_deactivate``, ``on_shutdown`` and process exit send the safe pressure (vent).
With ``autostart`` (default) the node configures and activates itself.

Stale commands (``reject_stale_commands``): the command callback takes rmw's message info, and
a command whose source timestamp is ``command_timeout`` or more old, or that was published
before a watchdog vent became due, is refused, so a command delivered late (after its
publisher died, or while this process stalled) cannot end a vent.

Latency: a valid command is sent on the bus at once, in its subscription callback. The
periodic work at ``rate_hz`` (watchdog, ``/pressure_states``, bus reconnect with backoff) runs
in that same callback right after the frames went out, once per period on a fixed schedule.
The timer restarts from every command's frame set with 1.5 periods to go: while commands come
at least every period (with up to half a period of jitter) it never fires, so no wake-up at a
random moment, or just before the next command, can delay that command. When commands are
slower or stop, it fires 1.5 periods after the last frame set and then every period: it
resends the gate's current output (regulators that expect cyclic setpoints stay fed; a frame
set goes out at least every 1.5 periods), runs the watchdog (a watchdog or stop change is
sent at once) and publishes ``/pressure_states``.
"""

import math
import sys
import threading
import time
from typing import Dict, Optional, Sequence

from agonist_ros.devices.can_valves import (
    BusHealth, DEFAULT_FULL_SCALE_MPA, RawLayout, ValveBus, ValveBusError)
from agonist_ros.devices.valve_safety import GateState, SafetyGate
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.exceptions import ParameterUninitializedException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

#: python-can's default multicast group (IPv4) for ``udp_multicast`` when no channel is given.
UDP_MULTICAST_GROUP = '239.74.163.2'
#: Channel used when ``can.channel`` is empty, per interface.
DEFAULT_CHANNELS = {'virtual': 'agonist', 'socketcan': 'can0',
                    'udp_multicast': UDP_MULTICAST_GROUP}
#: ``layout.<key>`` parameters -> :meth:`RawLayout.from_dict` keys (docs/can_protocol.md).
LAYOUT_DEFAULTS = {
    'command_base_id': 0x200,
    'feedback_base_id': 0x280,
    'channels_per_frame': 4,
    'full_scale_mpa': DEFAULT_FULL_SCALE_MPA,
    'byte_order': 'little',
    'is_extended_id': False,
}
WARN_PERIOD = 2.0   # s between repeated warnings of one kind
#: The message info of a command whose executor passes none: no source timestamp, no age.
_NO_INFO = {'source_timestamp': 0, 'publication_sequence_number': 0}


class ValveDriverNode(Node):
    """The valve driver lifecycle node (see the module docstring)."""

    def __init__(self, message_info: bool = True, **kwargs):
        """
        Create (and with ``autostart`` configure and activate) the node.

        ``message_info``: the executor that will spin this node passes rmw message info to
        subscription callbacks (:data:`common.PASSES_MESSAGE_INFO`); without it, commands
        carry no source timestamp and ``reject_stale_commands`` cannot act.
        """
        super().__init__('valve_driver', **kwargs)
        common.harden(self)   # invalid lifecycle/parameter requests are refused
        self._message_info = bool(message_info)
        self._now = common.clock_seconds(self)   # node clock, s
        self._lock = threading.Lock()
        self._declare_parameters()
        self._gate: Optional[SafetyGate] = None
        self._valves: Optional[ValveBus] = None
        self._latched: Optional[str] = None   # a ~/stop survives cleanup/configure
        self._active = False
        self._sub = None
        self._pub_states = None
        self._timer = None
        self._diag_timer = None
        self._pub_diag = None
        self._applied: Optional[Sequence[float]] = None   # MPa per actuator, as sent
        self._last_state: Optional[GateState] = None
        self._period = 0.01              # s, 1 / rate_hz (set at activation)
        self._slack = False              # the timer runs with 1.5 periods (commands feed)
        self._last_sent = -math.inf      # node time of the last frame set _send put out
        self._next_periodic = -math.inf  # node time the next periodic work is due
        self._last_health: Optional[BusHealth] = None
        self._last_bus_error = ''
        self._counts: Dict[str, int] = dict.fromkeys(
            ('commands', 'stale_commands', 'cycles_sent', 'cycles_not_sent', 'vents'), 0)
        self._check_age = True           # reject_stale_commands (read at configure)
        self._max_age_seen = 0.0         # s, oldest command seen (diagnostics)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/reset', self._on_reset)
        if self.get_parameter('autostart').value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # -- parameters --------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        d = common.declare
        d(self, 'autostart', True, 'Configure and activate at start (so `ros2 run` just works)',
          read_only=True)
        d(self, 'can.interface', 'virtual', 'python-can interface: socketcan (lab PC), virtual '
          '(one process), udp_multicast (across processes, never leaves this host)',
          read_only=True)
        d(self, 'can.channel', '', 'python-can channel (can0, a virtual bus name, a multicast '
          'group); empty = the interface default ' + str(DEFAULT_CHANNELS), read_only=True)
        d(self, 'can.bitrate', 1000000, 'CAN bit rate, bit/s (0 = leave the interface as '
          'configured)', 0, 8000000, read_only=True)
        d(self, 'can.port', 43113, 'UDP port of the udp_multicast interface', 1, 65535,
          read_only=True)
        for key, default in LAYOUT_DEFAULTS.items():
            lo, hi = {'command_base_id': (0, 0x1FFFFFFF), 'feedback_base_id': (-1, 0x1FFFFFFF),
                      'channels_per_frame': (1, 4), 'full_scale_mpa': (1e-6, 10.0)}.get(
                          key, (None, None))
            d(self, f'layout.{key}', default, f'Raw CAN layout: {key} (docs/can_protocol.md'
              + ('; -1 = regulators send no feedback' if key == 'feedback_base_id' else '')
              + ')', lo, hi, read_only=True)
        self.declare_parameter('layout.channel_map', Parameter.Type.INTEGER_ARRAY,
                               common.describe('Raw CAN layout: wire slot of every actuator '
                                               '(unset = identity)', read_only=True))
        self.declare_parameter('actuators', Parameter.Type.STRING_ARRAY, common.describe(
            'Actuator names, the order of /pressure_commands (sets the channel count)',
            read_only=True))
        p_max = d(self, 'p_max', DEFAULT_FULL_SCALE_MPA, 'Largest pressure ever sent, MPa '
                  '(muscles rated 0.2 MPa); commands are clamped to [0, p_max]', 0.0,
                  DEFAULT_FULL_SCALE_MPA, read_only=True)
        d(self, 'safe_pressure', 0.0, 'Pressure of the safe state (watchdog, stop, deactivate, '
          'exit), MPa; 0 = vent', 0.0, p_max, read_only=True)
        d(self, 'command_timeout', 0.1, 'No valid command for this long -> safe pressure, s',
          0.001, 10.0, read_only=True)
        d(self, 'rate_hz', 100.0, 'Resend / watchdog / /pressure_states rate, Hz', 1.0,
          1000.0, read_only=True)
        d(self, 'reject_stale_commands', True, 'Refuse a command published command_timeout or '
          'more before it reaches this node (its DDS source timestamp against the clock of '
          'this host), so a late-delivered command cannot end a watchdog vent; a publisher on '
          'another host needs its clock in sync with this one (chrony)', read_only=True)

    def _bus_from_parameters(self, n: int) -> ValveBus:
        p = {name: self.get_parameter(name).value for name in (
            'can.interface', 'can.channel', 'can.bitrate', 'can.port')}
        interface = p['can.interface']
        channel = p['can.channel'] or DEFAULT_CHANNELS.get(interface, '')
        kwargs = {}
        if interface == 'udp_multicast':
            # hop_limit 0 (IPv4 TTL 0): frames are looped back to this host, never routed.
            kwargs = {'port': p['can.port'], 'hop_limit': 0}
        layout = {key: self.get_parameter(f'layout.{key}').value for key in LAYOUT_DEFAULTS}
        try:
            layout['channel_map'] = list(self.get_parameter('layout.channel_map').value)
        except ParameterUninitializedException:
            layout['channel_map'] = []   # identity
        return ValveBus(RawLayout.from_dict(layout), n, interface, channel,
                        bitrate=p['can.bitrate'] or None, bus_kwargs=kwargs,
                        clock=self._now)

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Build the gate, open the bus; FAILURE (with the reason logged) on any error."""
        actuators = list(self.get_parameter('actuators').value or [])
        try:
            if not actuators:
                raise ValueError('parameter "actuators" is not set: start with --ros-args '
                                 '--params-file <share>/agonist_ros/config/<config>.yaml')
            valves = self._bus_from_parameters(len(actuators))
            gate = SafetyGate(len(actuators), self.get_parameter('p_max').value,
                              self.get_parameter('safe_pressure').value,
                              self.get_parameter('command_timeout').value,
                              full_scale=valves.layout.full_scale_mpa)
            valves.open()
        except (ValueError, ValveBusError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        if self._latched is not None:
            gate.stop(self._latched)
        with self._lock:
            self._gate, self._valves = gate, valves
            self._applied = None
        self._actuators = actuators
        self._check_age = bool(self.get_parameter('reject_stale_commands').value)
        if self._check_age and not self._message_info:
            self._check_age = False
            self.get_logger().info(
                'reject_stale_commands cannot act: this executor passes no message info '
                '(source timestamps) to callbacks; use the single or multi executor for a '
                'valve_driver whose commands come from another process')
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10,
                                               event_callbacks=common.publisher_events())
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f'{len(actuators)} actuators on {valves.interface} {valves.channel!r} '
            f'({valves.codec.n_frames} frames from 0x{valves.layout.command_base_id:X}), '
            f'p_max {gate.p_max} MPa, watchdog {gate.command_timeout} s'
            + ('' if self._check_age else ', stale commands NOT refused'))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Subscribe to commands and start the resend/watchdog timer."""
        self._pub_states = self.create_publisher(Float64MultiArray, '/pressure_states',
                                                 common.SENSOR_QOS,
                                                 event_callbacks=common.publisher_events())
        self._active = True
        callback = self._on_command if self._message_info else self._on_command_only
        self._sub = self.create_subscription(Float64MultiArray, '/pressure_commands',
                                             callback, common.COMMAND_QOS,
                                             event_callbacks=common.subscription_events())
        self._period = 1.0 / self.get_parameter('rate_hz').value
        self._timer = self.create_timer(self._period, self._on_tick)
        self._slack = False
        self._send()   # the safe output (or the latch) at once
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop taking commands and vent."""
        self._stop_io()
        self.vent('deactivated')
        gate = self._gate
        if gate is not None and gate.state is not GateState.STOPPED:
            gate.reset()   # a reactivation starts from the safe state, not the old command
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Close the bus."""
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Vent and close the bus."""
        self.vent_and_close()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: State) -> TransitionCallbackReturn:
        """Vent and close; back to unconfigured."""
        self.vent_and_close()
        return TransitionCallbackReturn.SUCCESS

    def _stop_io(self) -> None:
        self._active = False
        for entity, destroy in ((self._timer, self.destroy_timer),
                                (self._sub, self.destroy_subscription),
                                (self._pub_states, self.destroy_publisher)):
            if entity is not None:
                destroy(entity)
        self._timer = self._sub = self._pub_states = None

    def _close(self, reason: str = 'cleanup') -> None:
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        self._pub_diag = None
        self.release_bus(reason)

    @property
    def valve_bus(self) -> Optional[ValveBus]:
        """Return the ValveBus while configured (None otherwise); for tests and tools."""
        return self._valves

    def vent(self, reason: str) -> bool:
        """Send the safe pressure on every channel now (best effort); True if it went out."""
        with self._lock:
            valves, gate = self._valves, self._gate
        if valves is None or gate is None:
            return False
        safe = np.full(gate.n_channels, gate.safe_pressure)
        ok = valves.send(safe)
        with self._lock:
            self._counts['vents'] += 1
            self._applied = safe
        self.get_logger().info(f'{reason}: {"sent" if ok else "could NOT send"} '
                               f'{gate.safe_pressure} MPa to all {gate.n_channels} valves')
        return ok

    def release_bus(self, reason: str) -> None:
        """Vent and close the bus; needs no ROS context (process exit; idempotent)."""
        self.vent(reason)
        with self._lock:
            valves, self._valves, self._gate = self._valves, None, None
        if valves is not None:
            valves.close()

    def vent_and_close(self) -> None:
        """Stop the timers and subscription, vent and close the bus (shutdown; idempotent)."""
        self._stop_io()
        self._close('shutdown')

    # -- commands, timer ---------------------------------------------------------------------
    def _on_command_only(self, msg: Float64MultiArray) -> None:
        self._on_command(msg, _NO_INFO)

    def _on_command(self, msg: Float64MultiArray, info: dict) -> None:
        gate = self._gate
        if gate is None or not self._active:
            return
        self._counts['commands'] += 1
        now = self._now()
        age = None
        stamp = info['source_timestamp']   # ns, the publisher's system clock; 0 = unknown
        if self._check_age and stamp > 0:
            age = (time.time_ns() - stamp) * 1e-9
            if age > self._max_age_seen:
                self._max_age_seen = age
        before = gate.state
        verdict = gate.submit(now, msg.data, age)
        if not verdict.accepted:
            if verdict.stale:
                self._counts['stale_commands'] += 1
            self.get_logger().warning(
                f'refused /pressure_commands: {verdict.reason} (previous output kept; '
                f'{gate.counters.refused} refused so far)', throttle_duration_sec=WARN_PERIOD)
            return
        if before is GateState.WATCHDOG:
            published = 'at an unknown time' if age is None else f'{age * 1e3:.1f} ms ago'
            self.get_logger().info(f'commands resumed after the watchdog (published '
                                   f'{published}, publication '
                                   f'#{info["publication_sequence_number"]})')
        if verdict.clamped:
            self.get_logger().warning(f'/pressure_commands {verdict.reason}',
                                      throttle_duration_sec=WARN_PERIOD)
        self._send(now)   # at once (same time as the submit)
        if now >= self._next_periodic - 0.25 * self._period:
            self._periodic(now)   # after the frames, the furthest from the next command
        timer = self._timer
        if timer is not None:
            if not self._slack:
                timer.timer_period_ns = int(1.5e9 * self._period)
                self._slack = True
            timer.reset()   # fires only if no command comes for 1.5 periods

    def _on_tick(self) -> None:
        if self._slack:   # the first tick after commands stopped: every period from here
            self._timer.timer_period_ns = int(1e9 * self._period)
            self._timer.reset()
            self._slack = False
        self._periodic(self._now())

    def _periodic(self, now: float) -> None:
        """Run the work due once per period: reconnect, resend or watchdog, states."""
        valves = self._valves
        if valves is None:
            return
        due = self._next_periodic + self._period
        self._next_periodic = due if due > now else now + self._period
        if valves.health is BusHealth.ERROR and valves.maybe_reconnect(now):
            self.get_logger().info(f'CAN bus back after: {self._last_bus_error}')
        gate = self._gate
        if gate is not None and now - self._last_sent < 0.5 * self._period:
            # A command went out just now: only the watchdog's view, sent if it changed.
            state = gate.output_values(now)[1]
            if state is not self._last_state:
                state = self._send(now)
        else:
            state = self._send(now)
        if state is not self._last_state:
            if state is GateState.WATCHDOG:
                self.get_logger().warning(f'{self._gate.reason}: valves at the safe pressure')
            self._last_state = state
        self._publish_states()

    def _send(self, now: Optional[float] = None) -> Optional[GateState]:
        with self._lock:
            gate, valves = self._gate, self._valves
        if gate is None or valves is None:
            return None
        now = self._now() if now is None else now
        out, state = gate.output_values(now)
        ok = valves.send(out)
        if ok:
            self._last_sent = now
        with self._lock:
            self._applied = out
            self._counts['cycles_sent' if ok else 'cycles_not_sent'] += 1
        health = valves.health
        if health is not self._last_health:
            self._last_health = health
            if health is BusHealth.ERROR:
                self._last_bus_error = valves.status().last_error
                self.get_logger().error(f'CAN bus error: {self._last_bus_error}; retrying '
                                        'with backoff')
            self._publish_diagnostics()   # report a change of bus health at once
        return state

    def _publish_states(self) -> None:
        pub, valves, applied = self._pub_states, self._valves, self._applied
        if pub is None or valves is None or applied is None:
            return
        values = applied
        fb = valves.latest_feedback()
        if fb is not None:
            # Per channel: the regulator's report while fresh (within command_timeout), else
            # the applied setpoint.
            fresh = (self._now() - fb.stamps) <= self._gate.command_timeout
            values = np.where(fresh, fb.pressures, applied)
        pub.publish(common.multiarray(values, 'actuators'))

    # -- services ----------------------------------------------------------------------------
    def _on_stop(self, request: Trigger.Request, response: Trigger.Response):
        reason = 'stop requested on ~/stop'
        self._latched = reason
        gate = self._gate
        if gate is None:
            response.success = True
            response.message = ('latched (not configured: the valves are not driven; they '
                                'stay at the safe pressure when configured)')
            return response
        gate.stop(reason)
        self._send()
        ok = self._valves is not None and self._valves.health is BusHealth.OK
        response.success = ok
        response.message = (f'stopped: all {gate.n_channels} valves at {gate.safe_pressure} '
                            'MPa, latched until ~/reset' if ok else
                            'latched, but the CAN bus is in ERROR: the vent frames did not go '
                            f'out ({self._last_bus_error})')
        self.get_logger().warning(response.message)
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        self._latched = None
        gate = self._gate
        previous = gate.state.value if gate is not None else 'unconfigured'
        if gate is not None:
            gate.reset()
            self._send()
        response.success = True
        response.message = (f'released (was {previous}); valves stay at the safe pressure '
                            'until the next valid command')
        self.get_logger().info(response.message)
        return response

    # -- diagnostics -------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        pub, gate, valves = self._pub_diag, self._gate, self._valves
        if pub is None or gate is None or valves is None:
            return
        bus = valves.status()
        c = gate.counters
        level, message = common.OK, f'{gate.state.value}: {gate.reason}'
        if bus.health is not BusHealth.OK:
            level = common.ERROR
            message = f'CAN bus {bus.health.value}: {bus.last_error or self._last_bus_error}'
        elif gate.state in (GateState.WATCHDOG, GateState.STOPPED):
            level = common.WARN
        elif not self._active:
            message = 'inactive: valves at the safe pressure'
        fb = valves.latest_feedback()
        pairs = [('gate_state', gate.state.value), ('active', self._active),
                 ('bus_health', bus.health.value), ('bus_last_error', self._last_bus_error),
                 ('interface', valves.interface), ('channel', valves.channel),
                 ('watchdog_trips', c.watchdog_trips), ('stops', c.stops),
                 ('commands_accepted', c.accepted), ('commands_refused', c.refused),
                 ('commands_clamped', c.clamped_commands), ('channels_clamped',
                                                            c.clamped_channels),
                 ('frames_sent', bus.frames_sent), ('send_failures', bus.send_failures),
                 ('reconnects', bus.reconnects), ('reconnect_attempts', bus.reconnect_attempts),
                 ('feedback_frames', bus.feedback_frames),
                 ('malformed_frames', bus.malformed_frames),
                 ('foreign_frames', bus.foreign_frames),
                 ('receive_filter', bus.receive_filter),
                 ('feedback_age_s', self._now() - fb.latest_stamp if fb else math.nan),
                 ('stale_check', self._check_age),
                 ('oldest_command_age_s', self._max_age_seen)]
        pairs += list(self._counts.items())
        pub.publish(common.diagnostic_array(self, [common.status(
            self, level, message, pairs, hardware_id=f'{valves.interface}:{valves.channel}')]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros valve_driver``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: can.interface, can.channel, can.bitrate, can.port, layout.*, actuators, '
        'p_max, safe_pressure, command_timeout, reject_stale_commands, rate_hz, autostart. '
        'Topics: '
        '/pressure_commands -> CAN; /pressure_states, /diagnostics. Services: ~/stop, '
        '~/reset (std_srvs/Trigger).'), epilog=common.PARAMS_EPILOG)
    common.init_or_exit('valve_driver', args)
    node = common.build_or_exit('valve_driver', lambda: ValveDriverNode(
        message_info=common.PASSES_MESSAGE_INFO[common.executor_name_from_env()]))
    try:
        return common.spin_nodes([node], on_shutdown=node.vent_and_close)
    finally:
        node.release_bus('exit')   # also when the context is gone: the bus needs no ROS


if __name__ == '__main__':
    sys.exit(main())
