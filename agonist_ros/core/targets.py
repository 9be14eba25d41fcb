"""
Targets a user sends, and whether the controller applied them (pure: no rclpy).

``send_targets`` and ``trial_runner`` publish a target on ``/joint_targets`` and confirm it
from ``/ar_ac_controller/state``, resending until the state shows it: a target sent once
cannot be lost to discovery (a new participant's first message may reach a subscriber that
has not matched it yet and is then dropped, see README, "Targets").

* :func:`parse_targets`: ``hinge=-30deg`` / ``mp=-0.7`` command-line words -> rad;
* :func:`state_rows`: the ``~/state`` message (``dim[1].label`` names the columns) -> rows;
* :func:`applied`: does a state row set show every sent target?
* :func:`postures`: named postures of a config (``send_targets`` block,
  ``posture.<name>.<joint>``).
"""

import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

#: rad: a state target within this of the sent one shows it applied.
TOLERANCE = 1e-9


def parse_targets(words: Sequence[str]) -> Dict[str, float]:
    """
    Return ``{joint: rad}`` of words ``joint=value`` (also ``joint:=value``).

    A value ending in ``deg`` is degrees, else radians. Raises ValueError naming the word.
    """
    out: Dict[str, float] = {}
    for word in words:
        name, sep, value = word.replace(':=', '=').partition('=')
        if not sep or not name:
            raise ValueError(f'target {word!r} is not joint=value (e.g. hinge=-30deg)')
        text = value.strip()
        scale = 1.0
        if text.endswith('deg'):
            text, scale = text[:-3], math.pi / 180.0
        try:
            angle = float(text) * scale
        except ValueError:
            raise ValueError(f'target {word!r}: {value!r} is not a number (rad, or deg with '
                             'the suffix deg)') from None
        if not math.isfinite(angle):
            raise ValueError(f'target {word!r}: {value!r} is not finite')
        if name in out:
            raise ValueError(f'joint {name!r} is given twice')
        out[name] = angle
    return out


def state_rows(data: Sequence[float], dims: Sequence[Tuple[str, int]]) -> List[Dict[str, float]]:
    """
    Return one ``{column: value}`` per joint row of a ``~/state`` message.

    ``dims`` are ``(label, size)`` of ``layout.dim``: dim[0] the joints, dim[1] the columns
    (``target,measured,...``). Raises ValueError on a message of another shape.
    """
    if len(dims) < 2:
        raise ValueError(f'~/state has {len(dims)} layout dims, expected 2 (joints, fields)')
    names = dims[1][0].split(',')
    n, f = int(dims[0][1]), int(dims[1][1])
    if f != len(names) or len(data) < n * f:
        raise ValueError(f'~/state: {len(data)} values for {n} joints x {f} fields '
                         f'({len(names)} names)')
    return [dict(zip(names, data[k * f:(k + 1) * f])) for k in range(n)]


def applied(sent: Mapping[str, float], rows: Sequence[Mapping[str, float]],
            joints: Sequence[str],
            limits: Optional[Mapping[str, Tuple[float, float]]] = None
            ) -> Tuple[bool, Dict[str, float]]:
    """
    Return (every sent target is in force, ``{joint: state target}``).

    The state's ``target`` column is the target clamped into ``[theta_min, theta_max]``
    (eq. 5's range), so a sent value is compared clamped by ``limits`` (``{joint: (lo,
    hi)}``, rad) when they are given.
    """
    shown: Dict[str, float] = {}
    ok = True
    for name, value in sent.items():
        k = list(joints).index(name)
        if k >= len(rows):
            return False, shown
        target = float(rows[k].get('target', math.nan))
        shown[name] = target
        if limits is not None and name in limits:
            lo, hi = limits[name]
            value = min(max(value, lo), hi)
        ok = ok and abs(target - value) <= TOLERANCE
    return ok, shown


def postures(params: Mapping[str, object]) -> Dict[str, Dict[str, float]]:
    """Return ``{name: {joint: rad}}`` from flat ``posture.<name>.<joint>`` parameters."""
    out: Dict[str, Dict[str, float]] = {}
    for key, value in params.items():
        parts = key.split('.')
        if len(parts) == 3 and parts[0] == 'posture':
            out.setdefault(parts[1], {})[parts[2]] = float(value)
    return out


def check_joints(sent: Mapping[str, float], joints: Sequence[str]) -> Optional[str]:
    """Return why ``sent`` names a joint the controller does not have, or None."""
    unknown = [n for n in sent if n not in joints]
    if unknown:
        return f"unknown joint(s) {unknown} (the controller's joints: {list(joints)})"
    return None
