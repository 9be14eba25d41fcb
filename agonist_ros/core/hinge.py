"""
Joint angle of a hinge from the orientations of two 6-DOF sensors (no rclpy).

One sensor is fixed to the joint's proximal link, one to its distal link; each reports its
orientation in the tracker's (transmitter's) frame. With ``P`` and ``D`` the sensors'
orientations (rotations sensor frame -> transmitter frame):

* the **relative rotation** ``R = P^-1 D`` is the distal sensor's frame in the proximal
  sensor's frame; it does not depend on where the rig stands in the transmitter's field;
* at the straight (zero) pose it is ``Z``; flexing the joint by ``theta`` about the hinge
  turns it into ``Rot(a, theta) Z``, where ``a`` is the hinge axis in the proximal sensor's
  frame, whatever the two mountings are (``Rot(a, theta) = R Z^-1``);
* the **twist** of ``R Z^-1`` about ``a`` (swing-twist decomposition) is the joint angle; the
  swing, a rotation about an axis perpendicular to ``a``, is what the rig does besides
  turning about its hinge (sensor noise, a loose mounting) and does not enter the angle.

The calibration (:func:`fit_hinge`) finds ``Z`` (the average relative rotation while the
joint is held straight) and ``a`` (the principal axis of the rotation vectors of ``R Z^-1``
over a sweep through the joint's range), oriented so that the flexion of the sweep reads
negative (the package's convention: 0 straight, flexion negative).

Quaternions are ``(w, x, y, z)`` (scalar first, Hamilton product, ``v' = q v q*``). The
per-sample path (:meth:`HingeCalibration.angle`) is plain float arithmetic: a sample has a
handful of joints, for which numpy's per-call overhead would be most of the work.
"""

from dataclasses import dataclass
import math
from typing import Iterable, List, Mapping, Sequence, Tuple

import numpy as np

Quat = Tuple[float, float, float, float]
Vec = Tuple[float, float, float]

#: |q| may differ from 1 by this much before a quaternion is refused (records are doubles)
NORM_TOLERANCE = 1e-3


def _floats(values: Iterable[float], n: int, what: str) -> Tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f'{what} must be {n} numbers, got {values!r}') from None
    if len(out) != n:
        raise ValueError(f'{what} must be {n} numbers, got {len(out)}: {list(out)}')
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f'{what} must be finite, got {list(out)}')
    return out


def normalize(q: Sequence[float], what: str = 'quaternion') -> Quat:
    """Return ``q`` with norm 1; ValueError if it is not finite or not near a unit quaternion."""
    w, x, y, z = _floats(q, 4, what)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(n - 1.0) > NORM_TOLERANCE:
        raise ValueError(f'{what} {[w, x, y, z]} has norm {n:.6g}, not 1 '
                         f'(within {NORM_TOLERANCE})')
    return (w / n, x / n, y / n, z / n)


def unit_vector(v: Sequence[float], what: str = 'axis') -> Vec:
    """Return ``v`` scaled to length 1; ValueError if it is not finite or (near) zero."""
    x, y, z = _floats(v, 3, what)
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-9:
        raise ValueError(f'{what} {[x, y, z]} has no direction (length {n:.3g})')
    return (x / n, y / n, z / n)


