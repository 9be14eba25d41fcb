"""calibrate_tracker against the compiled stand-in: the --help example as printed, refusals."""

import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time

from agonist_ros.core import hinge
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.sim.parameters import TRACKER
from agonist_ros.sim.tracker_standin import (emulator_from_parameters, ENV_ADDRESS, ENV_OPTIONS,
                                             free_udp_port)
from agonist_ros.tools.calibrate_tracker import EXAMPLES
from conftest import REPO
import numpy as np
import pytest
import yaml

DEG = math.pi / 180.0


def _simulated_rig(port, noise=TRACKER.noise_std):
    """Return the rig of config/one_dof_tracker.yaml's plant_sim block, sending to ``port``."""
    params = load_parameters(config_path('one_dof_tracker'), 'plant_sim')
    params.update({'tracker.host': '127.0.0.1', 'tracker.port': port})
    return emulator_from_parameters(params, ['hinge'], noise_std=noise, seed=5)


def _example_arguments():
    """Return the arguments of --help's first example, as printed (continuations joined)."""
    text = EXAMPLES.split('\n', 1)[1].replace('\\\n', ' ')
    line = next(ln for ln in text.splitlines() if 'calibrate_tracker' in ln)
    args = line.split('ros2 run agonist_ros calibrate_tracker', 1)[1].split()
    assert args, line
    return args


