"""
PID controller for the joint-angle loop: pure logic, no ROS.

The feedback law is the paper's eq. 6 (section 3.4)::

    u = Kp e + Ki integral(e dt) + Kd de/dt,    e = setpoint - measurement

whose output ``u`` is then mapped to the antagonistic muscle ratio Ar by eq. 7.  This
module computes ``u``; the mapping to Ar and to pressures lives elsewhere.

Design, after control_toolbox's ``Pid`` (``pid.hpp`` / ``pid.cpp``) with its good habits
kept and two weak points improved:

* Kept: selectable anti-windup (back-calculation by default, conditional integration, or
  none), a clamp on the integral term and a clamp on the output, gains validated as a whole
  and swapped atomically, ``reset(keep_integral)``, ``dt == 0`` handled, non-finite input
  refused.
* Improved: the derivative acts on the *measurement* (``D = -Kd d(measurement)/dt``), not on
  the error, so a setpoint step gives no derivative kick; and it is low-pass filtered with
  time constant ``d_filter_tau``, so sensor noise is not amplified without bound.  With a
  constant setpoint ``-d(measurement)/dt == de/dt``, i.e. this is exactly eq. 6.

Discrete form, one ``update(setpoint, measurement, dt, u_ff)`` per sample:

* ``P = Kp e``.
* ``D``: the filtered derivative of the measurement, ``yd``, follows
  ``tau yd' + yd = y'`` discretised by backward Euler,
  ``yd_k = (tau yd_{k-1} + (y_k - y_{k-1})) / (tau + dt)``, stable for every ``dt > 0``
  (with ``tau = 0`` it is the plain difference quotient); ``D = -Kd yd``.  The first update
  after construction or ``reset()`` has no previous measurement, so ``D = 0``.
* ``I`` is stored as the integral *term* (``Ki * integral(e)``, output units), not as the
  integral of the error, so changing ``Ki`` does not jump the output.  It includes the
  current sample (``I_k = I_{k-1} + Ki e_k dt``): ``N`` updates of constant ``e`` contribute
  ``Ki e N dt``.  It is clamped to ``[i_min, i_max]``.
* ``u_unsat = u_ff + P + I + D`` and ``u = clamp(u_unsat, u_min, u_max)``.

Anti-windup modes (``PidGains.antiwindup``):

* ``'back_calculation'`` (default): ``I += dt (Ki e + (u - u_unsat) / Tt)``, evaluated
  implicitly (backward Euler, ``u`` and ``u_unsat`` of the new sample), which is stable for
  any ``dt / Tt`` and never pushes ``u_unsat`` past the limit it is tracking.  ``Tt`` is
  ``tracking_time`` or, when that is 0, the automatic rule of
  :meth:`PidGains.effective_tracking_time`.  With ``Ki == 0`` there is no integral action
  and the tracking term is not applied either (it would leave a permanent offset in ``I``).
* ``'conditional_integration'``: the integrator accumulates only while the output is not
  saturated, or when the error drives the output back out of saturation; it integrates up
  to the limit and no further.
* ``'none'``: plain integration, bounded only by ``[i_min, i_max]``.

Gain changes are bumpless: besides the integral-term storage above, when the new gains have
integral action (``Ki > 0``) :meth:`Pid.set_gains` moves ``I`` so that the last
``u_unsat`` is unchanged under the new ``Kp`` / ``Kd`` (the integrator then bleeds the
difference out); with ``Ki == 0`` there is nothing to absorb it and ``Kp`` / ``Kd`` act at
once.

``Pid`` is safe to call from several threads (one lock around its state).
"""

from dataclasses import dataclass
import math
import numbers
import threading

ANTIWINDUP_MODES = ('back_calculation', 'conditional_integration', 'none')


def _clamp(value, low, high):
    return min(max(value, low), high)


