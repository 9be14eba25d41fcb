"""
trial_runner against the live sim graph (``--launch-sim``): protocols, report, plot, bag.

The installed executable runs each protocol shortened; the tests read what a user reads:
the printed table, report.md, the PNG and the bag (through ``analyze``'s reader).
"""

import math
import subprocess

from agonist_ros.experiments import trial_report
from agonist_ros.experiments.bags import read_bag
import pytest
from waiting import stop_process

pytestmark = [pytest.mark.graph, pytest.mark.slow]


def _run(colcon_install, env, tmp_path, *args, timeout=240):
    exe = str(colcon_install / 'lib/agonist_ros/trial_runner')
    proc = subprocess.run([exe, '--out', str(tmp_path), *args], env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (trial,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    return proc.stdout, trial


def test_finger_posture_live_on_a_running_graph(colcon_install, installed_env, tmp_path):
    """
    Section 6.2 on a graph that has run its configured targets already (not --launch-sim).

    The run with the MP delay re-arms it through the controller's ~/rearm_delays.
    """
    graph = subprocess.Popen([str(colcon_install / 'lib/agonist_ros/bringup'), '--config',
                              'index_finger', '--sim'], env=installed_env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out, trial = _run(colcon_install, installed_env, tmp_path, '--protocol',
                          'finger_posture', '--rest', '1', '--hold', '4')
    finally:
        stop_process(graph)
    runs = trial_report.runs_from_bag(trial / 'bag')
    assert [(r.mode, r.note, r.joint) for r in runs[::3]] == [
        ('feedforward', 'MP delay 0.5 s', 'dip'), ('feedforward', 'no MP delay', 'dip'),
        ('feedback', '', 'dip')]
    assert [r.joint for r in runs] == ['dip', 'pip', 'mp'] * 3
    err = {(r.note or r.mode, r.joint): math.degrees(r.metrics()['steady_error'])
           for r in runs}
    # section 6.2 in feedforward: DIP and PIP less flexed than desired (target - final < 0),
    # less so with the MP delay; feedback holds the posture
    for joint in ('dip', 'pip'):
        assert err[('no MP delay', joint)] < -1.0
        assert err[('MP delay 0.5 s', joint)] > err[('no MP delay', joint)]
    assert all(abs(err[('feedback', j)]) < 2.0 for j in ('dip', 'pip', 'mp')), err
    assert runs[2].ac == pytest.approx(0.2)          # Ac on MP (section 6.2)
    assert '| 1 | step | feedforward (MP delay 0.5 s) | dip |' in out
    assert (trial / 'finger_posture.png').stat().st_size > 10_000
    assert 'finger_posture' in (trial / 'report.md').read_text()
    topics = read_bag(trial / 'bag', ['/diagnostics', '/parameter_events'])
    assert topics.get('/diagnostics') and topics.get('/parameter_events')


def test_sinusoid_and_ramp_tracking_live(colcon_install, installed_env, tmp_path):
    out, trial = _run(colcon_install, installed_env, tmp_path / 'sine', '--launch-sim',
                      'one_dof', '--protocol', 'sinusoid', '--frequency', '0.5', '--cycles', '1',
                      '--rest', '1', '--modes', 'feedback')
    (run,) = trial_report.runs_from_bag(trial / 'bag')
    m = run.metrics()
    assert run.kind == 'track' and len(run.targets) >= 100      # streamed at 50 Hz for 2 s
    assert 0.0 < m['lag'] < 1.0 and m['rms_error_lag'] <= m['rms_error']
    assert 'RMS error deg' in out and 'lag s' in out
    out, trial = _run(colcon_install, installed_env, tmp_path / 'ramp', '--launch-sim',
                      'one_dof', '--protocol', 'ramp', '--targets', '-40', '--ramp-time', '2',
                      '--hold', '2', '--rest', '1', '--modes', 'feedback')
    (run,) = trial_report.runs_from_bag(trial / 'bag')
    assert run.kind == 'track' and math.degrees(run.target) == pytest.approx(-40.0)
    assert math.degrees(run.metrics()['rms_error']) < 15.0
    assert (trial / 'ramp.png').stat().st_size > 10_000


def test_bad_options_are_refused(colcon_install, installed_env, tmp_path):
    exe = str(colcon_install / 'lib/agonist_ros/trial_runner')
    proc = subprocess.run([exe, '--out', str(tmp_path), '--frequency', '0'], env=installed_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and '--frequency = 0.0 must be > 0' in proc.stderr


def test_a_graph_without_angles_is_named_not_waited_for_forever(
        colcon_install, installed_env, tmp_path):
    """A controller without a sensor_bridge: trial_runner says what it misses, within --timeout."""
    lib = colcon_install / 'lib/agonist_ros'
    cfg = colcon_install / 'share/agonist_ros/config/one_dof.yaml'
    controller = subprocess.Popen([str(lib / 'ar_ac_controller'), '--ros-args', '--params-file',
                                   str(cfg)], env=installed_env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
    try:
        proc = subprocess.run([str(lib / 'trial_runner'), '--out', str(tmp_path), '--no-bag',
                               '--timeout', '4'], env=installed_env, capture_output=True,
                              text=True, timeout=120)
    finally:
        stop_process(controller)
    assert proc.returncode != 0
    assert 'no angles of hinge on /joint_states within 4 s (is sensor_bridge running' in \
        proc.stderr, proc.stdout + proc.stderr
