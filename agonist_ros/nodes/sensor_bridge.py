"""
sensor_bridge: device samples -> calibrated joint angles on ``/joint_states`` (lifecycle).

A thin shell over a :class:`~agonist_ros.devices.glove_stream.SensorBackend` chosen by the
``backend`` parameter from :data:`BACKENDS`:

* ``glove_stream``: the UDP stream of ``docs/sensor_stream.md``; the backend decodes and drops
  malformed and out-of-order packets in its own thread, the channel map
  (``map.<joint>.channel|sign|offset|scale``) turns channels into joint angles;
* ``replay``: a recorded session (``replay.path``: a CSV file or a rosbag2 directory of
  ``/joint_states``, :mod:`agonist_ros.devices.glove_replay`) played at its recorded pace
  (``replay.speed``, ``replay.loop``) through the same channel map;
* ``atc3dg``: a 3D Guidance tracker through the vendor's ATC3DG library
  (:mod:`agonist_ros.devices.atc3dg`, parameters ``tracker.*``); per joint the twist of the
  distal sensor's rotation in the proximal sensor's frame about the calibrated hinge axis
  (:mod:`agonist_ros.core.hinge`); refused records are counted by kind (``refused.<kind>``)
  and the sensors' status is in ``/diagnostics``.

Each backend's parameters are declared from its own entry. This node applies the jump guard
and publishes.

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
0.15-0.25 ms at the median and has longer tails (docs/benchmarks.md).

The executor thread shares the GIL with the receive thread, so it wakes as seldom as it can:
while samples flow, the staleness check is timed for the moment the newest sample would turn
stale (``stale_timeout`` after it, once per ``stale_timeout``); only while the stream is stale
does it poll every half ``stale_timeout`` (at most 50 ms) for samples coming back. The
publishers go without rclpy's default QoS-event handlers (fewer waitables per wake).
"""

from collections import deque
from dataclasses import dataclass
import math
import sys
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from agonist_ros.devices import atc3dg, glove_replay
from agonist_ros.devices.glove_stream import (
    ChannelMap, GloveReceiver, JumpGuard, MappingError, SensorBackend)
from agonist_ros.nodes import common
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.exceptions import ParameterUninitializedException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

PUBLISH_FROM = ('receive_thread', 'executor')
#: rad of a tracker joint's rotation about other axes than its hinge's beyond which the
#: calibration no longer fits (diagnostics WARN; calibrate_tracker refuses the same)
MAX_SWING = math.radians(5.0)
#: s after the newest sample would turn stale at which the staleness check runs
STALE_CHECK_MARGIN = 0.001


@dataclass
class Backend:
    """A started-on-demand device: the backend and how its samples become joint angles."""

    device: SensorBackend
    #: sample -> joint angles (rad, ``joints`` order; a list of floats or an array); may raise
    #: MappingError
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


def _declare_channel_map(node: Node, joints: Sequence[str]) -> None:
    d = common.declare
    for k, j in enumerate(joints):
        d(node, f'map.{j}.channel', k, f'Device channel of joint {j}', 0, 1023,
          read_only=True)
        d(node, f'map.{j}.sign', 1.0, f'Direction of joint {j}: +1 or -1 (flexion is '
          'negative)', -1.0, 1.0, read_only=True, constraints='+1.0 or -1.0')
        d(node, f'map.{j}.offset', 0.0, f'Added to joint {j} after sign and scale, rad',
          -2 * math.pi, 2 * math.pi, read_only=True)
        d(node, f'map.{j}.scale', 1.0, f'Gain of joint {j} (> 0)', 1e-6, 100.0,
          read_only=True)


