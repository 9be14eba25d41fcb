"""Hinge angle from two sensor orientations: swing-twist, relative rotation, calibration fit."""

import math

from agonist_ros.core import hinge
from hypothesis import assume, given, settings, strategies as st
import numpy as np
import pytest

DEG = math.pi / 180.0
unit = st.floats(-1.0, 1.0, allow_nan=False)
vectors = st.tuples(unit, unit, unit).filter(lambda v: math.sqrt(sum(c * c for c in v)) > 0.1)
quaternions = st.tuples(unit, unit, unit, unit).filter(
    lambda q: math.sqrt(sum(c * c for c in q)) > 0.1)
angles = st.floats(-math.pi + 1e-6, math.pi - 1e-6, allow_nan=False)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _matrix(q):
    """Rotation matrix of (w, x, y, z): the textbook formula, independent of hinge.py."""
    w, x, y, z = _unit(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rodrigues(axis, angle):
    k = _unit(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _twist_by_matrices(r, a):
    """
    Return the twist of matrix ``r`` about unit ``a``, by matrices.

    Remove the swing (the shortest rotation that takes ``a`` to ``r a``), then read the angle
    of what is left in the plane normal to ``a``.
    """
    ra = r @ a
    k = np.cross(a, ra)
    swing = np.eye(3)
    if np.linalg.norm(k) > 1e-15:
        swing = _rodrigues(k, math.atan2(np.linalg.norm(k), a @ ra))
    t = swing.T @ r
    u = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(u) < 0.5:
        u = np.cross(a, [0.0, 1.0, 0.0])
    u = _unit(u)
    tu = t @ u
    return math.atan2(a @ np.cross(u, tu), u @ tu)


def _wrapped(d):
    return (d + math.pi) % (2 * math.pi) - math.pi


def _perpendicular(a, v):
    p = np.asarray(v, dtype=float) - (np.asarray(v) @ a) * a
    return p


@settings(max_examples=300, deadline=None)
@given(q=quaternions, axis=vectors)
def test_twist_agrees_with_an_independent_matrix_formula(q, axis):
    a = _unit(axis)
    r = _matrix(q)
    assume(a @ (r @ a) > -0.99)          # a swing of 180 deg has no defined twist
    expected = _twist_by_matrices(r, a)
    got = hinge.twist_angle(hinge.normalize(_unit(q)), tuple(a))
    assert abs(_wrapped(got - expected)) <= 1e-9


@settings(max_examples=300, deadline=None)
@given(axis=vectors, other=vectors, theta=angles, beta=st.floats(-3.0, 3.0),
       swing_first=st.booleans())
def test_swing_about_other_axes_does_not_leak_into_the_twist(
        axis, other, theta, beta, swing_first):
    a = _unit(axis)
    p = _perpendicular(a, other)
    assume(np.linalg.norm(p) > 1e-3)
    twist = hinge.from_axis_angle(tuple(a), theta)
    swing = hinge.from_axis_angle(tuple(p), beta)
    q = hinge.multiply(swing, twist) if swing_first else hinge.multiply(twist, swing)
    assert abs(_wrapped(hinge.twist_angle(q, tuple(a)) - theta)) <= 1e-9
    s, t = hinge.swing_twist(q, tuple(a))
    assert hinge.multiply(s, t) == pytest.approx(q, abs=1e-12)
    # the swing part turns about an axis perpendicular to a: no component along a
    assert abs(np.dot(s[1:], a)) <= 1e-12


def _rig(mount_p, mount_d, base, hinge_axis, theta):
    """Sensor orientations of a simulated hinge: link orientations times the mountings."""
    proximal_link = base
    distal_link = hinge.multiply(base, hinge.from_axis_angle(hinge_axis, theta))
    return (hinge.multiply(proximal_link, hinge.normalize(_unit(mount_p))),
            hinge.multiply(distal_link, hinge.normalize(_unit(mount_d))))


@settings(max_examples=200, deadline=None)
@given(mount_p=quaternions, mount_d=quaternions, base=quaternions, base2=quaternions,
       hinge_axis=vectors, theta=angles)
def test_relative_rotation_gives_the_angle_whatever_the_mountings_and_the_rig_pose(
        mount_p, mount_d, base, base2, hinge_axis, theta):
    base = hinge.normalize(_unit(base))
    n = tuple(_unit(hinge_axis))
    mp = hinge.normalize(_unit(mount_p))
    # the calibration a lab would get: the zero pose, and the hinge axis in the proximal
    # sensor's frame (M_p^-1 n)
    zero = hinge.relative_rotation(*_rig(mount_p, mount_d, base, n, 0.0))
    cal = hinge.HingeCalibration(hinge.rotate(hinge.conjugate(mp), n), zero)
    for b in (base, hinge.normalize(_unit(base2))):     # the rig moved in the field
        rel = hinge.relative_rotation(*_rig(mount_p, mount_d, b, n, theta))
        assert abs(_wrapped(cal.angle(rel) - theta)) <= 1e-9
        assert cal.swing(rel) <= 1e-7


def _sweep(rng, mount_p, mount_d, n, angles_rad, noise):
    """Noisy relative rotations of a hinge flexed through ``angles_rad`` (per-sensor noise)."""
    out = []
    for theta in angles_rad:
        p, d = _rig(mount_p, mount_d, (1.0, 0.0, 0.0, 0.0), n, theta)
        p = hinge.multiply(p, hinge.from_rotation_vector(rng.normal(0, noise, 3)))
        d = hinge.multiply(d, hinge.from_rotation_vector(rng.normal(0, noise, 3)))
        out.append(hinge.relative_rotation(p, d))
    return out


@settings(max_examples=60, deadline=None)
@given(mount_p=quaternions, mount_d=quaternions, hinge_axis=vectors,
       seed=st.integers(0, 2 ** 31 - 1))
def test_calibration_recovers_a_random_mounting_and_axis_within_half_a_degree(
        mount_p, mount_d, hinge_axis, seed):
    rng = np.random.default_rng(seed)
    n = tuple(_unit(hinge_axis))
    noise = 0.15 * DEG / math.sqrt(2)             # the tracker's 0.15 deg RMS on the angle
    zero = _sweep(rng, mount_p, mount_d, n, [0.0] * 100, noise)
    flex = np.concatenate([np.linspace(0, -80 * DEG, 200),
                           np.linspace(-80 * DEG, 20 * DEG, 200)])
    fit = hinge.fit_hinge(zero, _sweep(rng, mount_p, mount_d, n, flex, noise))
    mp = hinge.normalize(_unit(mount_p))
    true_axis = np.array(hinge.rotate(hinge.conjugate(mp), n))
    # flexion (negative theta of the simulated joint) reads negative: the axis keeps its sign
    axis_error = math.acos(min(1.0, float(np.dot(fit.calibration.axis, true_axis))))
    assert axis_error <= 0.5 * DEG
    true_zero = hinge.relative_rotation(*_rig(mount_p, mount_d, (1, 0, 0, 0), n, 0.0))
    zero_error = hinge.angle_of(hinge.multiply(fit.calibration.zero, hinge.conjugate(true_zero)))
    assert zero_error <= 0.5 * DEG
    assert fit.covered[0] == pytest.approx(-80 * DEG, abs=1 * DEG)
    assert fit.covered[1] == pytest.approx(20 * DEG, abs=1 * DEG)
    assert fit.residual < 1 * DEG


def test_flexing_the_simulated_joint_reads_negative_whichever_way_the_sensor_is_turned():
    rng = np.random.default_rng(3)
    n = (0.0, 0.0, 1.0)
    for mount_p in ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 0, 1), (0.5, 0.5, 0.5, 0.5)):
        zero = _sweep(rng, mount_p, (1, 0, 0, 0), n, [0.0] * 20, 0.0)
        flex = _sweep(rng, mount_p, (1, 0, 0, 0), n, np.linspace(0, -60 * DEG, 50), 0.0)
        cal = hinge.fit_hinge(zero, flex).calibration
        for theta in (-10 * DEG, -45 * DEG, 15 * DEG):
            (rel,) = _sweep(rng, mount_p, (1, 0, 0, 0), n, [theta], 0.0)
            assert cal.angle(rel) == pytest.approx(theta, abs=1e-9)


