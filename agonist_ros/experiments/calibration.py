"""
Calibration of the Ar-theta correspondence (the paper's future research (1), section 7).

The controller maps a desired angle to Ar by eq. 5 with ``theta_min`` / ``theta_max``. On a
real (or simulated) joint the steady state at a given Ar differs: asymmetric moment arms,
unequal muscles, a shared extensor. Both routines write the *effective* range
``theta_min' = a``, ``theta_max' = a + k`` of a fitted line ``theta = a + k Ar`` per joint
into the ``ar_ac_controller`` block of a copy of the config: a parameters YAML the
controller takes with ``--params-file`` unchanged (eq. 5 with the corrected range is exactly
the inverse of the fitted line).

* :func:`calibrate` (a lone antagonistic pair, e.g. ``one_dof``): sweeps Ar at a fixed Ac in
  feedforward (the real controller in the loop, steady state after ``duration`` s) and fits
  the line through the points inside a working window and clear of the hard stops.
  ``passes > 1`` repeats the sweep through the corrected range and refits.
* :func:`calibrate_synergy` (a tendon group with a shared extensor, e.g. ``index_finger``):
  under the shared extensor a joint's steady angle at a given Ar depends on where the other
  joints are, so a sweep that moves every joint at the same Ar does not transfer to a
  grasp posture. Instead the routine picks operating points along a posture family (a grasp
  synergy) ``s * direction`` for several scales ``s``, finds at each point the Ar vector
  that holds exactly that posture in feedforward (:func:`solve_postures`: Newton iterations
  with a finite-difference Jacobian, each iteration one batch of trials), and fits per joint
  the line through (Ar found, angle wanted) over the points. Postures between the scales
  are interpolated; the calibration holds for that family, that Ac and that activation
  schedule (MP delay) only, since a per-joint line cannot express the coupling elsewhere.
"""

import math
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from agonist_ros.core.coordination import AR_FLOOR
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path
from agonist_ros.experiments.protocols import (controller_for, FINGER_TARGETS_DEG,
                                               load_config, run_batch)
import numpy as np
import yaml

#: Scales of the §6 posture used by :func:`calibrate_synergy` by default: the §6 targets
#: themselves (s = 1) are not among them, they are interpolated.
SYNERGY_SCALES = (0.5, 0.75, 1.25, 1.5)


def _ranges(params: Mapping[str, Any]) -> Tuple[HandModel, np.ndarray, np.ndarray]:
    model = HandModel.from_parameters(params)
    tmin = np.array([s.theta_min for s in model.specs])
    tmax = np.array([s.theta_max for s in model.specs])
    return model, tmin, tmax


def sweep(params: Mapping[str, Any], ars: Sequence[float], ac: Optional[float] = None,
          duration: float = 8.0, seed: int = 0,
          sim_overrides: Optional[Mapping[str, Any]] = None, plant_config=None,
          seeds: Optional[Sequence[int]] = None, params_per_seed=None) -> np.ndarray:
    """
    Return the steady angles for every joint at the same Ar (feedforward).

    One seed: (len(ars), N). With ``seeds``: (len(seeds), len(ars), N), seed k's controller
    built from ``params_per_seed[k]`` when given (its own calibrated range).
    """
    keys = [seed] if seeds is None else [int(x) for x in seeds]
    per_seed = params_per_seed or [params] * len(keys)
    ars = np.asarray(ars, dtype=float)
    ctrls, targets, row_seeds = [], [], []
    for key, prm in zip(keys, per_seed):
        _, tmin, tmax = _ranges(prm)
        targets += list(tmin + ars[:, None] * (tmax - tmin))
        ctrls += [controller_for(prm, mode='feedforward', ac=ac) for _ in ars]
        row_seeds += [key] * len(ars)
    res = run_batch(params, ctrls, np.array(targets), row_seeds, duration, sim_overrides,
                    record_every=50, plant_config=plant_config)
    out = res.final(0.2).reshape(len(keys), len(ars), -1)
    return out[0] if seeds is None else out