def _is_real(value):
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class PidGains:
    """
    PID gains and limits; immutable, checked by :meth:`validate`.

    ``i_min`` / ``i_max`` clamp the integral term (output units), ``u_min`` / ``u_max`` the
    output.  ``tracking_time`` is the back-calculation time constant Tt in seconds
    (0.0 = automatic, see :meth:`effective_tracking_time`); ``d_filter_tau`` is the time
    constant in seconds of the first-order low-pass on the derivative (0.0 = unfiltered).
    """

    p: float
    i: float
    d: float
    i_min: float = -math.inf
    i_max: float = math.inf
    u_min: float = -math.inf
    u_max: float = math.inf
    antiwindup: str = 'back_calculation'
    tracking_time: float = 0.0
    d_filter_tau: float = 0.01

    def validate(self) -> 'PidGains':
        """Return self if every field is valid, else raise ValueError naming the field."""
        for name in ('p', 'i', 'd', 'tracking_time', 'd_filter_tau'):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or value < 0:
                raise ValueError(
                    f'PidGains.{name} = {value!r} must be a finite number >= 0')
        for name in ('i_min', 'i_max', 'u_min', 'u_max'):
            value = getattr(self, name)
            if not _is_real(value) or math.isnan(value):
                raise ValueError(
                    f'PidGains.{name} = {value!r} must be a number (not NaN; +-inf allowed)')
        if self.i_min == math.inf:
            raise ValueError(f'PidGains.i_min = {self.i_min!r} must be < inf')
        if self.i_max == -math.inf:
            raise ValueError(f'PidGains.i_max = {self.i_max!r} must be > -inf')
        if not self.i_min <= self.i_max:
            raise ValueError(
                f'PidGains.i_min = {self.i_min!r} must be <= i_max = {self.i_max!r}')
        if not self.u_min < self.u_max:
            raise ValueError(
                f'PidGains.u_min = {self.u_min!r} must be < u_max = {self.u_max!r}')
        if self.antiwindup not in ANTIWINDUP_MODES:
            raise ValueError(
                f'PidGains.antiwindup = {self.antiwindup!r} must be one of {ANTIWINDUP_MODES}')
        return self

    def effective_tracking_time(self) -> float:
        """
        Return the back-calculation time constant Tt in seconds.

        ``tracking_time`` if it is > 0; otherwise the automatic rule (Astrom and Hagglund's
        rule of thumb, Tt between Td and Ti), with Ti = Kp/Ki and Td = Kd/Kp:

        * Ki == 0: ``math.inf`` (no integral action, so no tracking).
        * Kd > 0: ``sqrt(Ti Td) = sqrt(Kd / Ki)``, which stays defined when Kp == 0.
        * Kd == 0, Kp > 0 (PI): ``Ti = Kp / Ki``.
        * Kd == 0, Kp == 0 (pure I): ``0.0``, i.e. instantaneous tracking: the integral is
          held exactly where it puts ``u_unsat`` on the limit (no time scale to use).
        """
        if self.tracking_time > 0.0:
            return float(self.tracking_time)
        if self.i == 0.0:
            return math.inf
        if self.d > 0.0:
            return math.sqrt(self.d / self.i)
        if self.p > 0.0:
            return self.p / self.i
        return 0.0


@dataclass(frozen=True)
class PidState:
    """
    What the last update computed (all in output units except ``error``).

    ``saturated``: ``u`` differs from ``u_unsat`` (the output clamp is active).
    ``integrating``: this sample's ``Ki e dt`` was applied to the integral (wholly or up to
    the limit); False when conditional integration held the integrator, and before any
    update.
    """

    error: float = 0.0
    p_term: float = 0.0
    i_term: float = 0.0
    d_term: float = 0.0
    u_unsat: float = 0.0
    u: float = 0.0
    saturated: bool = False
    integrating: bool = False


