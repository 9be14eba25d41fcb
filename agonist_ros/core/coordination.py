"""
Coordination of an antagonistic muscle pair by ratio (Ar) and activity (Ac).

The equations of the paper (section 3), each with its defined behaviour at the edges:

* eq. 5   ``Ar = (theta - theta_min) / (theta_max - theta_min)``  (:func:`theta_to_ar`)
* eq. 7   ``Ar = (u - theta_min) / (theta_max - theta_min)``      (:func:`u_to_ar`, same map)
* eq. 3-4 ``Pe = Ar Ac``, ``Pf = (1 - Ar) Ac``                    (:func:`pressures_from_ar_ac`)
* eq. 1-2 ``Ar = Pe / (Pe + Pf)``, ``Ac = Pe + Pf``               (:func:`ar_ac_from_pressures`)
* eq. 8-17 one extensor shared by a tendon group of n joints, Ac given on the master joint
  (:func:`solve_tendon_group`).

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
from typing import Sequence, Tuple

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


def theta_to_ar(theta: float, theta_min: float, theta_max: float) -> Tuple[float, bool]:
    """Map an angle to Ar by eq. 5; return ``(Ar, clamped)`` with Ar in [0, 1]."""
    theta = _finite('theta', theta)
    _check_range(theta_min, theta_max)
    ar = (theta - theta_min) / (theta_max - theta_min)
    if ar < 0.0:
        return 0.0, True
    if ar > 1.0:
        return 1.0, True
    return ar, False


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
    return ar * ac, (1.0 - ar) * ac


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
    pe = used[master] * ac_master
    acs = []
    flexors = []
    for k, ar in enumerate(used):
        ac_k = ac_master if k == master else pe / ar
        acs.append(ac_k)
        flexors.append((1.0 - ar) * ac_k)
    return GroupSolution(pe, tuple(flexors), tuple(acs), tuple(used), tuple(floored))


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
    clipped = np.clip(arr, 0.0, p_max)
    return clipped, clipped != arr
