"""
ar_ac_controller's node rules, without ROS: ``ControllerPolicy``.

:class:`~agonist_ros.core.controller.ArAcController` is one control cycle; this is what the
node does around it, each method taking ``now`` (the node clock, s) and returning what to do:

* :meth:`ControllerPolicy.on_measurement` (``/joint_states``), :meth:`on_target`
  (``/joint_targets``), :meth:`on_trajectory` (``~/joint_trajectory``): check the message
  (names, lengths, finiteness; the name list of the last valid message is cached with its
  index, so a message naming the same joints only needs its length and finiteness checked),
  store it, and run a cycle: every valid measurement runs one (lowest latency), a target or
  a trajectory runs one in ``feedforward`` mode. A measurement stamped more
  than ``future_tolerance`` ahead of ``now`` is refused and counted: freshness is bounded on
  both sides (``-future_tolerance <= now - stamp <= stale_timeout``), so a message stamped in
  the future cannot keep a frozen measurement fresh. An unstamped message (stamp 0) counts as
  received at ``now``.
* Trajectories (``trajectory_msgs/JointTrajectory``, joint_trajectory_controller's topic
  semantics, :class:`~agonist_ros.core.trajectory.TrajectoryFollower`): an accepted one is
  sampled at the start of every cycle and writes the targets of the joints it names; a new
  one replaces the running one from its start; a ``/joint_targets`` message cancels it (the
  joints stay where it had brought them, the named ones go to their new targets). A refused
  one (unknown joint, a non-finite value, times not increasing, no points) changes nothing
  and is counted (``refused_trajectories``) with its reason. :attr:`trajectory_columns` is
  the progress per joint for ``~/state``.
* :meth:`rearm_delays`: the next target or trajectory starts a new motion, and the
  activation delays (``joint.<j>.delay``) run again from it.
* :meth:`on_tick` (the fallback timer, ``rate_hz``): a cycle if none ran within 0.9 periods,
  so feedforward runs with no sensor; every other cycle asks the node to restart the timer
  (:attr:`Cycle.restart_fallback`), so while measurements come faster than ``rate_hz`` the
  timer does not fire at all. :meth:`next_wake` says when it is due.
* :meth:`published`: the command of the last cycle is out (latency stamp -> published).
* :meth:`diagnostics`: level, message, key/values; more than one publisher on
  ``/joint_states`` (the measurement jumps between sources) is a WARN.
* :meth:`check` / :meth:`apply`: a parameter change validated against the cores first, then
  applied atomically.

A cycle returns a :class:`Cycle` (publish its pressures); a refused input a
:class:`Refused` (log it if ``log``: at most once per ``WARN_PERIOD`` and kind). With
``use_sim_time`` and no ``/clock`` message yet the node clock reads 0: no cycle runs
(refused as ``no_clock``, so the valve driver's watchdog vents) until ``/clock`` is published.
A clock that goes back (a restarted ``/clock`` source) restarts the controller's time (PIDs and
activation delays) and forgets the measurement stamps of the old time line.
"""

import math
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

from agonist_ros.core.controller import ArAcController, ControllerConfig, StepResult
from agonist_ros.core.hand import HandModel
from agonist_ros.core.node_policy import ERROR, OK, Throttle, WARN
from agonist_ros.core.trajectory import Point, TrajectoryError, TrajectoryFollower

#: s between repeated log lines of one kind
WARN_PERIOD = 2.0
#: the ControllerConfig fields that are parameters of the same name
CONFIG_KEYS = ('mode', 'stale_timeout', 'stale_policy', 'antiwindup', 'd_filter_tau')
#: the policy's own live parameter
FUTURE_TOLERANCE = 'future_tolerance'
#: latencies kept for the report
LATENCIES_KEPT = 500
NO_CLOCK = ('use_sim_time is true and no /clock message has been received: no control cycle '
            'runs (the valve driver vents on its command timeout) until /clock is published')


class Cycle(NamedTuple):
    """A control cycle ran: publish ``result.pressure_values``."""

    result: StepResult
    #: restart the fallback timer (every cycle that is not the timer's)
    restart_fallback: bool
    #: publish ``~/state`` from this cycle (at most ``state_rate_hz``)
    publish_state: bool
    #: a warning to log with it ('' if none)
    warning: str = ''


