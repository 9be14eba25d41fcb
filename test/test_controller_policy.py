"""ControllerPolicy: the controller node's rules stepped through scenarios on a fake clock."""

import math

from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.controller_policy import ControllerPolicy, Cycle, Refused
from agonist_ros.core.hand import HandModel
from agonist_ros.core.node_policy import ERROR, OK, WARN
from agonist_ros.core.params import config_path, load_parameters
import pytest

DEG = math.pi / 180.0
T0 = 5000.0
#: -30 deg at Ac 0.15 on the 1-DOF joint, eq. 5: Ar = 1/3 -> Pf = 0.1, Pe = 0.05
FEEDFORWARD = [0.1, 0.05]


def _policy(config='one_dof', mode=None, rate_hz=200.0, state_rate_hz=100.0, **kwargs):
    params = load_parameters(config_path(config))
    model = HandModel.from_parameters(params)
    cfg = ControllerConfig(mode=mode or params.get('mode', 'feedforward'))
    return ControllerPolicy(ArAcController(model, cfg), rate_hz=rate_hz,
                            state_rate_hz=state_rate_hz, **kwargs)


def _report(policy, now, publishers=()):
    level, message, pairs = policy.diagnostics(now, publishers)
    return level, message, dict(pairs)


def _pressures(out):
    assert type(out) is Cycle, out
    return list(out.result.pressure_values)


def test_every_valid_measurement_runs_a_cycle_that_restarts_the_fallback():
    p = _policy(mode='feedback')
    out = p.on_measurement(T0, ['hinge'], [0.0], T0)
    assert type(out) is Cycle and out.restart_fallback and out.result.feedback
    assert p.on_tick(T0 + 0.004) is None          # within 0.9 of a 5 ms period
    assert p.next_wake(T0 + 0.004) == pytest.approx(T0 + 0.005)
    tick = p.on_tick(T0 + 0.0045)
    assert type(tick) is Cycle and not tick.restart_fallback


def test_feedforward_runs_from_the_timer_with_no_sensor_at_all():
    p = _policy(mode='feedforward')
    outs = [p.on_tick(T0 + 0.005 * k) for k in range(5)]
    assert all(type(o) is Cycle for o in outs)
    assert _pressures(outs[-1]) == pytest.approx(FEEDFORWARD)


def test_a_target_runs_a_cycle_in_feedforward_only():
    ff = _policy(mode='feedforward')
    assert _pressures(ff.on_target(T0, ['hinge'], [-60 * DEG])) == pytest.approx([0.125, 0.025])
    fb = _policy(mode='feedback')
    assert fb.on_target(T0, ['hinge'], [-60 * DEG]) is None


def test_state_is_published_at_most_at_state_rate_hz():
    p = _policy(mode='feedback', state_rate_hz=100.0)
    due = [p.on_measurement(T0 + 0.002 * k, ['hinge'], [0.0], T0 + 0.002 * k).publish_state
           for k in range(10)]                     # 500 Hz measurements for 20 ms
    assert due == [True, False, False, False, False, True, False, False, False, False]
    every = _policy(mode='feedback', state_rate_hz=0.0)
    assert all(every.on_measurement(T0 + 0.002 * k, ['hinge'], [0.0], T0).publish_state
               for k in range(3))


def test_the_future_stamp_scenario_of_the_issue():
    """Bridge dead, one message stamped 30 s ahead, feedback mode: no wind-up, no "running"."""
    p = _policy(mode='feedback')
    t = T0
    for _ in range(20):                            # the sensor alive at 100 Hz, joint at 0
        p.on_measurement(t, ['hinge'], [0.0], t)
        t += 0.01
    ahead = p.on_measurement(t, ['hinge'], [0.0], t + 30.0)
    assert type(ahead) is Refused and ahead.kind == 'future_stamps' and ahead.log
    assert '30.000 s ahead' in ahead.reason and 'future_tolerance 0.05 s' in ahead.reason
    outs = [p.on_tick(t + 0.005 * k) for k in range(1, 400)]   # 2 s of timer cycles
    stale = [o for o in outs if o.result.stale]
    assert len(stale) >= 370                       # from stale_timeout (0.1 s) on
    assert all(_pressures(o) == pytest.approx(FEEDFORWARD, abs=1e-12) for o in stale)
    level, message, values = _report(p, t + 2.0)
    assert level == WARN and 'stale' in message and 'running' not in message
    assert 'ahead refused (the last 30.000 s ahead)' in message
    assert values['future_stamps'] == 1


