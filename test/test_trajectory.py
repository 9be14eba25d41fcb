"""The JointTrajectory follower: joint_trajectory_controller's topic semantics, fake time."""

import math

from agonist_ros.core.trajectory import Point, TrajectoryError, TrajectoryFollower
from hypothesis import given, strategies as st
import pytest

JOINTS = ['dip', 'pip', 'mp']


def test_interpolates_from_the_start_to_each_point_then_holds():
    f = TrajectoryFollower(JOINTS)
    f.set_trajectory(10.0, ['mp'], [Point(1.0, (-0.4,)), Point(3.0, (-0.8,))])
    before = [0.0, -0.1, 0.0]
    out, prog = f.sample(10.5, before)
    assert out == pytest.approx([0.0, -0.1, -0.2])        # halfway from 0 to the first point
    assert prog.active and prog.point == 0 and not prog.done
    out, prog = f.sample(12.0, out)
    assert out[2] == pytest.approx(-0.6) and prog.point == 1
    assert prog.fraction == pytest.approx(2.0 / 3.0)
    out, prog = f.sample(20.0, out)
    assert out == pytest.approx([0.0, -0.1, -0.8]) and prog.done and prog.point == 2


def test_a_stamp_in_the_future_waits_and_a_first_point_at_zero_is_taken_at_once():
    f = TrajectoryFollower(JOINTS)
    f.set_trajectory(0.0, ['dip', 'pip'], [Point(0.0, (-0.3, -0.2)), Point(1.0, (-0.5, -0.4))],
                     stamp=5.0)
    out, prog = f.sample(4.9, [0.0, 0.0, 0.0])
    assert out == [0.0, 0.0, 0.0] and not prog.active
    out, _ = f.sample(5.0, out)
    assert out == pytest.approx([-0.3, -0.2, 0.0])
    out, _ = f.sample(5.5, out)
    assert out == pytest.approx([-0.4, -0.3, 0.0])


def test_a_new_trajectory_replaces_the_running_one_from_where_it_is():
    f = TrajectoryFollower(JOINTS)
    f.set_trajectory(0.0, ['mp'], [Point(2.0, (-1.0,))])
    out, _ = f.sample(1.0, [0.0, 0.0, 0.0])
    assert out[2] == pytest.approx(-0.5)
    f.set_trajectory(1.0, ['mp'], [Point(1.0, (0.0,))])     # back to 0 within 1 s
    out, _ = f.sample(1.5, out)
    assert out[2] == pytest.approx(-0.25)                   # from -0.5, halfway to 0
    out, prog = f.sample(2.5, out)
    assert out[2] == pytest.approx(0.0) and prog.done


def test_a_later_trajectory_takes_over_at_its_start():
    f = TrajectoryFollower(JOINTS)
    f.set_trajectory(0.0, ['mp'], [Point(2.0, (-1.0,))])
    f.set_trajectory(0.0, ['mp', 'dip'], [Point(1.0, (0.0, -0.2))], stamp=1.0)
    out, _ = f.sample(0.5, [0.0, 0.0, 0.0])
    assert out[2] == pytest.approx(-0.25)                   # the first one still runs
    out, _ = f.sample(1.5, out)
    # the second started at 1 s from mp = -0.5 (where the first was) and dip = 0
    assert out == pytest.approx([-0.1, 0.0, -0.25])


def test_velocities_make_a_cubic_segment():
    f = TrajectoryFollower(['mp'])
    f.set_trajectory(0.0, ['mp'], [Point(0.0, (0.0,), (0.0,)), Point(2.0, (-1.0,), (0.0,))])
    out, _ = f.sample(1.0, [0.0])
    assert out[0] == pytest.approx(-0.5)                    # symmetric: the midpoint
    out, _ = f.sample(0.5, [0.0])
    assert out[0] == pytest.approx(-(3 * 0.25 ** 2 - 2 * 0.25 ** 3))   # slow start


@pytest.mark.parametrize('names, points, match', [
    ([], [Point(1.0, ())], 'empty'),
    (['hinge'], [Point(1.0, (0.0,))], "unknown joint names \\['hinge'\\]"),
    (['mp', 'mp'], [Point(1.0, (0.0, 0.0))], 'named twice'),
    (['mp'], [], 'no points'),
    (['mp'], [Point(-1.0, (0.0,))], 'time_from_start = -1.0 s must be >= 0'),
    (['mp'], [Point(1.0, (0.0,)), Point(1.0, (0.1,))], r'points\[1\].* must be after'),
    (['mp'], [Point(1.0, (0.0, 1.0))], '2 positions for 1 joints'),
    (['mp'], [Point(1.0, (math.nan,))], 'not finite'),
    (['mp'], [Point(1.0, (0.0,), (1.0, 2.0))], '2 velocities'),
])
def test_invalid_trajectories_are_refused_and_change_nothing(names, points, match):
    f = TrajectoryFollower(JOINTS)
    f.set_trajectory(0.0, ['mp'], [Point(1.0, (-1.0,))])
    with pytest.raises(TrajectoryError, match=match):
        f.set_trajectory(0.5, names, points)
    out, _ = f.sample(1.0, [0.0, 0.0, 0.0])
    assert out[2] == pytest.approx(-1.0)                    # the accepted one still runs


@given(st.lists(st.floats(-1.5, 0.0), min_size=2, max_size=6),
       st.floats(0.0, 10.0))
def test_linear_targets_stay_within_the_points_and_the_origin(positions, t):
    f = TrajectoryFollower(['mp'])
    f.set_trajectory(0.0, ['mp'], [Point(0.5 * (k + 1), (p,)) for k, p in enumerate(positions)])
    out, _ = f.sample(t, [0.0])
    assert min(positions + [0.0]) - 1e-12 <= out[0] <= max(positions + [0.0]) + 1e-12
