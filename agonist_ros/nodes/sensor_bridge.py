"""
sensor_bridge: device samples -> calibrated joint angles on ``/joint_states`` (lifecycle).

A thin shell over a :class:`~agonist_ros.devices.sensor_backend.SensorBackend` chosen by the
``backend`` parameter from :data:`BACKENDS`:

* ``glove_stream``: the UDP stream of ``docs/sensor_stream.md``; the backend decodes and drops
  malformed and out-of-order packets, and packets of other senders, in its own thread, the
  channel map (``map.<joint>.channel|sign|offset|scale``) turns channels into joint angles;
* ``replay``: a recorded session (``replay.path``: a CSV file or a rosbag2 directory of
  ``/joint_states``, :mod:`agonist_ros.devices.glove_replay`) played at its recorded pace
  (``replay.speed``, ``replay.loop``) through the same channel map;
* ``atc3dg``: a 3D Guidance tracker through the vendor's ATC3DG library
  (:mod:`agonist_ros.devices.atc3dg`, parameters ``tracker.*``); per joint the twist of the
  distal sensor's rotation in the proximal sensor's frame about the calibrated hinge axis
  (:mod:`agonist_ros.core.hinge`); refused records are counted by kind (``refused.<kind>``)
  and the sensors' status is in ``/diagnostics``.

Each backend's parameters are declared from its own entry. The rules are
:class:`~agonist_ros.core.bridge_policy.BridgePolicy`'s: the mapping, the jump guard and the
counts per sample, the stream's state (waiting, flowing, stale, silent), what is logged and
when the stale check runs. This node declares the parameters, wires the backend, the timers
and the publishers to the policy, and publishes.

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
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from agonist_ros.core.bridge_policy import BridgePolicy, Refusal
from agonist_ros.core.node_policy import check_names
from agonist_ros.devices import atc3dg, glove_replay
from agonist_ros.devices.channel_map import ChannelMap, MappingError
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.jump_guard import JumpGuard
from agonist_ros.devices.sensor_backend import SensorBackend
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

PUBLISH_FROM = ('receive_thread', 'executor')
#: the channel-map fields that are live (the channel itself is wiring: read-only)
LIVE_MAP = ('sign', 'offset', 'scale')
#: rad of a tracker joint's rotation about other axes than its hinge's beyond which the
#: calibration no longer fits (diagnostics WARN; calibrate_tracker refuses the same)
MAX_SWING = math.radians(5.0)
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
    #: extra (key, value) pairs for /diagnostics
    diagnostics: Callable[[], List[Tuple[str, Any]]] = list
    #: why the device's last reading was refused ('' if it was not): diagnostics WARN
    problem: Callable[[], str] = str
    #: the prefix of the per-kind counts of dropped readings in /diagnostics
    refusal_label: str = 'malformed'
    #: ChannelMap -> mapping to use from the next sample on (None: the backend has no map)
    remap: Optional[Callable[[ChannelMap], Callable[[Any], Any]]] = None
    #: the stream's stale_timeout changed: how long it keeps to its sender (s)
    set_source_timeout: Callable[[float], None] = lambda timeout: None


def _declare_channel_map(node: Node, joints: Sequence[str]) -> None:
    """Declare ``map.<joint>.*`` and check the map they make (ConfigError naming the value)."""
    d = common.declare
    for k, j in enumerate(joints):
        d(node, f'map.{j}.channel', k, f'Device channel of joint {j}', 0, 1023,
          read_only=True)
        d(node, f'map.{j}.sign', 1.0, f'Direction of joint {j}: +1 or -1 (flexion is '
          'negative). Live', -1.0, 1.0, constraints='+1.0 or -1.0')
        d(node, f'map.{j}.offset', 0.0, f'Added to joint {j} after sign and scale, rad. Live',
          -2 * math.pi, 2 * math.pi)
        d(node, f'map.{j}.scale', 1.0, f'Gain of joint {j} (> 0). Live', 1e-6, 100.0)
    try:
        _channel_map(node, joints)
    except ValueError as exc:   # ChannelError names the parameter
        raise common.ConfigError(str(exc)) from None


def _channel_map(node: Node, joints: Sequence[str]) -> ChannelMap:
    params = {f'map.{j}.{fld}': node.get_parameter(f'map.{j}.{fld}').value
              for j in joints for fld in ChannelMap.FIELDS}
    return ChannelMap.from_flat(params, joints, prefix='map')


def _declare_glove_stream(node: Node, joints: Sequence[str]) -> None:
    common.declare(node, 'glove.host', '127.0.0.1', 'Address to receive the glove stream on',
                   read_only=True)
    common.declare(node, 'glove.port', 50000, 'UDP port of the glove stream (0 = any free '
                   'port)', 0, 65535, read_only=True)
    _declare_channel_map(node, joints)


def _create_glove_stream(node: Node, joints: Sequence[str],
                         clock: Callable[[], float]) -> Backend:
    channel_map = _channel_map(node, joints)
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
                   close=receiver.close, remap=lambda m: m.apply_list,
                   set_source_timeout=receiver.set_source_timeout)


def _declare_replay(node: Node, joints: Sequence[str]) -> None:
    d = common.declare
    d(node, 'replay.path', '', 'Recorded session to play: a .csv file or a rosbag2 directory '
      '(docs/sensor_stream.md, "Recorded sessions")', read_only=True)
    d(node, 'replay.topic', '/joint_states', 'JointState topic of a bag', read_only=True)
    d(node, 'replay.speed', 1.0, 'Replay speed (1 = as recorded)', 0.01, 100.0, read_only=True)
    d(node, 'replay.loop', False, 'Start over after the last sample', read_only=True)
    _declare_channel_map(node, joints)


def _create_replay(node: Node, joints: Sequence[str], clock: Callable[[], float]) -> Backend:
    path = node.get_parameter('replay.path').value
    if not path:
        raise ValueError('replay.path is not set: give a recorded session (.csv or a bag)')
    recording = glove_replay.load_recording(path, node.get_parameter('replay.topic').value)
    channel_map = _channel_map(node, joints)
    if len(recording.channels) < channel_map.required_channels:
        raise ValueError(f'{path} has {len(recording.channels)} channels, the channel map '
                         f'(map.<joint>.channel) needs {channel_map.required_channels}')
    player = glove_replay.ReplayBackend(recording, speed=node.get_parameter('replay.speed').value,
                                        loop=node.get_parameter('replay.loop').value,
                                        clock=clock)
    return Backend(device=player, to_angles=channel_map.apply_list,
                   hardware_id=glove_replay.describe(recording), close=player.close,
                   remap=lambda m: m.apply_list)


def _declare_atc3dg(node: Node, joints: Sequence[str]) -> None:
    for name, default, description, lo, hi, choices in atc3dg.PARAMETERS:
        common.declare(node, f'tracker.{name}', default, description, lo, hi, read_only=True,
                       constraints=('one of: ' + ', '.join(choices)) if choices else '')
    for k, joint in enumerate(joints):
        for name, description, default in atc3dg.JOINT_PARAMETERS:
            text = description.format(joint=joint)
            if default is None:      # a calibration: no default
                node.declare_parameter(f'tracker.{joint}.{name}', Parameter.Type.DOUBLE_ARRAY,
                                       common.describe(text, read_only=True))
            else:
                common.declare(node, f'tracker.{joint}.{name}', default(k), text, 0, 7,
                               read_only=True)


def _create_atc3dg(node: Node, joints: Sequence[str], clock: Callable[[], float]) -> Backend:
    names = [f'tracker.{n[0]}' for n in atc3dg.PARAMETERS] + [
        f'tracker.{j}.{n[0]}' for j in joints for n in atc3dg.JOINT_PARAMETERS]
    values = {}
    for n in names:
        try:
            values[n] = node.get_parameter(n).value
        except ParameterUninitializedException:    # a calibration not given
            values[n] = None
    config = atc3dg.TrackerConfig.from_parameters(values, joints)
    hinges = config.hinge_map()
    convention = config.quaternion_convention
    tracker = config.open_tracker(clock)
    last: Dict[str, Any] = {}                 # the newest mapped sample's orientations

    def to_angles(sample: atc3dg.TrackerSample) -> List[float]:
        orientations = sample.orientations(convention)
        last['orientations'] = orientations
        try:
            return hinges.angles(orientations)
        except ValueError as exc:
            raise MappingError(str(exc)) from None

    def swings() -> List[Tuple[str, float]]:
        o = last.get('orientations')
        return [] if o is None else list(zip(hinges.joints, hinges.swings(o)))

    def diagnostics() -> List[Tuple[str, Any]]:
        return tracker.diagnostics() + [(f'joint.{j}.swing_deg', math.degrees(v))
                                        for j, v in swings()]

    def problem() -> str:
        bad = [(j, v) for j, v in swings() if v > MAX_SWING]
        if tracker.problem() or not bad:
            return tracker.problem()
        return '; '.join(
            f'joint {j}: {math.degrees(v):.1f} deg of rotation not about the calibrated hinge '
            f'axis (> {math.degrees(MAX_SWING):.0f} deg): a sensor moved on its link or the '
            'calibration is not of this mounting (run calibrate_tracker)' for j, v in bad)

    return Backend(device=tracker, to_angles=to_angles, hardware_id=tracker.hardware_id,
                   close=tracker.close, diagnostics=diagnostics, problem=problem,
                   refusal_label='refused')


#: backend name -> (declare its parameters at construction (node, joints), create it at
#: configure (node, joints, clock) -> Backend)
BACKENDS: Dict[str, tuple] = {
    'glove_stream': (_declare_glove_stream, _create_glove_stream),
    'replay': (_declare_replay, _create_replay),
    'atc3dg': (_declare_atc3dg, _create_atc3dg),
}


class SensorBridgeNode(Node):
    """The sensor bridge lifecycle node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('sensor_bridge', **kwargs)
        common.harden(self)   # invalid lifecycle/parameter requests are refused
        self._now = common.clock_seconds(self)   # node clock, s
        self._joints = self._declare_parameters()
        common.warn_shadowed_overrides(self, local=common.local_names(kwargs))
        self._policy: Optional[BridgePolicy] = None   # built with the device, at configure
        self._backend: Optional[Backend] = None
        self._pub = None
        self._pub_diag = None
        self._diag_timer = None
        self._stale_timer = None
        self._handoff = deque(maxlen=64)
        self._msg = JointState(name=self._joints)   # the receive thread's reused message
        self._handoff_gc = None
        self._transition_error = ''
        self._starting = False
        self._before: Dict[str, Any] = {}
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        if self.get_parameter('autostart').value:
            self._starting = True
            try:
                # the lifecycle layer swallows the reason of a failure; the callbacks keep it
                for trigger in (self.trigger_configure, self.trigger_activate):
                    if trigger() != TransitionCallbackReturn.SUCCESS:
                        raise common.ConfigError(self._transition_error
                                                 or f'{trigger.__name__[8:]} failed')
            finally:
                self._starting = False

    # -- parameters --------------------------------------------------------------------------
    def _declare_parameters(self):
        """Declare every parameter; return the joints or raise ConfigError."""
        d = common.declare
        d(self, 'autostart', True, 'Configure and activate at start (so `ros2 run` just works)',
          read_only=True)
        backend = d(self, 'backend', 'glove_stream', 'Sensor device: ' + ' | '.join(BACKENDS),
                    read_only=True, constraints='one of: ' + ', '.join(BACKENDS))
        if backend not in BACKENDS:
            raise common.ConfigError(f"parameter 'backend' = {backend!r} is not one of "
                                     f'{sorted(BACKENDS)}')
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
        BACKENDS[backend][0](self, joints)
        d(self, 'jump_guard.max_step', 0.5, 'Largest plausible change of a joint between two '
          'samples, rad (0 = no jump guard). Live', 0.0, 2 * math.pi)
        d(self, 'stale_timeout', 0.1, 'No sample for this long -> stale (diagnostics ERROR '
          'once the stream has flowed); also how long the stream keeps to its sender, s. Live',
          0.001, 60.0)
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
        return joints

    # -- live parameters ---------------------------------------------------------------------
    def _live(self, parameters) -> Dict[str, Any]:
        return {p.name: p.value for p in parameters if p.name in ('jump_guard.max_step',
                                                                  'stale_timeout')
                or (p.name.startswith('map.') and p.name.rsplit('.', 1)[-1] in LIVE_MAP)}

    def _new_map(self, changes: Dict[str, Any]) -> Optional[ChannelMap]:
        """Return the channel map with ``changes`` (None if none of them is a map.* name)."""
        if not any(k.startswith('map.') for k in changes):
            return None
        params = {f'map.{j}.{fld}': self.get_parameter(f'map.{j}.{fld}').value
                  for j in self._joints for fld in ChannelMap.FIELDS}
        params.update(changes)
        return ChannelMap.from_flat(params, self._joints, prefix='map')

    def _validate_parameters(self, parameters) -> SetParametersResult:
        """Check a set of live parameters (the channel map's rules); other names pass."""
        changes = self._live(parameters)
        try:
            self._new_map(changes)
        except ValueError as exc:    # ChannelError names the parameter, value and rule
            self.get_logger().warning(f'refused parameter set: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._before = {k: self.get_parameter(k).value for k in changes}
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        """Swap the accepted values into the running policy and backend (one swap each)."""
        changes = self._live(parameters)
        if not changes:
            return
        old = self._before
        policy, backend = self._policy, self._backend
        if policy is not None:
            new_map = self._new_map(changes)
            if new_map is not None and backend is not None and backend.remap is not None:
                policy.set_mapping(backend.remap(new_map))
            if 'jump_guard.max_step' in changes:
                step = changes['jump_guard.max_step']
                policy.set_guard(JumpGuard(step) if step > 0 else None)
            if 'stale_timeout' in changes:
                policy.set_stale_timeout(changes['stale_timeout'])
                if backend is not None:
                    backend.set_source_timeout(changes['stale_timeout'])
        where = 'live' if policy is not None else 'takes effect at configure'
        self.get_logger().info(f'{where}: ' + ', '.join(
            f'{k}: {old.get(k)} -> {v}' for k, v in changes.items()))

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Open the device; FAILURE (reason logged, or kept for the start) on error."""
        backend_name = self.get_parameter('backend').value
        try:
            backend = BACKENDS[backend_name][1](self, self._joints, self._now)
        except (ValueError, OSError, RuntimeError) as exc:   # e.g. a device that is not there
            return self._failed('configure', f'{backend_name}: {exc}')
        max_step = self.get_parameter('jump_guard.max_step').value
        self._policy = BridgePolicy(
            self._joints, backend.to_angles, JumpGuard(max_step) if max_step > 0 else None,
            stale_timeout=self.get_parameter('stale_timeout').value,
            startup_grace=self.get_parameter('startup_grace').value)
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
        try:
            if self.get_parameter('publish_from').value == 'executor':
                self._handoff_gc = self.create_guard_condition(self._drain)
                self._backend.device.start(self._on_sample_handoff)
            else:
                self._backend.device.start(self._on_sample)
        except (ValueError, OSError, RuntimeError) as exc:   # a device opened again here
            self._stop_io()
            return self._failed('activate', str(exc))
        return super().on_activate(state)

    def _failed(self, transition: str, reason: str) -> TransitionCallbackReturn:
        """Keep the reason (it ends the process at start, in one line), else log it."""
        self._transition_error = reason
        if not self._starting:
            self.get_logger().error(f'{transition} failed: {reason}')
        return TransitionCallbackReturn.FAILURE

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
        if self._policy is not None:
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
        level, message, pairs = self._policy.diagnostics(
            self._now(), backend.device.stats(), problem=backend.problem(),
            refusal_label=backend.refusal_label)
        pairs = [('backend', self.get_parameter('backend').value)] + pairs
        pairs += backend.diagnostics()
        pub.publish(common.diagnostic_array(self, [common.status(
            self, _LEVELS[level], message, pairs, hardware_id=backend.hardware_id)]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros sensor_bridge``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: backend (' + ', '.join(BACKENDS) + '), joints, jump_guard.max_step, '
        'stale_timeout, startup_grace, publish_from, autostart; glove_stream: glove.host, '
        'glove.port, map.<joint>.{channel, sign, offset, scale}; replay: replay.{path, topic, '
        'speed, loop}, map.<joint>.*; atc3dg: tracker.{'
        + ', '.join(p[0] for p in atc3dg.PARAMETERS) + '}, tracker.<joint>.{'
        + ', '.join(p[0] for p in atc3dg.JOINT_PARAMETERS) + '} (calibrate_tracker writes '
        'axis and zero). Publishes /joint_states and /diagnostics. A configuration error '
        '(also a device that cannot be opened at start) ends it with one line and exit '
        'status 2.'),
        epilog=common.params_epilog('sensor_bridge', 'stale_timeout:=0.2'))
    common.init_or_exit('sensor_bridge', args)
    node = common.build_or_exit('sensor_bridge', SensorBridgeNode)
    try:
        return common.spin_nodes([node], on_shutdown=node.close)
    finally:
        node.release_device()   # also when the context is gone


if __name__ == '__main__':
    sys.exit(main())
