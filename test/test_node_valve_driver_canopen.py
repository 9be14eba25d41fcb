"""
valve_driver with ``layout.protocol: canopen`` against emulated CiA 401 modules (virtual CAN).

The wiring only: parameters -> CanopenValveBus, lifecycle -> NMT, /pressure_commands -> RPDO
outputs of the modules, TPDO inputs -> /pressure_states, module state -> /diagnostics. The
rules themselves are tested in test_canopen_valves.py and test_valve_safety.py.
"""

import time
import uuid

from agonist_ros.devices.canopen_layout import CanopenLayout
from agonist_ros.nodes.common import ConfigError
from agonist_ros.nodes.valve_driver import ValveDriverNode
from agonist_ros.sim.canopen_device import CanopenRegulatorEmulator
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import diagnostics_of, Graph, values_of, wait_until
import numpy as np
import pytest
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

N = 6          # actuators on module 2 (outputs 1-6: two RPDOs)
COUNT = 1.0 / 163835.0


@pytest.fixture(scope='module')
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


class Rig:
    """The emulated module, a canopen valve_driver on its channel, a command publisher."""

    def __init__(self, context, tmp_path, refuse=None, **params):
        self.channel = f'vdco-{uuid.uuid4().hex}'
        self.emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': self.channel},
                                            CanopenLayout(), N)
        if refuse:
            self.emu.refuse_write(*refuse)
        overrides = {'can.channel': self.channel, 'actuators': [f'a{i}' for i in range(N)],
                     'p_max': 0.2, 'command_timeout': 0.1, 'rate_hz': 100.0,
                     'layout.protocol': 'canopen',
                     'stop_latch_file': str(tmp_path / f'latch-{uuid.uuid4().hex}')}
        overrides.update(params)
        self.graph = Graph(context)
        try:
            node = ValveDriverNode(context=context, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()])
        except BaseException:
            self.graph.close()
            self.emu.close()
            raise
        self.node = self.graph.add(node)
        h = self.graph.helper
        self.pub = h.create_publisher(Float64MultiArray, '/pressure_commands', 10)
        self.diagnostics, self.states = [], []
        h.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        h.create_subscription(Float64MultiArray, '/pressure_states', self.states.append,
                              QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.stop = h.create_client(Trigger, '/valve_driver/stop')
        self.hardware_id = f'virtual:{self.channel}'

    def send(self, values):
        self.last_sent = time.monotonic()
        self.pub.publish(Float64MultiArray(data=[float(v) for v in values]))

    def diag(self):
        found = diagnostics_of(self.diagnostics, self.hardware_id)
        return found[-1] if found else None

    def close(self):
        self.graph.close()
        self.emu.close()


@pytest.fixture
def rig(context, tmp_path):
    rigs = []

    def make(**kwargs):
        r = Rig(context, tmp_path, **kwargs)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def test_commands_reach_the_module_outputs_and_feedback_comes_back(rig):
    r = rig()
    assert wait_until(lambda: r.emu.nmt_state(2) == 'OPERATIONAL', 5.0)
    assert wait_until(lambda: r.pub.get_subscription_count() > 0, 5.0)
    target = [0.02, 0.05, 0.1, 0.15, 0.2, 0.25]     # the last is clamped to p_max
    assert wait_until(lambda: (r.send(target), np.allclose(
        r.emu.commanded()[0], np.minimum(target, 0.2), atol=COUNT))[1], 5.0, period=0.02)
    assert r.emu.outputs(2)[5] == 32767 and r.emu.outputs(2)[6] == 32767
    r.emu.send_feedback([0.01] * N)
    assert wait_until(lambda: r.states and np.allclose(r.states[-1].data, 0.01, atol=2 * COUNT),
                      3.0, period=0.02)
    assert wait_until(lambda: r.diag() is not None, 3.0)
    v = values_of(r.diag())
    assert v['protocol'] == 'canopen' and v['module.2.nmt'] == 'OPERATIONAL'
    assert v['bus_health'] == 'ok'


def test_stop_vents_the_outputs_and_deactivate_sets_pre_operational(rig):
    r = rig()
    assert wait_until(lambda: r.emu.nmt_state(2) == 'OPERATIONAL', 5.0)
    assert wait_until(lambda: r.pub.get_subscription_count() > 0, 5.0)
    assert wait_until(lambda: (r.send([0.1] * N), r.emu.commanded()[0].min() > 0.09)[1], 5.0,
                      period=0.02)
    assert r.graph.call(r.stop, Trigger.Request()).success
    assert wait_until(lambda: not r.emu.commanded()[0].any(), 2.0)
    assert r.graph.change_state('valve_driver', 'deactivate')
    assert wait_until(lambda: r.emu.nmt_state(2) == 'PRE-OPERATIONAL', 2.0)


def test_a_silent_module_is_a_diagnostics_error_naming_it(rig):
    r = rig()
    assert wait_until(lambda: r.emu.nmt_state(2) == 'OPERATIONAL', 5.0)
    r.emu.stop_heartbeat(2)
    assert wait_until(lambda: r.diag() is not None and r.diag().level == DiagnosticStatus.ERROR,
                      5.0, period=0.02)
    assert 'module 2 heartbeat lost' in r.diag().message
    assert values_of(r.diag())['module.2.lost'] == 'True'


def test_an_sdo_abort_at_configure_is_a_configuration_error_with_the_reason(context, tmp_path):
    """With autostart the node ends (main: one line, exit 2); the module is never started."""
    channel = f'vdco-{uuid.uuid4().hex}'
    emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': channel},
                                   CanopenLayout(), N)
    emu.refuse_write(2, 0x1016, 1, 0x06010002)
    params = [Parameter('can.channel', value=channel),
              Parameter('actuators', value=[f'a{i}' for i in range(N)]),
              Parameter('layout.protocol', value='canopen'),
              Parameter('stop_latch_file', value=str(tmp_path / 'latch'))]
    try:
        with pytest.raises(ConfigError, match=r'0x1016:01.*SDO abort 0x06010002'):
            ValveDriverNode(context=context, parameter_overrides=params)
        assert emu.nmt_state(2) == 'PRE-OPERATIONAL'
        time.sleep(0.05)
        assert not emu.commanded()[0].any()
        node = ValveDriverNode(context=context, parameter_overrides=params + [
            Parameter('autostart', value=False)])
        try:
            assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        finally:
            node.destroy_node()
    finally:
        emu.close()