def fit_ranges(ars, theta, lower, upper, stop_margin: float = math.radians(3.0),
               window=None):
    """
    Fit ``theta = a + k Ar`` per joint; return (theta_min', theta_max') arrays.

    ``ars`` is (P,) (one Ar for every joint) or (P, N); points within ``stop_margin`` of a
    hard stop are left out; ``window`` (rad, (low, high)) restricts the fit to the working
    range of the joint.
    """
    theta = np.asarray(theta, dtype=float)
    n = theta.shape[1]
    ars = np.asarray(ars, dtype=float)
    if ars.ndim == 1:
        ars = np.repeat(ars[:, None], n, axis=1)
    new_min, new_max = np.zeros(n), np.zeros(n)
    for j in range(n):
        keep = (theta[:, j] > lower[j] + stop_margin) & (theta[:, j] < upper[j] - stop_margin)
        if window is not None:
            keep &= (theta[:, j] >= window[0]) & (theta[:, j] <= window[1])
        if keep.sum() < 2:
            raise ValueError(f'joint {j}: fewer than 2 points clear of the stops')
        k, a = np.polyfit(ars[keep, j], theta[keep, j], 1)
        if k <= 0.0:
            raise ValueError(f'joint {j}: the angle does not increase with Ar (slope {k:.3g})')
        new_min[j], new_max[j] = a, a + k
    return new_min, new_max


def _range_changes(model: HandModel, new_min, new_max) -> Dict[str, float]:
    out = {}
    for j, name in enumerate(model.joints):
        out[f'joint.{name}.theta_min'] = float(new_min[j])
        out[f'joint.{name}.theta_max'] = float(new_max[j])
    return out


def calibrate(config: Union[str, Mapping[str, Any]] = 'one_dof', ac: Optional[float] = None,
              ars: Sequence[float] = tuple(np.linspace(0.05, 0.95, 13)), passes: int = 1,
              duration: float = 8.0, seed: int = 0,
              sim_overrides: Optional[Mapping[str, Any]] = None,
              window=None) -> Dict[str, float]:
    """Return the corrected ``joint.<j>.theta_min`` / ``theta_max`` of an Ar sweep."""
    return calibrate_seeds(config, [seed], ac, ars, passes, duration, sim_overrides, window)[0]


def calibrate_seeds(config: Union[str, Mapping[str, Any]], seeds: Sequence[int],
                    ac: Optional[float] = None,
                    ars: Sequence[float] = tuple(np.linspace(0.05, 0.95, 13)),
                    passes: int = 1, duration: float = 8.0,
                    sim_overrides: Optional[Mapping[str, Any]] = None,
                    window=None) -> List[Dict[str, float]]:
    """:func:`calibrate` of every seed (each robot on itself), all sweeps in one batch."""
    params = load_config(config)
    model, lower, upper = _ranges(params)
    current = [dict(params) for _ in seeds]
    ars = np.asarray(ars, dtype=float)
    for _ in range(max(1, passes)):
        # the sweep commands Ar = ars through the current range: that Ar is what the fit needs
        theta = sweep(params, ars, ac, duration, sim_overrides=sim_overrides,
                      plant_config=params, seeds=seeds, params_per_seed=current)
        for k, cur in enumerate(current):
            new_min, new_max = fit_ranges(ars, theta[k], lower, upper, window=window)
            cur.update(_range_changes(model, new_min, new_max))
    return [_range_changes(model, *_ranges(cur)[1:]) for cur in current]


def steady_angles(params: Mapping[str, Any], ars, ac: Optional[float] = None,
                  delay: Optional[float] = None, duration: float = 8.0, seed: int = 0,
                  sim_overrides: Optional[Mapping[str, Any]] = None,
                  seeds: Optional[Sequence[int]] = None) -> np.ndarray:
    """
    Return the steady angles (P, N) when the controller commands the Ar rows ``ars`` (P, N).

    Feedforward from full extension: the real controller of ``params`` gets the target
    ``theta_min + Ar (theta_max - theta_min)`` (eq. 5 inverted), so it commands that Ar.
    Row p runs on ``seeds[p]`` (default: every row on ``seed``).
    """
    _, tmin, tmax = _ranges(params)
    ars = np.atleast_2d(np.asarray(ars, dtype=float))
    rows = [seed] * len(ars) if seeds is None else [int(x) for x in seeds]
    ctrls = [controller_for(params, mode='feedforward', ac=ac, delay=delay) for _ in ars]
    res = run_batch(params, ctrls, tmin + ars * (tmax - tmin), rows, duration,
                    sim_overrides, record_every=50)
    return res.final(0.2)


def _newton_step(goal, theta, probed, moved, span, max_change):
    """
    Return one Newton step in Ar from finite differences, limited to ``max_change``.

    ``probed[j]``: the steady angles with joint j's Ar moved by ``moved[j]``. A joint that
    did not move with its own Ar (at a stop) gets eq. 5's slope instead.
    """
    n = len(goal)
    jac = np.empty((n, n))
    for j in range(n):
        jac[:, j] = (probed[j] - theta) / moved[j]
        if jac[j, j] < 0.3 * span[j]:
            jac[:, j] = 0.0
            jac[j, j] = span[j]
    try:
        delta = np.linalg.solve(jac, goal - theta)
    except np.linalg.LinAlgError:
        delta = (goal - theta) / span
    return np.clip(delta, -max_change, max_change)


