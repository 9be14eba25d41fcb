"""analyze: trial bags (ours and plain recordings) -> the step metrics a user reads."""

import json
import math

from agonist_ros.experiments import analyze, trial_report
from agonist_ros.experiments.bags import BagWriter
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

DEG = math.pi / 180.0


def _write_trial(path, with_runs):
    """Two steps of a first-order joint (tau 0.2 s) that settles 2 deg short of -30 deg."""
    t_ns, theta, runs = 0, 0.0, []
    with BagWriter(path) as bag:
        for target, final in ((-30 * DEG, -28 * DEG), (0.0, 0.0)):
            t0 = t_ns
            bag.write('/joint_targets', t_ns, serialize_message(
                JointState(name=['hinge'], position=[target])))
            start = theta
            for _ in range(300):          # 3 s at 100 Hz
                t_ns += 10_000_000
                theta += (final - theta) * 0.01 / 0.2
                bag.write('/joint_states', t_ns, serialize_message(
                    JointState(name=['hinge'], position=[theta])))
            runs.append({'mode': 'feedback', 'joint': 'hinge', 'ac': 0.15, 'target': target,
                         'start': start, 't0_ns': t0, 't1_ns': t_ns})
        if with_runs:
            bag.set_custom_data(trial_report.RUNS_KEY, json.dumps(runs))


@pytest.mark.parametrize('with_runs', [True, False])
def test_runs_and_metrics_from_a_bag(tmp_path, with_runs):
    _write_trial(tmp_path / 'bag', with_runs)
    runs = trial_report.runs_from_bag(tmp_path / 'bag')
    assert [r.target for r in runs] == pytest.approx([-30 * DEG, 0.0])
    assert [r.mode for r in runs] == (['feedback'] * 2 if with_runs else ['unknown'] * 2)
    m = runs[0].metrics()
    assert math.degrees(m['steady_error']) == pytest.approx(-2.0, abs=0.05)
    # theta_k = final (1 - 0.95^k): the first k past 10 % and 90 % of the -30 deg step
    first = [math.ceil(math.log(1 - f * 30 / 28) / math.log(0.95)) for f in (0.1, 0.9)]
    # (without run metadata the start is the first sample, not 0: a sample or two off)
    assert m['rise_time'] == pytest.approx((first[1] - first[0]) * 0.01,
                                           abs=1e-6 if with_runs else 0.025)
    assert m['overshoot_pct'] == 0.0


def test_cli_prints_the_table_and_saves_the_plot(tmp_path, capsys):
    _write_trial(tmp_path / 'bag', True)
    assert analyze.main([str(tmp_path / 'bag'), '--out', str(tmp_path / 'plots')]) == 0
    out = capsys.readouterr().out
    assert '| 1 | step | feedback | hinge | 0.15 | unknown | -30 | -28.0 | -2.00 |' in out
    assert (tmp_path / 'plots' / 'bag_steps.png').stat().st_size > 10_000


def test_cli_refuses_what_is_not_a_bag(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    assert analyze.main([str(tmp_path / 'empty')]) == 2
    assert 'analyze:' in capsys.readouterr().err
