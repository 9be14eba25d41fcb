"""
sensor_bridge's rules over time, without ROS: ``BridgePolicy``.

The node calls it and acts on the answer:

* :meth:`BridgePolicy.on_sample` (the backend's receive thread, for every sample the backend
  accepted): map the sample to joint angles, apply the jump guard, count; returns the angles
  to publish (a list of floats, stamped ``now`` by the node) or a :class:`Refusal`.
* :meth:`BridgePolicy.on_tick` (the node's stale timer): the stream's state and its changes,
  what to log, whether to report at once, and when to be called again (:class:`Tick`).
* :meth:`BridgePolicy.diagnostics` (the node's 1 Hz report): level, message and key/values.

Stream states: ``waiting`` (active, no sample published yet), ``flowing``, ``stale`` (a
stream that was flowing has published nothing for ``stale_timeout``) and ``silent`` (no sample
at all for ``startup_grace`` since activation). Start-up is quiet: while ``waiting`` nothing
is logged and the report is OK, then WARN once ``stale_timeout`` has passed; ERROR (report and
one log line) comes only when a flowing stream stops, or when ``startup_grace`` passes without
a sample. The timer wakes as seldom as it can, because the executor shares the GIL with the
receive thread: while the stream flows, once per ``stale_timeout``, at the moment the newest
sample would turn stale; otherwise a poll every half ``stale_timeout`` (at most 50 ms) for
samples coming back.

One clock: ``now`` of every call, and the receive time of every sample, are the node clock.
"""

from array import array
from dataclasses import dataclass
import math
from typing import Any, Callable, List, Sequence, Tuple, Union

from agonist_ros.core.node_policy import ERROR, OK, Throttle, WARN

#: s after the newest sample would turn stale at which the stale check runs
STALE_CHECK_MARGIN = 0.001
#: s, the longest poll period while the stream is not flowing
MAX_POLL = 0.05
#: s between two log lines of one kind of refusal
WARN_PERIOD = 2.0
#: receive - device time offsets kept for the clock-offset report
OFFSETS_KEPT = 1000

STATES = ('inactive', 'waiting', 'flowing', 'stale', 'silent')


@dataclass(frozen=True)
class Refusal:
    """A sample the bridge does not publish: ``kind`` (``mapping``, ``jump``) and why."""

    kind: str
    reason: str
    #: log this one (the first of its kind in ``WARN_PERIOD``)
    log: bool


@dataclass(frozen=True)
class Tick:
    """What :meth:`BridgePolicy.on_tick` asks the node to do."""

    state: str
    #: publish the diagnostics now (the state changed)
    report: bool
    #: '' (nothing), 'info', 'warning' or 'error'
    log_level: str
    log: str
    #: node-clock time at which to call on_tick again
    next_wake: float


