"""
Targets sent once are never lost: ``send_targets`` confirms each from ``~/state``.

The pure rules (parsing, the state's rows, what counts as applied) are tested directly; the
graph test runs the installed ``bringup`` (one_dof, sim) and sends 20 single targets, each
from a new DDS participant that publishes and leaves as ``ros2 topic pub --once`` does,
while a recorder is subscribed to ``/joint_targets``, and sees all 20 applied in
``/ar_ac_controller/state`` through an observer of its own.
"""

import math
import subprocess
import threading
import time

from agonist_ros.core import targets
import pytest
from waiting import stop_process

DEG = math.pi / 180.0
FIELDS = 'target,measured,error,u,ar,ac,saturated,target_clamped,active'


def test_parse_targets_in_rad_and_deg():
    got = targets.parse_targets(['hinge=-30deg', 'mp:=-0.7'])
    assert got == {'hinge': pytest.approx(-30 * DEG), 'mp': -0.7}
    for bad, match in (('hinge', 'not joint=value'), ('hinge=abc', 'not a number'),
                       ('hinge=nan', 'not finite')):
        with pytest.raises(ValueError, match=match):
            targets.parse_targets([bad])
    with pytest.raises(ValueError, match='twice'):
        targets.parse_targets(['hinge=0', 'hinge=1'])


def _rows(*target_clamped):
    data = []
    for target, clamped in target_clamped:
        data += [target, 0.0, 0.0, target, 0.5, 0.15, 0.0, clamped, 1.0]
    return targets.state_rows(data, [('joints', len(target_clamped)), (FIELDS, 9)])


def test_applied_compares_the_clamped_target():
    joints = ['dip', 'pip', 'mp']
    limits = {j: (-90 * DEG, 0.0) for j in joints}
    rows = _rows((-25 * DEG, 0.0), (-30 * DEG, 0.0), (-90 * DEG, 1.0))
    assert targets.applied({'dip': -25 * DEG}, rows, joints, limits)[0]
    ok, shown = targets.applied({'dip': -25 * DEG, 'pip': -31 * DEG}, rows, joints, limits)
    assert not ok and shown['pip'] == pytest.approx(-30 * DEG)
    # -100 deg is clamped to theta_min = -90 deg: that is what the state shows
    assert targets.applied({'mp': -100 * DEG}, rows, joints, limits)[0]
    # +10 deg would be clamped to theta_max = 0, not to -90 deg
    assert not targets.applied({'mp': 10 * DEG}, rows, joints, limits)[0]
    # a controller without a target yet shows NaN
    assert not targets.applied({'dip': 0.0}, _rows((math.nan, 0.0)), ['dip'], limits)[0]


def test_state_rows_refuse_another_shape():
    with pytest.raises(ValueError, match='expected 2'):
        targets.state_rows([0.0] * 9, [('joints', 1)])
    with pytest.raises(ValueError, match='values for 2 joints'):
        targets.state_rows([0.0] * 9, [('joints', 2), (FIELDS, 9)])


def test_postures_of_the_shipped_finger_config():
    from agonist_ros.core.params import config_path, load_parameters
    named = targets.postures(load_parameters(config_path('index_finger'), 'send_targets'))
    assert {'open', 'paper_6_2', 'power_grasp'} <= set(named)
    assert named['paper_6_2'] == pytest.approx({'dip': -25 * DEG, 'pip': -30 * DEG,
                                                'mp': -40 * DEG})


@pytest.mark.parametrize('config', ['one_dof', 'index_finger', 'squse_hand'])
def test_every_shipped_posture_names_joints_of_its_config_within_their_range(config):
    from agonist_ros.core.params import config_path, load_parameters
    path = config_path(config)
    named = targets.postures(load_parameters(path, 'send_targets'))
    controller = load_parameters(path, 'ar_ac_controller')
    assert named, f'{config}: no named postures'
    for name, posture in named.items():
        assert set(posture) <= set(controller['joints']), (config, name)
        for joint, angle in posture.items():
            lo = controller[f'joint.{joint}.theta_min']
            hi = controller[f'joint.{joint}.theta_max']
            assert lo <= angle <= hi, (config, name, joint, angle, lo, hi)
    if config == 'squse_hand':
        assert {'open', 'power_grasp', 'pinch', 'point'} <= set(named)