def test_a_sweep_about_two_axes_is_refused_with_the_residual():
    rng = np.random.default_rng(1)
    zero = _sweep(rng, (1, 0, 0, 0), (1, 0, 0, 0), (0, 0, 1), [0.0] * 20, 0.0)
    # turned about z, then about x: no single axis does both
    bend = hinge.from_axis_angle((0, 0, 1), -60 * DEG)
    wobble = ([hinge.from_axis_angle((0, 0, 1), t) for t in np.linspace(0, -60 * DEG, 30)]
              + [hinge.multiply(hinge.from_axis_angle((1, 0, 0), t), bend)
                 for t in np.linspace(0, -40 * DEG, 30)])
    with pytest.raises(hinge.CalibrationError, match=r'residual .* deg > 5.00 deg'):
        hinge.fit_hinge(zero, wobble)


@pytest.mark.parametrize('case, match', [
    ('small_range', r'covered \d+\.\d deg < 20.0 deg'),
    ('moving_zero', r'moved during the zero pose'),
    ('no_sweep', r'0 sweep samples'),
    ('no_zero', r'no zero-pose samples'),
])
def test_fit_refusals_say_what_and_why(case, match):
    rng = np.random.default_rng(2)
    n = (0, 0, 1)
    zero = _sweep(rng, (1, 0, 0, 0), (1, 0, 0, 0), n, [0.0] * 20, 0.0)
    sweep = _sweep(rng, (1, 0, 0, 0), (1, 0, 0, 0), n, np.linspace(0, -60 * DEG, 50), 0.0)
    if case == 'small_range':
        sweep = _sweep(rng, (1, 0, 0, 0), (1, 0, 0, 0), n, np.linspace(0, -8 * DEG, 50), 0.0)
    elif case == 'moving_zero':
        zero = _sweep(rng, (1, 0, 0, 0), (1, 0, 0, 0), n, np.linspace(0, 5 * DEG, 20), 0.0)
    elif case == 'no_sweep':
        sweep = []
    else:
        zero = []
    with pytest.raises(hinge.CalibrationError, match=match):
        hinge.fit_hinge(zero, sweep)


