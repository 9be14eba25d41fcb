"""
The canopen layout across processes: valve_driver and plant_sim's emulated CiA 401 modules.

The executables run as in test_graph.py (the rig of graph_rig.py: udp_multicast, hop limit 0,
a group and port per test), with ``layout.protocol: canopen`` on both sides. An independent
observer in this process sees every frame with its kernel receive stamp and asks the modules
over SDO (its own ``canopen`` client), so the device side is checked by the device's own
answers.
"""

import math
import signal
import threading
import time

from agonist_ros.devices.canopen_layout import CanopenLayout, plan_modules, resolve_eds
import can
import canopen
from diagnostic_msgs.msg import DiagnosticStatus
from graph_rig import (clock_offset, graph_domain, Observer, Processes, settled_error, since,
                       wait_for)
from node_harness import StallProbe, values_of
import pytest

pytestmark = pytest.mark.graph

DEG = math.pi / 180.0

CANOPEN = {'layout.protocol': 'canopen'}
CONSUMER_TIMEOUT = 0.1     # canopen.consumer_timeout (default): the modules' watch of the PC
MODULE_TIMEOUT = 0.1       # canopen.module_timeout (default): the driver's watch of a module
PC_HEARTBEAT = 0x700 + 127
MODULE = 2


class CanopenObserver(can.Listener):
    """Every frame with its kernel stamp (monotonic clock), and an SDO client of module 2."""

    def __init__(self, group, port):
        bus = can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0,
                      receive_own_messages=False)
        self.frames = []
        self._lock = threading.Lock()
        self._offset = clock_offset()
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.listeners.append(self)
        self.node = canopen.RemoteNode(MODULE, resolve_eds(''))
        self.network.add_node(self.node)
        self.network.connect()

    def on_message_received(self, msg):
        with self._lock:
            self.frames.append((msg.timestamp - self._offset, msg.arbitration_id,
                                bytes(msg.data)))

    def on_error(self, exc):
        time.sleep(0.05)

    def of(self, can_id, t0=-math.inf):
        with self._lock:
            return [(t, d) for t, i, d in since(self.frames, t0) if i == can_id]

    def read(self, index, sub=None):
        obj = self.node.sdo[index]
        return (obj if sub is None else obj[sub]).raw

    def close(self):
        self.network.disconnect()


@pytest.fixture
def co_graph(colcon_install, installed_env, tmp_path):
    domain = graph_domain()
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path / 'ros_home'))
    procs = Processes(colcon_install, env, tmp_path)
    observer = CanopenObserver(procs.group, procs.port)
    obs = Observer(domain)
    yield procs, observer, obs
    obs.close()
    procs.stop()
    observer.close()


def _start_all(procs, plant_sim=None):
    procs.start('plant_sim', extra={'plant_sim': {**CANOPEN, **(plant_sim or {})}})
    procs.start('valve_driver', 'sensor_bridge', 'ar_ac_controller',
                extra={'valve_driver': CANOPEN})


def _operational(observer, t0=-math.inf):
    beats = observer.of(0x700 + MODULE, t0)
    return bool(beats) and beats[-1][1][0] == 0x05


def _pressurised(observer, t0=-math.inf):
    rpdos = observer.of(0x200 + MODULE, t0)
    return bool(rpdos) and int.from_bytes(rpdos[-1][1][:2], 'little') > 0


def test_configure_leaves_the_modules_exactly_configured(co_graph):
    procs, observer, obs = co_graph
    _start_all(procs)
    assert wait_for(lambda: _operational(observer), 25.0), procs.logs()
    od = {MODULE: canopen.import_od(resolve_eds(''), MODULE)}
    plan, = plan_modules(CanopenLayout(), 2, od)
    for (index, sub), value in plan.final_values().items():
        entry = observer.node.sdo[index]
        got = (entry if index == 0x1017 else entry[sub]).raw
        assert got == value, f'0x{index:04X}:{sub:02X} = {got!r}, planned {value!r}'
    assert observer.read(0x1016, 1) == (127 << 16) | 100
    assert observer.read(0x6443, 1) == observer.read(0x6443, 2) == 1
    assert observer.read(0x6444, 1) == observer.read(0x6444, 2) == 0


def test_minus_30_deg_through_the_canopen_layout(co_graph):
    procs, observer, obs = co_graph
    _start_all(procs)
    ok = wait_for(lambda: settled_error(obs, -30 * DEG) < 1.0 * DEG, timeout=30.0)
    assert ok, (f'error {math.degrees(settled_error(obs, -30 * DEG)):.2f} deg\n'
                + procs.logs())
    assert observer.of(0x180 + MODULE), 'no TPDO feedback from the module'


