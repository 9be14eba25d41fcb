"""
Metrics of the experiments beyond the paper's (pure numpy): tracking, stiffness, spread.

* :func:`sine_response`: gain, phase and RMS error of a response to a sinusoidal target;
* :func:`iae`: integral of the absolute error (the tuning criterion of the baselines);
* :func:`differential_stiffness`: stiffness from the deflections under two torques of one
  sign (the dry friction, which takes the same share of both, cancels);
* :func:`spread`: mean, min and max over seeds, as every claim is reported.
"""

import math
from typing import Dict, Tuple

import numpy as np


def sine_response(t, theta, centre: float, amplitude: float, hz: float,
                  start: float = 0.0) -> Dict[str, float]:
    """
    Return ``gain``, ``phase_deg`` and ``rms_error`` of ``theta(t)`` (rad) tracking a sine.

    The target is ``centre + amplitude sin(2 pi hz t)``. Over the whole periods after
    ``start`` the response's component at ``hz`` is found by least squares (with an offset);
    ``gain`` is its amplitude over ``amplitude``, ``phase_deg`` its phase relative to the
    target (negative: lagging), ``rms_error`` the RMS of target - theta there (rad).
    """
    t = np.asarray(t, dtype=float)
    theta = np.asarray(theta, dtype=float)
    periods = math.floor((t[-1] - start) * hz + 1e-9)
    if periods < 1:
        raise ValueError(f'sine_response: no whole period of {hz} Hz after t = {start} s')
    keep = (t >= t[-1] - periods / hz - 1e-9)
    tk, yk = t[keep], theta[keep]
    w = 2.0 * math.pi * hz
    basis = np.column_stack([np.sin(w * tk), np.cos(w * tk), np.ones_like(tk)])
    (a, b, _), *_ = np.linalg.lstsq(basis, yk, rcond=None)
    target = centre + amplitude * np.sin(w * tk)
    return {'gain': float(math.hypot(a, b) / amplitude),
            'phase_deg': float(math.degrees(math.atan2(b, a))),
            'rms_error': float(np.sqrt(np.mean((target - yk) ** 2)))}


def iae(t, theta, target: float, until: float = math.inf) -> float:
    """Return the integral of |target - theta| dt over ``t <= until`` (rad s)."""
    t = np.asarray(t, dtype=float)
    err = np.abs(target - np.asarray(theta, dtype=float))
    keep = t <= until + 1e-9
    return float(np.trapezoid(err[keep], t[keep]))


def differential_stiffness(torques, deflections):
    """
    Return the stiffness (torque units per rad) from deflections under two torques.

    ``torques`` and ``deflections`` are pairs measured from the same resting state (each
    deflection a number or an array, one per trial), both torques of one sign: a joint with
    dry friction stops ``tau_f / k`` short of ``tau / k`` under either, so
    ``(tau_2 - tau_1) / (d_2 - d_1)`` is the elastic stiffness ``k`` (inf where the joint
    did not move between them).
    """
    (t1, t2), (d1, d2) = torques, deflections
    diff = np.asarray(d2, dtype=float) - np.asarray(d1, dtype=float)
    with np.errstate(divide='ignore'):
        return np.where(diff == 0.0, np.inf, (t2 - t1) / np.where(diff == 0.0, 1.0, diff))


def spread(values) -> Tuple[float, float, float]:
    """Return (mean, min, max) of ``values`` ignoring NaN (all NaN: three NaN)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    return (float(v.mean()), float(v.min()), float(v.max()))


def fmt_spread(values, digits: int = 1, unit: str = '') -> str:
    """Return ``'mean [min, max] unit'`` of ``values`` (see :func:`spread`)."""
    mean, lo, hi = spread(values)
    tail = f' {unit}' if unit else ''
    return f'{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]{tail}'