def test_an_unknown_protocol_is_refused_at_start_with_the_allowed_values(context):
    with pytest.raises(ValueError, match=r"layout.protocol = 'canbus' is not one of"):
        ValveDriverNode(context=context,
                        parameter_overrides=[Parameter('layout.protocol', value='canbus')])


def test_a_consumer_time_the_send_cadence_cannot_keep_is_a_configuration_error(context):
    # 1.5 / 100 Hz + 0.02 s = 0.035 s
    with pytest.raises(ConfigError, match=r"'canopen.consumer_timeout' = 0.03 s must exceed"):
        ValveDriverNode(context=context, parameter_overrides=[
            Parameter('actuators', value=['a', 'b']),
            Parameter('layout.protocol', value='canopen'),
            Parameter('canopen.consumer_timeout', value=0.03)])


def test_the_watchdog_vents_the_module_outputs_when_commands_stop(rig):
    r = rig()
    assert wait_until(lambda: r.emu.nmt_state(2) == 'OPERATIONAL', 5.0)
    assert wait_until(lambda: r.pub.get_subscription_count() > 0, 5.0)
    assert wait_until(lambda: (r.send([0.1] * N), r.emu.commanded()[0].min() > 0.09)[1], 5.0,
                      period=0.02)
    t_last = r.last_sent             # the last command
    assert wait_until(lambda: not r.emu.commanded()[0].any(), 2.0)
    assert time.monotonic() - t_last >= 0.1   # not before command_timeout
    time.sleep(0.3)                  # the driver keeps feeding the modules: no device trip
    assert r.emu.nmt_state(2) == 'OPERATIONAL' and not r.emu.vent_events()