def _channel_map(node: Node, joints: Sequence[str]) -> ChannelMap:
    params = {}
    for j in joints:
        for fld in ChannelMap.FIELDS:
            params[f'map.{j}.{fld}'] = node.get_parameter(f'map.{j}.{fld}').value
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
    receiver = GloveReceiver(node.get_parameter('glove.host').value,
                             node.get_parameter('glove.port').value, clock=clock)
    host, port = receiver.address
    return Backend(device=receiver, to_angles=channel_map.apply_list, hardware_id=f'{host}:{port}',
                   close=receiver.close)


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
                   hardware_id=glove_replay.describe(recording), close=player.close)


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
        self._declare_parameters()
        self._backend: Optional[Backend] = None
        self._pub = None
        self._pub_diag = None
        self._diag_timer = None
        self._stale_timer = None
        self._guard: Optional[JumpGuard] = None
        self._handoff = deque(maxlen=64)
        self._msg = JointState()        # the receive thread's reused message
        self._handoff_gc = None
        self._stale = False
        self._t_activated = 0.0
        self._stale_timeout = 0.1
        self._counts: Dict[str, int] = dict.fromkeys(
            ('published', 'jump_rejected', 'jump_reacquired', 'mapping_errors'), 0)
        self._offsets = deque(maxlen=1000)   # receive - device time, s
        self._last_diag = (0, math.nan)      # (published, time) at the last report
        if self.get_parameter('autostart').value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # -- parameters --------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        d = common.declare
        d(self, 'autostart', True, 'Configure and activate at start (so `ros2 run` just works)',
          read_only=True)
        backend = d(self, 'backend', 'glove_stream', 'Sensor device: ' + ' | '.join(BACKENDS),
                    read_only=True, constraints='one of: ' + ', '.join(BACKENDS))
        if backend not in BACKENDS:
            raise ValueError(f'backend {backend!r} is unknown; known: {sorted(BACKENDS)}')
        joints = self.declare_parameter(
            'joints', Parameter.Type.STRING_ARRAY, common.describe(
                'Joint names, the order of /joint_states', read_only=True)).value
        if not joints:
            raise ValueError('parameter "joints" is not set: start with --ros-args '
                             '--params-file <share>/agonist_ros/config/<config>.yaml')
        self._joints = list(joints)
        BACKENDS[backend][0](self, self._joints)
        d(self, 'jump_guard.max_step', 0.5, 'Largest plausible change of a joint between two '
          'samples, rad (0 = no jump guard)', 0.0, 2 * math.pi, read_only=True)
        d(self, 'stale_timeout', 0.1, 'No sample for this long -> diagnostics ERROR, s',
          0.001, 60.0, read_only=True)
        d(self, 'publish_from', 'receive_thread', 'Where /joint_states is published: '
          + ' | '.join(PUBLISH_FROM) + ' (receive_thread has the lower latency)',
          read_only=True, constraints='one of: ' + ', '.join(PUBLISH_FROM))

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Build the mapping and open the device; FAILURE (reason logged) on error."""
        backend_name = self.get_parameter('backend').value
        publish_from = self.get_parameter('publish_from').value
        try:
            if publish_from not in PUBLISH_FROM:
                raise ValueError(f'publish_from {publish_from!r} is not one of {PUBLISH_FROM}')
            backend = BACKENDS[backend_name][1](self, self._joints, self._now)
        except (ValueError, OSError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        max_step = self.get_parameter('jump_guard.max_step').value
        self._guard = JumpGuard(max_step) if max_step > 0 else None
        self._backend = backend
        self._stale_timeout = self.get_parameter('stale_timeout').value
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10,
                                               event_callbacks=common.publisher_events())
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f'{backend_name} on {backend.hardware_id}: '
                               f'{len(self._joints)} joints {self._joints}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start publishing and receiving."""
        self._pub = self.create_publisher(JointState, '/joint_states', common.SENSOR_QOS,
                                          event_callbacks=common.publisher_events())
        self._t_activated = self._now()
        self._stale = False
        # no sample yet: stale when stale_timeout has passed since now (then re-armed)
        self._stale_timer = self.create_timer(self._stale_timeout + STALE_CHECK_MARGIN,
                                              self._check_stale)
        try:
            if self.get_parameter('publish_from').value == 'executor':
                self._handoff_gc = self.create_guard_condition(self._drain)
                self._backend.device.start(self._on_sample_handoff)
            else:
                self._msg = JointState(name=self._joints)
                self._backend.device.start(self._on_sample)
        except (ValueError, OSError) as exc:     # a device opened again on activate
            self.get_logger().error(f'activate failed: {exc}')
            self._stop_io()
            return TransitionCallbackReturn.FAILURE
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
    def _to_message(self, sample, receive_time: float,
                    msg: Optional[JointState] = None) -> Optional[JointState]:
        """Map, guard and stamp one sample into ``msg`` (a new one if None); None if dropped."""
        try:
            angles = self._backend.to_angles(sample)
        except MappingError as exc:
            self._counts['mapping_errors'] += 1
            self.get_logger().warning(f'dropped sample: {exc}', throttle_duration_sec=2.0)
            return None
        if self._guard is not None:
            verdict = self._guard.check(angles)
            if verdict.reacquired:
                self._counts['jump_reacquired'] += len(verdict.reacquired)
            if not verdict.accepted:
                self._counts['jump_rejected'] += 1
                self.get_logger().warning(f'jump guard: {verdict.reason}',
                                          throttle_duration_sec=2.0)
                return None
        device_time = getattr(sample, 'device_time', None)
        if device_time is not None:
            self._offsets.append(receive_time - device_time)
        if msg is None:
            msg = JointState(name=self._joints)
        ns = int(round(receive_time * 1e9))
        stamp = msg.header.stamp
        stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.position = angles if isinstance(angles, list) else angles.tolist()
        return msg

    def _on_sample(self, sample, receive_time: float) -> None:
        # One message, reused: publish() has serialised it when it returns, and only the
        # receive thread calls this.
        msg = self._to_message(sample, receive_time, self._msg)
        pub = self._pub
        if msg is not None and pub is not None:
            pub.publish(msg)
            self._counts['published'] += 1

    def _on_sample_handoff(self, sample, receive_time: float) -> None:
        msg = self._to_message(sample, receive_time)
        gc = self._handoff_gc
        if msg is not None and gc is not None:
            self._handoff.append(msg)
            gc.trigger()

    def _drain(self) -> None:
        pub = self._pub
        while self._handoff:
            msg = self._handoff.popleft()
            if pub is not None:
                pub.publish(msg)
                self._counts['published'] += 1

    # -- staleness, diagnostics --------------------------------------------------------------
    def _age(self) -> float:
        """Seconds since the last accepted sample (since activation if none yet)."""
        backend = self._backend
        if backend is None:
            return math.inf
        last = backend.device.stats().last_sample_time
        if math.isnan(last):
            last = self._t_activated
        return self._now() - last

    def _check_stale(self) -> None:
        age = self._age()
        stale = age > self._stale_timeout
        if stale != self._stale:
            self._stale = stale
            if stale:
                self.get_logger().error(f'no sample for {age:.3f} s (stale_timeout '
                                        f'{self._stale_timeout} s)')
            else:
                self.get_logger().info('samples flowing again')
            self._publish_diagnostics()   # report the change at once
        timer = self._stale_timer
        if timer is not None:
            # Next check: when the newest sample turns stale (samples flowing), or the next
            # poll for samples coming back (stale).
            wait = (min(self._stale_timeout / 2, 0.05) if stale
                    else self._stale_timeout - age + STALE_CHECK_MARGIN)
            timer.timer_period_ns = max(int(wait * 1e9), 1_000_000)
            timer.reset()

    def _publish_diagnostics(self) -> None:
        pub, backend = self._pub_diag, self._backend
        if pub is None or backend is None:
            return
        st = backend.device.stats()
        now = self._now()
        published = self._counts['published']
        n0, t0 = self._last_diag
        rate = (published - n0) / (now - t0) if now > t0 else math.nan
        self._last_diag = (published, now)
        active = self._pub is not None
        age = self._age() if active else math.nan
        if not active:
            level, message = common.OK, 'inactive'
        elif age > self._stale_timeout:
            level, message = common.ERROR, (f'stale: no sample for {age:.3f} s '
                                            f'(stale_timeout {self._stale_timeout} s)')
        elif backend.problem():
            level, message = common.WARN, backend.problem()
        elif st.malformed or st.out_of_order or st.duplicates or self._counts['jump_rejected']:
            level, message = common.OK, 'streaming (some packets dropped, see counters)'
        else:
            level, message = common.OK, 'streaming'
        offsets = np.array(self._offsets) if self._offsets else None
        pairs = [('backend', self.get_parameter('backend').value), ('age_s', age),
                 ('rate_hz', rate), ('received', st.received), ('accepted', st.accepted),
                 (backend.refusal_label, st.malformed), ('duplicates', st.duplicates),
                 ('out_of_order', st.out_of_order), ('lost', st.lost),
                 ('restarts', st.restarts), ('callback_errors', st.callback_errors),
                 ('last_error', st.last_error)]
        pairs += [(f'{backend.refusal_label}.{k}', v)
                  for k, v in sorted(st.malformed_by_kind.items())]
        pairs += list(self._counts.items()) + backend.diagnostics()
        if offsets is not None:
            pairs += [('clock_offset_min_s', float(offsets.min())),
                      ('clock_offset_spread_ms', float((offsets.max() - offsets.min()) * 1e3))]
        pub.publish(common.diagnostic_array(self, [common.status(
            self, level, message, pairs, hardware_id=backend.hardware_id)]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros sensor_bridge``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: backend (' + ', '.join(BACKENDS) + '), joints, jump_guard.max_step, '
        'stale_timeout, publish_from, autostart; glove_stream: glove.host, glove.port, '
        'map.<joint>.{channel, sign, offset, scale}; replay: replay.{path, topic, speed, '
        'loop}, map.<joint>.*; atc3dg: tracker.{'
        + ', '.join(p[0] for p in atc3dg.PARAMETERS) + '}, tracker.<joint>.{'
        + ', '.join(p[0] for p in atc3dg.JOINT_PARAMETERS) + '} (calibrate_tracker writes '
        'axis and zero). Publishes /joint_states and /diagnostics.'),
        epilog=common.PARAMS_EPILOG)
    common.init_or_exit('sensor_bridge', args)
    node = common.build_or_exit('sensor_bridge', SensorBridgeNode)
    try:
        return common.spin_nodes([node], on_shutdown=node.close)
    finally:
        node.release_device()   # also when the context is gone


if __name__ == '__main__':
    sys.exit(main())