def solve_postures(params: Mapping[str, Any], goals, ac: Optional[float] = None,
                   delay: Optional[float] = None, duration: float = 6.0, seed: int = 0,
                   iterations: int = 10, tolerance: float = math.radians(0.2),
                   step: float = 0.05, max_change: float = 0.15,
                   sim_overrides: Optional[Mapping[str, Any]] = None,
                   seeds: Optional[Sequence[int]] = None,
                   measure: Optional[Callable[[np.ndarray], np.ndarray]] = None):
    """
    Find per posture the Ar vector that holds ``goals`` (P, N, rad) in feedforward.

    ``measure(ar_rows) -> angles`` (both (R, N)) gives the steady angles of commanded Ar
    rows; by default :func:`steady_angles` on the simulator, on the live rig a function that
    holds each row and reads the joints (``calibrate_live``).

    Damped Newton iterations from eq. 5, all postures in one batch: each iteration runs the
    current Ar rows and, per joint, the rows with that joint's Ar moved by ``step`` (a
    finite-difference Jacobian of the steady angles, the coupling included). A joint that
    did not move (at a stop) gets the nominal slope of eq. 5 instead; a Newton step is
    limited to ``max_change`` in Ar, and a step that made the posture worse is taken back and
    halved. Stops when every joint of every posture is within ``tolerance`` or after
    ``iterations`` batches. Return ``(ar, theta, iterations_run)``: the best Ar found (P, N)
    and the steady angles it gave. Posture p is held on robot ``seeds[p]`` (default: all on
    ``seed``).
    """
    _, tmin, tmax = _ranges(params)
    span = tmax - tmin
    goals = np.atleast_2d(np.asarray(goals, dtype=float))
    p, n = goals.shape
    row_seeds = np.array([seed] * p if seeds is None else [int(x) for x in seeds])
    ar = np.clip((goals - tmin) / span, AR_FLOOR, 1.0)
    best_ar, best_theta = ar.copy(), np.full_like(goals, np.nan)
    best_err = np.full(p, np.inf)
    newton = np.zeros_like(goals)
    gain = np.ones(p)
    for it in range(1, iterations + 1):
        todo = np.flatnonzero(best_err > tolerance)     # postures not yet held
        q = len(todo)
        probes = []
        for j in range(n):
            probe = ar[todo].copy()
            up = probe[:, j] + step <= 1.0
            probe[:, j] = np.where(up, probe[:, j] + step, probe[:, j] - step)
            probes.append(probe)
        rows = np.concatenate([ar[todo], *probes])
        th = (steady_angles(params, rows, ac, delay, duration, sim_overrides=sim_overrides,
                            seeds=np.tile(row_seeds[todo], n + 1).tolist())
              if measure is None else np.asarray(measure(rows), dtype=float))
        for r, i in enumerate(todo):
            theta = th[r]
            err = float(np.abs(goals[i] - theta).max())
            if err < best_err[i]:
                best_ar[i], best_theta[i], best_err[i] = ar[i], theta, err
                newton[i] = _newton_step(goals[i], theta,
                                         [th[(1 + j) * q + r] for j in range(n)],
                                         [probes[j][r, j] - ar[i, j] for j in range(n)],
                                         span, max_change)
                gain[i] = 1.0
            else:                                   # worse: back to the best, half the step
                gain[i] *= 0.5
            ar[i] = np.clip(best_ar[i] + gain[i] * newton[i], AR_FLOOR, 1.0)
        if np.all(best_err <= tolerance):
            return best_ar, best_theta, it
    return best_ar, best_theta, iterations


def synergy_postures(direction_deg: Sequence[float] = FINGER_TARGETS_DEG,
                     scales: Sequence[float] = SYNERGY_SCALES) -> np.ndarray:
    """Return the postures ``s * direction`` (len(scales), N) in rad."""
    return np.outer(np.asarray(scales, dtype=float), np.radians(direction_deg))


