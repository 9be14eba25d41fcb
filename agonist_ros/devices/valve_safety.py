"""
Safety gate between pressure commands and the valves (pure; the valve_driver node wraps it).

The gate is the only path from a command to the regulators. It refuses malformed commands
whole (wrong length, NaN/Inf), clamps the rest into ``[0, p_max]``, falls back to the safe
pressure when commands stop (watchdog) and latches a stop until ``reset()``. Time is always
passed in (``now``, seconds of the caller's clock), so tests need no sleeps and
``use_sim_time`` works. A command may carry its ``age`` (how long ago it was published): one
older than ``command_timeout`` is refused as stale, and after a watchdog vent only a command
published after the vent became due ends it. So a command that was delayed on its way (a
transport retry, a stalled executor) cannot revive the valves after its publisher died, and
the watchdog counts from the publication, not from the late arrival. Whatever happens,
:meth:`SafetyGate.output` returns finite values in ``[0, p_max]``.
"""

from dataclasses import dataclass
import enum
import math
import threading
from typing import Any, Optional, Sequence, Tuple

from agonist_ros.core.floats import plain_floats
from agonist_ros.core.ratings import RATED_PRESSURE
import numpy as np


class GateState(enum.Enum):
    """What :meth:`SafetyGate.output` is currently applying."""

    WAITING = 'waiting'    # no valid command yet (or since reset): safe pressure
    ACTIVE = 'active'      # the latest valid (clamped) command
    WATCHDOG = 'watchdog'  # no valid command for command_timeout: safe pressure, latched
    STOPPED = 'stopped'    # stop() called: safe pressure, latched until reset()


@dataclass(frozen=True)
class Verdict:
    """Result of :meth:`SafetyGate.submit`."""

    accepted: bool
    reason: str
    #: indices of channels that were clamped into [0, p_max] (empty if none, or refused)
    clamped: Tuple[int, ...] = ()
    #: refused as stale: published command_timeout or more ago, or before a watchdog vent
    stale: bool = False


@dataclass(frozen=True)
class GateCounters:
    """Counters for diagnostics."""

    accepted: int
    refused: int
    clamped_commands: int
    clamped_channels: int
    watchdog_trips: int
    stops: int


#: The verdict of every accepted, unclamped command (immutable, so one object serves all).
_ACCEPTED = Verdict(True, 'ok')


def _finite_number(name: str, value: Any) -> float:
    if type(value) is float and math.isfinite(value):   # the common case, checked first
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f'{name} must be a number, got {value!r}')
    if not math.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value!r}')
    return float(value)


def _guard(x: float, safe: float, p_max: float) -> float:
    # Output guard for a value outside [0, p_max]: non-finite -> safe, then clamp (as
    # np.minimum(np.maximum(x, 0.0), p_max), which also turns -0.0 into 0.0).
    if not math.isfinite(x):
        x = safe
    x = x if x > 0.0 else 0.0
    return x if x < p_max else p_max


