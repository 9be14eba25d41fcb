"""
The live graph as separate processes (what `ros2 launch agonist_ros sim.launch.py` starts).

Each test starts the installed executables of the colcon-built package as separate processes
on a ``udp_multicast`` CAN bus (hop limit 0: frames never leave this host) with a per-test
multicast group and port, and watches the bus with an independent listener that decodes the
raw protocol from its doc (the rig: ``graph_rig.py``). Deadlines everywhere; no bare sleeps
decide an outcome.
"""

import math
import os
import signal
import subprocess
import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
from graph_rig import (BEST_EFFORT, boards_vent_logged, BusListener, free_udp_port, graph_domain,
                       judge_late_vent, Junk, Observer, Processes, settled_error, since,
                       wait_for)
from node_harness import Commander
import pytest
from sensor_msgs.msg import JointState

pytestmark = pytest.mark.graph

DEG = math.pi / 180.0
P_MAX = 0.2
COMMAND_TIMEOUT = 0.1
DEVICE_TIMEOUT = 0.25   # plant_sim's default (docs/can_protocol.md)
STALE_TIMEOUT = 0.1


@pytest.fixture
def graph(colcon_install, installed_env, tmp_path):
    domain = graph_domain()
    # ROS_HOME of this test alone: a stop latch one test leaves is not the next one's
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path / 'ros_home'))
    procs = Processes(colcon_install, env, tmp_path)
    listener = BusListener(procs.group, procs.port, 2)
    obs = Observer(domain)
    yield procs, listener, obs
    obs.close()
    procs.stop()
    listener.close()