def test_kill_9_of_the_valve_driver_the_modules_vent_within_the_consumer_time(co_graph):
    procs, observer, obs = co_graph
    _start_all(procs)
    assert wait_for(lambda: _pressurised(observer), 25.0), procs.logs()
    t_kill = time.monotonic()
    procs.signal('valve_driver', signal.SIGKILL)
    emcy = 0x80 + MODULE
    assert wait_for(lambda: observer.of(emcy, t_kill), 2.0), procs.logs()
    t_vent, data = observer.of(emcy, t_kill)[0]
    assert int.from_bytes(data[:2], 'little') == 0x8130       # heartbeat consumer error
    beats = observer.of(PC_HEARTBEAT)
    last_beat = max(t for t, _ in beats if t <= t_vent)
    assert last_beat <= t_kill + 0.005, 'the PC heartbeat outlived the kill'
    # the device's own reaction time, measured from the frames; then the bound from the kill
    assert t_vent - last_beat >= CONSUMER_TIMEOUT - 0.002, \
        f'vented {t_vent - last_beat:.3f} s after the last heartbeat: too early'
    assert t_vent - t_kill <= CONSUMER_TIMEOUT + 0.05, \
        f'vent {t_vent - t_kill:.3f} s after the kill\n' + procs.logs()
    # the outputs hold the error value 0x6444 (vent), as the module itself says
    assert observer.read(0x6411, 1) == observer.read(0x6411, 2) == 0
    assert wait_for(lambda: observer.of(0x700 + MODULE, t_vent + 0.001), 1.0)
    assert observer.of(0x700 + MODULE, t_vent + 0.001)[-1][1][0] == 0x7F   # pre-operational


def test_a_module_that_stops_its_heartbeat_errors_and_vents_the_driver(co_graph):
    procs, observer, obs = co_graph
    _start_all(procs)
    assert wait_for(lambda: _pressurised(observer), 25.0), procs.logs()
    # the observer hears the driver's /diagnostics (discovery done) before the fault
    assert wait_for(lambda: any(s.name.endswith('valve_driver') for _, s in obs.diags), 10.0)
    t0 = time.monotonic()
    observer.node.sdo[0x1017].raw = 0          # the module's heartbeat producer off
    assert wait_for(lambda: any(int.from_bytes(d[:2], 'little') == 0 and
                                int.from_bytes(d[2:4], 'little') == 0
                                for _, d in observer.of(0x200 + MODULE, t0)), 2.0), \
        procs.logs()
    last_beat = observer.of(0x700 + MODULE)[-1][0]
    t_vent = next(t for t, d in observer.of(0x200 + MODULE, t0)
                  if d[:4] == bytes(4))
    # (an upper bound only: a stall of the whole machine may vent earlier, by the watchdog;
    # that the heartbeat loss was seen is checked by the ERROR below)
    assert t_vent - last_beat <= MODULE_TIMEOUT + 0.05, \
        f'vent {t_vent - last_beat:.3f} s after the module last beat\n' + procs.logs()

    def error_reported():
        # (the first ERROR naming the loss: under load a reconnect may already report a newer
        # fault in the latest status)
        found = [s for t, s in obs.diags if t >= t0 and s.name.endswith('valve_driver')
                 and s.level == DiagnosticStatus.ERROR
                 and f'module {MODULE} heartbeat lost' in s.message]
        return found[0] if found else None
    assert wait_for(error_reported, 3.0), \
        [s.message for t, s in obs.diags if t >= t0][-5:]
    assert values_of(error_reported())['protocol'] == 'canopen'
    # the driver reconfigures the module (0x1017 again) and runs on
    assert wait_for(lambda: _pressurised(observer, t_vent + 0.01), 10.0), procs.logs()


def test_an_sdo_abort_at_configure_ends_the_driver_with_one_line(co_graph, tmp_path):
    """The modules refuse their configuration: a configuration error (exit 2), never started."""
    procs, observer, obs = co_graph
    # the modules' EDS lacks 0x1029 (error behaviour) that the driver's EDS has
    text = open(resolve_eds(''), encoding='ascii').read()
    lines, skip = [], False
    for line in text.splitlines():
        if line.startswith('['):
            skip = line.startswith('[1029')
        if not skip and line != '4=0x1029':
            lines.append(line)
    eds = tmp_path / 'no_1029.eds'
    eds.write_text('\n'.join(lines).replace('SupportedObjects=16', 'SupportedObjects=15')
                   + '\n', encoding='ascii')
    _start_all(procs, plant_sim={'canopen.eds': f'[{eds}]'})
    log = procs.tmp / 'valve_driver.log'
    assert wait_for(lambda: not procs.alive('valve_driver'), 30.0), procs.logs()
    assert procs.procs['valve_driver'][0].returncode == 2, procs.logs()
    lines = [x for x in log.read_text().splitlines() if x.strip()]
    assert len(lines) == 1 and 'configuration error' in lines[0], lines
    for word in ('module 2', '0x1029:01', 'SDO abort 0x06020000', 'Object does not exist'):
        assert word in lines[0], lines[0]
    assert 'Traceback' not in log.read_text()
    assert not _operational(observer), 'a module went operational after a failed configure'
    assert not observer.of(0x200 + MODULE), 'setpoints reached a module'
    assert not observer.of(PC_HEARTBEAT), 'the driver produced a heartbeat'