def multiply(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product ``a b`` (rotate by ``b``, then by ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def conjugate(q: Sequence[float]) -> Quat:
    """Return the conjugate of ``q`` (the inverse of a unit quaternion)."""
    w, x, y, z = q
    return (w, -x, -y, -z)


def from_axis_angle(axis: Sequence[float], angle: float) -> Quat:
    """Rotation by ``angle`` (rad, right hand) about ``axis``."""
    x, y, z = unit_vector(axis)
    s = math.sin(0.5 * angle)
    return (math.cos(0.5 * angle), s * x, s * y, s * z)


def from_rotation_vector(r: Sequence[float]) -> Quat:
    """Rotation by ``|r|`` about ``r``."""
    x, y, z = (float(v) for v in r)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-300:
        return (1.0, 0.0, 0.0, 0.0)
    return from_axis_angle((x, y, z), angle)


def rotation_vector(q: Sequence[float]) -> Vec:
    """Return axis * angle of ``q``, angle in [0, pi]."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-300:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(s, w)
    return (x / s * angle, y / s * angle, z / s * angle)


def angle_of(q: Sequence[float]) -> float:
    """Rotation angle of ``q`` in [0, pi] (rad)."""
    w, x, y, z = q
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


def rotate(q: Sequence[float], v: Sequence[float]) -> Vec:
    """Return ``v`` rotated by ``q``."""
    _, x, y, z = multiply(multiply(q, (0.0, *v)), conjugate(q))
    return (x, y, z)


def relative_rotation(proximal: Sequence[float], distal: Sequence[float]) -> Quat:
    """
    Return the distal sensor's orientation in the proximal sensor's frame, ``P^-1 D``.

    ``proximal`` and ``distal`` are the sensors' orientations in one common frame (sensor
    frame -> that frame), unit quaternions.
    """
    return multiply(conjugate(proximal), distal)


def swing_twist(q: Sequence[float], axis: Sequence[float]) -> Tuple[Quat, Quat]:
    """
    Split ``q`` into ``swing * twist`` about the unit vector ``axis``.

    ``twist`` turns about ``axis``, ``swing`` about an axis perpendicular to it.
    When ``q`` turns through exactly 180 deg about an axis perpendicular to ``axis``, the
    twist is undefined; the identity is returned as the twist.
    """
    w, x, y, z = q
    ax, ay, az = axis
    p = x * ax + y * ay + z * az
    n = math.sqrt(w * w + p * p)
    if n < 1e-12:
        twist = (1.0, 0.0, 0.0, 0.0)
    else:
        twist = (w / n, p / n * ax, p / n * ay, p / n * az)
    return multiply(q, conjugate(twist)), twist


def twist_angle(q: Sequence[float], axis: Sequence[float]) -> float:
    """Return the angle (rad, in [-pi, pi]) by which ``q`` turns about the unit ``axis``."""
    w, x, y, z = q
    p = x * axis[0] + y * axis[1] + z * axis[2]
    if w < 0.0:
        w, p = -w, -p
    return 2.0 * math.atan2(p, w)


@dataclass(frozen=True)
class HingeCalibration:
    """
    The calibration of one joint's sensor pair.

    ``axis``: the hinge axis in the proximal sensor's frame (unit vector), pointing so that
    flexion turns negative about it; ``zero``: the relative rotation at the straight pose.
    """

    axis: Vec
    zero: Quat

    def __post_init__(self) -> None:
        object.__setattr__(self, 'axis', unit_vector(self.axis, 'hinge axis'))
        object.__setattr__(self, 'zero', normalize(self.zero, 'zero-pose rotation'))

    def angle(self, relative: Sequence[float]) -> float:
        """Return the joint angle, rad, of a relative rotation ``P^-1 D``."""
        return twist_angle(multiply(relative, conjugate(self.zero)), self.axis)

    def swing(self, relative: Sequence[float]) -> float:
        """Return the rotation of ``relative`` that is not about the hinge (rad, >= 0)."""
        swing, _ = swing_twist(multiply(relative, conjugate(self.zero)), self.axis)
        return angle_of(swing)


class CalibrationError(ValueError):
    """A zero pose or sweep from which no hinge can be fitted (the message says why)."""


@dataclass(frozen=True)
class HingeFit:
    """The result of :func:`fit_hinge`: the calibration and how well it fits (rad)."""

    calibration: HingeCalibration
    #: RMS of the swing (rotation not about the fitted axis) over the sweep
    residual: float
    #: the largest swing of one sweep sample
    max_swing: float
    #: joint angles the sweep covered: min, max (rad, flexion negative)
    covered: Tuple[float, float]
    #: largest angle between a zero-pose sample and their average
    zero_spread: float
    samples: int


def average_rotation(quaternions: Sequence[Sequence[float]]) -> Quat:
    """
    Return the average of unit quaternions, whatever their signs.

    Markley et al. 2007: the principal eigenvector of ``sum q q^T``.
    """
    q = np.asarray(quaternions, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4 or len(q) == 0:
        raise CalibrationError(f'need at least one quaternion (w, x, y, z), got shape {q.shape}')
    values, vectors = np.linalg.eigh(q.T @ q)
    mean = vectors[:, int(np.argmax(values))]
    if mean[0] < 0.0:
        mean = -mean
    return tuple(float(v) for v in mean / np.linalg.norm(mean))


def fit_hinge(zero: Sequence[Sequence[float]], sweep: Sequence[Sequence[float]], *,
              max_residual: float = math.radians(5.0), min_range: float = math.radians(20.0),
              max_zero_spread: float = math.radians(2.0),
              flexion_threshold: float = math.radians(10.0)) -> HingeFit:
    """
    Fit the zero pose and hinge axis from relative rotations ``P^-1 D``.

    ``zero``: samples while the joint is held straight; ``sweep``: samples while it is flexed
    through its range, starting from straight. The zero pose is their average rotation; the
    axis is the principal axis of the sweep's rotation vectors (of ``R Z^-1``), oriented so
    that the first sweep sample more than ``flexion_threshold`` from straight reads negative
    (the lab flexes first). Raises :class:`CalibrationError`: a zero pose that moved by more
    than ``max_zero_spread``, a sweep that covered less than ``min_range``, or one that does
    not turn about one axis (RMS swing ``residual`` > ``max_residual``).
    """
    if len(zero) < 1:
        raise CalibrationError('no zero-pose samples: hold the joint straight while recording')
    zero_q = [normalize(q, f'zero-pose sample {k}') for k, q in enumerate(zero)]
    sweep_q = [normalize(q, f'sweep sample {k}') for k, q in enumerate(sweep)]
    if len(sweep_q) < 3:
        raise CalibrationError(f'{len(sweep_q)} sweep samples: flex the joint through its range '
                               'while recording (at least 3 samples)')
    z = average_rotation(zero_q)
    spread = max(angle_of(multiply(q, conjugate(z))) for q in zero_q)
    if spread > max_zero_spread:
        raise CalibrationError(
            f'the joint moved during the zero pose: samples up to {math.degrees(spread):.2f} '
            f'deg from their average > {math.degrees(max_zero_spread):.2f} deg; hold it still')
    deltas = [multiply(q, conjugate(z)) for q in sweep_q]
    r = np.array([rotation_vector(d) for d in deltas])
    values, vectors = np.linalg.eigh(r.T @ r)
    axis = vectors[:, int(np.argmax(values))]
    angles = np.linalg.norm(r, axis=1)
    first = int(np.argmax(angles > flexion_threshold)) if (angles > flexion_threshold).any() \
        else int(np.argmax(angles))
    if float(r[first] @ axis) > 0.0:
        axis = -axis
    calibration = HingeCalibration(tuple(float(v) for v in axis), z)
    twists = np.array([calibration.angle(q) for q in sweep_q])
    swings = np.array([calibration.swing(q) for q in sweep_q])
    residual = float(np.sqrt(np.mean(swings ** 2)))
    fit = HingeFit(calibration, residual, float(swings.max()),
                   (float(twists.min()), float(twists.max())), float(spread),
                   len(zero_q) + len(sweep_q))
    covered = fit.covered[1] - fit.covered[0]
    if covered < min_range:
        raise CalibrationError(
            f'the sweep covered {math.degrees(covered):.1f} deg < {math.degrees(min_range):.1f}'
            ' deg: flex the joint through its range')
    if residual > max_residual:
        raise CalibrationError(
            f'the sweep does not turn about one axis: residual (RMS swing) '
            f'{math.degrees(residual):.2f} deg > {math.degrees(max_residual):.2f} deg '
            f'(largest {math.degrees(fit.max_swing):.2f} deg); check that both sensors are '
            'fixed to their links and that only this joint moved')
    return fit


class HingeMapError(ValueError):
    """A sample lacks a sensor a joint needs."""


@dataclass(frozen=True)
class JointSensors:
    """The sensor pair of one joint (sensor IDs as the tracker numbers them) + calibration."""

    proximal: int
    distal: int
    calibration: HingeCalibration

    def __post_init__(self) -> None:
        for name in ('proximal', 'distal'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f'{name} sensor must be an integer >= 0, got {v!r}')
        if self.proximal == self.distal:
            raise ValueError(f'proximal and distal sensor are the same ({self.proximal})')


class HingeMap:
    """Joint name -> :class:`JointSensors`; orientations -> joint angles in ``joints`` order."""

    def __init__(self, joints: Sequence[str], sensors: Mapping[str, JointSensors]) -> None:
        joints = list(joints)
        if not joints:
            raise ValueError('joints must name at least one joint')
        missing = [j for j in joints if j not in sensors]
        if missing:
            raise ValueError(f'no sensor pair configured for joint(s) {missing}')
        extra = sorted(set(sensors) - set(joints))
        if extra:
            raise ValueError(f'sensor pairs configured for unknown joint(s) {extra}; joints '
                             f'are {joints}')
        self.joints = tuple(joints)
        self.entries = tuple(sensors[j] for j in joints)

    @property
    def sensor_ids(self) -> Tuple[int, ...]:
        """Every sensor a joint uses, sorted."""
        return tuple(sorted({s for e in self.entries for s in (e.proximal, e.distal)}))

    def angles(self, orientations: Mapping[int, Sequence[float]]) -> List[float]:
        """Return the joint angles, rad, of sensor orientations (sensor -> transmitter)."""
        out = []
        for joint, e in zip(self.joints, self.entries):
            try:
                p, d = orientations[e.proximal], orientations[e.distal]
            except KeyError as exc:
                raise HingeMapError(f'joint {joint}: no orientation of sensor {exc.args[0]}') \
                    from None
            out.append(e.calibration.angle(relative_rotation(p, d)))
        return out

    def swings(self, orientations: Mapping[int, Sequence[float]]) -> List[float]:
        """Return each joint's rotation not about its hinge axis, rad (calibration check)."""
        return [e.calibration.swing(relative_rotation(orientations[e.proximal],
                                                      orientations[e.distal]))
                for e in self.entries]
