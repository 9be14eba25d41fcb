"""
Metrics of the paper's experiments, computed from protocol results (pure numpy).

* :func:`r_squared`: determination coefficient of the linear fit of
  ``(theta - theta_min) / (theta_max - theta_min)`` against Ar (paper Fig. 8, section 4.4).
* :func:`max_curve_deviation`: the largest difference between two Ac curves (Fig. 9).
* :func:`step_metrics`: steady-state error, rise time (10-90 %), overshoot, settling time
  (2 deg band) and RMS tracking error of a step response.
* :func:`tracking_metrics`: RMS and largest error of a joint following a time-varying target
  (a ramp, a sinusoid, a streamed trajectory), and its lag behind the target.

Overshoot is measured against the final value, as control texts define it: how far the
response goes past the value it settles at, in percent of its own travel from the start to
that value. A monotonic rise to a steady offset has no overshoot (its offset is the
steady-state error), and a response that passes the target on its way to a final value
beyond it overshoots only by what it goes past that final value.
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

    * ``final``: the mean over the last ``window`` s;
    * ``steady_error``: ``target - final`` (rad). Flexion is negative, so a joint that stops
      short of a flexion target (stays more extended) has a *negative* error and one that
      goes past it (more flexed) a positive one;
    * ``rise_time``: from 10 % to 90 % of the step ``target - start`` (s);
    * ``overshoot_pct``: the largest excursion past ``final`` in the direction of travel
      before the final window, in percent of ``final - start`` (0 for a monotonic response);
    * ``settling_time``: when the response last enters the ``band`` around the target (0 if
      always inside);
    * ``rms_error``: RMS of ``theta - target`` over the samples.

    Rise and settling times are NaN when never reached.
    """
    t = np.asarray(t, dtype=float)
    theta = np.asarray(theta, dtype=float)
    step = target - start
    in_window = t >= t[-1] - window - 1e-9
    final = float(theta[in_window].mean())
    frac = (theta - start) / step if step != 0 else np.zeros_like(theta)

    def first(cond):
        idx = np.flatnonzero(cond)
        return float(t[idx[0]]) if idx.size else float('nan')

    rise = first(frac >= 0.9) - first(frac >= 0.1)
    travel = final - start
    before = theta[~in_window]
    if abs(travel) > 1e-12 and before.size:
        past = float(np.max((before - final) * math.copysign(1.0, travel)))
        overshoot = max(0.0, past) / abs(travel) * 100.0
    else:
        overshoot = 0.0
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


def tracking_metrics(t, target, theta, max_lag: float = 1.0) -> Dict[str, float]:
    """
    Return how well ``theta(t)`` follows a time-varying ``target(t)`` (rad, s; same samples).

    * ``rms_error`` / ``max_error``: RMS and largest ``|theta - target|`` (rad);
    * ``mean_error``: mean of ``target - theta`` (the sign convention of ``steady_error``);
    * ``lag``: the delay ``tau`` in ``[0, max_lag]`` s that minimises the RMS of
      ``theta(t + tau) - target(t)`` (on a uniform grid at the median sample period), i.e.
      how far the joint runs behind the target;
    * ``rms_error_lag``: that smallest RMS, the error that is not explained by the lag.

    Raises ValueError with fewer than 3 samples.
    """
    t = np.asarray(t, dtype=float)
    target = np.asarray(target, dtype=float)
    theta = np.asarray(theta, dtype=float)
    if t.size < 3 or target.shape != t.shape or theta.shape != t.shape:
        raise ValueError(f'tracking metrics need >= 3 samples of t, target and theta of one '
                         f'length (got {t.size}, {target.size}, {theta.size})')
    err = theta - target
    dt = float(np.median(np.diff(t)))
    if not dt > 0.0:
        raise ValueError(f'sample times must increase (median step {dt!r} s)')
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    tgt = np.interp(grid, t, target)
    th = np.interp(grid, t, theta)
    best_k, best_rms = 0, float(np.sqrt(np.mean((th - tgt) ** 2)))
    for k in range(1, min(int(round(max_lag / dt)), grid.size - 3) + 1):
        rms = float(np.sqrt(np.mean((th[k:] - tgt[:-k]) ** 2)))
        if rms < best_rms:
            best_k, best_rms = k, rms
    return {'rms_error': float(np.sqrt(np.mean(err ** 2))),
            'max_error': float(np.max(np.abs(err))),
            'mean_error': float(np.mean(-err)),
            'lag': best_k * dt, 'rms_error_lag': best_rms}