class Pid:
    """PID controller with derivative on the measurement, see the module docstring."""

    def __init__(self, gains: PidGains):
        """Create a controller; raise ValueError if ``gains`` are invalid."""
        self._lock = threading.Lock()
        self._gains = gains.validate()
        self._i_term = 0.0
        self._reset_locked(keep_integral=False)

    @property
    def gains(self) -> PidGains:
        """Gains in use."""
        return self._gains

    @property
    def state(self) -> PidState:
        """State of the last update (or the idle state after construction / reset)."""
        return self._state

    def set_gains(self, gains: PidGains) -> None:
        """Validate and swap in new gains, bumplessly; on error nothing changes."""
        gains.validate()
        with self._lock:
            old = self._gains
            i_term = self._i_term
            if self._has_previous and gains.i > 0.0:
                # Keep u_unsat of the last sample: I absorbs the P and D differences.
                i_term += (old.p - gains.p) * self._state.error
                i_term += (gains.d - old.d) * self._d_meas
            i_term = _clamp(i_term, gains.i_min, gains.i_max)
            if not math.isfinite(i_term):
                raise ValueError(
                    f'set_gains: bumpless transfer gives a non-finite integral term {i_term!r}')
            s = self._state
            if self._has_previous:
                p_term = gains.p * s.error
                d_term = -gains.d * self._d_meas
                u_unsat = (s.u_unsat - s.p_term - s.i_term - s.d_term) + p_term + i_term + d_term
            else:
                p_term = d_term = u_unsat = 0.0
            u = _clamp(u_unsat, gains.u_min, gains.u_max)
            self._state = PidState(
                error=s.error, p_term=p_term, i_term=i_term, d_term=d_term, u_unsat=u_unsat,
                u=u, saturated=u != u_unsat, integrating=s.integrating)
            self._i_term = i_term
            self._gains = gains

    def reset(self, keep_integral: bool = False) -> None:
        """Forget derivative/filter state and the previous output; keep I if asked."""
        with self._lock:
            self._reset_locked(keep_integral)

    def _reset_locked(self, keep_integral):
        g = self._gains
        self._i_term = _clamp(self._i_term if keep_integral else 0.0, g.i_min, g.i_max)
        self._prev_measurement = 0.0
        self._d_meas = 0.0          # filtered d(measurement)/dt
        self._has_previous = False
        u = _clamp(0.0, g.u_min, g.u_max)
        self._state = PidState(i_term=self._i_term, u=u, saturated=u != 0.0)

    def update(self, setpoint: float, measurement: float, dt: float,
               u_ff: float = 0.0) -> float:
        """
        Advance one sample of ``dt`` seconds and return the clamped output ``u``.

        ``dt == 0`` returns the previous output without changing anything (before any
        update: 0 clamped into ``[u_min, u_max]``).  Negative or non-finite ``dt`` and
        non-finite ``setpoint``, ``measurement`` or ``u_ff`` raise ValueError and leave the
        state unchanged, as does an overflow to a non-finite result.
        """
        for name, value in (('setpoint', setpoint), ('measurement', measurement),
                            ('dt', dt), ('u_ff', u_ff)):
            if not _is_real(value) or not math.isfinite(value):
                raise ValueError(f'Pid.update: {name} = {value!r} must be a finite number')
        if dt < 0.0:
            raise ValueError(f'Pid.update: dt = {dt!r} must be >= 0')
        with self._lock:
            if dt == 0.0:
                return self._state.u
            return self._update_locked(
                float(setpoint), float(measurement), float(dt), float(u_ff))

    def _update_locked(self, setpoint, measurement, dt, u_ff):
        g = self._gains
        error = setpoint - measurement
        p_term = g.p * error

        if self._has_previous:
            tau = g.d_filter_tau
            d_meas = (tau * self._d_meas + (measurement - self._prev_measurement)) / (tau + dt)
        else:
            d_meas = 0.0
        d_term = -g.d * d_meas

        base = u_ff + p_term + d_term
        i_prev = self._i_term
        increment = g.i * error * dt
        candidate = i_prev + increment
        integrating = True
        if g.antiwindup == 'back_calculation':
            i_term = self._back_calculate(g, base, candidate, dt)
        elif g.antiwindup == 'conditional_integration':
            i_term = candidate
            if increment > 0.0 and base + candidate > g.u_max:
                # Integrate up to the upper limit, never further, never backwards.
                i_term = min(candidate, max(i_prev, g.u_max - base))
                integrating = i_term > i_prev
            elif increment < 0.0 and base + candidate < g.u_min:
                i_term = max(candidate, min(i_prev, g.u_min - base))
                integrating = i_term < i_prev
        else:
            i_term = candidate
        i_term = _clamp(i_term, g.i_min, g.i_max)

        u_unsat = base + i_term
        u = _clamp(u_unsat, g.u_min, g.u_max)
        for name, value in (('d_term', d_term), ('i_term', i_term), ('u_unsat', u_unsat)):
            if not math.isfinite(value):
                raise ValueError(
                    f'Pid.update: non-finite {name} = {value!r} (inputs too large for gains)')

        self._i_term = i_term
        self._d_meas = d_meas
        self._prev_measurement = measurement
        self._has_previous = True
        self._state = PidState(
            error=error, p_term=p_term, i_term=i_term, d_term=d_term, u_unsat=u_unsat, u=u,
            saturated=u != u_unsat, integrating=integrating)
        return u

    @staticmethod
    def _back_calculate(g, base, candidate, dt):
        """Solve I = candidate + dt/Tt (clamp(base + I) - (base + I)) for I (implicit)."""
        if g.i == 0.0:
            return candidate
        unsat = base + candidate
        if unsat > g.u_max:
            limit = g.u_max
        elif unsat < g.u_min:
            limit = g.u_min
        else:
            return candidate
        t_t = g.effective_tracking_time()
        if not math.isfinite(t_t):
            return candidate      # Ki so small that Kp/Ki overflows: no tracking to do
        # Convex combination of the plain integral and the one that puts u_unsat on the
        # limit (weights Tt and dt), so u_unsat stays on the saturated side and the implicit
        # equation holds exactly; Tt == 0 gives the limit itself.
        return (t_t * candidate + dt * (limit - base)) / (t_t + dt)
