"""
PID controllers for the joint-angle loop, one channel per joint: pure logic, no ROS.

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

Discrete form, per channel and sample (``setpoint``, ``measurement``, ``dt``, ``u_ff``):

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
integral action (``Ki > 0``) :meth:`PidBank.set_gains` moves ``I`` so that the last
``u_unsat`` is unchanged under the new ``Kp`` / ``Kd`` (the integrator then bleeds the
difference out); with ``Ki == 0`` there is nothing to absorb it and ``Kp`` / ``Kd`` act at
once.  A transfer that would put a non-finite integral term or output out is refused
(:meth:`PidBank.set_gains`).

``test/pid_reference.py`` holds a scalar reference of one channel, written out plainly;
``test_pid_bank.py`` requires the bank to equal it bit for bit.
"""

from dataclasses import dataclass
import math
import numbers
import threading
from typing import List, Optional, Sequence, Tuple

import numpy as np

ANTIWINDUP_MODES = ('back_calculation', 'conditional_integration', 'none')
#: PidBank's per-channel anti-windup rule: none to apply, back-calculation, conditional.
_PLAIN, _TRACK, _CONDITIONAL = 0, 1, 2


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


class PidBank:
    """
    N independent PID laws evaluated together, one :class:`PidGains` each.

    Channel ``k`` of ``update(setpoints, measurements, dt, u_ff)`` follows the module
    docstring's discrete law, anti-windup modes, clamps, ``dt == 0`` rule and bumpless
    :meth:`set_gains`, with the same IEEE operations in the same order as the scalar
    reference ``test/pid_reference.py`` (``test_pid_bank.py`` checks it).  Besides:

    * one ``dt`` for all channels, and every update advances every channel (so they share
      "has a previous measurement");
    * refusals name the channel: ``'PidBank.update: channel 3: setpoint = nan must be a
      finite number'`` (a bad ``dt``, shared by all channels, names none).  Input refusals
      are reported before overflows, each for the lowest channel concerned, and the state is
      unchanged;
    * the channels' constants are unpacked once per gain set and the state is kept as lists
      of floats, so an update is one pass of plain float arithmetic over the channels: for
      the tens of channels of a hand this is several times faster than numpy, whose cost
      per call dominates at that size (``bench/core_step.py``).  :attr:`states` builds the
      per-channel :class:`PidState` records, :attr:`i_terms`, :attr:`outputs` and
      :attr:`errors` give arrays;
    * an update or gain set that would give a non-finite value is refused (see
      :meth:`update` and :meth:`set_gains`), so no non-finite value ever comes out of a bank.

    Safe to call from several threads (one lock around its state).
    """

    def __init__(self, gains: Sequence[PidGains]):
        """Create N channels; raise ValueError (naming the channel) if any gains are invalid."""
        self._lock = threading.Lock()
        gains = self._validated(gains, 'PidBank')
        if not gains:
            raise ValueError('PidBank: needs at least one channel')
        self._n = len(gains)
        self._shape = (self._n,)
        self._consts = self._constants(gains)
        self._gains = gains
        self._i_term = [0.0] * self._n
        self._reset_locked(keep_integral=False)

    def __len__(self) -> int:
        """Return the number of channels."""
        return self._n

    @property
    def gains(self) -> Tuple[PidGains, ...]:
        """Gains in use, one per channel."""
        return self._gains

    @property
    def states(self) -> Tuple[PidState, ...]:
        """State of the last update per channel (or the idle state after construction/reset)."""
        with self._lock:
            rows = zip(self._error, self._p_term, self._i_term, self._d_term, self._u_unsat,
                       self._u, self._integrating)
            return tuple(PidState(error=e, p_term=p, i_term=i, d_term=d, u_unsat=uu, u=u,
                                  saturated=u != uu, integrating=g)
                         for e, p, i, d, uu, u, g in rows)

    @property
    def i_terms(self) -> np.ndarray:
        """Integral terms (output units) per channel, a copy."""
        return np.array(self._i_term, dtype=float)

    @property
    def outputs(self) -> np.ndarray:
        """Last outputs ``u`` per channel (as returned by the last update), a copy."""
        return np.array(self._u, dtype=float)

    @property
    def errors(self) -> np.ndarray:
        """Errors ``setpoint - measurement`` of the last update per channel, a copy."""
        return np.array(self._error, dtype=float)

    # -- gains -----------------------------------------------------------------------------
    def _validated(self, gains, who):
        gains = tuple(gains)
        for k, g in enumerate(gains):
            if not isinstance(g, PidGains):
                raise ValueError(f'{who}: channel {k}: {g!r} is not a PidGains')
            try:
                g.validate()
            except ValueError as exc:
                raise ValueError(f'{who}: channel {k}: {exc}') from None
        return gains

    @staticmethod
    def _constants(gains):
        """Per channel: (Kp, Ki, -Kd, tau, u_min, u_max, i_min, i_max, clamp_i, mode, Tt)."""
        rows = []
        for g in gains:
            t_t = g.effective_tracking_time()
            if g.antiwindup == 'back_calculation':
                # Back-calculation changes the plain integral only with Ki > 0 and a finite
                # Tt (a Ki so small that Kp/Ki overflows leaves nothing to track).
                mode = _TRACK if g.i > 0.0 and math.isfinite(t_t) else _PLAIN
            elif g.antiwindup == 'conditional_integration':
                mode = _CONDITIONAL
            else:
                mode = _PLAIN
            clamp_i = math.isfinite(g.i_min) or math.isfinite(g.i_max)
            rows.append((float(g.p), float(g.i), -float(g.d), float(g.d_filter_tau),
                         float(g.u_min), float(g.u_max), float(g.i_min), float(g.i_max),
                         clamp_i, mode, t_t if mode == _TRACK else 1.0))
        return tuple(rows)

    def set_gains(self, gains: Sequence[PidGains]) -> None:
        """
        Validate all new gains, then swap them in at once, bumplessly (module docstring).

        Raise ValueError naming the channel if any gains are invalid, the count differs, or a
        bumpless transfer would give a non-finite integral term or a non-finite ``u_unsat``
        (Ki == 0 and a Kp so large that ``Kp e`` overflows: a ``dt == 0`` update would return
        it, as an infinite output when ``u_max`` is infinite); then nothing changes.
        """
        gains = self._validated(gains, 'PidBank.set_gains')
        if len(gains) != self._n:
            raise ValueError(
                f'PidBank.set_gains: expected {self._n} PidGains, got {len(gains)}')
        new = self._constants(gains)
        with self._lock:
            has_previous = self._has_previous
            i_terms, p_terms, d_terms, u_unsats, us = [], [], [], [], []
            for k, (old_c, new_c) in enumerate(zip(self._consts, new)):
                p, i, neg_d, _, u_min, u_max, i_min, i_max = new_c[:8]
                i_term = self._i_term[k]
                if has_previous:
                    error, d_meas = self._error[k], self._d_meas[k]
                    if i > 0.0:
                        d_old, d_new = -old_c[2], -neg_d     # exact: negation is exact
                        i_term = i_term + (old_c[0] - p) * error
                        i_term = i_term + (d_new - d_old) * d_meas
                i_term = _clamp(i_term, i_min, i_max)
                if has_previous:
                    p_term = p * error
                    d_term = neg_d * d_meas
                    rest = self._u_unsat[k] - self._p_term[k] - self._i_term[k] - \
                        self._d_term[k]
                    u_unsat = rest + p_term + i_term + d_term
                else:
                    p_term = d_term = u_unsat = 0.0
                if not (math.isfinite(i_term) and math.isfinite(u_unsat)):
                    what = 'integral term' if not math.isfinite(i_term) else 'u_unsat'
                    value = i_term if what == 'integral term' else u_unsat
                    raise ValueError(
                        f'PidBank.set_gains: channel {k}: bumpless transfer gives a non-finite '
                        f'{what} {float(value)!r}')
                i_terms.append(i_term)
                p_terms.append(p_term)
                d_terms.append(d_term)
                u_unsats.append(u_unsat)
                us.append(_clamp(u_unsat, u_min, u_max))
            self._u = us
            self._p_term, self._d_term, self._u_unsat = p_terms, d_terms, u_unsats
            self._i_term = i_terms
            self._consts = new
            self._gains = gains

    # -- run -------------------------------------------------------------------------------
    def reset(self, keep_integral: bool = False) -> None:
        """Forget derivative/filter state and the previous outputs; keep I if asked."""
        with self._lock:
            self._reset_locked(keep_integral)

    def _reset_locked(self, keep_integral):
        n = self._n
        i_terms = self._i_term if keep_integral else [0.0] * n
        self._i_term = [_clamp(i, c[6], c[7]) for i, c in zip(i_terms, self._consts)]
        self._prev_measurement = [0.0] * n
        self._d_meas = [0.0] * n          # filtered d(measurement)/dt
        self._has_previous = False
        self._error = [0.0] * n
        self._p_term = [0.0] * n
        self._d_term = [0.0] * n
        self._u_unsat = [0.0] * n
        self._u = [_clamp(0.0, c[4], c[5]) for c in self._consts]
        self._integrating = [False] * n

    def _vector(self, name, values):
        arr = np.asarray(values, dtype=float)
        if arr.shape != self._shape:
            raise ValueError(
                f'PidBank.update: {name} must have shape {self._shape}, got {arr.shape}')
        return arr.tolist()

    def update(self, setpoints: Sequence[float], measurements: Sequence[float], dt: float,
               u_ff: Optional[Sequence[float]] = None) -> np.ndarray:
        """
        Advance every channel one sample of ``dt`` seconds; return the clamped outputs ``u``.

        ``u_ff`` None means 0 on every channel.  ``dt == 0`` returns the previous outputs
        without changing anything.  Negative or non-finite ``dt``, non-finite inputs and an
        overflow to a non-finite result raise ValueError naming the channel (see the class
        docstring) and leave the state unchanged.  The returned array is the caller's.
        """
        sp = self._vector('setpoints', setpoints)
        meas = self._vector('measurements', measurements)
        ff = None if u_ff is None else self._vector('u_ff', u_ff)
        return np.array(self.update_lists(sp, meas, dt, ff), dtype=float)

    def update_lists(self, sp: List[float], meas: List[float], dt: float,
                     ff: Optional[List[float]] = None) -> List[float]:
        """
        Do :meth:`update` on lists of N Python floats (no conversion); return a new list.

        For callers that hold their vectors as lists (the controller); the lengths are the
        caller's responsibility, everything else is checked as in :meth:`update`.
        """
        if not (type(dt) is float or _is_real(dt)) or not math.isfinite(dt) or dt < 0.0:
            self._refuse_inputs(sp, meas, dt, ff)
        dt = float(dt)
        with self._lock:
            if dt == 0.0:
                self._refuse_inputs(sp, meas, dt, ff)
                return list(self._u)
            return self._update_locked(sp, meas, dt, ff)

    def _update_locked(self, sp, meas, dt, ff):
        has_previous = self._has_previous
        errors, p_terms, d_terms, i_terms, u_unsats, us, integ, d_meases = \
            [], [], [], [], [], [], [], []
        # bound once: this loop is the controller's inner loop
        add_e, add_p, add_d, add_i = errors.append, p_terms.append, d_terms.append, \
            i_terms.append
        add_uu, add_u, add_g, add_dm = u_unsats.append, us.append, integ.append, \
            d_meases.append
        ffs = sp if ff is None else ff     # only read when ff is given
        for c, s, m, d_prev, m_prev, i_prev, f in zip(
                self._consts, sp, meas, self._d_meas, self._prev_measurement, self._i_term, ffs):
            p, i, neg_d, tau, u_min, u_max, i_min, i_max, clamp_i, mode, t_t = c
            error = s - m
            p_term = p * error
            d_meas = (tau * d_prev + (m - m_prev)) / (tau + dt) if has_previous else 0.0
            d_term = neg_d * d_meas
            base = p_term + d_term if ff is None else f + p_term + d_term
            increment = i * error * dt
            i_term = i_prev + increment     # the plain integral (the candidate)
            integrating = True
            if mode == _TRACK:
                unsat = base + i_term
                if unsat > u_max:
                    i_term = (t_t * i_term + dt * (u_max - base)) / (t_t + dt)
                elif unsat < u_min:
                    i_term = (t_t * i_term + dt * (u_min - base)) / (t_t + dt)
            elif mode == _CONDITIONAL:
                if increment > 0.0 and base + i_term > u_max:
                    i_term = min(i_term, max(i_prev, u_max - base))
                    integrating = i_term > i_prev
                elif increment < 0.0 and base + i_term < u_min:
                    i_term = max(i_term, min(i_prev, u_min - base))
                    integrating = i_term < i_prev
            if clamp_i:
                i_term = _clamp(i_term, i_min, i_max)
            u_unsat = base + i_term
            # _clamp(u_unsat, u_min, u_max) inline, with min/max's exact semantics
            u = u_min if u_min > u_unsat else u_unsat
            add_u(u_max if u_max < u else u)
            add_e(error)
            add_p(p_term)
            add_d(d_term)
            add_i(i_term)
            add_uu(u_unsat)
            add_g(integrating)
            add_dm(d_meas)
        # Any non-finite input, d_term or i_term makes u_unsat, so its sum, non-finite; the
        # sum can also overflow with finite terms, hence the full diagnosis before refusing.
        if not math.isfinite(sum(u_unsats)):
            self._refuse_inputs(sp, meas, dt, ff)
            for k, u_unsat in enumerate(u_unsats):
                if not math.isfinite(u_unsat):   # the lowest such channel, terms in order
                    for name, value in (('d_term', d_terms[k]), ('i_term', i_terms[k]),
                                        ('u_unsat', u_unsat)):
                        if not math.isfinite(value):
                            raise ValueError(
                                f'PidBank.update: channel {k}: non-finite {name} = '
                                f'{float(value)!r} (inputs too large for gains)')
        self._i_term = i_terms
        self._d_meas = d_meases
        self._prev_measurement = list(meas)
        self._has_previous = True
        self._error, self._p_term, self._d_term = errors, p_terms, d_terms
        self._u_unsat, self._u = u_unsats, us
        self._integrating = integ
        return list(us)

    def _refuse_inputs(self, sp, meas, dt, ff):
        """Raise the input refusal for the lowest channel with a bad input, if any."""
        dt_ok = _is_real(dt) and math.isfinite(dt)
        isfinite = math.isfinite
        bad = [k for k in range(self._n)
               if not (isfinite(sp[k]) and isfinite(meas[k]) and (ff is None or isfinite(ff[k])))]
        if dt_ok and dt >= 0.0 and not bad:
            return
        # A bad dt makes channel 0 refuse, at its first bad input in the order below.
        k = bad[0] if dt_ok and dt >= 0.0 else 0
        for name, value in (('setpoint', float(sp[k])), ('measurement', float(meas[k])),
                            ('dt', dt), ('u_ff', 0.0 if ff is None else float(ff[k]))):
            if not _is_real(value) or not math.isfinite(value):
                where = '' if name == 'dt' else f'channel {k}: '
                raise ValueError(
                    f'PidBank.update: {where}{name} = {value!r} must be a finite number')
        raise ValueError(f'PidBank.update: dt = {dt!r} must be >= 0')