def calibrate_synergy(config: Union[str, Mapping[str, Any]] = 'index_finger',
                      direction_deg: Sequence[float] = FINGER_TARGETS_DEG,
                      scales: Sequence[float] = SYNERGY_SCALES, ac: Optional[float] = None,
                      delay: Optional[float] = None, duration: float = 6.0, seed: int = 0,
                      tolerance: float = math.radians(0.2), iterations: int = 10,
                      sim_overrides: Optional[Mapping[str, Any]] = None,
                      info: Optional[Dict[str, Any]] = None,
                      measure: Optional[Callable[[np.ndarray], np.ndarray]] = None
                      ) -> Dict[str, float]:
    """
    Return the effective ``theta_min`` / ``theta_max`` per joint along a posture family.

    Operating points ``s * direction`` (deg) for every ``s`` in ``scales``; Ac and the
    activation delay of the master joints as in the config unless ``ac`` / ``delay`` are
    given (a given ``delay`` is written into the result, since the calibration holds for the
    schedule it ran with). ``info``, if given, receives the Ar found, the steady angles, the
    iterations and the fit residual per point and joint (rad). ``measure``: as for
    :func:`solve_postures` (the live rig instead of the simulator).
    """
    (changes, found), = calibrate_synergy_seeds(config, [seed], direction_deg, scales, ac,
                                                delay, duration, tolerance, iterations,
                                                sim_overrides, measure)
    if info is not None:
        info.update(found)
    return changes


def calibrate_synergy_seeds(config: Union[str, Mapping[str, Any]], seeds: Sequence[int],
                            direction_deg: Sequence[float] = FINGER_TARGETS_DEG,
                            scales: Sequence[float] = SYNERGY_SCALES,
                            ac: Optional[float] = None, delay: Optional[float] = None,
                            duration: float = 6.0, tolerance: float = math.radians(0.2),
                            iterations: int = 10,
                            sim_overrides: Optional[Mapping[str, Any]] = None,
                            measure: Optional[Callable[[np.ndarray], np.ndarray]] = None):
    """
    :func:`calibrate_synergy` of every seed in one Newton batch: [(changes, info)].

    ``measure`` (the live rig, :func:`solve_postures`) takes the place of the simulator; it
    measures one robot, so it goes with one seed.
    """
    if measure is not None and len(seeds) != 1:
        raise ValueError(f'measure reads one robot: give one seed, not {len(seeds)}')
    params = load_config(config)
    model, _, _ = _ranges(params)
    goals = synergy_postures(direction_deg, scales)
    q = len(goals)
    ar, theta, its = solve_postures(params, np.tile(goals, (len(seeds), 1)), ac, delay,
                                    duration, iterations=iterations, tolerance=tolerance,
                                    sim_overrides=sim_overrides,
                                    seeds=np.repeat(np.asarray(seeds), q).tolist(),
                                    measure=measure)
    out = []
    for k, key in enumerate(seeds):
        rows = slice(k * q, (k + 1) * q)
        miss = np.abs(goals - theta[rows])
        if np.any(miss > 5.0 * tolerance):
            raise ValueError(f'seed {key}: no Ar holds the postures within '
                             f'{math.degrees(5 * tolerance):.2f} deg after {its} iterations '
                             f'(worst {math.degrees(float(miss.max())):.2f} deg)')
        n = len(model.joints)
        new_min, new_max = fit_ranges(ar[rows], goals, np.full(n, -np.inf), np.full(n, np.inf),
                                      stop_margin=0.0)
        changes = _range_changes(model, new_min, new_max)
        if delay is not None:
            for g in model.groups:
                name = model.joints[g.master_joint]
                if model.specs[g.master_joint].delay > 0.0 or delay == 0.0:
                    changes[f'joint.{name}.delay'] = float(delay)
        out.append((changes, {'ar': ar[rows], 'theta': theta[rows], 'goals': goals,
                              'iterations': its,
                              'residual': goals - (new_min + ar[rows] * (new_max - new_min))}))
    return out


def write_params_file(config: str, changes: Mapping[str, float], path: str,
                      node: str = 'ar_ac_controller', note: str = '') -> str:
    """
    Write a copy of the config YAML with ``changes`` in the ``node`` block; return path.

    ``note`` (e.g. the postures the calibration holds for) goes into the header comment.
    """
    with open(config_path(config), encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    block = doc.setdefault(node, {}).setdefault('ros__parameters', {})
    for key, value in changes.items():
        block[key] = float(value)
    header = ('# Calibrated by agonist_ros.experiments.calibration (effective theta_min/'
              'theta_max,\n# eq. 5 inverted on the fitted Ar-theta line). Use with '
              '--params-file.\n')
    for line in note.splitlines():
        header += f'# {line}\n'
    with open(path, 'w', encoding='utf-8') as f:
        f.write(header)
        yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)
    return path