class Session:
    """calibrate_tracker in a child process; a simulated joint that follows its prompts."""

    def __init__(self, tmp_path, library, args, motion, answer_enter=True, command=None,
                 env=None):
        lib = tmp_path / 'lib'
        lib.mkdir(exist_ok=True)
        shutil.copy(library, lib / 'libATC3DG.so')    # the name tracker.library gives
        self.port = free_udp_port()
        env = dict(env or os.environ, PYTHONUNBUFFERED='1', LD_LIBRARY_PATH=str(lib),
                   **{ENV_ADDRESS: f'127.0.0.1:{self.port}', ENV_OPTIONS: ''})
        env.setdefault('PYTHONPATH', str(REPO))
        command = command or [sys.executable, '-m', 'agonist_ros.tools.calibrate_tracker']
        self.rig = _simulated_rig(self.port)
        self.motion = motion        # phase -> angle(t) in rad
        self.phase, self.lines = None, []
        self.proc = subprocess.Popen(
            [*command, *args], cwd=tmp_path,
            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        self._answer = answer_enter
        self._feeding = True
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith('1/2') or line.startswith('2/2'):
                self.phase = ('zero', time.monotonic()) if line.startswith('1/2') \
                    else ('sweep', time.monotonic())
                if self._answer:
                    self.proc.stdin.write('\n')
                    self.proc.stdin.flush()

    def _feed(self):
        t = 1000.0
        while self._feeding:
            phase = self.phase
            angle = 0.0 if phase is None else self.motion[phase[0]](time.monotonic() - phase[1])
            t += 1.0 / 80.0
            self.rig.send(t, [angle])
            time.sleep(1.0 / 80.0)

    def wait(self, timeout=60.0):
        try:
            self.proc.wait(timeout=timeout)
        finally:
            self._feeding = False
            self._feeder.join(timeout=2.0)
            self.rig.close()
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode, ''.join(self.lines), self.proc.stderr.read()


def _sweep(t, seconds=8.0):
    """Flex to -70 deg and back in ``seconds`` (a triangle, flexion first)."""
    x = min(t / seconds, 1.0)
    return -70 * DEG * (2 * x if x < 0.5 else 2 * (1 - x))


def test_the_help_example_as_printed_calibrates_the_simulated_rig(
        tmp_path, atc3dg_standin, colcon_install, installed_env):
    """The installed executable (what ``ros2 run`` starts), the stand-in as libATC3DG.so."""
    args = _example_arguments()
    assert args == ['--config', 'one_dof_tracker', '--joint', 'hinge', '--out',
                    'hinge_calibration.yaml']
    s = Session(tmp_path, atc3dg_standin, args, {'zero': lambda t: 0.0, 'sweep': _sweep},
                command=[str(colcon_install / 'lib/agonist_ros/calibrate_tracker')],
                env=installed_env)
    code, out, err = s.wait()
    assert code == 0, out + err
    assert 'wrote hinge_calibration.yaml' in out
    doc = yaml.safe_load((tmp_path / 'hinge_calibration.yaml').read_text())
    p = doc['sensor_bridge']['ros__parameters']
    assert (p['tracker.hinge.proximal'], p['tracker.hinge.distal']) == (0, 1)
    fitted = hinge.HingeCalibration(p['tracker.hinge.axis'], p['tracker.hinge.zero'])
    exact = s.rig.calibration('hinge')
    assert math.acos(min(1.0, np.dot(fitted.axis, exact.axis))) <= 0.5 * DEG
    assert hinge.angle_of(hinge.multiply(fitted.zero, hinge.conjugate(exact.zero))) <= 0.5 * DEG
    covered = re.search(r'sweep (-?\d+\.\d) \.\.\. (-?\d+\.\d) deg', out)
    assert covered and float(covered[1]) == pytest.approx(-70.0, abs=3.0), out
    assert re.search(r'residual 0\.\d\d deg RMS', out), out


def test_a_sweep_about_two_axes_is_refused_and_nothing_is_written(tmp_path, atc3dg_standin):
    def wobble(t):            # flexed, then the distal sensor turns on its link (about its
        # y axis: the link's z, perpendicular to the hinge)
        s.rig.mountings[1] = hinge.multiply(mounting, hinge.from_axis_angle(
            (0, 1, 0), -40 * DEG * min(max(t - 2.0, 0.0) / 2.0, 1.0)))
        return -70 * DEG * min(t / 2.0, 1.0)
    mounting = None
    s = Session(tmp_path, atc3dg_standin,
                ['--joint', 'hinge', '--no-wait', '--zero-time', '1', '--sweep-time', '4',
                 '--out', 'x.yaml'], {'zero': lambda t: 0.0, 'sweep': wobble},
                answer_enter=False)
    mounting = s.rig.mountings[1]
    code, out, err = s.wait()
    assert code == 1, out + err
    assert 'refused: the sweep does not turn about one axis' in err
    assert not (tmp_path / 'x.yaml').exists()


def test_an_existing_file_keeps_its_other_joints(tmp_path, atc3dg_standin):
    out = tmp_path / 'calibration.yaml'
    out.write_text(yaml.safe_dump({'sensor_bridge': {'ros__parameters': {
        'tracker.pip.axis': [1.0, 0.0, 0.0], 'tracker.pip.zero': [1.0, 0.0, 0.0, 0.0]}}}))
    s = Session(tmp_path, atc3dg_standin,
                ['--no-wait', '--zero-time', '1', '--sweep-time', '4', '--out', str(out)],
                {'zero': lambda t: 0.0, 'sweep': lambda t: _sweep(t, 4.0)}, answer_enter=False)
    code, stdout, err = s.wait()
    assert code == 0, stdout + err
    p = yaml.safe_load(out.read_text())['sensor_bridge']['ros__parameters']
    assert p['tracker.pip.axis'] == [1.0, 0.0, 0.0] and 'tracker.hinge.axis' in p


@pytest.mark.parametrize('args, words', [
    (['--joint', 'knee'], "--joint 'knee' is not one of the joints ['hinge']"),
    (['--library', '/nonexistent/libATC3DG.so'],
     "cannot load the ATC3DG library '/nonexistent/libATC3DG.so'"),
    (['--config', 'nope'], "unknown config 'nope'"),
])
def test_configuration_errors_exit_2_with_the_reason(tmp_path, args, words):
    proc = subprocess.run([sys.executable, '-m', 'agonist_ros.tools.calibrate_tracker',
                           '--no-wait', *args], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert words in proc.stderr


def test_the_shipped_calibration_is_the_simulated_rigs():
    """config/one_dof_tracker.yaml's sensor_bridge calibration fits its plant_sim rig."""
    bridge = load_parameters(config_path('one_dof_tracker'), 'sensor_bridge')
    shipped = hinge.HingeCalibration(bridge['tracker.hinge.axis'], bridge['tracker.hinge.zero'])
    exact = _simulated_rig(1, noise=0.0).calibration('hinge')
    assert math.acos(min(1.0, np.dot(shipped.axis, exact.axis))) <= 0.5 * DEG
    assert hinge.angle_of(hinge.multiply(shipped.zero, hinge.conjugate(exact.zero))) <= \
        0.5 * DEG
