"""
sensor_bridge: device samples -> calibrated joint angles on ``/joint_states`` (lifecycle).

A thin shell over a :class:`~agonist_ros.devices.sensor_backend.SensorBackend` chosen by the
``backend`` parameter from :data:`BACKENDS` (``glove_stream``: the UDP stream of
``docs/sensor_stream.md``; a tracker backend adds one entry) and over
:class:`~agonist_ros.core.bridge_policy.BridgePolicy`, which holds the rules: the channel
map, the jump guard and the counts per sample, the stream's state (waiting, flowing, stale,
silent), what is logged and when the stale check runs. The backend decodes and drops
malformed and out-of-order packets, and packets of other senders, in its own thread. This
node declares the parameters, wires the backend, the timers and the publishers to the
policy, and publishes.

Stamps: ``header.stamp`` is the node-clock time at which the receive thread read the
datagram (right after ``recvfrom``). The device timestamp in each packet is on the glove
PC's own, unsynchronised clock, so it is not copied into the stamp; it only orders packets
(with the sequence number) and is reported in diagnostics as the offset
``receive - device`` (its spread is the transport jitter, its drift the clock drift).

Latency: each accepted sample is published straight from the receive thread (rclpy
publishers are thread-safe), so no executor wake-up lies between the packet and
``/joint_states``; ``publish_from: executor`` hands samples to the executor through a guard
condition instead. Measured (bench/bridge_publish.py, UDP send -> subscriber in another
process): receive_thread is at the floor of a bare UDP->rclpy relay, the hand-off adds about
0.15-0.25 ms at the median and has longer tails (docs/benchmarks.md). The receive thread
reuses one JointState message and allocates only the angle list per sample.

The executor thread shares the GIL with the receive thread, so the stale timer wakes only
when the policy asks (:meth:`BridgePolicy.next_wake`). The publishers go without rclpy's
default QoS-event handlers (fewer waitables per wake).

Configuration errors (an unknown backend, a bad ``joints`` list, a channel map that breaks a
rule) end the process with one line naming the parameter, the value and the rule (exit status
2, :func:`common.build_or_exit`); so does a device that cannot be opened at start (a glove
port in use): the lifecycle layer would swallow the configure failure and leave the node
unconfigured, so with ``autostart`` it is raised as a :class:`common.ConfigError`. (The bridge
drives nothing: without it the controller's measurements go stale and its ``stale_policy``
runs.) Through ``<node>/change_state`` a configure failure is logged and answered FAILURE.
"""

from collections import deque
from dataclasses import dataclass
import math
import sys
from typing import Any, Callable, Dict, List, Optional, Tuple

from agonist_ros.core.bridge_policy import BridgePolicy, Refusal
from agonist_ros.core.node_policy import check_names
from agonist_ros.devices.channel_map import ChannelMap
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.jump_guard import JumpGuard
from agonist_ros.devices.sensor_backend import SensorBackend
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

PUBLISH_FROM = ('receive_thread', 'executor')
#: diagnostics level (core int) -> DiagnosticStatus level
_LEVELS = {0: common.OK, 1: common.WARN, 2: common.ERROR}


@dataclass
class Backend:
    """A started-on-demand device: the backend and how its samples become joint angles."""

    device: SensorBackend
    #: sample -> joint angles (rad, ``joints`` order; a list of floats or an array); may raise
    #: ValueError (e.g. MappingError)
    to_angles: Callable[[Any], Any]
    #: what to show in diagnostics (``host:port``, serial number, ...)
    hardware_id: str
    close: Callable[[], None]
    #: the backend's own key/values for the report (sensors, status bits, ...), if any
    diagnostics: Callable[[], List[Tuple[str, Any]]] = list


def _declare_glove_stream(node: Node) -> None:
    common.declare(node, 'glove.host', '127.0.0.1', 'Address to receive the glove stream on',
                   read_only=True)
    common.declare(node, 'glove.port', 50000, 'UDP port of the glove stream (0 = any free '
                   'port)', 0, 65535, read_only=True)