class Refused(NamedTuple):
    """An input (or a cycle) refused: ``kind`` and why; ``log`` if this one is to be logged."""

    kind: str
    reason: str
    log: bool


class ControllerPolicy:
    """The node rules of ar_ac_controller (see the module docstring)."""

    COUNTS = ('cycles', 'measurements', 'targets', 'refused_measurements', 'refused_targets',
              'trajectories', 'refused_trajectories', 'delay_rearms', 'future_stamps',
              'stale_cycles', 'saturated_cycles', 'core_errors', 'no_clock', 'clock_jumps')

    def __init__(self, controller: ArAcController, *, rate_hz: float, state_rate_hz: float,
                 future_tolerance: float = 0.05) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f'rate_hz = {rate_hz!r} must be > 0')
        if not (math.isfinite(state_rate_hz) and state_rate_hz >= 0.0):
            raise ValueError(f'state_rate_hz = {state_rate_hz!r} must be >= 0')
        self._ctl = controller
        self.future_tolerance = _tolerance(future_tolerance)
        self.period = 1.0 / rate_hz
        self._state_period = 1.0 / state_rate_hz if state_rate_hz > 0.0 else 0.0
        model = controller.model
        n = len(model.joints)
        self._index = {name: k for k, name in enumerate(model.joints)}
        self._last_names: Dict[str, Tuple[Any, Any]] = {'targets': (None, None),
                                                        'measurements': (None, None)}
        # Joint-order state as lists of floats (the core takes lists without conversion).
        self._targets = [float(s.target) if s.target is not None
                         else min(max(0.0, s.theta_min), s.theta_max) for s in model.specs]
        self._have_target = any(s.target is not None for s in model.specs)
        self._measured = [math.nan] * n
        self._stamps = [-math.inf] * n
        self._measured_complete = False   # every joint measured once (then always finite)
        self.counts: Dict[str, int] = dict.fromkeys(self.COUNTS, 0)
        self._throttle = Throttle(WARN_PERIOD)
        self._last_cycle = -math.inf
        self._last_state = -math.inf
        self._last_result: Optional[StepResult] = None
        self._cycle_stamp: Optional[float] = None     # measurement stamp of the last cycle
        self._latency = [math.nan] * LATENCIES_KEPT   # s, measurement stamp -> published
        self._n_latency = 0
        self._future_seen = 0          # future_stamps at the last report
        self._last_ahead = math.nan    # s, how far ahead the last refused stamp was
        self._no_clock_seen = 0
        self._follower = TrajectoryFollower(model.joints)
        #: per joint: 1.0 while a trajectory drives it towards its last point, else 0.0
        self._traj_active = [0.0] * n
        #: per joint: elapsed / duration of the latest trajectory naming it, NaN if none
        self._traj_progress = [math.nan] * n
        self._rearm = False

    # -- read-only views ---------------------------------------------------------------------
    @property
    def model(self) -> HandModel:
        """Return the hand model in use."""
        return self._ctl.model

    @property
    def config(self) -> ControllerConfig:
        """Return the controller's mode and policies in use."""
        return self._ctl.config

    @property
    def waiting_for_target(self) -> bool:
        """Return True while no target was given (configured or received)."""
        return not self._have_target

    # -- inputs ------------------------------------------------------------------------------
    def on_measurement(self, now: float, names: Sequence[str], positions: Sequence[float],
                       stamp: float) -> Union[Cycle, Refused]:
        """Take one ``/joint_states`` message (``stamp`` in s, 0 = unstamped); run a cycle."""
        if not now > 0.0:                  # no clock: a stamp cannot be judged
            return self._no_clock(now)
        parsed = self._parse('measurements', names, positions, now)
        if type(parsed) is Refused:
            return parsed
        index, values = parsed
        if not stamp > 0.0:
            stamp = now
        elif stamp - now > self.future_tolerance:
            self.counts['future_stamps'] += 1
            self._last_ahead = stamp - now
            return Refused('future_stamps', (
                f'refused /joint_states stamped {stamp - now:.3f} s ahead of the node '
                f'clock (future_tolerance {self.future_tolerance:g} s): a sender clock not in '
                f'sync, or a replayed message ({self.counts["future_stamps"]} refused so '
                'far)'), self._throttle.due('future_stamps', now))
        _put(self._measured, index, values)
        _put(self._stamps, index, [stamp] * len(values))
        if not self._measured_complete:
            self._measured_complete = math.isfinite(sum(self._measured))
        self.counts['measurements'] += 1
        return self._cycle(now, stamp, False)

    def on_target(self, now: float, names: Sequence[str],
                  positions: Sequence[float]) -> Union[Cycle, Refused, None]:
        """Take one ``/joint_targets`` message; run a cycle in feedforward mode (else None)."""
        parsed = self._parse('targets', names, positions, now)
        if type(parsed) is Refused:
            return parsed
        index, values = parsed
        if self._follower.pending:          # a target by hand takes over from a trajectory
            self._follower.cancel()
            self._traj_active = [0.0] * len(self._targets)
        _put(self._traj_progress, index, [math.nan] * len(values))
        _put(self._targets, index, values)
        self._new_motion(now)
        self.counts['targets'] += 1
        if self._ctl.config.mode == 'feedforward':
            return self._cycle(now, None, False)
        return None

    def on_trajectory(self, now: float, names: Sequence[str], points: Sequence[Point],
                      stamp: Optional[float] = None) -> Union[Cycle, Refused, None]:
        """
        Take one ``~/joint_trajectory`` message; run a cycle in feedforward mode (else None).

        ``points``: :class:`~agonist_ros.core.trajectory.Point` (``t`` = time_from_start, s);
        ``stamp``: ``header.stamp`` in s of the node clock, 0 or None = start at ``now``.
        """
        try:
            self._follower.set_trajectory(now, names, points, stamp)
        except (TrajectoryError, TypeError, ValueError) as exc:
            self.counts['refused_trajectories'] += 1
            n = self.counts['refused_trajectories']
            return Refused('refused_trajectories', f'refused ~/joint_trajectory: {exc} ({n} '
                           'refused so far; the running trajectory and the targets stay)',
                           self._throttle.due('refused_trajectories', now))
        self._new_motion(now)
        self.counts['trajectories'] += 1
        if self._ctl.config.mode == 'feedforward':
            return self._cycle(now, None, False)
        return None

    def rearm_delays(self, now: float) -> str:
        """Make the next target or trajectory restart the activation delays; say which."""
        self._rearm = True
        delayed = [f'{s.name} {s.delay:g} s' for s in self.model.specs if s.delay > 0.0]
        return ('the activation delays run again from the next target or trajectory: '
                + (', '.join(delayed) if delayed else 'no joint has a delay (joint.<j>.delay '
                   '= 0 everywhere)'))

    def _new_motion(self, now: float) -> None:
        self._have_target = True
        if self._rearm:
            self._rearm = False
            self._ctl.restart_delays(now)
            self.counts['delay_rearms'] += 1

    @property
    def trajectory_columns(self) -> Tuple[List[float], List[float]]:
        """Return (active, progress) per joint as of the last cycle (``~/state`` columns)."""
        return self._traj_active, self._traj_progress

    def on_tick(self, now: float) -> Union[Cycle, Refused, None]:
        """Run the fallback timer's cycle if none ran within the last 0.9 periods (else None)."""
        if now - self._last_cycle >= 0.9 * self.period or now < self._last_cycle:
            return self._cycle(now, None, True)
        return None

    def next_wake(self, now: float) -> float:
        """Return when the fallback timer is due (a period after the last cycle)."""
        return max(self._last_cycle + self.period, now)

    def published(self, now: float) -> None:
        """Record that the last cycle's command was published at ``now`` (latency)."""
        stamp = self._cycle_stamp
        if stamp is not None:
            n = self._n_latency
            self._latency[n % LATENCIES_KEPT] = now - stamp
            self._n_latency = n + 1

    # -- the cycle ---------------------------------------------------------------------------
    def _cycle(self, now: float, measurement_stamp: Optional[float],
               from_timer: bool) -> Union[Cycle, Refused]:
        if not now > 0.0:
            return self._no_clock(now)
        warning = ''
        if now < self._last_cycle:
            warning = self._clock_went_back(now)
        if self._follower.pending:
            self._sample_trajectory(now)
        measured = stamp = None
        if self._measured_complete:
            measured = list(self._measured)
            stamps = self._stamps
            stamp = min(stamps)
            if max(stamps) - now > self.future_tolerance:   # none may lie ahead either
                stamp = -math.inf
        try:
            r = self._ctl.step(now, list(self._targets) if self._have_target else None,
                               measured, stamp)
        except ValueError as exc:
            self.counts['core_errors'] += 1
            return Refused('core_errors', f'control cycle refused: {exc}',
                           self._throttle.due('core_errors', now))
        counts = self.counts
        counts['cycles'] += 1
        counts['stale_cycles'] += r.stale
        counts['saturated_cycles'] += r.any_saturated
        self._last_cycle = now
        self._last_result = r
        self._cycle_stamp = measurement_stamp
        state_due = now - self._last_state >= self._state_period or now < self._last_state
        if state_due:
            self._last_state = now
        return Cycle(r, not from_timer, state_due, warning)

    def _sample_trajectory(self, now: float) -> None:
        """Write the running trajectory's targets at ``now`` and its progress per joint."""
        self._targets, _ = self._follower.sample(now, self._targets)
        index, elapsed, duration = self._follower.running(now)
        if not index:
            return
        done = elapsed >= duration
        fraction = 1.0 if duration <= 0.0 or done else max(0.0, elapsed / duration)
        active, progress = [0.0] * len(self._targets), self._traj_progress
        self._traj_active = active
        for k in index:
            active[k] = 0.0 if done else 1.0
            progress[k] = fraction

    def _no_clock(self, now: float) -> Refused:
        self.counts['no_clock'] += 1
        return Refused('no_clock', NO_CLOCK, self._throttle.due('no_clock', now))

    def _clock_went_back(self, now: float) -> str:
        self.counts['clock_jumps'] += 1
        back = self._last_cycle - now
        self._ctl.reset()
        self._follower.cancel()                  # its start lies on the old time line
        self._traj_active = [0.0] * len(self._targets)
        self._stamps = [-math.inf] * len(self._stamps)
        self._last_state = -math.inf
        return (f'the node clock went back {back:.3f} s (to {now:.3f} s; use_sim_time: a '
                'restarted /clock source?): PIDs and activation delays restart, a running '
                'trajectory is dropped')

    # -- input checks ------------------------------------------------------------------------
    def _parse(self, kind: str, names: Sequence[str], positions: Sequence[float],
               now: float) -> Union[Tuple[Any, List[float]], Refused]:
        """
        Return ``(index, positions)`` of a valid message, else a counted :class:`Refused`.

        ``index`` addresses the joint arrays (a slice when the message names every joint in
        model order). A message naming the same joints as the last valid one of its kind only
        needs its length and finiteness checked (one sum; a sum that overflows on finite
        values takes the full path and passes).
        """
        last_names, last_index = self._last_names[kind]
        if names == last_names and len(positions) == len(names) \
                and math.isfinite(sum(positions)):
            return last_index, positions
        names, positions = list(names), list(positions)
        reason = None
        if len(names) != len(positions):
            reason = f'{len(names)} names but {len(positions)} positions'
        elif not names:
            reason = 'no joints named'
        else:
            unknown = [n for n in names if n not in self._index]
            bad = [(n, v) for n, v in zip(names, positions) if not math.isfinite(v)]
            if unknown:
                reason = f'unknown joint names {unknown} (joints: {list(self._index)})'
            elif bad:
                reason = f'non-finite angle {bad[0][0]} = {bad[0][1]}'
            elif len(set(names)) != len(names):
                reason = 'a joint is named twice'
        if reason is not None:
            key = 'refused_' + kind
            self.counts[key] += 1
            topic = '/joint_states' if kind == 'measurements' else '/joint_targets'
            return Refused(key, f'refused {topic}: {reason} ({self.counts[key]} refused so '
                           'far)', self._throttle.due(key, now))
        index = [self._index[n] for n in names]
        if index == list(range(len(self._index))):
            index = slice(None)
        self._last_names[kind] = (names, index)
        return index, [float(v) for v in positions]

    # -- parameters --------------------------------------------------------------------------
    def check(self, changes: Mapping[str, Any]) -> Tuple[HandModel, ControllerConfig, float]:
        """
        Return (model, config, future_tolerance) with ``changes`` applied, or raise ValueError.

        ``changes`` maps parameter names to values; names this policy does not own are ignored.
        """
        model_changes = {k: v for k, v in changes.items() if k.startswith(('joint.', 'gains.'))}
        config_changes = {k: v for k, v in changes.items() if k in CONFIG_KEYS}
        for name, value in model_changes.items():
            if value is None:
                raise ValueError(f'{name} cannot be undeclared')
        model = self.model.with_parameters(model_changes) if model_changes else self.model
        config = self.config
        if config_changes:
            values = {k: getattr(config, k) for k in CONFIG_KEYS}
            values.update(config_changes)
            config = ControllerConfig(**values).validate()
        tolerance = self.future_tolerance
        if FUTURE_TOLERANCE in changes:
            tolerance = _tolerance(changes[FUTURE_TOLERANCE])
        return model, config, tolerance

    def apply(self, changes: Mapping[str, Any]) -> None:
        """Apply ``changes`` (validated by :meth:`check`) atomically, for the next cycle."""
        model, config, tolerance = self.check(changes)
        self._ctl.set_model(model)
        self._ctl.set_config(config)
        self.future_tolerance = tolerance

    # -- the report --------------------------------------------------------------------------
    def diagnostics(self, now: float,
                    publishers: Sequence[str] = ()) -> Tuple[int, str, List[Tuple[str, Any]]]:
        """
        Return (level, message, key/values) of the report at ``now``.

        ``publishers``: the nodes publishing ``/joint_states``. Refused future stamps and a
        missing clock are reported when they happened since the last report.
        """
        r = self._last_result
        cfg = self._ctl.config
        found: List[Tuple[int, str]] = []
        if self.counts['no_clock'] > self._no_clock_seen:
            found.append((ERROR, 'no /clock received (use_sim_time): no control cycle runs'))
        self._no_clock_seen = self.counts['no_clock']
        if r is None or r.waiting:
            found.append((OK, 'waiting for a target (all valves at 0 MPa)'))
        elif r.stale:
            found.append((WARN, f'measurements stale (> {cfg.stale_timeout:g} s): policy '
                                f'{cfg.stale_policy}'))
        if r is not None and not r.waiting and r.any_saturated:
            sat = [a for a, s in zip(self.model.actuators, r.saturated) if s]
            found.append((WARN, f'saturated at p_max: {", ".join(sat)}'))
        if len(publishers) > 1:
            twins = sorted({p for p in publishers if publishers.count(p) > 1})
            why = (f'; {", ".join(twins)} listed more than once: a restarted node whose '
                   'predecessor stays in the graph until its DDS lease ends, or two nodes '
                   'of one name' if twins else '')
            found.append((WARN, f'{len(publishers)} publishers on /joint_states '
                                f'({", ".join(publishers)}): the measurement can jump '
                                f'between sources{why}'))
        future = self.counts['future_stamps'] - self._future_seen
        self._future_seen = self.counts['future_stamps']
        if future > 0:
            found.append((WARN, f'{future} /joint_states stamped more than future_tolerance '
                                f'({self.future_tolerance:g} s) ahead refused (the last '
                                f'{self._last_ahead:.3f} s ahead)'))
        if not found:
            found.append((OK, 'running'))
        level = max(lv for lv, _ in found)
        message = '; '.join(text for lv, text in found if lv == level or level == OK)
        pairs: List[Tuple[str, Any]] = [('mode', cfg.mode)] + list(self.counts.items())
        pairs += [('future_tolerance_s', self.future_tolerance),
                  ('joint_states_publishers', len(publishers))]
        latencies = [v for v in self._latency if v == v]
        if latencies:
            latencies.sort()
            pairs += [('latency_p50_ms', latencies[len(latencies) // 2] * 1e3),
                      ('latency_max_ms', latencies[-1] * 1e3)]
        if r is not None and not r.waiting:
            pairs += [(f'saturated.{a}', True)
                      for a, s in zip(self.model.actuators, r.saturated) if s]
        return level, message, pairs


def _tolerance(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value < 0.0:
        raise ValueError(f'future_tolerance = {value!r} s must be a finite number >= 0')
    return float(value)


def _put(values: list, index, new) -> None:
    """Write ``new`` into ``values`` at ``index`` (a slice or a list of positions)."""
    if type(index) is slice:
        values[index] = new
    else:
        for k, v in zip(index, new):
            values[k] = v