class BridgePolicy:
    """
    The stream rules of sensor_bridge (see the module docstring).

    ``to_angles(sample)`` maps a sample to joint angles (rad, ``joints`` order; a list of
    floats or an array) and raises ValueError for a sample it cannot map; ``guard`` is a
    :class:`~agonist_ros.devices.jump_guard.JumpGuard` or None.
    """

    def __init__(self, joints: Sequence[str], to_angles: Callable[[Any], Any],
                 guard: Any = None, *, stale_timeout: float, startup_grace: float) -> None:
        for name, value in (('stale_timeout', stale_timeout), ('startup_grace', startup_grace)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0.0:
                raise ValueError(f'{name} = {value!r} s must be a finite number >= 0')
        if stale_timeout <= 0.0:
            raise ValueError(f'stale_timeout = {stale_timeout!r} s must be > 0')
        self.joints = tuple(joints)
        self._to_angles = to_angles
        self._guard = guard
        self.stale_timeout = float(stale_timeout)
        self.startup_grace = float(startup_grace)
        self._throttle = Throttle(WARN_PERIOD)
        self.published = 0
        self.jump_rejected = 0
        self.jump_reacquired = 0
        self.mapping_errors = 0
        self._offsets = array('d', [math.nan] * OFFSETS_KEPT)   # receive - device time, s
        self._n_offsets = 0
        self._state = 'inactive'
        self._t_activated = math.nan
        self._t_first = math.nan          # first sample published since activation
        self._last_published = -math.inf
        self._last_report = (0, math.nan, 0)   # (published, time, foreign) at the last report

    # -- live settings -----------------------------------------------------------------------
    def set_mapping(self, to_angles: Callable[[Any], Any]) -> None:
        """Map the next samples with ``to_angles`` (a recalibrated channel map; one swap)."""
        self._to_angles = to_angles

    def set_guard(self, guard: Any) -> None:
        """Judge the next samples with ``guard`` (a JumpGuard, or None: no jump guard)."""
        self._guard = guard

    def set_stale_timeout(self, stale_timeout: float) -> None:
        """Judge staleness by ``stale_timeout`` s from the next tick on (ValueError if <= 0)."""
        if isinstance(stale_timeout, bool) or not isinstance(stale_timeout, (int, float)) \
                or not math.isfinite(stale_timeout) or stale_timeout <= 0.0:
            raise ValueError(f'stale_timeout = {stale_timeout!r} s must be a finite number > 0')
        self.stale_timeout = float(stale_timeout)

    # -- lifecycle ---------------------------------------------------------------------------
    def activate(self, now: float) -> None:
        """Start watching the stream at ``now``: no sample yet (the jump guard forgets)."""
        self._state = 'waiting'
        self._t_activated = float(now)
        self._t_first = math.nan
        self._last_published = -math.inf
        if self._guard is not None:
            self._guard.reset()

    def deactivate(self) -> None:
        """Stop watching (no sample is expected)."""
        self._state = 'inactive'

    @property
    def state(self) -> str:
        """Return the stream state as of the last :meth:`on_tick`."""
        return self._state

    # -- samples (the backend's thread) ------------------------------------------------------
    def on_sample(self, now: float, sample: Any) -> Union[List[float], Refusal]:
        """Return the joint angles of ``sample`` (received at ``now``) to publish, or why not."""
        try:
            angles = self._to_angles(sample)
        except ValueError as exc:
            self.mapping_errors += 1
            return Refusal('mapping', f'dropped sample: {exc}',
                           self._throttle.due('mapping', now))
        if type(angles) is not list:
            angles = angles.tolist()
        guard = self._guard
        if guard is not None:
            verdict = guard.check(angles)
            if verdict.reacquired:
                self.jump_reacquired += len(verdict.reacquired)
            if not verdict.accepted:
                self.jump_rejected += 1
                return Refusal('jump', f'jump guard: {verdict.reason}',
                               self._throttle.due('jump', now))
        device_time = getattr(sample, 'device_time', None)
        if device_time is not None:
            n = self._n_offsets
            self._offsets[n % OFFSETS_KEPT] = now - device_time
            self._n_offsets = n + 1
        if self._last_published == -math.inf:     # the first sample since activation
            self._t_first = now
        self._last_published = now
        self.published += 1
        return angles

    # -- the stale timer ---------------------------------------------------------------------
    def _classify(self, now: float) -> Tuple[str, float]:
        """Return (state, age) at ``now``: age since the last sample, or since activation."""
        if self._state == 'inactive':
            return 'inactive', math.nan
        last = self._last_published
        if last == -math.inf:
            age = now - self._t_activated
            return ('silent' if age >= self.startup_grace else 'waiting'), age
        age = now - last
        return ('stale' if age > self.stale_timeout else 'flowing'), age

    def on_tick(self, now: float) -> Tick:
        """Classify the stream at ``now``; say what changed and when to look again."""
        before = self._state
        state, age = self._classify(now)
        self._state = state
        level, text = '', ''
        if state != before and before != 'inactive':
            if state == 'stale':
                level, text = 'error', (f'no sample for {age:.3f} s (stale_timeout '
                                        f'{self.stale_timeout:g} s)')
            elif state == 'silent':
                level, text = 'error', (f'no sample in {age:.3f} s since activation '
                                        f'(startup_grace {self.startup_grace:g} s)')
            elif state == 'flowing' and before == 'stale':
                level, text = 'info', 'samples flowing again'
            elif state == 'flowing':
                level, text = 'info', (f'first sample {self._t_first - self._t_activated:.3f} '
                                       's after activation')
        return Tick(state, state != before, level, text, self.next_wake(now))

    def next_wake(self, now: float) -> float:
        """Return when :meth:`on_tick` should run next (node clock, s)."""
        if self._state == 'flowing':
            return max(self._last_published + self.stale_timeout + STALE_CHECK_MARGIN,
                       now + STALE_CHECK_MARGIN)
        return now + min(self.stale_timeout / 2, MAX_POLL)

    # -- the report --------------------------------------------------------------------------
    def diagnostics(self, now: float, stats: Any, problem: str = '',
                    refusal_label: str = 'malformed') -> Tuple[int, str, List[Tuple[str, Any]]]:
        """
        Return (level, message, key/values) of the report at ``now``.

        ``stats`` is the backend's :class:`~agonist_ros.devices.sensor_backend.BackendStats`;
        ``problem`` why the device's last reading was refused ('' if it was not: a WARN while
        the stream flows); ``refusal_label`` the key of the backend's dropped readings
        (``malformed`` packets of the glove, ``refused`` tracker records). The rate and
        "packets from another sender" cover the time since the last report. The state is the
        one of the last :meth:`on_tick` (a change is reported, and logged, by the tick that
        finds it, so the report never says more than the log); the age is that at ``now``.
        """
        state, age = self._state, self._classify(now)[1]
        published = self.published
        n0, t0, f0 = self._last_report
        rate = (published - n0) / (now - t0) if now > t0 else math.nan
        foreign = getattr(stats, 'foreign_packets', 0)
        self._last_report = (published, now, foreign)
        level, message = self._level(state, age, stats, foreign - f0, problem)
        pairs = [('state', state), ('age_s', age), ('rate_hz', rate),
                 ('received', stats.received), ('accepted', stats.accepted),
                 (refusal_label, stats.malformed), ('duplicates', stats.duplicates),
                 ('out_of_order', stats.out_of_order), ('lost', stats.lost),
                 ('restarts', stats.restarts), ('callback_errors', stats.callback_errors),
                 ('last_error', stats.last_error)]
        pairs += [(f'{refusal_label}.{k}', v)
                  for k, v in sorted(stats.malformed_by_kind.items())]
        pairs += [('published', published), ('jump_rejected', self.jump_rejected),
                  ('jump_reacquired', self.jump_reacquired),
                  ('mapping_errors', self.mapping_errors),
                  ('source', getattr(stats, 'source', '')), ('foreign_packets', foreign),
                  ('foreign_source', getattr(stats, 'foreign_source', '')),
                  ('source_changes', getattr(stats, 'source_changes', 0))]
        offsets = [v for v in self._offsets if v == v]
        if offsets:
            lo, hi = min(offsets), max(offsets)
            pairs += [('clock_offset_min_s', lo), ('clock_offset_spread_ms', (hi - lo) * 1e3)]
        return level, message, pairs

    def _level(self, state: str, age: float, stats: Any, new_foreign: int,
               problem: str) -> Tuple[int, str]:
        if state == 'inactive':
            return OK, 'inactive'
        if state == 'stale':
            return ERROR, (f'stale: no sample for {age:.3f} s '
                           f'(stale_timeout {self.stale_timeout:g} s)')
        if state == 'silent':
            return ERROR, (f'stale: no sample in {age:.3f} s since activation '
                           f'(startup_grace {self.startup_grace:g} s)')
        if state == 'waiting':
            if age > self.stale_timeout:
                return WARN, (f'no sample yet, {age:.3f} s since activation (ERROR after '
                              f'startup_grace {self.startup_grace:g} s)')
            return OK, 'waiting for the first sample'
        if problem:
            return WARN, problem
        if new_foreign > 0:
            return WARN, (f'{new_foreign} packets from another sender '
                          f'({getattr(stats, "foreign_source", "")}) refused: the stream is '
                          f'bound to {getattr(stats, "source", "")}')
        if stats.malformed or stats.out_of_order or stats.duplicates or self.jump_rejected:
            return OK, 'streaming (some packets dropped, see counters)'
        return OK, 'streaming'