def _create_glove_stream(node: Node, channel_map: ChannelMap,
                         clock: Callable[[], float]) -> Backend:
    host = node.get_parameter('glove.host').value
    port = node.get_parameter('glove.port').value
    # The stream keeps to its first sender until that one is stale for stale_timeout; a
    # packet with fewer channels than the map reads is refused as count_mismatch.
    try:
        receiver = GloveReceiver(host, port, clock=clock,
                                 min_channels=channel_map.required_channels,
                                 source_timeout=node.get_parameter('stale_timeout').value)
    except OSError as exc:
        raise OSError(exc.errno, f'{exc.strerror} (parameters glove.host = {host!r}, '
                      f'glove.port = {port})') from exc
    host, port = receiver.address
    return Backend(device=receiver, to_angles=channel_map.apply_list, hardware_id=f'{host}:{port}',
                   close=receiver.close)


#: backend name -> (declare its parameters at construction, create it at configure)
BACKENDS: Dict[str, tuple] = {
    'glove_stream': (_declare_glove_stream, _create_glove_stream),
}


class SensorBridgeNode(Node):
    """The sensor bridge lifecycle node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('sensor_bridge', **kwargs)
        common.harden(self)   # invalid lifecycle/parameter requests are refused
        self._now = common.clock_seconds(self)   # node clock, s
        self._joints, self._channel_map = self._declare_parameters()
        max_step = self.get_parameter('jump_guard.max_step').value
        self._policy = BridgePolicy(
            self._joints, self._channel_map.apply_list,
            JumpGuard(max_step) if max_step > 0 else None,
            stale_timeout=self.get_parameter('stale_timeout').value,
            startup_grace=self.get_parameter('startup_grace').value)
        self._backend: Optional[Backend] = None
        self._pub = None
        self._pub_diag = None
        self._diag_timer = None
        self._stale_timer = None
        self._handoff = deque(maxlen=64)
        self._msg = JointState(name=self._joints)   # the receive thread's reused message
        self._handoff_gc = None
        self._configure_error = ''
        self._starting = False
        if self.get_parameter('autostart').value:
            self._starting = True
            try:
                if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                    # the lifecycle layer swallowed the reason; on_configure kept it
                    raise common.ConfigError(self._configure_error or 'configure failed')
            finally:
                self._starting = False
            self.trigger_activate()

    # -- parameters --------------------------------------------------------------------------
    def _declare_parameters(self):
        """Declare every parameter; return (joints, channel map) or raise ConfigError."""
        d = common.declare
        d(self, 'autostart', True, 'Configure and activate at start (so `ros2 run` just works)',
          read_only=True)
        backend = d(self, 'backend', 'glove_stream', 'Sensor device: ' + ' | '.join(BACKENDS),
                    read_only=True, constraints='one of: ' + ', '.join(BACKENDS))
        if backend not in BACKENDS:
            raise common.ConfigError(f"parameter 'backend' = {backend!r} is not one of "
                                     f'{sorted(BACKENDS)}')
        BACKENDS[backend][0](self)
        joints = self.declare_parameter(
            'joints', Parameter.Type.STRING_ARRAY, common.describe(
                'Joint names, the order of /joint_states', read_only=True)).value
        if not joints:
            raise common.ConfigError(
                "parameter 'joints' is not set: start with --ros-args --params-file "
                '<share>/agonist_ros/config/<config>.yaml')
        try:
            joints = check_names('joints', joints)
        except ValueError as exc:
            raise common.ConfigError(str(exc)) from None
        for k, j in enumerate(joints):
            d(self, f'map.{j}.channel', k, f'Device channel of joint {j}', 0, 1023,
              read_only=True)
            d(self, f'map.{j}.sign', 1.0, f'Direction of joint {j}: +1 or -1 (flexion is '
              'negative)', -1.0, 1.0, read_only=True, constraints='+1.0 or -1.0')
            d(self, f'map.{j}.offset', 0.0, f'Added to joint {j} after sign and scale, rad',
              -2 * math.pi, 2 * math.pi, read_only=True)
            d(self, f'map.{j}.scale', 1.0, f'Gain of joint {j} (> 0)', 1e-6, 100.0,
              read_only=True)
        d(self, 'jump_guard.max_step', 0.5, 'Largest plausible change of a joint between two '
          'samples, rad (0 = no jump guard)', 0.0, 2 * math.pi, read_only=True)
        d(self, 'stale_timeout', 0.1, 'No sample for this long -> stale (diagnostics ERROR '
          'once the stream has flowed); also how long the stream keeps to its sender, s',
          0.001, 60.0, read_only=True)
        d(self, 'startup_grace', 5.0, 'No sample in this long since activation -> '
          'diagnostics ERROR and one log line (before: WARN, nothing logged), s',
          0.0, 600.0, read_only=True)
        publish_from = d(self, 'publish_from', 'receive_thread', 'Where /joint_states is '
                         'published: ' + ' | '.join(PUBLISH_FROM) + ' (receive_thread has the '
                         'lower latency)', read_only=True,
                         constraints='one of: ' + ', '.join(PUBLISH_FROM))
        if publish_from not in PUBLISH_FROM:
            raise common.ConfigError(f"parameter 'publish_from' = {publish_from!r} is not one "
                                     f'of {list(PUBLISH_FROM)}')
        return joints, self._build_channel_map(joints)

    def _build_channel_map(self, joints: List[str]) -> ChannelMap:
        params = {f'map.{j}.{fld}': self.get_parameter(f'map.{j}.{fld}').value
                  for j in joints for fld in ChannelMap.FIELDS}
        try:
            return ChannelMap.from_flat(params, joints, prefix='map')
        except ValueError as exc:   # ChannelError names the parameter
            raise common.ConfigError(str(exc)) from None

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Open the device; FAILURE (reason logged, or kept for the start) on error."""
        backend_name = self.get_parameter('backend').value
        try:
            backend = BACKENDS[backend_name][1](self, self._channel_map, self._now)
        except (ValueError, OSError, RuntimeError) as exc:   # e.g. a device that is not there
            self._configure_error = f'{backend_name}: {exc}'
            if not self._starting:   # at start the reason ends the process (one line)
                self.get_logger().error(f'configure failed: {self._configure_error}')
            return TransitionCallbackReturn.FAILURE
        self._backend = backend
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10,
                                               event_callbacks=common.publisher_events())
        # the report runs on the steady clock: it also comes while no /clock is received
        self._diag_timer = self.create_timer(
            1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'{backend_name} on {backend.hardware_id}: '
                               f'{len(self._joints)} joints {self._joints}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start publishing and receiving."""
        self._pub = self.create_publisher(JointState, '/joint_states', common.SENSOR_QOS,
                                          event_callbacks=common.publisher_events())
        now = self._now()
        self._policy.activate(now)
        self._stale_timer = self.create_timer(self._policy.next_wake(now) - now,
                                              self._on_stale_timer)
        if self.get_clock().ros_time_is_active and now == 0.0:
            self.get_logger().warning(
                'use_sim_time is true but no /clock message has been received: samples are '
                'stamped 0 and the stale check waits until /clock is published')
        if self.get_parameter('publish_from').value == 'executor':
            self._handoff_gc = self.create_guard_condition(self._drain)
            self._backend.device.start(self._on_sample_handoff)
        else:
            self._backend.device.start(self._on_sample)
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop receiving (joins the receive thread) and publishing."""
        self._stop_io()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Close the device."""
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Stop and close the device."""
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: State) -> TransitionCallbackReturn:
        """Stop and close the device; back to unconfigured."""
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def _stop_io(self) -> None:
        if self._backend is not None:
            self._backend.device.stop()   # no sample callback runs after this
        self._policy.deactivate()
        for entity, destroy in ((self._stale_timer, self.destroy_timer),
                                (self._handoff_gc, self.destroy_guard_condition),
                                (self._pub, self.destroy_publisher)):
            if entity is not None:
                destroy(entity)
        self._stale_timer = self._handoff_gc = self._pub = None

    def _close(self) -> None:
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        self._pub_diag = None
        backend, self._backend = self._backend, None
        if backend is not None:
            backend.close()

    def release_device(self) -> None:
        """Close the device without touching ROS entities (process exit; idempotent)."""
        backend, self._backend = self._backend, None
        if backend is not None:
            backend.close()

    def close(self) -> None:
        """Stop and close everything (shutdown; idempotent)."""
        self._stop_io()
        self._close()

    @property
    def address(self) -> str:
        """Return where the device is (``host:port`` for the glove stream), '' if closed."""
        return self._backend.hardware_id if self._backend is not None else ''

    # -- samples (receive thread) ------------------------------------------------------------
    def _stamped(self, msg: JointState, angles: List[float], receive_time: float) -> JointState:
        ns = int(round(receive_time * 1e9))
        stamp = msg.header.stamp
        stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.position = angles
        return msg

    def _on_sample(self, sample, receive_time: float) -> None:
        # One message, reused: publish() has serialised it when it returns, and only the
        # receive thread calls this.
        out = self._policy.on_sample(receive_time, sample)
        if type(out) is list:
            pub = self._pub
            if pub is not None:
                pub.publish(self._stamped(self._msg, out, receive_time))
        elif out.log:
            self.get_logger().warning(out.reason)

    def _on_sample_handoff(self, sample, receive_time: float) -> None:
        out = self._policy.on_sample(receive_time, sample)
        if isinstance(out, Refusal):
            if out.log:
                self.get_logger().warning(out.reason)
            return
        gc = self._handoff_gc
        if gc is not None:
            self._handoff.append(self._stamped(JointState(name=self._joints), out,
                                               receive_time))
            gc.trigger()

    def _drain(self) -> None:
        pub = self._pub
        while self._handoff:
            msg = self._handoff.popleft()
            if pub is not None:
                pub.publish(msg)

    # -- the stale timer, diagnostics --------------------------------------------------------
    def _on_stale_timer(self) -> None:
        now = self._now()
        tick = self._policy.on_tick(now)
        # one call site per level: rclpy's logger refuses a severity change at one site
        if tick.log_level == 'error':
            self.get_logger().error(tick.log)
        elif tick.log_level == 'warning':
            self.get_logger().warning(tick.log)
        elif tick.log_level == 'info':
            self.get_logger().info(tick.log)
        if tick.report:
            self._publish_diagnostics()   # report the change at once
        timer = self._stale_timer
        if timer is not None:
            timer.timer_period_ns = max(int((tick.next_wake - now) * 1e9), 1_000_000)
            timer.reset()

    def _publish_diagnostics(self) -> None:
        pub, backend = self._pub_diag, self._backend
        if pub is None or backend is None:
            return
        level, message, pairs = self._policy.diagnostics(self._now(), backend.device.stats())
        pairs = [('backend', self.get_parameter('backend').value)] + pairs
        pairs += backend.diagnostics()
        pub.publish(common.diagnostic_array(self, [common.status(
            self, _LEVELS[level], message, pairs, hardware_id=backend.hardware_id)]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros sensor_bridge``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: backend (' + ', '.join(BACKENDS) + '), glove.host, glove.port, joints, '
        'map.<joint>.{channel, sign, offset, scale}, jump_guard.max_step, stale_timeout, '
        'startup_grace, publish_from, autostart. Publishes /joint_states and /diagnostics. '
        'A configuration error ends it with one line and exit status 2.'),
        epilog=common.PARAMS_EPILOG)
    common.init_or_exit('sensor_bridge', args)
    node = common.build_or_exit('sensor_bridge', SensorBridgeNode)
    try:
        return common.spin_nodes([node], on_shutdown=node.close)
    finally:
        node.release_device()   # also when the context is gone


if __name__ == '__main__':
    sys.exit(main())
