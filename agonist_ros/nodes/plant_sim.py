"""
plant_sim: the simulated robot standing where the hardware stands.

It speaks the real wire protocols, so the real valve_driver and sensor_bridge run unchanged:

* the pressure regulators: a :class:`~agonist_ros.sim.emulators.RegulatorEmulator` on the
  CAN bus (``can.interface`` / ``can.channel`` / ``can.port``, raw layout ``layout.*``)
  decodes the setpoint frames; the setpoints drive the plant; feedback frames with the
  actual muscle pressures go back at ``feedback_rate_hz``, and a board that hears no
  command frame for ``device_timeout`` vents its channels (docs/can_protocol.md), logged as
  a warning and counted in diagnostics. With ``layout.protocol: canopen``
  the regulators sit behind emulated CiA 401 modules instead
  (:class:`~agonist_ros.sim.canopen_device.CanopenRegulatorEmulator`, the ``canopen.*``
  block): RPDO setpoints, TPDO feedback every ``canopen.feedback_period``, and the modules
  vent by themselves when the valve driver's heartbeat stops;
* the musculoskeletal plant (:class:`~agonist_ros.sim.plant.Plant`) integrated in a
  dedicated thread, locked to the wall clock times ``real_time_factor`` in chunks of
  ``step`` seconds;
* the joint sensor: the :class:`~agonist_ros.sim.sensor.SensorModel` (rate, noise, latency,
  quantisation) read out and sent as ``sensor.output`` says (:data:`SENSOR_OUTPUTS`):
  ``glove_stream``, the UDP glove stream (docs/sensor_stream.md) to ``glove.host:glove.port``
  at ``glove.rate_hz``, channel k = joint k, in rad; or ``atc3dg``, the two sensors' poses of
  every joint (mounting rotations ``tracker.<joint>.*_mounting``, orientation noise of
  ``sensor.noise_std`` on the angle) at ``tracker.rate_hz`` to the ATC3DG stand-in at
  ``tracker.host:tracker.port`` (:mod:`agonist_ros.sim.tracker_standin`), which
  sensor_bridge's ``atc3dg`` backend loads.

The ``can.*`` and ``layout.*`` parameters are declared from the same tables as valve_driver's
(:mod:`agonist_ros.devices.can_params`).

Which hand: the ``config`` parameter (one_dof | index_finger | squse_hand | a YAML path),
set by the ``plant_sim:`` block of each shipped config, so ``--params-file
config/<name>.yaml`` picks the matching plant. The plant's joints and actuators must equal
the shared ``joints`` / ``actuators`` parameters when those are given.

Publishes ``~/ground_truth`` (sensor_msgs/JointState: true angles and velocities, stamp =
node clock) and ``/diagnostics``. Subscribes ``~/external_torque`` (std_msgs/Float64MultiArray,
N m per joint in ``joints`` order, positive towards extension): the torque acts on the plant
until the next message; a message the plant refuses (wrong length, not finite, beyond
+-10 N m) changes nothing, is counted (``torque_errors``) and reported with its reason.
The integration thread never falls behind silently: a chunk started more than two steps
late is an overrun, and a lag beyond ``max_lag`` is dropped (the simulation slows down) and
reported; both are counted in diagnostics (WARN).
"""

from dataclasses import fields
import math
import sys
import threading
import time
from typing import Dict, List

from agonist_ros.core.params import ParamSpec
from agonist_ros.devices import can_params
from agonist_ros.nodes import common
from agonist_ros.nodes.canopen_params import canopen_layout, declare_protocol
from agonist_ros.sim import tracker_standin
from agonist_ros.sim.emulators import GloveEmulator, RegulatorEmulator
from agonist_ros.sim.parameters import GLOVE, SimParameters, TRACKER
from agonist_ros.sim.plant import Plant
from agonist_ros.sim.sensor import SensorModel
import can
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

