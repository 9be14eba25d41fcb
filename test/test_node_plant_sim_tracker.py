"""plant_sim with ``sensor.output: atc3dg``: its sensor poses read back through the stand-in."""

import math
import os
import threading
import time
import uuid

from agonist_ros.core import hinge
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.devices.atc3dg import Atc3dgTracker
from agonist_ros.devices.can_codec import RawCodec, RawLayout
from agonist_ros.nodes.plant_sim import PlantSimNode
from agonist_ros.sim.tracker_standin import (emulator_from_parameters, ENV_ADDRESS,
                                             ENV_OPTIONS, free_udp_port)
import can
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from waiting import wait_until

DEG = math.pi / 180.0


class Rig:
    """plant_sim (one_dof_tracker) on a virtual bus; the stand-in read by the tracker backend."""

    def __init__(self, library, **overrides):
        port = free_udp_port()
        os.environ[ENV_ADDRESS] = f'127.0.0.1:{port}'
        os.environ[ENV_OPTIONS] = ''
        self.samples = []
        self._lock = threading.Lock()
        self.tracker = Atc3dgTracker(library, (0, 1), measurement_rate=80.0)
        self.channel = f'plant_sim_tracker_{uuid.uuid4().hex}'
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx,
                   args=['--ros-args', '--params-file', config_path('one_dof_tracker')])
        params = {'can.channel': self.channel, 'tracker.port': port, **overrides}
        self.node = PlantSimNode(context=self.ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._run = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        self.bus = can.Bus(interface='virtual', channel=self.channel)
        self.codec = RawCodec(RawLayout(), 2)
        sim = load_parameters(config_path('one_dof_tracker'), 'plant_sim')
        self.calibration = emulator_from_parameters(sim, ['hinge']).calibration('hinge')
        self.tracker.start(self._on_sample)

    def _on_sample(self, sample, receive_time):
        o = sample.orientations()
        with self._lock:
            self.samples.append((sample.device_time,
                                 self.calibration.angle(hinge.relative_rotation(o[0], o[1]))))

    def _spin(self):
        while self._run and self.ctx.ok():
            self.ex.spin_once(timeout_sec=0.01)

    def close(self):
        self.tracker.close()
        self._run = False
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)
        self.bus.shutdown()
        os.environ.pop(ENV_ADDRESS, None)
        os.environ.pop(ENV_OPTIONS, None)


@pytest.fixture
def rig(atc3dg_standin):
    rigs = []

    def make(**overrides):
        r = Rig(str(atc3dg_standin), **overrides)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def test_the_tracker_measures_the_plants_angle_at_its_rate_with_its_noise(rig):
    r = rig(**{'sensor.noise_std': 0.15 * DEG})
    assert wait_until(lambda: len(r.samples) >= 200, 10.0), r.tracker.stats()
    times, angles = (np.array(v) for v in zip(*r.samples[-200:]))
    # the plant rests at 0 (no pressure): what is left is the sensor noise, 0.15 deg RMS
    assert abs(angles.mean()) < 0.05 * DEG
    assert 0.12 * DEG < angles.std() < 0.18 * DEG, math.degrees(angles.std())
    # one record per simulated period of tracker.rate_hz (80 Hz), stamped with sim time
    # (a read the loaded machine delays past the next record sees a step of 2 periods)
    steps = np.diff(times)
    single = steps[steps < 1.5 / 80.0]
    assert len(single) > len(steps) / 2, steps
    assert np.allclose(single, 1 / 80.0, atol=1e-9), steps
    assert np.allclose(steps / (1 / 80.0), np.round(steps / (1 / 80.0)), atol=1e-6)


def test_flexing_the_simulated_joint_reads_negative_on_the_tracker(rig):
    r = rig(**{'sensor.noise_std': 0.0})
    assert wait_until(lambda: r.samples, 10.0)
    # Pf 0.1, Pe 0.05 MPa (Ar 1/3, about -30 deg): the plant flexes and comes to rest
    history = []
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        for msg in r.codec.encode_commands([0.1, 0.05]):
            r.bus.send(msg)
        history.append((time.monotonic(), float(r.node.plant.angles[0])))
        recent = [a for t, a in history if t > history[-1][0] - 0.5]
        if history[-1][1] < -10 * DEG and max(recent) - min(recent) < 0.05 * DEG:
            break
        time.sleep(0.02)
    true = history[-1][1]
    assert true < -10 * DEG and max(recent) - min(recent) < 0.05 * DEG, history[-5:]
    assert wait_until(lambda: abs(r.samples[-1][1] - true) < 0.1 * DEG, 2.0), \
        (math.degrees(r.samples[-1][1]), math.degrees(true))


def test_a_bad_mounting_is_refused_at_start_with_the_parameter(atc3dg_standin):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file',
                                  config_path('one_dof_tracker')])
    try:
        with pytest.raises(ValueError, match=r'mounting of sensor 1 \[0\.0, 0\.0, 0\.0, 0\.0\] '
                                             r'has norm 0'):
            PlantSimNode(context=ctx, parameter_overrides=[
                Parameter('can.channel', value=f'x{uuid.uuid4().hex}'),
                Parameter('tracker.hinge.distal_mounting', value=[0.0, 0.0, 0.0, 0.0])])
    finally:
        rclpy.try_shutdown(context=ctx)
