"""
Calibration of the Ar-theta correspondence (the paper's future research (1), section 7).

The controller maps a desired angle to Ar by eq. 5 with ``theta_min`` / ``theta_max``. On a
real (or simulated) joint the steady state at a given Ar differs: asymmetric moment arms,
unequal muscles, a shared extensor. The routine:

1. sweeps Ar at a fixed Ac in feedforward (every joint of a tendon group at the same Ar, the
   hand closing evenly; the real controller and sensor in the loop, steady state after
   ``duration`` s);
2. fits, per joint, the line ``theta = a + k Ar`` through the points that are clear of the
   hard stops (a point within ``stop_margin`` of a stop says nothing about the slope);
3. writes the *effective* range ``theta_min' = a``, ``theta_max' = a + k`` into the
   ``ar_ac_controller`` block of a copy of the config: a parameters YAML the controller takes
   with ``--params-file`` unchanged (eq. 5 with the corrected range is exactly the inverse of
   the fitted line).

``passes > 1`` repeats the sweep with the corrected controller (the shared extensor makes a
finger joint's line depend on where the others are; a second pass re-centres it).
"""

import math
from typing import Any, Dict, Mapping, Optional, Sequence, Union

from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path
from agonist_ros.experiments.protocols import controller_for, load_config, run_batch
import numpy as np
import yaml


def sweep(params: Mapping[str, Any], ars: Sequence[float], ac: Optional[float] = None,
          duration: float = 8.0, seed: int = 0,
          sim_overrides: Optional[Mapping[str, Any]] = None, plant_config=None) -> np.ndarray:
    """Return the steady angles (len(ars), N) for every joint at the same Ar (feedforward)."""
    model = HandModel.from_parameters(params)
    tmin = np.array([s.theta_min for s in model.specs])
    tmax = np.array([s.theta_max for s in model.specs])
    ars = np.asarray(ars, dtype=float)
    targets = tmin + ars[:, None] * (tmax - tmin)
    ctrls = [controller_for(params, mode='feedforward', ac=ac) for _ in ars]
    res = run_batch(params, ctrls, targets, [seed] * len(ars), duration, sim_overrides,
                    record_every=50, plant_config=plant_config)
    return res.final(0.2)


def fit_ranges(ars, theta, lower, upper, stop_margin: float = math.radians(3.0),
               window=None):
    """
    Fit ``theta = a + k Ar`` per joint; return (theta_min', theta_max') arrays.

    ``window`` (rad, (low, high)) restricts the fit to the working range of the joint.
    """
    ars = np.asarray(ars, dtype=float)
    theta = np.asarray(theta, dtype=float)
    n = theta.shape[1]
    new_min, new_max = np.zeros(n), np.zeros(n)
    for j in range(n):
        keep = (theta[:, j] > lower[j] + stop_margin) & (theta[:, j] < upper[j] - stop_margin)
        if window is not None:
            keep &= (theta[:, j] >= window[0]) & (theta[:, j] <= window[1])
        if window is not None:
            keep &= (theta[:, j] >= window[0]) & (theta[:, j] <= window[1])
        if keep.sum() < 2:
            raise ValueError(f'joint {j}: fewer than 2 sweep points clear of the stops')
        k, a = np.polyfit(ars[keep], theta[keep, j], 1)
        if k <= 0.0:
            raise ValueError(f'joint {j}: the angle does not increase with Ar (slope {k:.3g})')
        new_min[j], new_max[j] = a, a + k
    return new_min, new_max


def calibrate(config: Union[str, Mapping[str, Any]] = 'one_dof', ac: Optional[float] = None,
              ars: Sequence[float] = tuple(np.linspace(0.05, 0.95, 13)), passes: int = 1,
              duration: float = 8.0, seed: int = 0,
              sim_overrides: Optional[Mapping[str, Any]] = None,
              window=None) -> Dict[str, float]:
    """Return the corrected ``joint.<j>.theta_min`` / ``theta_max`` parameters."""
    params = load_config(config)
    model = HandModel.from_parameters(params)
    lower = np.array([s.theta_min for s in model.specs])
    upper = np.array([s.theta_max for s in model.specs])
    current = dict(params)
    ars = np.asarray(ars, dtype=float)
    for _ in range(max(1, passes)):
        cur_model = HandModel.from_parameters(current)
        cmin = np.array([s.theta_min for s in cur_model.specs])
        cmax = np.array([s.theta_max for s in cur_model.specs])
        theta = sweep(current, ars, ac, duration, seed, sim_overrides, plant_config=params)
        # the sweep commanded Ar through the current range: that Ar is what the fit needs
        ar_used = (theta * 0.0) + ars[:, None]
        new_min, new_max = fit_ranges(ar_used[:, 0], theta, lower, upper, window=window)
        # a later pass sweeps through the corrected range: map its Ar back to the line
        del cmin, cmax
        for j, name in enumerate(model.joints):
            current[f'joint.{name}.theta_min'] = float(new_min[j])
            current[f'joint.{name}.theta_max'] = float(new_max[j])
    return {k: v for k, v in current.items() if k.endswith(('.theta_min', '.theta_max'))}


def write_params_file(config: str, changes: Mapping[str, float], path: str,
                      node: str = 'ar_ac_controller') -> str:
    """Write a copy of the config YAML with ``changes`` in the ``node`` block; return path."""
    with open(config_path(config), encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    block = doc.setdefault(node, {}).setdefault('ros__parameters', {})
    for key, value in changes.items():
        block[key] = float(value)
    header = ('# Calibrated by agonist_ros.experiments.calibration (effective theta_min/'
              'theta_max,\n# eq. 5 inverted on the fitted Ar-theta line). Use with '
              '--params-file.\n')
    with open(path, 'w', encoding='utf-8') as f:
        f.write(header)
        yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)
    return path