#: While the module is lost: how long the test calls ~/stop, and the bounds it checks.
LOST_WINDOW = 5.0          # s of calls, over the driver's first reconnect attempts
STOP_ANSWER_BOUND = 0.15   # s from a ~/stop request to its answer (an attempt: 0.3 s)
DIAGNOSTICS_PERIOD = 1.0   # s, valve_driver's /diagnostics timer
DIAGNOSTICS_SLACK = 0.25   # s a report of the driver may come late (its own stamps)


def _stop_calls_while_lost(procs, obs, window):
    """
    Call ~/stop back to back for ``window`` s.

    Returns (request time, answer s, s this process stalled, s the driver's executor waited
    for a CPU meanwhile) per call, and (time, the driver's run-queue wait so far) samples.
    """
    calls, samples = [], []
    t_end = time.monotonic() + window
    with StallProbe() as probe:
        while time.monotonic() < t_end:
            samples.append((time.monotonic(), procs.runqueue_wait('valve_driver')))
            t0, response = obs.trigger(obs.stop_cli, timeout=5.0)
            t1 = time.monotonic()
            samples.append((t1, procs.runqueue_wait('valve_driver')))
            assert 'CAN bus is down' in response.message, response.message
            calls.append((t0, t1 - t0, probe.max_stall(t0, t1), samples[-1][1] - samples[-2][1]))
            time.sleep(0.02)
    return calls, samples


def _waited(samples, t0, t1):
    """Return the driver's run-queue wait over [t0, t1], from the samples around it."""
    before = [w for t, w in samples if t <= t0] or [samples[0][1]]
    after = [w for t, w in samples if t >= t1] or [samples[-1][1]]
    return after[0] - before[-1]


def _stop_report(calls, t0):
    """Split the ~/stop calls over the bound into the driver's and the machine's; a summary."""
    def row(t, d, s, w):
        return round(t - t0, 3), round(d, 3), round(s, 3), round(w, 3)
    over = [c for c in calls if c[1] > STOP_ANSWER_BOUND]
    slow = [row(*c) for c in over if c[1] - c[2] - c[3] > STOP_ANSWER_BOUND]
    excused = [row(*c) for c in over if c[1] - c[2] - c[3] <= STOP_ANSWER_BOUND]
    answers = sorted(d for _, d, _, _ in calls)
    return slow, (
        f'{len(calls)} ~/stop calls, answered in {answers[0]:.3f}-{answers[-1]:.3f} s (median '
        f'{answers[len(answers) // 2]:.3f}); over {STOP_ANSWER_BOUND} s as (s after the '
        f'start, answer s, s this process stalled, s the driver waited for a CPU): the '
        f"driver's {slow}, the machine's {excused}")


def test_stop_and_diagnostics_answer_while_the_driver_reconnects_to_a_lost_module(co_graph):
    """
    plant_sim dies (kill -9): the module is lost, and the driver reconnects in the background.

    Its reconnect attempts (each waits for the module's SDO answer) run off the executor:
    ``~/stop`` is answered within :data:`STOP_ANSWER_BOUND` and ``/diagnostics`` come every
    period (the driver's own stamps) all along. A late answer or report is the machine's,
    not the driver's, when this process stalled (``StallProbe``) or the driver's executor
    waited for a CPU (``Processes.runqueue_wait``) long enough to explain it.
    """
    procs, observer, obs = co_graph
    procs.start('plant_sim', extra={'plant_sim': CANOPEN})
    procs.start('valve_driver', extra={'valve_driver': CANOPEN})
    assert wait_for(lambda: _operational(observer), 25.0), procs.logs()
    assert wait_for(lambda: any(s.name.endswith('valve_driver') for _, s in obs.diags), 10.0)
    t_kill = procs.kill('plant_sim')

    def lost():
        return any(s.level == DiagnosticStatus.ERROR and f'module {MODULE} heartbeat lost'
                   in s.message for _, s, _ in obs.statuses('valve_driver', t_kill))
    assert wait_for(lost, 3.0), procs.logs()
    t0 = time.monotonic()
    calls, samples = _stop_calls_while_lost(procs, obs, LOST_WINDOW)
    t1 = time.monotonic()
    slow, report = _stop_report(calls, t0)
    print(report)
    assert not slow, report + '\n' + procs.logs()
    stamps = sorted({tn for _, _, tn in obs.statuses('valve_driver', t0 - DIAGNOSTICS_PERIOD)})
    gaps = [(b - a, _waited(samples, a, b)) for a, b in zip(stamps, stamps[1:])]
    late = [(round(g, 3), round(w, 3)) for g, w in gaps
            if g - w > DIAGNOSTICS_PERIOD + DIAGNOSTICS_SLACK]
    print(f'/diagnostics of the driver: {len(stamps)} reports, longest gap '
          f'{max(g for g, _ in gaps):.3f} s')
    assert stamps[-1] >= t1 - DIAGNOSTICS_PERIOD - DIAGNOSTICS_SLACK, 'the reports stopped'
    assert not late, (f'gaps between /diagnostics reports of the driver (its own stamps) as '
                      f'(s, s its executor waited for a CPU): {late}')