def test_a_stamp_within_the_tolerance_is_fresh_and_one_beyond_is_not():
    p = _policy(mode='feedback', future_tolerance=0.0625)   # binary fractions: exact
    assert p.on_measurement(T0, ['hinge'], [0.0], T0 + 0.0625).result.feedback
    assert type(p.on_measurement(T0 + 0.0625, ['hinge'], [0.0], T0 + 0.1875)) is Refused


def test_refused_future_stamps_are_logged_at_most_every_two_seconds():
    p = _policy(mode='feedback')
    logs = [p.on_measurement(T0 + 0.5 * k, ['hinge'], [0.0], T0 + 100.0).log for k in range(6)]
    assert logs == [True, False, False, False, True, False]
    assert p.counts['future_stamps'] == 6


def test_a_stored_stamp_ahead_of_a_clock_that_went_back_is_not_fresh():
    p = _policy(mode='feedback')
    p.on_measurement(T0, ['hinge'], [0.0], T0)
    out = p.on_tick(T0 - 10.0)                     # the clock went 10 s back
    assert type(out) is Cycle and out.result.stale and not out.result.feedback
    assert 'the node clock went back 10.000 s' in out.warning
    assert 'PIDs and activation delays restart' in out.warning
    assert p.counts['clock_jumps'] == 1
    # fresh measurements on the new time line close the loop again, without an error
    assert p.on_measurement(T0 - 9.99, ['hinge'], [0.0], T0 - 9.99).result.feedback


def test_no_clock_runs_no_cycle_and_says_why():
    p = _policy(mode='feedback')
    out = p.on_measurement(0.0, ['hinge'], [0.0], 1.8e9)
    assert type(out) is Refused and out.kind == 'no_clock' and out.log
    assert 'no /clock message has been received' in out.reason
    assert 'went backwards' not in out.reason
    assert type(p.on_tick(0.0)) is Refused
    level, message, values = _report(p, 0.0)
    assert level == ERROR and 'no /clock received' in message and values['cycles'] == 0


def test_an_unstamped_measurement_counts_as_received_now():
    p = _policy(mode='feedback')
    assert p.on_measurement(T0, ['hinge'], [0.0], 0.0).result.feedback


@pytest.mark.parametrize('names, positions, words', [
    (['elbow'], [0.1], ['unknown joint names', 'elbow']),
    (['hinge'], [math.nan], ['non-finite angle hinge = nan']),
    (['hinge'], [0.1, 0.2], ['1 names but 2 positions']),
    ([], [], ['no joints named']),
])
def test_bad_messages_are_refused_counted_and_keep_the_last_value(names, positions, words):
    p = _policy(mode='feedforward')
    p.on_target(T0, ['hinge'], [-60 * DEG])
    out = p.on_target(T0 + 0.01, names, positions)
    assert type(out) is Refused and out.kind == 'refused_targets'
    assert all(w in out.reason for w in words), out.reason
    assert _pressures(p.on_tick(T0 + 0.02)) == pytest.approx([0.125, 0.025])
    bad = p.on_measurement(T0 + 0.03, names, positions, T0)
    assert type(bad) is Refused and bad.kind == 'refused_measurements'
    assert (p.counts['refused_targets'], p.counts['refused_measurements']) == (1, 1)


def test_messages_naming_joints_in_any_order_or_subset_land_on_the_right_joints():
    p = _policy('index_finger', mode='feedforward')
    out = p.on_target(T0, ['mp', 'dip'], [-10 * DEG, -20 * DEG])
    assert list(out.result.target[[0, 2]]) == pytest.approx([-20 * DEG, -10 * DEG])
    same = p.on_target(T0 + 0.01, ['mp', 'dip'], [-11 * DEG, -21 * DEG])   # the cached index
    assert list(same.result.target[[0, 2]]) == pytest.approx([-21 * DEG, -11 * DEG])


def test_diagnostics_warn_on_more_than_one_joint_states_publisher():
    p = _policy(mode='feedforward')
    p.on_tick(T0)
    assert _report(p, T0, ['/sensor_bridge'])[:2] == (OK, 'running')
    level, message, values = _report(p, T0, ['/sensor_bridge', '/stray'])
    assert level == WARN
    assert message == ('2 publishers on /joint_states (/sensor_bridge, /stray): the '
                       'measurement can jump between sources')
    assert values['joint_states_publishers'] == 2
    # a restarted bridge whose dead predecessor is still listed: said as what it likely is
    level, message, _ = _report(p, T0, ['/sensor_bridge', '/sensor_bridge'])
    assert level == WARN and 'listed more than once: a restarted node' in message


def test_latency_is_measurement_stamp_to_published():
    q = _policy(mode='feedback')
    for k in range(5):
        q.on_measurement(T0 + 0.01 * k, ['hinge'], [0.0], T0 + 0.01 * k - 0.001 * k)
        q.published(T0 + 0.01 * k + 0.0005)
    values = _report(q, T0 + 0.05)[2]
    assert values['latency_p50_ms'] == pytest.approx(2.5)
    assert values['latency_max_ms'] == pytest.approx(4.5)