#: Live parameters (everything else is read-only: it shapes the plant or the devices).
LIVE = ('real_time_factor',)
RTF_RANGE = (0.01, 1000.0)
#: A chunk that starts later than this (wall s, or two steps if longer) is an overrun.
OVERRUN_LAG = 0.005
#: Longest stretch of integration (wall s) between clock checks when catching up.
SLICE = 0.01
#: Numeric simulator fields that may be overridden as ``sim.<field>`` parameters.
SIM_FIELDS = tuple(f.name for f in fields(SimParameters)
                   if f.type in (float, 'float'))


#: The shared topology and the plant's own parameters (declared from these tables).
TOPOLOGY = (
    ParamSpec('joints', None, 'Joint names (shared topology; must match the plant)',
              array='string_array'),
    ParamSpec('actuators', None, 'Actuator names (shared topology; must match the plant)',
              array='string_array'),
    ParamSpec('seed', 0, 'Seed of the actuator spread and the sensor noise', 0, 2 ** 31 - 1),
    ParamSpec('real_time_factor', 1.0, 'Simulated seconds per wall second (1 = real time, '
              '> 1 faster)', *RTF_RANGE, read_only=False),
    ParamSpec('step', 0.002, 'Integration chunk between clock checks, s (the plant steps '
              'internally at its own dt)', 1e-4, 0.05),
    ParamSpec('max_lag', 0.05, 'Lag behind the clock (wall s) beyond which simulated time is '
              'dropped', 0.005, 10.0),
    ParamSpec('ground_truth_rate_hz', 100.0, 'Rate of ~/ground_truth, Hz (simulated time)',
              1.0, 5000.0),
    ParamSpec('initial_angles', None, 'Initial joint angles, rad (unset: 0 clipped to the '
              'range)', array='double_array'),
)
#: The simulated devices' own parameters (the sensor's follow the plant's data set).
DEVICES = (
    ParamSpec('feedback_rate_hz', 100.0, 'Rate of the pressure feedback frames, Hz (0: none)',
              0.0, 2000.0),
    ParamSpec('device_timeout', 0.25, 'raw layout: each regulator board (one command frame '
              'ID) vents its channels when no command frame came on its ID for this long, s '
              '(docs/can_protocol.md; 0 = hold the last setpoint)', 0.0, 10.0),
)


def _glove_output(node: Node, data, noise: float, seed: int):
    """Declare the glove stream to ``glove.host:glove.port`` (docs/sensor_stream.md)."""
    d = common.declare
    target = (d(node, 'glove.host', '127.0.0.1', 'Where sensor_bridge listens for the glove '
                'stream', read_only=True),
              d(node, 'glove.port', 50000, 'UDP port of the sensor_bridge glove stream', 1,
                65535, read_only=True))
    rate = d(node, 'glove.rate_hz', data.rate_hz, 'Sample rate of the simulated glove, Hz', 1.0,
             5000.0, read_only=True)
    n = len(node.plant.joints)
    return rate, lambda: GloveEmulator(*target, n), f'glove stream to {target[0]}:{target[1]}'


def _tracker_output(node: Node, data, noise: float, seed: int):
    """Declare the sensor poses of every joint to the ATC3DG stand-in (``tracker.*``)."""
    d = common.declare
    values = {}
    for name, default, description, lo, hi in tracker_standin.SIM_PARAMETERS:
        values[f'tracker.{name}'] = d(node, f'tracker.{name}', default, description, lo, hi,
                                      read_only=True)
    joints = node.plant.joints
    for k, joint in enumerate(joints):
        for name, default, description in tracker_standin.SIM_JOINT_PARAMETERS:
            key = f'tracker.{joint}.{name}'
            values[key] = d(node, key, default(k), description.format(joint=joint),
                            0 if name in ('proximal', 'distal') else None,
                            tracker_standin.MAX_SENSORS - 1
                            if name in ('proximal', 'distal') else None, read_only=True)
    where = f'tracker poses to the ATC3DG stand-in at {values["tracker.host"]}:' \
        f'{values["tracker.port"]}'
    return values['tracker.rate_hz'], lambda: tracker_standin.emulator_from_parameters(
        values, joints, noise, seed + 2), where


#: ``sensor.output`` -> declare(node, sensor data, noise, seed) -> (rate, open(), where)
SENSOR_OUTPUTS = {'glove_stream': _glove_output, 'atc3dg': _tracker_output}


