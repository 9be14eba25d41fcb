"""
Metrics of the paper's experiments, computed from protocol results (pure numpy).

* :func:`r_squared`: determination coefficient of the linear fit of
  ``(theta - theta_min) / (theta_max - theta_min)`` against Ar (paper Fig. 8, section 4.4).
* :func:`max_curve_deviation`: the largest difference between two Ac curves (Fig. 9).
* :func:`step_metrics`: steady-state error, rise time (10-90 %), overshoot, settling time
  (2 deg band) and RMS tracking error of a step response.
"""

import math
from typing import Dict

import numpy as np


def r_squared(ar, theta, theta_min: float, theta_max: float) -> float:
    """Return R^2 of the least-squares line through (Ar, normalised angle)."""
    x = np.asarray(ar, dtype=float)
    y = (np.asarray(theta, dtype=float) - theta_min) / (theta_max - theta_min)
    slope, offset = np.polyfit(x, y, 1)
    resid = y - (slope * x + offset)
    total = np.sum((y - y.mean()) ** 2)
    return float(1.0 - np.sum(resid ** 2) / total) if total > 0 else float('nan')


def max_curve_deviation(theta_a, theta_b) -> float:
    """Return the largest absolute difference between two curves (same units as input)."""
    return float(np.max(np.abs(np.asarray(theta_a) - np.asarray(theta_b))))


def step_metrics(t, theta, target: float, start: float = 0.0, window: float = 0.5,
                 band: float = math.radians(2.0)) -> Dict[str, float]:
    """
    Return the step metrics of one joint's response ``theta(t)`` (rad, s).

    ``steady_error`` is target minus the mean over the last ``window`` s (positive: short of a
    flexion target means the joint stayed more extended); rise and settling times are NaN when
    never reached.
    """
    t = np.asarray(t, dtype=float)
    theta = np.asarray(theta, dtype=float)
    step = target - start
    final = float(theta[t >= t[-1] - window - 1e-9].mean())
    frac = (theta - start) / step if step != 0 else np.zeros_like(theta)

    def first(cond):
        idx = np.flatnonzero(cond)
        return float(t[idx[0]]) if idx.size else float('nan')

    rise = first(frac >= 0.9) - first(frac >= 0.1)
    overshoot = float(max(0.0, np.max(frac) - 1.0) * 100.0) if step != 0 else 0.0
    outside = np.flatnonzero(np.abs(theta - target) > band)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == len(t) - 1:
        settling = float('nan')
    else:
        settling = float(t[outside[-1] + 1])
    return {'steady_error': float(target - final), 'final': final, 'rise_time': rise,
            'overshoot_pct': overshoot, 'settling_time': settling,
            'rms_error': float(np.sqrt(np.mean((theta - target) ** 2)))}
