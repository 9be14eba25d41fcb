"""
Coordination of an antagonistic muscle pair by ratio (Ar) and activity (Ac).

The equations of the paper (section 3), each with its defined behaviour at the edges:

* eq. 5   ``Ar = (theta - theta_min) / (theta_max - theta_min)``  (:func:`theta_to_ar`)
* eq. 7   ``Ar = (u - theta_min) / (theta_max - theta_min)``      (:func:`u_to_ar`, same map)
* eq. 3-4 ``Pe = Ar Ac``, ``Pf = (1 - Ar) Ac``                    (:func:`pressures_from_ar_ac`)
* eq. 1-2 ``Ar = Pe / (Pe + Pf)``, ``Ac = Pe + Pf``               (:func:`ar_ac_from_pressures`)
* eq. 8-17 one extensor shared by a tendon group of n joints, Ac given on the master joint
  (:func:`solve_tendon_group`).

Each equation is computed in one place, a function that runs once per control cycle on lists
of floats for every joint of a hand (:func:`angles_to_ar` for eq. 5 and 7,
:func:`tendon_pressures` for eq. 3-4 and 11-17, :func:`clip_pressures` for saturation), with
per-joint constants prepared once (:func:`ar_row`, :func:`group_row`; plain tuples, which a
loop unpacks faster than any tuple subclass). These take their inputs as valid (checked once,
when the rows were built) and do nothing but the arithmetic, because the controller calls
them on every cycle. The scalar functions above check their inputs, refuse bad ones with
:class:`CoordinationError`, and then call them.

Edge behaviour (documented here once, tested in ``test/test_coordination.py``):

* A target (or PID output u) outside ``[theta_min, theta_max]`` is clamped into the range;
  the result carries ``clamped=True``.
* Non-finite inputs (NaN, +/-Inf) are refused with :class:`CoordinationError`, never turned
  into NaN pressures. ``theta_min >= theta_max`` and ``Ac <= 0`` are refused the same way.
* In a tendon group with more than one joint the shared extensor pressure is divided by the
  joints' Ar (eq. 14-15). Every Ar of such a group is therefore floored at :data:`AR_FLOOR`
  (flagged ``floored``): eq. 14-17 stay finite, and the master's ``Pe`` never collapses to 0.
  A lone pair (one joint) has no division and uses Ar in ``[0, 1]`` unfloored.
* Pressures above ``p_max`` are saturated to ``p_max`` and flagged per actuator
  (:func:`saturate`); negative pressures cannot arise from valid Ar/Ac but are clipped to 0
  and flagged all the same.
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

import numpy as np

#: Smallest Ar used inside a shared-extensor group (eq. 14-17 divide by Ar). At 0.02 the
#: flexor of a fully flexed joint asks for 49 x Pe, which saturates at p_max anyway, so the
#: floor changes no reachable command while keeping every number finite.
AR_FLOOR = 0.02


class CoordinationError(ValueError):
    """An input the Ar/Ac equations cannot take (non-finite, empty range, Ac <= 0)."""


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise CoordinationError(f'{name} = {value!r} is not finite')
    return value


def _check_range(theta_min: float, theta_max: float) -> None:
    _finite('theta_min', theta_min)
    _finite('theta_max', theta_max)
    if not theta_min < theta_max:
        raise CoordinationError(
            f'theta_min = {theta_min!r} must be < theta_max = {theta_max!r}')


#: Per joint, what eq. 5 / 7 need: ``(theta_min, theta_max - theta_min, floor)``.
ArRow = Tuple[float, float, float]
#: Per joint, what eq. 11-17 need: ``(master, ac_own, ac_master, flexor, extensor)``.
GroupRow = Tuple[int, Optional[float], float, int, int]


def ar_row(theta_min: float, theta_max: float, shared: bool = False) -> ArRow:
    """
    Return what eq. 5 / 7 need of a joint; refuse a non-finite or empty range.

    ``(theta_min, span, floor)``: ``span = theta_max - theta_min`` (rad) and the smallest
    Ar, :data:`AR_FLOOR` in a shared-extensor group (``shared``), else 0.
    """
    _check_range(theta_min, theta_max)
    return (float(theta_min), float(theta_max) - float(theta_min),
            AR_FLOOR if shared else 0.0)


def angles_to_ar(values: Sequence[float],
                 rows: Sequence[ArRow]) -> Tuple[List[float], List[bool]]:
    """
    Return Ar per joint by eq. 5 (``values`` are angles) or eq. 7 (PID outputs u), and flags.

    ``Ar = (value - theta_min) / (theta_max - theta_min)`` clamped into ``[floor, 1]``; the
    flag is True where the clamp or the floor changed it. ``values`` are finite floats, one
    per row (unchecked: the per-cycle path).
    """
    ars = []
    limited = []
    add_ar, add_limited = ars.append, limited.append
    for value, (theta_min, span, floor) in zip(values, rows):
        raw = (value - theta_min) / span
        ar = floor if raw < floor else (1.0 if raw > 1.0 else raw)
        add_ar(ar)
        add_limited(ar != raw)
    return ars, limited


def theta_to_ar(theta: float, theta_min: float, theta_max: float) -> Tuple[float, bool]:
    """Map an angle to Ar by eq. 5; return ``(Ar, clamped)`` with Ar in [0, 1]."""
    theta = _finite('theta', theta)
    (ar,), (clamped,) = angles_to_ar([theta], [ar_row(theta_min, theta_max)])
    return ar, clamped


def u_to_ar(u: float, theta_min: float, theta_max: float) -> Tuple[float, bool]:
    """Map the PID control signal u to Ar by eq. 7 (the same affine map as eq. 5)."""
    return theta_to_ar(u, theta_min, theta_max)


def ar_to_theta(ar: float, theta_min: float, theta_max: float) -> float:
    """Invert eq. 5: the angle the ideal joint holds at ratio Ar."""
    ar = _finite('Ar', ar)
    _check_range(theta_min, theta_max)
    return theta_min + ar * (theta_max - theta_min)


def _check_ac(ac: float) -> float:
    ac = _finite('Ac', ac)
    if ac <= 0.0:
        raise CoordinationError(f'Ac = {ac!r} MPa must be > 0')
    return ac


def pressures_from_ar_ac(ar: float, ac: float) -> Tuple[float, float]:
    """Return ``(Pe, Pf)`` of eq. 3-4 for Ar in [0, 1] and Ac > 0 (MPa)."""
    ar = _finite('Ar', ar)
    if not 0.0 <= ar <= 1.0:
        raise CoordinationError(f'Ar = {ar!r} must be within [0, 1]')
    ac = _check_ac(ac)
    (pf, pe), _ = tendon_pressures([ar], [group_row(0, ac, ac, 0, 1)], [True], 2)
    return pe, pf


def ar_ac_from_pressures(pe: float, pf: float) -> Tuple[float, float]:
    """Return ``(Ar, Ac)`` of eq. 1-2 from the extensor and flexor pressures (MPa)."""
    pe = _finite('Pe', pe)
    pf = _finite('Pf', pf)
    if pe < 0.0 or pf < 0.0:
        raise CoordinationError(f'pressures must be >= 0 MPa, got Pe = {pe!r}, Pf = {pf!r}')
    ac = pe + pf
    if ac <= 0.0:
        raise CoordinationError('Ar is undefined when Pe + Pf = 0 (both muscles vented)')
    return pe / ac, ac


@dataclass(frozen=True)
class GroupSolution:
    """
    Pressures of one tendon group (eq. 11-17) before saturation.

    ``flexor`` and ``ac`` and ``ar`` and ``floored`` are per joint, in the group's order.
    """

    extensor: float
    flexor: Tuple[float, ...]
    ac: Tuple[float, ...]
    ar: Tuple[float, ...]
    floored: Tuple[bool, ...]


def group_row(master: int, ac_own: Optional[float], ac_master: float, flexor: int,
              extensor: int) -> GroupRow:
    """
    Return what eq. 11-17 need of a joint (indices into the hand's joints and actuators).

    ``master``: the joint whose Ac is given in this joint's group; ``ac_own``: this joint's
    Ac if it is that master, else None; ``ac_master``: the master's Ac (MPa, > 0, checked
    by the caller); ``flexor``: this joint's flexor; ``extensor``: its group's extensor.
    """
    return (master, ac_own, ac_master, flexor, extensor)


def tendon_pressures(ars: Sequence[float], rows: Sequence[GroupRow], active: Sequence[bool],
                     n_actuators: int) -> Tuple[List[float], List[float]]:
    """
    Return the pressures per actuator and Ac per joint of eq. 3-4 and 11-17 (MPa).

    For every group, with Ar of its master ``m``: ``Pe = Ar_m Ac_m`` (eq. 11) on the shared
    extensor, ``Pf_m = (1 - Ar_m) Ac_m`` (eq. 12), and for every other joint ``Ac_j = Pe /
    Ar_j`` (eq. 13-15) and ``Pf_j = (1 - Ar_j) Ac_j`` (eq. 16-17); a lone pair is eq. 3-4.
    A joint that is not ``active`` leaves its flexor (and, for a master, the extensor) at 0.
    ``ars`` come from :func:`angles_to_ar` (a non-master's Ar >= :data:`AR_FLOOR` > 0); no
    saturation here (:func:`clip_pressures`). Unchecked: the per-cycle path.
    """
    pressures = [0.0] * n_actuators
    acs = []
    add_ac = acs.append
    for (master, ac_own, ac_master, flexor, extensor), ar, on in zip(rows, ars, active):
        pe = ars[master] * ac_master                          # eq. 11
        ac = ac_own if ac_own is not None else pe / ar        # eq. 13-15
        add_ac(ac)
        if on:
            pressures[flexor] = (1.0 - ar) * ac               # eq. 12, 16-17
            if ac_own is not None:
                pressures[extensor] = pe
    return pressures, acs


def solve_tendon_group(ars: Sequence[float], master: int, ac_master: float) -> GroupSolution:
    """
    Solve a tendon group: n flexor joints sharing one extensor (eq. 8-17).

    ``ars`` are the joints' Ar (eq. 8-10, already in [0, 1]); ``master`` indexes the joint
    whose Ac is given (the paper's MP, Ac3). Then ``Pe = Ar_m Ac_m`` (eq. 11),
    ``Pf_m = (1 - Ar_m) Ac_m`` (eq. 12) and for every other joint ``Ac_j = Pe / Ar_j``
    (eq. 13-15) and ``Pf_j = (1 - Ar_j) Ac_j`` (eq. 16-17). For n > 1 every Ar is floored at
    :data:`AR_FLOOR` (see the module docstring); for n = 1 this is eq. 3-4.
    """
    n = len(ars)
    if n == 0:
        raise CoordinationError('a tendon group needs at least one joint')
    if not 0 <= master < n:
        raise CoordinationError(f'master index {master} outside the group of {n} joints')
    ac_master = _check_ac(ac_master)
    floor = AR_FLOOR if n > 1 else 0.0
    used = []
    floored = []
    for k, ar in enumerate(ars):
        ar = _finite(f'Ar[{k}]', ar)
        if not 0.0 <= ar <= 1.0:
            raise CoordinationError(f'Ar[{k}] = {ar!r} must be within [0, 1]')
        used.append(max(ar, floor))
        floored.append(ar < floor)
    rows = [group_row(master, ac_master if k == master else None, ac_master, k, n)
            for k in range(n)]
    pressures, acs = tendon_pressures(used, rows, [True] * n, n + 1)
    return GroupSolution(pressures[n], tuple(pressures[:n]), tuple(acs), tuple(used),
                         tuple(floored))


def clip_pressures(pressures: Sequence[float],
                   p_max: float) -> Tuple[List[float], List[bool]]:
    """
    Clip finite pressures into ``[0, p_max]``; return the clipped list and a flag per value.

    Unchecked (the per-cycle path): :func:`saturate` refuses non-finite values first.
    """
    clipped = [0.0 if p < 0.0 else (p_max if p > p_max else p) for p in pressures]
    return clipped, [c != p for c, p in zip(clipped, pressures)]


def saturate(pressures: np.ndarray, p_max: float) -> Tuple[np.ndarray, np.ndarray]:
    """
    Clip pressures into ``[0, p_max]``; return ``(clipped, flags)`` per actuator.

    Non-finite pressures are refused: they can only come from a bug upstream, and a valve
    must never see them.
    """
    p_max = _finite('p_max', p_max)
    if p_max <= 0.0:
        raise CoordinationError(f'p_max = {p_max!r} MPa must be > 0')
    arr = np.asarray(pressures, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise CoordinationError(f'pressure[{bad}] = {float(arr[bad])!r} is not finite')
    clipped, flags = clip_pressures(arr.ravel().tolist(), p_max)
    return (np.array(clipped, dtype=float).reshape(arr.shape),
            np.array(flags, dtype=bool).reshape(arr.shape))
