"""
McKibben muscle: Tondu's contraction force (paper eq. 25) with Kelvin-Voigt viscosity.

Force law, per muscle (vectorised over any leading shape)::

    tondu  (eq. 25): F = K P (1 - beta eps)^2 - b          (K = pi r0^2 a, N/MPa)
    scaled rubber  : F = K P (1 - beta eps)^2 - b P / P0   (Tondu & Lopez 2000)
    linear (eq. 26): F = P (alpha - beta_l eps)
    tension        : T = max(F + c P dx/dt, 0)              (eq. 18, Kelvin-Voigt)

``eps = (x0 - x) / x0`` is the contraction ratio. ``b`` is the passive rubber term: the
pressure must first overcome the rubber tube before the braid pulls, so low pressures are
ineffective (a muscle below ``p_threshold`` pulls nothing even fully stretched) and the
maximum contraction shrinks with the pressure, which is what makes the paper's P-bar (eq. 2).
A tendon cannot push: the tension is clipped at 0 (a slack muscle), except in the 'linear'
law of the paper's proof, which is used exactly as written.

The paper prints ``b`` as a constant (``rubber_term='constant'``, the default). Tondu & Lopez
(2000) scale the rubber term with the pressure (``rubber_term='scaled'``): the same force at
the rated pressure ``P0``, but no threshold pressure, and a maximum contraction that does not
depend on the pressure (so no P-bar, eq. 2).

The coefficients follow from Table 3 at the rated pressure P0 = 0.2 MPa: the force at
``eps = 0`` is the muscle's maximum force and the force is 0 at its maximum contraction:

* ``b = K p_threshold`` and ``K (P0 - p_threshold) = F_max``;
* ``(1 - beta eps_max)^2 = b / (K P0)``, i.e. ``beta = (1 - sqrt(p_threshold / P0)) / eps_max``;
* linear: ``alpha = F_max / P0`` and ``beta_l = alpha / eps_max``.
"""

from dataclasses import dataclass

from agonist_ros.core.ratings import RATED_PRESSURE
import numpy as np


@dataclass(frozen=True)
class MuscleCoefficients:
    """Force-law coefficients of a set of muscles (arrays of equal shape)."""

    gain: np.ndarray        # K (tondu) or alpha (linear), N/MPa
    beta: np.ndarray        # 1 (of contraction ratio)
    rubber: np.ndarray      # b, N (0 for the linear law)


def coefficients(max_force, contraction, p_threshold,
                 force_law: str = 'tondu') -> MuscleCoefficients:
    """Return the coefficients matching Table 3 (``max_force`` N, ``contraction`` ratio)."""
    max_force = np.asarray(max_force, dtype=float)
    contraction = np.asarray(contraction, dtype=float)
    if np.any(max_force <= 0.0) or np.any(contraction <= 0.0) or np.any(contraction >= 1.0):
        raise ValueError('muscle max_force must be > 0 and contraction within (0, 1)')
    if force_law == 'linear':
        alpha = max_force / RATED_PRESSURE
        return MuscleCoefficients(alpha, alpha / contraction, np.zeros_like(alpha))
    p_threshold = np.asarray(p_threshold, dtype=float)
    if np.any(p_threshold < 0.0) or np.any(p_threshold >= RATED_PRESSURE):
        raise ValueError(f'p_threshold = {p_threshold!r} MPa must be within [0, {RATED_PRESSURE})')
    gain = max_force / (RATED_PRESSURE - p_threshold)
    beta = (1.0 - np.sqrt(p_threshold / RATED_PRESSURE)) / contraction
    return MuscleCoefficients(gain, beta, gain * p_threshold)


RUBBER_TERMS = ('constant', 'scaled')


def static_force(pressure, eps, coef: MuscleCoefficients, force_law: str = 'tondu',
                 rubber_term: str = 'constant'):
    """Return the elastic force of eq. 25 (or 26) in N, not yet clipped at 0."""
    if force_law == 'linear':
        return pressure * (coef.gain - coef.beta * eps)
    u = np.maximum(1.0 - coef.beta * eps, 0.0)
    if rubber_term == 'scaled':
        return pressure * (coef.gain * u * u - coef.rubber * (1.0 / RATED_PRESSURE))
    return coef.gain * pressure * u * u - coef.rubber


def tension(pressure, eps, eps_rate_length, coef: MuscleCoefficients, viscosity: float,
            force_law: str = 'tondu', rubber_term: str = 'constant'):
    """
    Return the tendon tension in N: elastic force plus Kelvin-Voigt viscosity.

    ``eps_rate_length`` is dx/dt (m/s, positive when the muscle lengthens).
    """
    f = static_force(pressure, eps, coef, force_law, rubber_term) + \
        viscosity * pressure * eps_rate_length
    if force_law == 'linear':
        return f
    return np.maximum(f, 0.0)


def stiffness(pressure, eps, coef: MuscleCoefficients, force_law: str = 'tondu'):
    """
    Return dF/d(eps) of a stretched muscle, N per unit strain (>= 0: force grows as eps falls).

    The tangent of eq. 25 (``2 K P beta (1 - beta eps)``, the rubber term is constant in eps
    either way) or the constant slope ``P beta_l`` of eq. 26; eq. 29's ``k = beta P / x0`` is
    this divided by the muscle's natural length.
    """
    if force_law == 'linear':
        return pressure * coef.beta
    return 2.0 * coef.gain * pressure * coef.beta * np.maximum(1.0 - coef.beta * eps, 0.0)


def max_contraction(pressure, coef: MuscleCoefficients, rubber_term: str = 'constant'):
    """Return the contraction at which the Tondu force vanishes (0 if it never pulls)."""
    pressure = np.asarray(pressure, dtype=float)
    with np.errstate(divide='ignore', invalid='ignore'):
        if rubber_term == 'scaled':
            ratio = np.where(pressure > 0.0, coef.rubber / (coef.gain * RATED_PRESSURE), np.inf)
        else:
            ratio = np.where(pressure > 0.0, coef.rubber / (coef.gain * pressure), np.inf)
    return np.where(ratio < 1.0, (1.0 - np.sqrt(np.minimum(ratio, 1.0))) / coef.beta, 0.0)