def test_hinge_map_reads_each_joint_from_its_pair_and_names_a_missing_sensor():
    cal = hinge.HingeCalibration((0, 0, 1), (1, 0, 0, 0))
    m = hinge.HingeMap(['a', 'b'], {'a': hinge.JointSensors(0, 1, cal),
                                    'b': hinge.JointSensors(1, 3, cal)})
    assert m.sensor_ids == (0, 1, 3)
    q = {0: (1, 0, 0, 0), 1: hinge.from_axis_angle((0, 0, 1), -0.3),
         3: hinge.from_axis_angle((0, 0, 1), -0.5)}
    assert m.angles(q) == pytest.approx([-0.3, -0.2])
    del q[3]
    with pytest.raises(hinge.HingeMapError, match='joint b: no orientation of sensor 3'):
        m.angles(q)
    with pytest.raises(ValueError, match=r"no sensor pair configured for joint\(s\) \['b'\]"):
        hinge.HingeMap(['a', 'b'], {'a': hinge.JointSensors(0, 1, cal)})
    with pytest.raises(ValueError, match='the same'):
        hinge.JointSensors(2, 2, cal)


@pytest.mark.parametrize('q, match', [((0, 0, 0, 0), 'norm 0'), ((1, 0, 0, math.nan), 'finite'),
                                      ((1, 0), '4 numbers')])
def test_bad_quaternions_are_refused_with_the_value(q, match):
    with pytest.raises(ValueError, match=match):
        hinge.normalize(q)