class PlantSimNode(Node):
    """The simulated robot (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('plant_sim', **kwargs)
        common.harden(self)   # undeclared/batch parameter sets refused with the reason
        self._declare_parameters()
        common.warn_shadowed_overrides(self, local=common.local_names(kwargs))
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._counts: Dict[str, float] = dict.fromkeys((
            'steps', 'overruns', 'resyncs', 'glove_packets', 'glove_errors',
            'feedback_frames', 'feedback_errors', 'command_errors', 'torque_errors'), 0)
        self._dropped = 0.0          # simulated seconds skipped to catch up with the clock
        self._max_lag = 0.0          # largest lag at the start of a chunk since last report
        self._cost = 0.0             # wall seconds spent integrating since last report
        self._window_start = time.monotonic()
        self._window_sim = 0.0
        self._sim_time = 0.0
        self._last_error = ''
        self._reported_overruns = 0
        self._pub_truth = self.create_publisher(JointState, '~/ground_truth',
                                                common.COMMAND_QOS)
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Float64MultiArray, '~/external_torque', self._on_torque,
                                 common.COMMAND_QOS)
        self._open_devices()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(1.0, self._publish_diagnostics)
        self._thread = threading.Thread(target=self._run, name='plant_sim', daemon=True)
        self._thread.start()
        self.get_logger().info(
            f'{self._config}: {len(self.plant.joints)} joints, {len(self.plant.actuators)} '
            f'actuators; regulators on {self._bus_args["interface"]}:'
            f'{self._bus_args["channel"]}; {self._sensor_target} at '
            f'{self.sensor.rate_hz:g} Hz; x{self._rtf:g} real time, step {self._step * 1e3:g} ms')

    # -- parameters ------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        d = common.declare
        config = d(self, 'config', '', 'Which plant: one_dof | index_finger | squse_hand | '
                   'path to a parameters YAML (the shipped configs set it)', read_only=True)
        if not config:
            raise common.ConfigError(
                "parameter 'config' is not set: start with --ros-args --params-file "
                '<share>/agonist_ros/config/<one_dof|index_finger|squse_hand>.yaml (or -p '
                'config:=one_dof)')
        p = common.declare_table(self, TOPOLOGY + can_params.CAN_PARAMETERS
                                 + can_params.LAYOUT_PARAMETERS + DEVICES)
        sim = self._declare_sim_fields()
        self._config = config
        self.plant = Plant.from_config(config, p['seed'], **sim)   # a name or a YAML path
        for what in ('joints', 'actuators'):
            given, mine = p[what], getattr(self.plant, what)
            if given and tuple(given) != tuple(mine):
                raise common.ConfigError(f"parameter '{what}' = {list(given)} differs from "
                                         f'the plant of config {config!r}: {list(mine)}')
        if p['initial_angles']:
            self.plant.reset(p['initial_angles'])     # raises ValueError naming the joints
        self._rtf, self._step = p['real_time_factor'], p['step']
        self._max_lag_allowed = p['max_lag']
        self._gt_period = 1.0 / p['ground_truth_rate_hz']
        fb = p['feedback_rate_hz']
        self._feedback_period = 1.0 / fb if fb > 0.0 else math.inf
        self._device_timeout = p['device_timeout']
        bus = can_params.bus_arguments(p)
        self._bus_args = {'interface': bus['interface'], 'channel': bus['channel'],
                          **bus['bus_kwargs']}
        self._layout = can_params.layout_from_parameters(p, len(self.plant.actuators))
        n = len(self.plant.joints)
        self._protocol = declare_protocol(self)
        self._canopen = canopen_layout(self) if self._protocol == 'canopen' else None
        data = TRACKER if n == 1 else GLOVE
        noise = d(self, 'sensor.noise_std', data.noise_std, 'Sensor noise, rad RMS', 0.0, 0.5,
                  read_only=True)
        latency = d(self, 'sensor.latency', data.latency, 'Sensor latency, s', 0.0, 1.0,
                    read_only=True)
        quantisation = d(self, 'sensor.quantisation', data.quantisation, 'Sensor resolution, '
                         'rad (glove_stream)', 0.0, 0.1, read_only=True)
        output = d(self, 'sensor.output', 'glove_stream', 'Where the simulated sensor reports: '
                   + ' | '.join(SENSOR_OUTPUTS), read_only=True,
                   constraints='one of: ' + ', '.join(SENSOR_OUTPUTS))
        if output not in SENSOR_OUTPUTS:
            raise common.ConfigError(f"parameter 'sensor.output' = {output!r} is not one of "
                                     f'{list(SENSOR_OUTPUTS)}')
        rate, self._open_sensor_output, self._sensor_target = SENSOR_OUTPUTS[output](
            self, data, noise, p['seed'])
        on_angles = output == 'glove_stream'   # the tracker adds its noise per sensor
        self.sensor = SensorModel(n, rate, noise if on_angles else 0.0, latency,
                                  quantisation if on_angles else 0.0, seed=p['seed'] + 1)
        if self._canopen is not None:   # the modules' TPDO event timer sets the rate
            self._feedback_period = (self._canopen.feedback_period if self._canopen.feedback
                                     else math.inf)

    def _declare_sim_fields(self) -> Dict[str, float]:
        """Declare ``sim.<field>`` where the configuration gives it; return those values."""
        sim = {}
        for name in SIM_FIELDS:
            key = f'sim.{name}'
            described = common.describe(
                f'Simulator parameter {name} (agonist_ros.sim.parameters; default '
                f'{float(getattr(SimParameters(), name)):g})', read_only=True)
            # A parameter without a default holds the configuration's value, if any; it is
            # declared again read-only (it acts at start only) where there is one.
            value = common.declare_double_tolerant(self, key, Parameter.Type.DOUBLE,
                                                   common.describe(described.description))
            self.undeclare_parameter(key)
            if value is not None:
                sim[name] = self.declare_parameter(key, value, described,
                                                   ignore_override=True).value
        return sim

    def _validate_parameters(self, parameters: List[Parameter]) -> SetParametersResult:
        """Check live sets; answer success for names this node does not own."""
        for p in parameters:
            if p.name == 'real_time_factor':
                v = p.value
                if not isinstance(v, float) or not RTF_RANGE[0] <= v <= RTF_RANGE[1]:
                    return SetParametersResult(
                        successful=False, reason=f'real_time_factor = {v!r} must be a float '
                        f'in [{RTF_RANGE[0]}, {RTF_RANGE[1]}]')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: List[Parameter]) -> None:
        for p in parameters:
            if p.name == 'real_time_factor':
                self._rtf = float(p.value)     # the thread re-bases its clock on change

    # -- devices ---------------------------------------------------------------------------
    def _open_devices(self) -> None:
        try:
            if self._canopen is not None:   # (the raw layout does not load canopen)
                from agonist_ros.sim.canopen_device import CanopenRegulatorEmulator
                self.regulators = CanopenRegulatorEmulator(self._bus_args, self._canopen,
                                                           len(self.plant.actuators))
            else:
                self.regulators = RegulatorEmulator(self._bus_args, self._layout,
                                                    len(self.plant.actuators),
                                                    device_timeout=self._device_timeout)
        except (can.CanError, OSError, ValueError) as exc:
            raise common.ConfigError(
                f"cannot open the CAN bus of parameters 'can.interface' = "
                f"{self._bus_args['interface']!r}, 'can.channel' = {self._bus_args['channel']!r}"
                f': {type(exc).__name__}: {exc}') from exc
        try:
            self.sensor_output = self._open_sensor_output()
        except (OSError, ValueError):
            self.regulators.close()
            raise

    def close(self) -> None:
        """Stop the integration thread and close the bus and the sensor socket (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.regulators.close()
        self.sensor_output.close()

    def destroy_node(self):
        """Close the devices, then destroy the node."""
        self.close()
        return super().destroy_node()

    # -- the integration thread ------------------------------------------------------------
    def _run(self) -> None:
        plant, sensor = self.plant, self.sensor
        step = self._step
        rtf = self._rtf
        sim = plant.t                                   # the timeline, in whole steps
        wall0, sim0 = time.monotonic(), sim
        next_feedback = next_truth = sim
        last_stamp = None
        timeouts = vented = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._rtf != rtf:                        # live change: re-base the clock
                rtf, wall0, sim0 = self._rtf, now, sim
            target = sim0 + (now - wall0) * rtf
            lag = (target - sim - step) / rtf           # wall s behind the due time
            if lag > max(2.0 * step / rtf, OVERRUN_LAG):
                self._counts['overruns'] += 1
            if lag > self._max_lag_allowed:             # cannot catch up: drop, and say so
                with self._lock:
                    self._dropped += target - sim - step
                    self._counts['resyncs'] += 1
                wall0, sim0 = now, sim + step
                target = sim0
            self._max_lag = max(self._max_lag, lag)
            commanded, _ = self.regulators.commanded()
            if self._device_timeout > 0.0 and self._canopen is None:
                timeouts, vented = self._report_timeouts(timeouts, vented)
            try:
                plant.set_commands(commanded)
            except ValueError as exc:
                self._error('command_errors', f'setpoints refused: {exc}')
            t0 = time.perf_counter()
            while sim + step <= target + 1e-9 and not self._stop.is_set():
                if time.perf_counter() - t0 > SLICE:    # bounded slices: publish, check
                    break
                plant.advance(step)
                sim += step
                self._counts['steps'] += 1
                if sensor.due(sim):
                    sensor.sample(sim, plant.angles)
                angles, stamp = sensor.reading(sim)
                if stamp is not None and stamp != last_stamp:
                    last_stamp = stamp
                    self._send_glove(angles, stamp)
            self._cost += time.perf_counter() - t0
            self._sim_time = sim
            if sim >= next_truth:
                next_truth = sim + self._gt_period
                self._publish_truth()
            if sim >= next_feedback:
                next_feedback = sim + self._feedback_period * rtf
                self._send_feedback()
            wake = wall0 + (sim + step - sim0) / rtf
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def _on_torque(self, msg: Float64MultiArray) -> None:
        try:
            self.plant.set_external_torque(list(msg.data))
        except ValueError as exc:
            self._error('torque_errors', f'external torque refused: {exc}')
            self.get_logger().warning(f'external torque refused: {exc}',
                                      throttle_duration_sec=1.0)

    def _report_timeouts(self, timeouts: int, vented: int):
        now_timeouts, now_vented = self.regulators.timeout_state()
        if now_timeouts > timeouts:
            self.get_logger().warning(
                f'regulators: no command frame for device_timeout {self._device_timeout} s on '
                f'{now_timeouts - timeouts} board(s): venting their channels (setpoint 0 MPa); '
                f'{now_vented} of {self.regulators.codec.n_frames} boards vented')
        elif now_vented < vented and now_vented == 0:
            self.get_logger().info('regulators: command frames again on every board')
        return now_timeouts, now_vented

    def _error(self, counter: str, text: str) -> None:
        with self._lock:
            self._counts[counter] += 1
            self._last_error = text

    def _send_glove(self, angles: np.ndarray, stamp: float) -> None:
        try:
            self.sensor_output.send_angles(angles, device_time=stamp)
            self._counts['glove_packets'] += 1
        except (OSError, ValueError) as exc:
            self._error('glove_errors', f'sensor send failed: {exc}')

    def _send_feedback(self) -> None:
        try:
            if self._canopen is not None:
                self._counts['feedback_frames'] += self.regulators.send_feedback(
                    self.plant.pressures)
                return
            if self._layout.feedback_base_id is None:
                return
            self.regulators.send_feedback(self.plant.pressures)
            self._counts['feedback_frames'] += self.regulators.codec.n_frames
        except (can.CanError, OSError, ValueError) as exc:
            self._error('feedback_errors', f'feedback send failed: {exc}')

    def _publish_truth(self) -> None:
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(self.plant.joints)
        msg.position = self.plant.angles.tolist()
        msg.velocity = self.plant.velocities.tolist()
        try:
            self._pub_truth.publish(msg)
        except Exception as exc:    # context shutting down under the thread
            if not self._stop.is_set():
                self._error('command_errors', f'ground truth publish failed: {exc}')

    # -- diagnostics -----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        with self._lock:
            c = dict(self._counts)
            dropped, last_error = self._dropped, self._last_error
        wall = max(now - self._window_start, 1e-9)
        sim_t = self._sim_time
        achieved = (sim_t - self._window_sim) / wall
        load = self._cost / wall
        max_lag = self._max_lag
        self._window_start, self._window_sim, self._cost, self._max_lag = now, sim_t, 0.0, 0.0
        new_overruns = c['overruns'] - self._reported_overruns
        self._reported_overruns = c['overruns']
        warnings = []
        if c['glove_errors'] or c['feedback_errors'] or c['command_errors'] or \
                c['torque_errors']:
            warnings.append(last_error)
        reg = self.regulators.stats()
        if reg.get('boards_vented'):
            warnings.append(f"{reg['boards_vented']} regulator board(s) vented: no command "
                            f'frame for device_timeout {self._device_timeout} s')
        if new_overruns:
            warnings.append(
                f'behind the clock: {new_overruns} overruns in the last {wall:.2g} s, '
                f'x{achieved:.3g} of x{self._rtf:g} real time, {dropped:.3g} s dropped so far')
        level = common.WARN if warnings else common.OK
        message = '; '.join(warnings) or f'running at x{achieved:.3g} real time'
        pairs = [('config', self._config), ('sim_time', sim_t),
                 ('real_time_factor', self._rtf), ('achieved_real_time_factor', achieved),
                 ('load', load), ('max_lag_ms', max_lag * 1e3), ('dropped_sim_time', dropped),
                 ('regulator_frames', reg['frames']), ('malformed_frames', reg['malformed']),
                 ('foreign_frames', reg['foreign']),
                 ('receive_errors', reg['receive_errors']),
                 ('receive_filter', reg['receive_filter']),
                 ('last_error', last_error), ('protocol', self._protocol)] + list(c.items())
        if 'nmt' in reg:   # canopen: the emulated modules' side
            pairs += [(f'module.{n}.nmt', state) for n, state in reg['nmt'].items()]
            pairs += [('vent_events', reg['vent_events']), ('emcy_sent', reg['emcy_sent'])]
        else:   # raw: the boards' device timeout
            pairs += [('device_timeout', self._device_timeout),
                      ('device_timeouts', reg['device_timeouts']),
                      ('boards_vented', reg['boards_vented'])]
        self._pub_diag.publish(common.diagnostic_array(
            self, [common.status(self, level, message, pairs)]))


def main(args=None) -> int:
    """Run the node (``ros2 run agonist_ros plant_sim``)."""
    common.parse_cli(args, __doc__.strip().split('\n')[0] + '\n\n' + (
        'Parameters: config (one_dof | index_finger | squse_hand | YAML path; set by the '
        'shipped configs), seed, real_time_factor, step, max_lag, ground_truth_rate_hz, '
        'initial_angles, can.{interface, channel, bitrate, port}, layout.protocol (raw | '
        'canopen), layout.*, canopen.*, feedback_rate_hz, device_timeout (raw: the boards '
        'vent after this long without a command frame; default 0.25 s, 0 = hold), '
        'sensor.{output, noise_std, latency, quantisation}, glove.{host, port, rate_hz} '
        '(glove_stream), tracker.{' + ', '.join(p[0] for p in tracker_standin.SIM_PARAMETERS)
        + '}, tracker.<joint>.{' + ', '.join(p[0] for p in tracker_standin.SIM_JOINT_PARAMETERS)
        + '} (atc3dg), sim.<field>.\n'
        'Topics: ~/ground_truth (out, sensor_msgs/JointState); ~/external_torque (in, '
        'std_msgs/Float64MultiArray, N m per joint, positive extends).'),
        epilog=common.params_epilog('plant_sim', 'seed:=3'))
    common.init_or_exit('plant_sim', args)
    node = common.build_or_exit('plant_sim', PlantSimNode)
    return common.spin_nodes([node])


if __name__ == '__main__':
    sys.exit(main())