def test_no_target_yet_is_reported_as_waiting():
    params = load_parameters(config_path('one_dof'))
    params.pop('joint.hinge.target')
    p = ControllerPolicy(ArAcController(HandModel.from_parameters(params)), rate_hz=200.0,
                         state_rate_hz=100.0)
    assert p.waiting_for_target
    assert _pressures(p.on_tick(T0)) == [0.0, 0.0]
    assert p.diagnostics(T0)[:2] == (OK, 'waiting for a target (all valves at 0 MPa)')


def test_parameter_changes_are_checked_first_then_applied_atomically():
    p = _policy(mode='feedforward')
    with pytest.raises(ValueError, match='theta_max'):
        p.check({'joint.hinge.ac': 0.2, 'joint.hinge.theta_max': -2.0})
    assert p.model.spec('hinge').ac == 0.15
    with pytest.raises(ValueError, match='future_tolerance = -1.0'):
        p.check({'future_tolerance': -1.0})
    with pytest.raises(ValueError, match='cannot be undeclared'):
        p.check({'gains.hinge.p': None})
    p.apply({'joint.hinge.ac': 0.2, 'future_tolerance': 0.2, 'mode': 'feedback',
             'other.node.parameter': 1})
    assert (p.model.spec('hinge').ac, p.future_tolerance, p.config.mode) == \
        (0.2, 0.2, 'feedback')


@pytest.mark.parametrize('kwargs, words', [
    ({'rate_hz': 0.0}, ['rate_hz', '> 0']),
    ({'state_rate_hz': -1.0}, ['state_rate_hz', '>= 0']),
    ({'future_tolerance': math.nan}, ['future_tolerance', 'nan']),
])
def test_construction_is_validated(kwargs, words):
    values = {'rate_hz': 200.0, 'state_rate_hz': 100.0}
    values.update(kwargs)
    model = HandModel.from_parameters(load_parameters(config_path('one_dof')))
    with pytest.raises(ValueError) as err:
        ControllerPolicy(ArAcController(model), **values)
    assert all(w in str(err.value) for w in words)


# -- trajectories (~/joint_trajectory) and the activation delay's re-arm -----------------------
def _finger(mode='feedforward'):
    return _policy('index_finger', mode=mode)


def _targets(out):
    assert type(out) is Cycle, out
    return list(out.result.target)


def test_a_trajectory_is_interpolated_every_cycle_and_its_progress_is_reported():
    from agonist_ros.core.trajectory import Point
    p = _policy(mode='feedforward')      # one_dof starts at its configured -30 deg
    out = p.on_trajectory(T0, ['hinge'], [Point(1.0, (-60 * DEG,)), Point(2.0, (0.0,))])
    assert type(out) is Cycle and _targets(out) == pytest.approx([-30 * DEG])
    assert p.trajectory_columns == ([1.0], [0.0])
    assert _targets(p.on_tick(T0 + 0.5)) == pytest.approx([-45 * DEG])   # halfway to point 0
    assert p.trajectory_columns[1] == pytest.approx([0.25])
    assert _targets(p.on_tick(T0 + 1.5)) == pytest.approx([-30 * DEG])   # halfway 0 -> 1
    assert _targets(p.on_tick(T0 + 3.0)) == pytest.approx([0.0])         # holds the last
    assert p.trajectory_columns == ([0.0], [1.0])
    assert _report(p, T0 + 3.0)[2]['trajectories'] == 1


def test_a_header_stamp_starts_it_later_and_a_new_one_replaces_it_from_where_it_is():
    from agonist_ros.core.trajectory import Point
    p = _policy(mode='feedforward')
    p.on_trajectory(T0, ['hinge'], [Point(1.0, (-90 * DEG,))], stamp=T0 + 1.0)
    assert _targets(p.on_tick(T0 + 0.5)) == pytest.approx([-30 * DEG])   # not started yet
    assert p.trajectory_columns[0] == [0.0] and math.isnan(p.trajectory_columns[1][0])
    assert _targets(p.on_tick(T0 + 1.5)) == pytest.approx([-60 * DEG])
    p.on_trajectory(T0 + 1.5, ['hinge'], [Point(1.0, (0.0,))])           # replaces it
    assert _targets(p.on_tick(T0 + 2.0)) == pytest.approx([-30 * DEG])   # from -60 to 0
    assert p.trajectory_columns[1] == pytest.approx([0.5])


