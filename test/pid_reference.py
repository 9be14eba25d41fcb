"""
Scalar reference PID for the tests and bench/core_step.py (not part of the package).

``Pid`` computes one channel of :class:`agonist_ros.core.pid.PidBank` in plain, unrolled
form: one ``update(setpoint, measurement, dt, u_ff)`` per sample, the discrete law and
anti-windup modes of the ``agonist_ros.core.pid`` module docstring, with the same IEEE
operations in the same order.  ``test_pid_bank.py`` requires the bank to equal N of these
(outputs, states and refusals); ``bench/core_step.py`` times one per joint as the baseline
of the bank.  Its refusals carry ``Pid``'s own prefix (``Pid.update: ...``,
``set_gains: ...``); the bank's name the channel.
"""

import math
import numbers
import threading

from agonist_ros.core.pid import PidGains, PidState


def _clamp(value, low, high):
    return min(max(value, low), high)


def _is_real(value):
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class Pid:
    """One PID channel with derivative on the measurement (see the module docstring)."""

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
        """
        Validate and swap in new gains, bumplessly; on error nothing changes.

        Refused: invalid gains, and a transfer that gives a non-finite integral term or
        ``u_unsat`` (PidBank's rule).
        """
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
            if not math.isfinite(u_unsat):
                # PidBank's rule: no gain set may put a non-finite value out (see there).
                raise ValueError(
                    f'set_gains: bumpless transfer gives a non-finite u_unsat {u_unsat!r}')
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