class SafetyGate:
    """
    Validate, clamp and watchdog pressure commands for ``n_channels`` valves.

    ``p_max`` (MPa) must satisfy ``0 < p_max <= full_scale`` (the encoder's range; by default
    the muscles' rating, which is also the raw CAN layout's default full scale),
    ``safe_pressure`` must lie in ``[0, p_max]`` (0.0 = vent), ``command_timeout`` > 0 s.
    The watchdog trips when ``now - t_last_valid >= command_timeout``. Thread-safe: the
    command subscription and the output timer may run in different threads.
    """

    def __init__(self, n_channels: int, p_max: float, safe_pressure: float = 0.0,
                 command_timeout: float = 0.5,
                 full_scale: float = RATED_PRESSURE) -> None:
        if isinstance(n_channels, bool) or not isinstance(n_channels, (int, np.integer)) \
                or n_channels < 1:
            raise ValueError(f'n_channels must be an integer >= 1, got {n_channels!r}')
        full_scale = _finite_number('full_scale', full_scale)
        if full_scale <= 0.0:
            raise ValueError(f'full_scale must be > 0 MPa, got {full_scale}')
        p_max = _finite_number('p_max', p_max)
        if not 0.0 < p_max <= full_scale:
            raise ValueError(f'p_max = {p_max} MPa is outside (0, {full_scale}] MPa '
                             '(0 < p_max <= full scale, the largest encodable pressure)')
        safe_pressure = _finite_number('safe_pressure', safe_pressure)
        if not 0.0 <= safe_pressure <= p_max:
            raise ValueError(f'safe_pressure = {safe_pressure} MPa is outside [0, {p_max}] MPa '
                             '(0 <= safe_pressure <= p_max)')
        command_timeout = _finite_number('command_timeout', command_timeout)
        if command_timeout <= 0.0:
            raise ValueError(f'command_timeout must be > 0 s, got {command_timeout}')
        self.n_channels = int(n_channels)
        self.p_max = p_max
        self.safe_pressure = safe_pressure
        self.command_timeout = command_timeout
        self.full_scale = full_scale
        self._lock = threading.Lock()
        # Commands are kept as tuples of Python floats (immutable: never aliased or copied).
        self._safe: Tuple[float, ...] = (safe_pressure,) * self.n_channels
        self._command = self._safe
        self._state = GateState.WAITING
        self._reason = 'no command received yet'
        self._t_last: float = math.nan
        self._t_deadline: float = math.nan   # when the last watchdog vent became due
        self._stop_reason = ''
        self._accepted = 0
        self._refused = 0
        self._clamped_commands = 0
        self._clamped_channels = 0
        self._trips = 0
        self._stops = 0

    def set_limits(self, safe_pressure: float, command_timeout: float) -> None:
        """
        Change the safe pressure and the watchdog timeout at once (validated as at start).

        A latched state (watchdog, stop, waiting) applies the new safe pressure from the next
        output on; the watchdog judges the time since the last valid command by the new
        timeout from the next call on. Raises ValueError (nothing changed) on a bad value.
        """
        safe_pressure = _finite_number('safe_pressure', safe_pressure)
        if not 0.0 <= safe_pressure <= self.p_max:
            raise ValueError(f'safe_pressure = {safe_pressure} MPa is outside [0, {self.p_max}] '
                             'MPa (0 <= safe_pressure <= p_max)')
        command_timeout = _finite_number('command_timeout', command_timeout)
        if command_timeout <= 0.0:
            raise ValueError(f'command_timeout must be > 0 s, got {command_timeout}')
        with self._lock:
            latched_safe = self._command is self._safe
            self.safe_pressure = safe_pressure
            self.command_timeout = command_timeout
            self._safe = (safe_pressure,) * self.n_channels
            if latched_safe:
                self._command = self._safe

    # -- inputs ------------------------------------------------------------------------------
    def submit(self, now: float, values: Sequence[float],
               age: Optional[float] = None) -> Verdict:
        """
        Offer a command at time ``now``; refused whole if malformed, else clamped and used.

        ``age`` (s): how long before ``now`` the command was published, if known (None:
        unknown, the command counts as published at ``now``). A command with
        ``age >= command_timeout`` is refused as stale, and so is one published before the
        watchdog's deadline passed when the watchdog has vented (only a newer command ends a
        vent). An accepted command counts for the watchdog from ``now - age``. A negative age
        (the publisher's clock runs ahead of ours) counts as 0; a non-finite one is refused.
        """
        now = _finite_number('now', now)
        with self._lock:
            return self._submit(now, values, age)

    def _submit(self, now: float, values: Sequence[float],
                age: Optional[float] = None) -> Verdict:
        self._update(now)
        if self._state is GateState.STOPPED:
            return self._refuse(f'stopped ({self._stop_reason}): latched until reset')
        t_pub = now
        if age is not None:
            if not math.isfinite(age):
                return self._refuse(f'command age {age} s is not finite')
            if age >= self.command_timeout:
                return self._refuse(f'stale command: published {age:.3f} s ago >= '
                                    f'command_timeout {self.command_timeout} s', stale=True)
            if age > 0.0:
                t_pub = now - age
            if self._state is GateState.WATCHDOG and t_pub < self._t_deadline <= now:
                # (a deadline after now: the clock jumped back, e.g. sim time restarted)
                return self._refuse(
                    f'stale command: published {self._t_deadline - t_pub:.3f} s before the '
                    'watchdog vented (a vent ends only with a command published after it)',
                    stale=True)
            if t_pub < self._t_last:   # never moves the watchdog back (False while NaN)
                t_pub = self._t_last
        v = plain_floats(values)
        if v is None:
            try:
                a = np.asarray(values)
                if a.dtype.kind not in 'iuf':   # strings, bools, objects (e.g. 10**400)
                    raise TypeError(f'elements of type {a.dtype}')
                a = a.astype(float)
            except (TypeError, ValueError, OverflowError) as exc:
                return self._refuse(f'command is not a list of numbers: {exc}')
            if a.ndim != 1 or a.shape[0] != self.n_channels:
                got = a.shape[0] if a.ndim == 1 else f'shape {a.shape}'
                return self._refuse(f'expected {self.n_channels} values, got {got}')
            v = a.tolist()
        elif len(v) != self.n_channels:
            return self._refuse(f'expected {self.n_channels} values, got {len(v)}')
        if not math.isfinite(sum(v)):
            # NaN/Inf somewhere, or only a sum of large finite values that overflowed
            bad = [i for i, x in enumerate(v) if not math.isfinite(x)]
            if bad:
                i = bad[0]
                more = f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''
                return self._refuse(f'value[{i}] = {v[i]} is not finite{more}')
        p_max = self.p_max
        clamped: Tuple[int, ...] = ()
        lo, hi = min(v), max(v)
        if lo >= 0.0 and hi <= p_max:
            command = tuple(v)   # may hold -0.0: output() returns it as 0.0
        else:
            if lo < 0.0 or hi > p_max:
                clamped = tuple(i for i, x in enumerate(v) if x < 0.0 or x > p_max)
            command = tuple(p_max if x > p_max else (x if x > 0.0 else 0.0) for x in v)
        self._command = command
        self._t_last = t_pub
        self._accepted += 1
        if self._state is not GateState.ACTIVE:
            self._reason = 'commands flowing'
        self._state = GateState.ACTIVE
        if clamped:
            self._clamped_commands += 1
            self._clamped_channels += len(clamped)
            detail = ', '.join(f'[{i}]={v[i]:g}' for i in clamped)
            return Verdict(True, f'clamped {detail} into [0, {self.p_max}] MPa', clamped)
        return _ACCEPTED

    def stop(self, reason: str = 'stop requested') -> None:
        """Command the safe pressure and latch until :meth:`reset`."""
        with self._lock:
            self._stop(reason)

    def _stop(self, reason: str) -> None:
        if self._state is not GateState.STOPPED:
            self._stops += 1
        self._state = GateState.STOPPED
        self._stop_reason = str(reason) or 'stop requested'
        self._reason = f'stopped: {self._stop_reason}'
        self._command = self._safe

    def reset(self) -> None:
        """Release a stop (or a watchdog latch): back to WAITING until a new valid command."""
        with self._lock:
            self._reset()

    def _reset(self) -> None:
        self._state = GateState.WAITING
        self._reason = 'reset; waiting for a command'
        self._stop_reason = ''
        self._command = self._safe
        self._t_last = math.nan

    # -- output ------------------------------------------------------------------------------
    def output(self, now: float) -> Tuple[np.ndarray, GateState]:
        """Pressures to apply at time ``now`` (a fresh array, finite, in [0, p_max])."""
        values, state = self.output_values(now)
        return np.array(values), state

    def output_values(self, now: float) -> Tuple[Tuple[float, ...], GateState]:
        """Do :meth:`output`, with the pressures as a tuple of floats (no array built)."""
        now = _finite_number('now', now)
        with self._lock:
            self._update(now)
            state = self._state
            values = self._command if state is GateState.ACTIVE else self._safe
        # Belt and braces: never let anything outside [0, p_max] through (non-finite -> safe
        # pressure, then clamped); ``+ 0.0`` turns -0.0 into 0.0.
        p_max, safe = self.p_max, self.safe_pressure
        return tuple([x + 0.0 if 0.0 <= x <= p_max else _guard(x, safe, p_max)
                      for x in values]), state

    @property
    def state(self) -> GateState:
        """State as of the last submit/output call."""
        return self._state

    @property
    def reason(self) -> str:
        """Human-readable reason for the current state (for diagnostics)."""
        return self._reason

    @property
    def last_valid_time(self) -> float:
        """Time of the last accepted command (NaN if none since construction/reset)."""
        return self._t_last

    @property
    def counters(self) -> GateCounters:
        """Counters since construction."""
        with self._lock:
            return self._counters()

    def _counters(self) -> GateCounters:
        return GateCounters(accepted=self._accepted, refused=self._refused,
                            clamped_commands=self._clamped_commands,
                            clamped_channels=self._clamped_channels,
                            watchdog_trips=self._trips, stops=self._stops)

    # -- internals ---------------------------------------------------------------------------
    def _refuse(self, reason: str, stale: bool = False) -> Verdict:
        self._refused += 1
        return Verdict(False, reason, stale=stale)

    def _update(self, now: float) -> None:
        if self._state is not GateState.ACTIVE:
            return
        if now < self._t_last:
            # The clock jumped back (e.g. sim time restarted): restart the timeout window from
            # here rather than waiting for the old stamp to come round again.
            self._t_last = now
            return
        elapsed = now - self._t_last
        if elapsed >= self.command_timeout:
            self._t_deadline = self._t_last + self.command_timeout
            self._state = GateState.WATCHDOG
            self._trips += 1
            self._reason = (f'watchdog: no valid command for {elapsed:.3f} s '
                            f'(timeout {self.command_timeout} s)')
            self._command = self._safe