def test_a_partial_trajectory_keeps_the_other_joints_and_a_target_cancels_it():
    from agonist_ros.core.trajectory import Point
    p = _finger()
    start = _targets(p.on_tick(T0))
    p.on_trajectory(T0, ['mp'], [Point(2.0, (-80 * DEG,))])
    mid = _targets(p.on_tick(T0 + 1.0))
    assert mid[:2] == pytest.approx(start[:2])
    assert mid[2] == pytest.approx((start[2] - 80 * DEG) / 2)
    assert p.trajectory_columns[0] == [0.0, 0.0, 1.0]
    p.on_target(T0 + 1.0, ['dip'], [-10 * DEG])       # by hand: the trajectory stops here
    after = _targets(p.on_tick(T0 + 1.5))
    assert after == pytest.approx([-10 * DEG, start[1], mid[2]])
    active, progress = p.trajectory_columns
    assert active == [0.0, 0.0, 0.0] and math.isnan(progress[0])
    assert progress[2] == pytest.approx(0.5)


@pytest.mark.parametrize('names, points, reason', [
    (['elbow'], [(1.0, (0.1,))], "unknown joint names ['elbow']"),
    (['hinge'], [(1.0, (math.nan,))], 'is not finite'),
    (['hinge'], [(1.0, (0.1,)), (1.0, (0.2,))], 'must be after points[0]'),
    (['hinge'], [(2.0, (0.1,)), (1.0, (0.2,))], 'must be after points[0]'),
    (['hinge'], [], 'has no points'),
    (['hinge'], [(1.0, (0.1, 0.2))], 'has 2 positions for 1 joints'),
    ([], [(1.0, ())], 'joint_names is empty'),
])
def test_a_refused_trajectory_says_why_is_counted_and_changes_nothing(names, points, reason):
    from agonist_ros.core.trajectory import Point
    p = _policy(mode='feedforward')
    p.on_trajectory(T0, ['hinge'], [Point(1.0, (-60 * DEG,))])
    before = _targets(p.on_tick(T0 + 0.5))
    out = p.on_trajectory(T0 + 0.5, names, [Point(t, pos) for t, pos in points])
    assert type(out) is Refused and out.kind == 'refused_trajectories' and out.log
    assert reason in out.reason and 'refused ~/joint_trajectory' in out.reason, out.reason
    assert _targets(p.on_tick(T0 + 1.0)) == pytest.approx([-60 * DEG])   # the old one runs on
    assert before == pytest.approx([-45 * DEG])
    assert _report(p, T0 + 1.0)[2]['refused_trajectories'] == 1


def _mp_pair(out):
    """Return (flexor p3f, extensor pe) of the index finger's MP pair."""
    pressures = _pressures(out)
    return pressures[2], pressures[3]


def test_rearm_delays_makes_the_next_target_start_a_new_motion():
    """Section 6.2: the MP pair starts 0.5 s after DIP/PIP at the start of a motion."""
    p = _finger()
    p.apply({'joint.mp.delay': 0.5})
    p.on_target(T0, ['dip', 'pip', 'mp'], [0.0, 0.0, 0.0])
    assert _mp_pair(p.on_tick(T0 + 1.0)) != (0.0, 0.0)       # the first motion's delay ran
    text = p.rearm_delays(T0 + 2.0)
    assert 'mp 0.5 s' in text
    assert _mp_pair(p.on_tick(T0 + 2.5)) != (0.0, 0.0)       # nothing until the next target
    p.on_target(T0 + 3.0, ['dip', 'pip', 'mp'], [-25 * DEG, -30 * DEG, -40 * DEG])
    out = p.on_tick(T0 + 3.2)
    assert _mp_pair(out) == (0.0, 0.0) and list(out.result.active) == [True, True, False]
    assert _pressures(out)[:2] != [0.0, 0.0]                 # DIP/PIP move at once
    out = p.on_tick(T0 + 3.5)
    assert _mp_pair(out) != (0.0, 0.0) and all(out.result.active)
    p.on_target(T0 + 4.0, ['mp'], [-20 * DEG])               # not re-armed: no new delay
    assert all(p.on_tick(T0 + 4.1).result.active)
    assert _report(p, T0 + 4.1)[2]['delay_rearms'] == 1


def test_rearm_delays_also_restarts_at_a_trajectory():
    from agonist_ros.core.trajectory import Point
    p = _finger()
    p.apply({'joint.mp.delay': 0.5})
    p.on_target(T0, ['mp'], [0.0])
    p.on_tick(T0 + 1.0)
    p.rearm_delays(T0 + 1.0)
    p.on_trajectory(T0 + 2.0, ['mp'], [Point(1.0, (-40 * DEG,))])
    assert list(p.on_tick(T0 + 2.2).result.active) == [True, True, False]
    assert all(p.on_tick(T0 + 2.6).result.active)