# -- the live graph ----------------------------------------------------------------------
class Watcher:
    """Recorder of /joint_targets and observer of ~/state, in a context of its own."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = Node('targets_watcher', context=self.ctx)
        self.recorded, self.state_targets = [], []
        self.node.create_subscription(
            JointState, '/joint_targets', lambda m: self.recorded.append(list(m.position)), 10)
        self.node.create_subscription(
            Float64MultiArray, '/ar_ac_controller/state',
            lambda m: self.state_targets.append(m.data[0]), 10)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._run = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self._run and self.ctx.ok():
            self.ex.spin_once(timeout_sec=0.02)

    def seen(self, value):
        return any(abs(v - value) < 1e-9 for v in list(self.state_targets))

    def close(self):
        import rclpy
        self._run = False
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def sim_graph(colcon_install, installed_env):
    exe = colcon_install / 'lib/agonist_ros/bringup'
    proc = subprocess.Popen([str(exe), '--config', 'one_dof'], env=installed_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watcher = None
    try:
        watcher = Watcher()
        yield proc, watcher
    finally:
        if watcher is not None:
            watcher.close()
        stop_process(proc)


@pytest.mark.graph
def test_twenty_single_targets_from_new_participants_are_all_applied(
        sim_graph, colcon_install, installed_env):
    import rclpy
    from agonist_ros.nodes.send_targets import send
    proc, watcher = sim_graph
    deadline = time.monotonic() + 30.0
    while not watcher.state_targets and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[0]
        time.sleep(0.05)
    assert watcher.state_targets, 'no /ar_ac_controller/state within 30 s'
    sent = [(-5.0 - 2.5 * k) * DEG for k in range(20)]     # 20 distinct targets
    for value in sent:
        ctx = rclpy.Context()                 # a new participant per target
        rclpy.init(context=ctx)
        try:
            send({'hinge': value}, timeout=10.0, context=ctx, log=lambda *a: None)
        finally:
            rclpy.try_shutdown(context=ctx)
    # the independent observer saw each of them in force, in the controller's own state
    assert all(watcher.seen(v) for v in sent), \
        [math.degrees(v) for v in sent if not watcher.seen(v)]
    # (the recorder was on the topic throughout; like any subscriber it may itself miss a
    # single publish from a participant it has not matched yet: send_targets confirms the
    # controller, the one that must not miss it)
    assert watcher.recorded

    # the installed executable, as README and --help print it
    exe = str(colcon_install / 'lib/agonist_ros/send_targets')
    out = subprocess.run([exe, 'hinge=-12.5deg'], env=installed_env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'applied: hinge = -0.2182 rad (-12.50 deg)' in out.stdout
    assert watcher.seen(-12.5 * DEG)
    bad = subprocess.run([exe, 'hnge=-10deg', '--timeout', '10'], env=installed_env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "unknown joint(s) ['hnge'] (the controller's joints: ['hinge'])" in bad.stderr


def test_help_examples_that_need_no_graph(capsys):
    from agonist_ros.nodes import send_targets
    assert send_targets.main(['send_targets', '--config', 'index_finger',
                              '--list-postures']) == 0
    out = capsys.readouterr().out
    assert 'paper_6_2: dip=-25.0deg, pip=-30.0deg, mp=-40.0deg' in out
    assert send_targets.main(['send_targets', '--posture', 'open']) == 2
    assert '--posture and --list-postures need --config' in capsys.readouterr().err
    assert send_targets.main(['send_targets', '--config', 'one_dof', '--posture', 'fist']) == 2
    assert "'fist' is not a posture of one_dof (postures: ['step_30', 'step_60', " \
        "'straight'])" in capsys.readouterr().err