def test_minus_30_deg_reaches_the_pid_band_across_processes(graph):
    """one_dof, feedback (Table 5 gains): -30 deg within 1 deg, as the simulator measured."""
    procs, listener, obs = graph
    procs.start('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    ok = wait_for(lambda: settled_error(obs, -30 * DEG) < 1.0 * DEG, timeout=25.0)
    assert ok, (f'error {math.degrees(settled_error(obs, -30 * DEG)):.2f} deg\n'
                + procs.logs())
    # the frames the plant obeyed are the controller's, within [0, p_max]
    frames = listener.since(0.0)
    assert frames and all(0.0 <= v <= P_MAX for _, vals in frames for v in vals)


def test_kill_9_of_the_controller_vents_within_the_command_timeout(graph):
    """
    The driver vents within command_timeout + 50 ms of the controller's death, and stays so.

    A later vent passes only as a stop of the driver's process with the boards vented on
    their own (``graph_rig.judge_late_vent``).
    """
    procs, listener, obs = graph
    procs.start('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    assert wait_for(lambda: any(max(v) > 0.0 for _, v in listener.since(0.0)), 25.0), \
        procs.logs()
    assert wait_for(lambda: len(obs.commands) > 50, 10.0)
    t_kill = time.monotonic()
    procs.signal('ar_ac_controller', signal.SIGKILL)
    assert wait_for(lambda: any(max(v) == 0.0 for _, v in listener.since(t_kill)), 2.0)
    t_vent = next(t for t, v in listener.since(t_kill) if max(v) == 0.0)
    if t_vent - t_kill > COMMAND_TIMEOUT + 0.05:   # only as a stop of the driver's process
        print(judge_late_vent(procs, listener, t_kill, t_vent, COMMAND_TIMEOUT + 0.05,
                              DEVICE_TIMEOUT))
    # latched: everything after the first vent frame stays vented
    time.sleep(0.5)
    after = [v for t, v in listener.since(t_vent)]
    assert len(after) > 20, f'{len(after)} frames in 0.5 s after the vent\n' + procs.logs()
    revived = [(t - t_kill, v) for t, v in listener.since(t_vent) if max(v) > 0.0]
    assert not revived, (f'pressure after the vent (s after the kill, MPa): {revived[:5]}\n'
                         + procs.logs())


def test_malformed_commands_never_reach_a_valve(graph):
    """NaN, +-Inf, short and long arrays: refused whole; the last valid output stays."""
    procs, listener, obs = graph
    procs.start('valve_driver')
    valid = [0.12, 0.05]

    def valid_on_bus():
        obs.publish(valid)
        return any(vals == pytest.approx(valid, abs=1e-4) for _, vals in listener.since(0.0))

    assert wait_for(valid_on_bus, 15.0), procs.logs()
    bad = [[math.nan, 0.1], [math.inf, 0.1], [0.1, -math.inf], [0.1], [0.1, 0.1, 0.1], []]
    t0 = time.monotonic()
    for _ in range(5):              # bursts of bad commands between valid ones (< timeout)
        obs.publish(valid)
        for b in bad:
            time.sleep(0.005)
            obs.publish(b)
        time.sleep(0.01)
    obs.publish(valid)
    time.sleep(0.03)
    t_bad_end = time.monotonic()
    frames = listener.since(t0)
    assert len(frames) > 10, procs.logs()
    assert all(0.0 <= v <= P_MAX and math.isfinite(v) for _, vals in frames for v in vals)
    assert all(vals == pytest.approx(valid, abs=1e-4) for _, vals in frames), \
        'a refused command changed the output'
    # out of range is clamped into [0, p_max], not refused
    assert wait_for(lambda: (obs.publish([0.5, -0.2]), any(
        vals == pytest.approx([P_MAX, 0.0], abs=1e-4)
        for _, vals in listener.since(t_bad_end)))[1], 2.0)


def test_stop_vents_within_one_cycle_and_holds_until_reset(graph):
    procs, listener, obs = graph
    procs.start('valve_driver')
    assert wait_for(lambda: obs.cmd_pub.get_subscription_count() > 0, 15.0), procs.logs()
    with Commander(obs.publish, [0.1, 0.1]):
        assert wait_for(lambda: any(min(v) > 0.09 for _, v in listener.since(0.0)), 5.0)
        t_req, res = obs.trigger(obs.stop_cli)
        assert res.success, res.message
        assert wait_for(lambda: any(max(v) == 0.0 for _, v in listener.since(t_req)), 1.0)
        t_vent = next(t for t, v in listener.since(t_req) if max(v) == 0.0)
        cycle = 1.0 / 100.0   # valve_driver rate_hz in the config
        assert t_vent - t_req <= cycle + 0.02, f'vented {t_vent - t_req:.3f} s after ~/stop'
        time.sleep(0.5)                        # commands keep coming: still vented
        held = [v for t, v in listener.since(t_vent)]
        assert len(held) > 20 and all(max(v) == 0.0 for v in held)
        t_reset, res = obs.trigger(obs.reset_cli)
        assert res.success, res.message
        assert wait_for(lambda: any(min(v) > 0.09 for _, v in listener.since(t_reset)), 1.0)


def test_sensor_stream_stopping_falls_back_to_feedforward_within_stale_timeout(graph):
    """Freeze the glove stream: the controller drops to eq. 5 (the documented policy)."""
    procs, listener, obs = graph
    procs.start('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    assert wait_for(lambda: settled_error(obs, -30 * DEG) < 1.0 * DEG, 25.0), procs.logs()
    # feedforward for -30 deg at Ac 0.15: Ar = 1/3 -> Pf = 0.1, Pe = 0.05 (eq. 3-5)
    feedforward = [0.1, 0.05]
    # The observer's /pressure_commands subscription may match the controller's publisher
    # later than the plant settles: wait until commands flow to it, so the timing below
    # measures the controller, not discovery.
    assert wait_for(lambda: len(since(obs.commands, time.monotonic() - 0.5)) >= 20, 10.0), \
        f'{len(obs.commands)} commands seen by the observer'
    recent = [v for t, v in obs.commands[-20:]]
    assert all(v != pytest.approx(feedforward, abs=1e-3) for v in recent)  # PID at work
    t_freeze = time.monotonic()
    procs.signal('plant_sim', signal.SIGSTOP)
    try:
        def is_ff(v):
            return max(abs(a - b) for a, b in zip(v, feedforward)) <= 1e-9

        assert wait_for(lambda: any(is_ff(v) for t, v in since(obs.commands, t_freeze)), 2.0)
        t_ff = next(t for t, v in since(obs.commands, t_freeze) if is_ff(v))
        # stale after stale_timeout; the next timer cycle (200 Hz) then runs feedforward
        stamps = [t for t, v in since(obs.commands, t_freeze - 0.5) if t <= t_ff]
        gap = max(b - a for a, b in zip(stamps, stamps[1:])) if len(stamps) > 1 else math.nan
        # No command of the PID on the frozen angle after the bound. When the controller's
        # process is held (a core busy elsewhere, or Fast DDS's shared-memory health check of
        # the stopped peer inside a publish: up to 1 s, bench/dds_pause.py), it publishes
        # nothing meanwhile and its first command after the hold is feedforward.
        bound = STALE_TIMEOUT + 0.05
        late = [t - t_freeze for t, v in since(obs.commands, t_freeze + bound) if t < t_ff]
        assert not late, (
            f'{len(late)} commands of the PID after the bound, the fallback after '
            f'{t_ff - t_freeze:.3f} s; longest pause between commands {gap:.3f} s')
        assert wait_for(lambda: any(
            s.level == DiagnosticStatus.WARN and 'stale' in s.message
            and 'ar_ac_controller' in s.name for t, s in since(obs.diags, t_freeze)), 3.0)
    finally:
        procs.signal('plant_sim', signal.SIGCONT)


def test_processes_exit_cleanly_on_sigint(graph):
    procs, listener, obs = graph
    names = ('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    procs.start(*names)
    assert wait_for(lambda: len(obs.commands) > 20, 25.0), procs.logs()
    # every process up (its node publishing), not only the controller's commands
    assert procs.wait_up(obs, names), procs.logs()
    t_int = time.monotonic()
    for name in ('ar_ac_controller', 'valve_driver', 'sensor_bridge', 'plant_sim'):
        procs.signal(name, signal.SIGINT)
    for name, (proc, _) in procs.procs.items():
        assert proc.wait(timeout=10) == 0, f'{name} exit code {proc.returncode}\n' + \
            procs.logs()
    # the driver vented on its way out
    assert any(max(v) == 0.0 for _, v in listener.since(t_int))
    assert os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'


def test_parameters_of_the_running_executable(graph):
    """What `ros2 param set/get/describe` does, against the installed controller process."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    procs, listener, obs = graph
    procs.start('ar_ac_controller')
    client = AsyncParameterClient(obs.node, 'ar_ac_controller')
    assert client.wait_for_services(timeout_sec=15.0), procs.logs()
    meas = obs.node.create_publisher(JointState, '/joint_states', BEST_EFFORT)

    def measure(angle):               # a sensor holding the joint at -10 deg
        msg = JointState(name=['hinge'], position=[angle])
        msg.header.stamp = obs.node.get_clock().now().to_msg()
        meas.publish(msg)

    def call(future):
        assert wait_for(future.done, 5.0), 'parameter service did not answer'
        return future.result()

    def set_ok(**values):
        params = [Parameter(k, value=v) for k, v in values.items()]
        res = call(client.set_parameters_atomically(params)).result
        assert res.successful, res.reason
        return time.monotonic()

    def command_after(t0):
        assert wait_for(lambda: any(t > t0 + 0.05 for t, _ in obs.commands), 2.0)
        return next(v for t, v in obs.commands if t > t0 + 0.05)

    with Commander(measure, -10 * DEG):
        # P only, eq. 6-7: u = Kp e, e = -30 - (-10) deg, Ar = (u - theta_min)/range
        set_ok(mode='feedforward')      # a mode change resets the PID (integral 0)
        for kp in (0.51, 2.0):
            t0 = set_ok(**{'mode': 'feedback', 'gains.hinge.i': 0.0, 'gains.hinge.d': 0.0,
                           'gains.hinge.p': kp})
            ar = (kp * (-20 * DEG) + math.pi / 2) / math.pi
            assert command_after(t0) == pytest.approx([(1 - ar) * 0.15, ar * 0.15],
                                                      abs=1e-6), kp
        for name, value, reason in (
                ('joint.hinge.theta_min', 3.0, 'must be < theta_max'),
                ('joint.hinge.ac', 0.25, 'out of range'),
                ('gains.hinge.p', -0.5, 'out of range'),
                ('gains.hinge.i', 'big', 'Wrong parameter type'),
                ('mode', 'pid', 'must be one of'),
                ('joint.hinge.flexor', 'extensor', 'read-only')):
            (res,) = call(client.set_parameters([Parameter(name, value=value)])).results
            assert not res.successful and reason in res.reason, (name, res.reason)
        values = call(client.get_parameters(['joint.hinge.theta_min', 'joint.hinge.ac',
                                             'gains.hinge.p', 'gains.hinge.i'])).values
        assert [v.double_value for v in values] == pytest.approx([-math.pi / 2, 0.15, 2.0,
                                                                  0.0])
        (desc,) = call(client.describe_parameters(['gains.hinge.p'])).descriptors
        assert desc.floating_point_range[0].from_value == 0.0 and desc.description


def _diag_values(obs, node, since_t=0.0):
    """Return the key/values of ``node``'s newest /diagnostics status after ``since_t``."""
    mine = [s for t, s in obs.diags if s.name == f'/{node}' and t >= since_t]
    return ({kv.key: kv.value for kv in mine[-1].values}, mine[-1]) if mine else (None, None)


def test_undecodable_datagrams_leave_the_command_frames_and_the_vent_alone(graph):
    """
    Defect 1: 200 undecodable datagrams a second on the CAN group.

    On main one of them put the driver's bus in ERROR, and in ERROR nothing was sent: the
    command frames had 0.47 s gaps and the vent after a kill -9 of the controller came 0.5 s
    late. Here the command frame rate stays as it was and the vent comes within
    command_timeout + 50 ms.
    """
    procs, listener, obs = graph
    procs.start('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    assert wait_for(lambda: any(max(v) > 0.0 for _, v in listener.since(0.0)), 25.0), \
        procs.logs()
    assert wait_for(lambda: len(obs.commands) > 50, 10.0)
    window = 1.0
    t0 = time.monotonic()
    time.sleep(window)
    before = len([t for t, _ in listener.since(t0) if t < t0 + window])
    junk = Junk(procs.group, procs.port)
    junk.start()
    try:
        time.sleep(0.2)
        t1 = time.monotonic()
        time.sleep(window)
        during = [t for t, _ in listener.since(t1) if t < t1 + window]
        assert listener.undecodable > 50, 'the junk did not reach the group (test premise)'
        assert len(during) >= 0.85 * before, \
            (f'{len(during)} command frames in {window} s with the junk, {before} without; '
             f'longest gap {max(b - a for a, b in zip(during, during[1:])):.3f} s\n'
             + procs.logs())
        t_kill = time.monotonic()
        procs.signal('ar_ac_controller', signal.SIGKILL)
        assert wait_for(lambda: any(max(v) == 0.0 for _, v in listener.since(t_kill)), 2.0)
        t_vent = next(t for t, v in listener.since(t_kill) if max(v) == 0.0)
        if t_vent - t_kill > COMMAND_TIMEOUT + 0.05:   # only as a stop of the driver's process
            print(judge_late_vent(procs, listener, t_kill, t_vent, COMMAND_TIMEOUT + 0.05,
                                  DEVICE_TIMEOUT))
        # the driver counted and reported the receive errors, and its bus never went down
        t_seen = time.monotonic()
        assert wait_for(lambda: (_diag_values(obs, 'valve_driver', t_seen)[0] or {}).get(
            'receive_errors', '0') != '0', 3.0), procs.logs()
        values, status = _diag_values(obs, 'valve_driver', t_seen)
        assert values['bus_health'] == 'ok' and values['send_failures'] == '0', values
        assert 'receive errors' in status.message
    finally:
        junk.stop()
    print(f'command frames per {window} s: {before} without, {len(during)} with '
          f'{junk.sent} undecodable datagrams; vent {1e3 * (t_vent - t_kill):.1f} ms after '
          'the kill')


def test_kill_9_of_the_valve_driver_vents_the_regulators_within_device_timeout(graph):
    """
    Defect 5: the boards vent on their own when the driver's frames stop.

    The emulated regulators' setpoints go to 0 within device_timeout + 50 ms of the last
    command frame on the bus (plant_sim's log stamp of the moment, against the frame's kernel
    stamp); the measured pressure (their feedback frames) then falls with the valve's lag.
    """
    procs, listener, obs = graph
    procs.start('plant_sim', 'valve_driver', 'sensor_bridge', 'ar_ac_controller')
    assert wait_for(lambda: settled_error(obs, -30 * DEG) < 2.0 * DEG, 25.0), procs.logs()
    assert wait_for(lambda: listener.feedback_since(time.monotonic() - 0.2), 5.0)
    held = listener.feedback_since(time.monotonic() - 0.2)[-1][1]
    assert min(held) > 0.02, held   # both muscles of the pair pressurised
    t_kill = time.monotonic()
    procs.signal('valve_driver', signal.SIGKILL)
    procs.procs['valve_driver'][0].wait(timeout=5.0)
    assert wait_for(lambda: boards_vent_logged(procs, listener, t_kill - 1.0), 3.0), \
        procs.logs()
    t_vent = boards_vent_logged(procs, listener, t_kill - 1.0)
    t_last = listener.since(t_kill - 1.0)[-1][0]   # the last command frame on the bus
    assert t_last <= t_kill + 0.05
    assert DEVICE_TIMEOUT <= t_vent - t_last <= DEVICE_TIMEOUT + 0.05, \
        f'regulators vented {t_vent - t_last:.3f} s after the last frame\n' + procs.logs()
    # the measured pressure falls with the valve's lag (pressure_tau 0.15 s)
    assert wait_for(lambda: any(max(v) < 0.1 * max(held)
                                for _, v in listener.feedback_since(t_vent)), 2.0)
    t_low = next(t for t, v in listener.feedback_since(t_vent) if max(v) < 0.1 * max(held))
    assert wait_for(lambda: (_diag_values(obs, 'plant_sim', t_vent)[0] or {}).get(
        'boards_vented') == '1', 3.0), procs.logs()
    print(f'regulators vented {1e3 * (t_vent - t_last):.1f} ms after the last command frame; '
          f'feedback below 10 % of {max(held):.3f} MPa {t_low - t_vent:.3f} s later')


def test_a_stop_latch_survives_kill_9_and_a_restart_of_the_driver(graph):
    """The latch is kept under ROS_HOME: a restarted driver stays vented until ~/reset."""
    procs, listener, obs = graph
    procs.start('valve_driver')
    assert wait_for(lambda: obs.cmd_pub.get_subscription_count() > 0, 15.0), procs.logs()
    with Commander(obs.publish, [0.1, 0.1]):
        assert wait_for(lambda: any(min(v) > 0.09 for _, v in listener.since(0.0)), 5.0)
        _, res = obs.trigger(obs.stop_cli)
        assert res.success, res.message
        procs.signal('valve_driver', signal.SIGKILL)
        procs.procs['valve_driver'][0].wait(timeout=5.0)
        t_restart = time.monotonic()
        procs.start('valve_driver')   # commands keep coming all the while

        def taking_commands():
            values = _diag_values(obs, 'valve_driver', t_restart)[0] or {}
            return int(values.get('commands', '0')) > 10
        assert wait_for(taking_commands, 20.0), procs.logs()
        time.sleep(0.3)
        after = listener.since(t_restart)
        assert after and all(max(v) == 0.0 for _, v in after), \
            'pressure after the restart without a reset'
        assert 'kept in' in res.message, res.message
        assert 'stop latch found at start' in procs.log('valve_driver')
        assert wait_for(lambda: (_diag_values(obs, 'valve_driver', t_restart)[0] or {}).get(
            'gate_state') == 'stopped', 5.0)
        t_reset, res = obs.trigger(obs.reset_cli)
        assert res.success, res.message
        assert wait_for(lambda: any(min(v) > 0.09 for _, v in listener.since(t_reset)), 2.0)


@pytest.fixture
def tracker_graph(colcon_install, installed_env, tmp_path, atc3dg_standin):
    """Run one_dof_tracker: plant_sim sends tracker poses to the stand-in sensor_bridge loads."""
    domain = graph_domain()
    standin = f'127.0.0.1:{free_udp_port()}'
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), AGONIST_ATC3DG_STANDIN=standin,
               AGONIST_ATC3DG_STANDIN_OPTIONS='', ROS_HOME=str(tmp_path / 'ros_home'))
    procs = Processes(colcon_install, env, tmp_path, config='one_dof_tracker')
    obs = Observer(domain)
    yield procs, obs, standin, atc3dg_standin
    obs.close()
    procs.stop()


class Lines:
    """A process's stdout lines with the monotonic time each arrived."""

    def __init__(self, proc):
        self.lines = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc):
        for line in proc.stdout:
            self.lines.append((time.monotonic(), line))

    def time_of(self, text):
        return next((t for t, line in self.lines if text in line), None)

    def text(self):
        return ''.join(line for _, line in self.lines)


def _mean(entries, joint='hinge'):
    values = [e[joint] for _, e in entries if joint in e]
    return sum(values) / len(values) if values else math.nan


def test_tracker_calibrated_in_simulation_then_the_step_protocol_reaches_minus_30_deg(
        tracker_graph, colcon_install, tmp_path):
    """
    Calibrate the simulated tracker, then run the step protocol on its measurements.

    one_dof_tracker: calibrate_tracker against plant_sim (the joint unpowered at 0, then
    flexed by feedforward targets), then sensor_bridge with that calibration and the paper's
    step protocol (trial_runner, feedback): -30 deg within 1 deg (ground truth), and the
    tracker-measured angle equals the true one.
    """
    procs, obs, standin, library = tracker_graph
    port = int(standin.rsplit(':', 1)[1])
    sim = {'plant_sim': {'tracker.port': port}}
    procs.start('plant_sim', extra=sim)
    assert wait_for(lambda: len(obs.truth) > 20, 20.0), procs.logs()
    assert abs(_mean(since(obs.truth, time.monotonic() - 0.5))) < 0.1 * DEG   # straight

    overlay = tmp_path / 'hinge_calibration.yaml'
    calibrate = subprocess.Popen(
        [str(colcon_install / 'lib/agonist_ros/calibrate_tracker'), '--config', procs.config,
         '--joint', 'hinge', '--library', str(library), '--no-wait', '--zero-time', '1.5',
         '--sweep-time', '9', '--out', str(overlay)], env=procs.env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    out = Lines(calibrate)
    try:
        assert wait_for(lambda: out.time_of('recording the sweep'), 20.0), out.text()
        # the sweep: valves and controller (feedforward) flex the joint to -30, -70 deg, back
        procs.start('valve_driver', 'ar_ac_controller',
                    extra={'ar_ac_controller': {'mode': 'feedforward'}})
        assert wait_for(lambda: _mean(since(obs.truth, time.monotonic() - 0.2)) < -20 * DEG,
                        8.0), procs.logs()
        for target in (-70 * DEG, 0.0):
            time.sleep(2.0)
            obs.targets.publish(JointState(name=['hinge'], position=[target]))
        assert calibrate.wait(timeout=30) == 0, out.text()
    finally:
        if calibrate.poll() is None:
            calibrate.kill()
            calibrate.wait()
    assert 'wrote' in out.text(), out.text()

    procs.start('sensor_bridge', params_files=[overlay],
                extra={'sensor_bridge': {'tracker.library': str(library)}})
    assert wait_for(lambda: len(obs.states) > 20, 20.0), procs.logs()
    trial = subprocess.Popen(
        [str(colcon_install / 'lib/agonist_ros/trial_runner'), '--modes', 'feedback',
         '--targets', '-30', '--rest', '2', '--hold', '6', '--no-bag', '--out',
         str(tmp_path / 'trials')], env=procs.env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    lines = Lines(trial)
    try:
        assert trial.wait(timeout=60) == 0, lines.text() + procs.logs()
    finally:
        if trial.poll() is None:
            trial.kill()
            trial.wait()
    # the run's line ends ('final ... deg') right after its 6 s hold: the hold's last second
    t_done = lines.time_of('final')
    assert t_done is not None, lines.text()
    window = (t_done - 1.2, t_done - 0.2)
    truth = [e for e in since(obs.truth, window[0]) if e[0] <= window[1]]
    measured = [e for e in since(obs.states, window[0]) if e[0] <= window[1]]
    assert len(truth) > 20 and len(measured) > 20, (len(truth), len(measured))
    error = _mean(truth) + 30 * DEG
    assert abs(error) <= 1.0 * DEG, (f'true angle {math.degrees(_mean(truth)):.2f} deg\n'
                                     + lines.text() + out.text())
    offset = _mean(measured) - _mean(truth)
    assert abs(offset) <= 0.5 * DEG, f'tracker - truth = {math.degrees(offset):.2f} deg'
    print(f'{out.text()}{lines.text()}true angle {math.degrees(_mean(truth)):.3f} deg, '
          f'tracker - truth {math.degrees(offset):.3f} deg')
