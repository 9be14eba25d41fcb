"""
The valve driver's policy without ROS: what goes to the valves when, and what is reported.

:class:`ValveDriverCore` is to the valve_driver node what control_toolbox's ``Pid`` is to
``PidROS``: every rule the driver enforces over time lives here, every method takes the time
``now`` (seconds of one clock: the node's) and returns what to do, and nothing here imports
rclpy or touches a bus. The node declares parameters, calls these methods from its
subscription, timer and services, sends what they return through its
:class:`~agonist_ros.devices.can_bus.ValveOutput`, reports each send back with :meth:`sent`,
and publishes.

The rules (docs/architecture.md, "Valve driver"):

* Commands: the :class:`~agonist_ros.devices.valve_safety.SafetyGate` refuses malformed and
  stale commands, clamps the rest into ``[0, p_max]``, trips the watchdog and holds the stop
  latch (the one latch: a ``~/stop`` is also written to a :class:`LatchFile`, so it survives a
  crash and a restart). A command whose ``layout.dim[0].label`` is set to anything but
  ``actuators`` is refused. A valid command is sent at once (:meth:`on_command`).
* Schedule: the periodic work (resend, watchdog, reports) runs once per period of
  ``rate_hz`` on a fixed schedule, right after a command's frames while commands come
  (:meth:`tick_due`). The node's timer waits :attr:`timer_period`: 1.5 periods after each
  command (so it fires only when commands stop or come slower than ``rate_hz``), then one
  period. A tick resends the gate's output unless a command put the same values on the bus
  within the last half period (so a watchdog or stop change goes out at once).
* Output down: a send that fails marks the output down (:meth:`sent`); while down no command
  is sent and every tick tries the safe output, which, once it goes out, brings it back up.
  After a failed send the regulators may hold part of a frame set (one muscle of a pair
  updated, the other not), so the first output after a loss is the safe one.
* Reports: ``/pressure_states`` carries, per channel, the regulator's measured pressure while
  it is younger than ``feedback_timeout`` and NaN otherwise (never a setpoint passed off as
  a measurement); the setpoints that went out are :attr:`applied`. Feedback older than
  ``feedback_timeout`` while commanding is WARN, older than
  :data:`FEEDBACK_ERROR_FACTOR` times that ERROR; feedback above ``p_max +
  feedback_tolerance``, receive errors and foreign senders on the command IDs are counted
  and reported (:meth:`report`, :meth:`diagnostics`).
* Messages: :attr:`events` collects ``(level, text)`` lines for the node's log, each kind
  at most every :data:`WARN_PERIOD` seconds (the suppressed ones are counted in the next).
"""

from dataclasses import dataclass, replace
import json
import math
import os
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from agonist_ros.devices.can_bus import BusHealth, BusStatus, FeedbackSnapshot
from agonist_ros.devices.valve_safety import GateState, SafetyGate
import numpy as np

#: s between two log lines of one kind (refusals, clamps, receive errors, ...).
WARN_PERIOD = 2.0
#: Feedback older than this many ``feedback_timeout`` while commanding is ERROR (WARN before).
FEEDBACK_ERROR_FACTOR = 5.0
#: s a foreign sender, a receive error or feedback above the limit keeps its diagnostics level.
REPORT_HOLD = 2.0
#: The node's timer waits this many periods after a command's frames (see the module doc).
SLACK = 1.5
#: The label ``/pressure_commands`` carries in ``layout.dim[0]`` (docs/architecture.md).
ACTUATORS_LABEL = 'actuators'
#: What :meth:`ValveDriverCore.on_command` and :meth:`~ValveDriverCore.on_tick` return when
#: nothing is to be sent.
NOTHING: Tuple[float, ...] = ()

INFO, WARN, ERROR = 'info', 'warn', 'error'
#: The settings :meth:`ValveDriverCore.reconfigure` changes while the driver runs (live
#: parameters); the others (actuators, p_max, the layout, the bus) change the wiring.
LIVE = ('command_timeout', 'feedback_timeout', 'feedback_tolerance', 'safe_pressure',
        'rate_hz')
_LEVELS = {'ok': 0, WARN: 1, ERROR: 2}


def _number(name: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        raise ValueError(f"parameter '{name}' = {value!r} must be a finite number")
    if value < lo or value > hi or (lo_open and value == lo):
        rule = f'({lo}, {hi}]' if lo_open else f'[{lo}, {hi}]'
        raise ValueError(f"parameter '{name}' = {value!r} is outside {rule}")
    return float(value)


@dataclass(frozen=True)
class DriverConfig:
    """
    The valve driver's settings, validated; errors name the parameter, value and rule.

    ``full_scale_mpa`` is the output's encodable maximum (``layout.full_scale_mpa``);
    ``feedback`` says whether the regulators report pressures at all.
    """

    actuators: Tuple[str, ...]
    p_max: float
    safe_pressure: float = 0.0
    command_timeout: float = 0.1
    rate_hz: float = 100.0
    reject_stale_commands: bool = True
    feedback: bool = True
    feedback_timeout: float = 0.2
    feedback_tolerance: float = 0.01
    full_scale_mpa: float = 0.2

    def __post_init__(self) -> None:
        names = self.actuators
        if names is None:
            raise ValueError("parameter 'actuators' is not set: give the actuator names (the "
                             'order of /pressure_commands) in the --params-file, e.g. '
                             '<share>/agonist_ros/config/one_dof.yaml')
        names = tuple(names)
        if not names:
            raise ValueError("parameter 'actuators' = [] is empty: name every actuator (the "
                             'order of /pressure_commands)')
        twice = sorted({a for a in names if names.count(a) > 1})
        if twice:
            raise ValueError(f"parameter 'actuators' = {list(names)} names {twice} more than "
                             'once: every actuator has its own valve channel')
        object.__setattr__(self, 'actuators', names)
        fs = _number('layout.full_scale_mpa', self.full_scale_mpa, 0.0, math.inf, True)
        p_max = _number('p_max', self.p_max, 0.0, math.inf, True)
        if p_max > fs:
            raise ValueError(f"parameter 'p_max' = {p_max} exceeds 'layout.full_scale_mpa' = "
                             f'{fs}: p_max <= full_scale_mpa (the wire encodes 0 ... '
                             'full_scale_mpa)')
        _number('safe_pressure', self.safe_pressure, 0.0, p_max)
        _number('command_timeout', self.command_timeout, 0.0, math.inf, True)
        _number('rate_hz', self.rate_hz, 0.0, math.inf, True)
        _number('feedback_timeout', self.feedback_timeout, 0.0, math.inf, True)
        _number('feedback_tolerance', self.feedback_tolerance, 0.0, math.inf)

    @property
    def feedback_limit(self) -> float:
        """Return the largest feedback value taken as plausible, MPa (p_max + tolerance)."""
        return self.p_max + self.feedback_tolerance


class LatchFile:
    """
    A stop latch kept in a file, so that it survives a crash and a restart of the driver.

    The file exists while the latch holds: :meth:`save` writes it (atomically, then syncs),
    :meth:`clear` removes it, :meth:`load` reads it back at configure. A file that exists but
    cannot be read still latches (the driver cannot tell why it was written).
    """

    def __init__(self, path: str) -> None:
        self.path = str(path)

    def load(self) -> Optional[str]:
        """Return why the latch holds (reason, since when, where), or None if it does not."""
        try:
            with open(self.path, encoding='utf-8') as f:
                text = f.read()
        except FileNotFoundError:
            return None
        except OSError as exc:
            return f'latch file {self.path} exists but cannot be read ({exc.strerror})'
        try:
            data = json.loads(text)
            reason, since = str(data['reason']), str(data['since'])
        except (ValueError, KeyError, TypeError):
            return f'latch file {self.path} exists (contents not understood)'
        return f'{reason}, latched since {since} (kept in {self.path})'

    def save(self, reason: str, wall_time: Optional[float] = None) -> Optional[str]:
        """Write the latch; return None, or why it could not be written."""
        wall_time = time.time() if wall_time is None else wall_time
        since = time.strftime('%Y-%m-%dT%H:%M:%S%z', time.localtime(wall_time))
        tmp = f'{self.path}.tmp{os.getpid()}'
        try:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            with open(tmp, 'w', encoding='utf-8') as f:
                json.dump({'reason': reason, 'since': since}, f)
                f.write('\n')
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            fd = os.open(os.path.dirname(os.path.abspath(self.path)), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            return f'cannot write {self.path}: {exc.strerror or exc}'
        return None

    def clear(self) -> Optional[str]:
        """Remove the latch; return None, or why it could not be removed."""
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        except OSError as exc:
            return f'cannot remove {self.path}: {exc.strerror or exc}'
        return None


def default_latch_path(node_name: str, environ: Optional[Mapping[str, str]] = None) -> str:
    """
    Return ``$ROS_HOME/agonist_ros/<node>.stop_latch`` (ROS_HOME defaults to ``~/.ros``).

    ``node_name`` is the fully qualified node name; a namespace becomes part of the file
    name (``/left/valve_driver`` -> ``left.valve_driver.stop_latch``).
    """
    env = os.environ if environ is None else environ
    home = env.get('ROS_HOME') or os.path.join(os.path.expanduser('~'), '.ros')
    name = node_name.strip('/').replace('/', '.') or 'valve_driver'
    return os.path.join(home, 'agonist_ros', f'{name}.stop_latch')


class ValveDriverCore:
    """
    The valve driver's rules over time for one configuration (see the module docstring).

    Not thread-safe: the node calls it from its executor thread only.
    """

    def __init__(self, config: DriverConfig, latch: Optional[LatchFile] = None) -> None:
        self.config = config
        n = len(config.actuators)
        self.gate = SafetyGate(n, config.p_max, config.safe_pressure, config.command_timeout,
                               full_scale=config.full_scale_mpa)
        self.period = 1.0 / config.rate_hz
        #: (level, text) lines for the node's log; the node logs and clears them
        self.events: List[Tuple[str, str]] = []
        #: s the node's timer waits from its last reset (see the module docstring)
        self.timer_period = self.period
        #: the diagnostics' level may have changed (feedback, a foreign sender): publish now
        self.urgent = False
        self._latch = latch
        self._safe = tuple([config.safe_pressure + 0.0] * n)
        self._active = False
        self._down = False
        self._down_reason = ''
        self._last_sent = -math.inf
        self._next_periodic = -math.inf
        self._last_state: Optional[GateState] = None
        self._applied: Optional[Tuple[float, ...]] = None
        self._throttle: Dict[str, Tuple[float, int]] = {}
        self.counts: Dict[str, int] = dict.fromkeys(
            ('commands', 'stale_commands', 'label_refused', 'cycles_sent', 'cycles_not_sent',
             'vents'), 0)
        self._max_age = 0.0
        self._feedback_level = 'ok'
        self._commanding_since: Optional[float] = None
        self._seen = {'over': 0, 'foreign': 0, 'receive': 0}
        self._since = {'over': -math.inf, 'foreign': -math.inf, 'receive': -math.inf}
        self._latch_note = ''
        self._stop_reason = ''
        reason = latch.load() if latch is not None else None
        if reason is not None:
            self.gate.stop(reason)
            self._log(WARN, f'stop latch found at start: {reason}; valves '
                      f'{self._safe_text()} until ~/reset')

    # -- helpers -----------------------------------------------------------------------------
    def _safe_text(self) -> str:
        p = self.config.safe_pressure
        return 'vented (0 MPa)' if p == 0.0 else f'at the safe pressure {p} MPa'

    def _log(self, level: str, text: str) -> None:
        self.events.append((level, text))

    def _throttled(self, now: float, kind: str, level: str, text: str) -> None:
        last, suppressed = self._throttle.get(kind, (-math.inf, 0))
        if now - last >= WARN_PERIOD or now < last:
            more = f' ({suppressed} more like it since the last)' if suppressed else ''
            self._log(level, text + more)
            self._throttle[kind] = (now, 0)
        else:
            self._throttle[kind] = (last, suppressed + 1)

    @property
    def active(self) -> bool:
        """Return whether the driver takes commands (lifecycle state active)."""
        return self._active

    @property
    def down(self) -> bool:
        """Return whether the last send failed, or the output could not be opened."""
        return self._down

    @property
    def applied(self) -> Optional[Tuple[float, ...]]:
        """Return the setpoints that last went out (MPa per actuator), None before any."""
        return self._applied

    @property
    def safe_values(self) -> Tuple[float, ...]:
        """Return the safe pressure on every channel."""
        return self._safe

    # -- live settings -----------------------------------------------------------------------
    def check(self, changes: Mapping[str, Any]) -> DriverConfig:
        """
        Return the configuration with ``changes`` (names of :data:`LIVE`) applied.

        Raises ValueError naming the parameter, the value and the rule; names that are not
        live are refused too (they change the wiring: restart the driver).
        """
        wiring = sorted(set(changes) - set(LIVE))
        if wiring:
            raise ValueError(f'{wiring} cannot change while the driver runs (live: '
                             f'{", ".join(LIVE)})')
        values = {}
        for name, value in changes.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"parameter '{name}' = {value!r} must be a number")
            values[name] = float(value)
        return replace(self.config, **values)

    def reconfigure(self, now: float, changes: Mapping[str, Any]) -> List[str]:
        """
        Apply ``changes`` (validated by :meth:`check`) at once; return ``name: old -> new``.

        ``safe_pressure`` and ``command_timeout`` go to the gate together (a latched state
        takes the new safe pressure from the next output on); ``rate_hz`` re-plans the
        periodic work: the next is due one new period after the last (at once if that has
        passed), never later than it was planned; feedback rules apply from the next report.
        """
        new = self.check(changes)
        old = self.config
        self.gate.set_limits(new.safe_pressure, new.command_timeout)
        self.config = new
        self._safe = tuple([new.safe_pressure + 0.0] * len(new.actuators))
        if new.rate_hz != old.rate_hz:
            slack = self.timer_period > self.period * 1.01
            last = self._next_periodic - self.period       # the last periodic work
            self.period = 1.0 / new.rate_hz
            self.timer_period = SLACK * self.period if slack else self.period
            self._next_periodic = min(self._next_periodic, max(last + self.period, now))
        units = {'command_timeout': 's', 'feedback_timeout': 's', 'feedback_tolerance': 'MPa',
                 'safe_pressure': 'MPa', 'rate_hz': 'Hz'}
        lines = [f'{name}: {getattr(old, name):g} -> {getattr(new, name):g} {units[name]}'
                 for name in LIVE if getattr(old, name) != getattr(new, name)]
        for line in lines:
            self._log(INFO, f'live: {line}')
        return lines

    # -- lifecycle ---------------------------------------------------------------------------
    def activate(self, now: float) -> Tuple[float, ...]:
        """Take commands from now on; return what to send at once (the gate's output)."""
        self._active = True
        self._last_state = None
        self.timer_period = self.period
        self._next_periodic = now
        if self._down:
            return self._safe
        return self.gate.output_values(now)[0]

    def deactivate(self, now: float) -> Tuple[float, ...]:
        """Stop taking commands; return the safe output (vent) to send."""
        self._active = False
        if self.gate.state is not GateState.STOPPED:
            self.gate.reset()   # a reactivation starts from the safe state, not the old command
        self.counts['vents'] += 1
        return self._safe

    def vent(self) -> Tuple[float, ...]:
        """Return the safe output to send now (shutdown, exit); counted as a vent."""
        self.counts['vents'] += 1
        return self._safe

    def output(self, now: float) -> Tuple[float, ...]:
        """Return the gate's output at ``now`` (the safe one while inactive or down)."""
        if not self._active or self._down:
            return self._safe
        return self.gate.output_values(now)[0]

    def output_down(self, reason: str) -> None:
        """Note that the output cannot be opened (at configure): down until a send goes out."""
        if not self._down:
            self._log(ERROR, f'CAN bus error: {reason}; retrying with backoff, the safe '
                      'output first once the bus is back')
        self._down, self._down_reason = True, reason

    # -- commands ----------------------------------------------------------------------------
    def on_command(self, now: float, values: Sequence[float], age: Optional[float] = None,
                   label: str = '') -> Tuple[float, ...]:
        """
        Take one ``/pressure_commands`` message at ``now``; return the pressures to send.

        ``age``: how long ago it was published (None: unknown), ``label``: its
        ``layout.dim[0].label`` ('' when unset). Returns :data:`NOTHING` when it is refused
        (the reason is in :attr:`events`), when inactive, and while the output is down.
        """
        if not self._active:
            return NOTHING
        self.counts['commands'] += 1
        if age is not None and age > self._max_age:
            self._max_age = age
        if label and label != ACTUATORS_LABEL:
            self.counts['label_refused'] += 1
            self._refused(now, f'layout.dim[0].label = {label!r}, expected '
                          f'{ACTUATORS_LABEL!r} (a message meant for another topic?)')
            return NOTHING
        gate = self.gate
        before = gate.state
        verdict = gate.submit(now, values, age)
        if not verdict.accepted:
            if verdict.stale:
                self.counts['stale_commands'] += 1
            self._refused(now, verdict.reason)
            return NOTHING
        if before is not GateState.ACTIVE:
            self._commanding_since = now
        if before is GateState.WATCHDOG:
            published = 'at an unknown time' if age is None else f'{age * 1e3:.1f} ms ago'
            self._log(INFO, f'commands resumed after the watchdog (published {published})')
        if verdict.clamped:
            self._throttled(now, 'clamped', WARN, f'/pressure_commands {verdict.reason}')
        self.timer_period = SLACK * self.period
        if self._down:
            return NOTHING   # the periodic work tries the safe output
        return gate.output_values(now)[0]

    def _refused(self, now: float, reason: str) -> None:
        state = self.gate.state
        if state is GateState.ACTIVE:
            effect = 'the previous command stays applied'
        elif state is GateState.STOPPED:
            effect = f'valves {self._safe_text()}, latched until ~/reset'
        elif state is GateState.WATCHDOG:
            effect = (f'valves stay {self._safe_text()} (watchdog) until a valid command '
                      'published after the vent')
        else:
            effect = f'valves stay {self._safe_text()} until a valid command'
        refused = self.gate.counters.refused + self.counts['label_refused']
        self._throttled(now, 'refused', WARN, f'refused /pressure_commands: {reason}; '
                        f'{effect} ({refused} refused so far)')

    # -- the periodic work -------------------------------------------------------------------
    def tick_due(self, now: float) -> bool:
        """Return whether the periodic work is due at ``now`` (called after a command)."""
        return now >= self._next_periodic - 0.25 * self.period

    def on_tick(self, now: float, from_timer: bool = True) -> Tuple[float, ...]:
        """
        Do the work due once per period at ``now``; return the pressures to send.

        ``from_timer``: called by the node's timer (the timer then waits one period again)
        rather than after a command. Returns the gate's output to resend unless a command
        put the same values on the bus within the last half period (then :data:`NOTHING`);
        the safe output while the output is down; :data:`NOTHING` while inactive.
        """
        if from_timer:
            self.timer_period = self.period
        due = self._next_periodic + self.period
        self._next_periodic = due if due > now else now + self.period
        if not self._active:
            return NOTHING
        values, state = self.gate.output_values(now)
        changed = state is not self._last_state
        if changed:
            if state is GateState.WATCHDOG:
                self._log(WARN, f'{self.gate.reason}: valves {self._safe_text()}')
            self._last_state = state
        if self._down:
            return self._safe
        if now - self._last_sent < 0.5 * self.period and values == self._applied:
            return NOTHING   # these values went out just now (a command's frames)
        return values

    def sent(self, now: float, values: Tuple[float, ...], ok: bool, reason: str = '') -> None:
        """Take the result of sending ``values`` at ``now`` (``reason``: why it failed)."""
        if ok:
            self._last_sent = now
            self._applied = values
            self.counts['cycles_sent'] += 1
            if self._down:
                self._down = False
                self._log(INFO, f'CAN bus back (after: {self._down_reason}); sent the safe '
                          'output first')
            return
        self.counts['cycles_not_sent'] += 1
        if not self._down:
            self._down, self._down_reason = True, reason
            self._log(ERROR, f'CAN bus error: {reason}; the safe output is tried every '
                      'period, the bus reopened with backoff')

    # -- stop latch --------------------------------------------------------------------------
    def stop(self, now: float, reason: str) -> Tuple[float, ...]:
        """
        Latch the safe output until :meth:`reset`; return it, to be sent at once.

        Then :meth:`keep_latch` writes the latch file (after the vent: a file system may take
        milliseconds to sync).
        """
        self.gate.stop(reason)
        self._stop_reason = reason
        return self._safe

    def keep_latch(self) -> str:
        """Write the stop latch to the latch file; return '' or why it could not be written."""
        if self._latch is None or self.gate.state is not GateState.STOPPED:
            return ''
        self._latch_note = self._latch.save(self._stop_reason) or ''
        return self._latch_note

    def reset(self, now: float) -> Tuple[str, str]:
        """Release the latch; return the state before and '' or why the file stays."""
        previous = self.gate.state.value
        self.gate.reset()
        problem = self._latch.clear() if self._latch is not None else ''
        self._latch_note = problem or ''
        return previous, problem or ''

    # -- reports -----------------------------------------------------------------------------
    def report(self, now: float, status: BusStatus,
               feedback: Optional[FeedbackSnapshot]) -> np.ndarray:
        """
        Return ``/pressure_states`` at ``now``; log changes of feedback and bus reports.

        Per channel: the regulator's latest report while younger than ``feedback_timeout``,
        else NaN.
        """
        cfg = self.config
        n = len(cfg.actuators)
        if feedback is None:
            states = np.full(n, math.nan)
            ages = np.full(n, math.inf)
        else:
            ages = np.where(np.isnan(feedback.stamps), math.inf, now - feedback.stamps)
            states = np.where(ages <= cfg.feedback_timeout, feedback.pressures, math.nan)
        self._check_feedback(now, ages)
        self._check_bus(now, status)
        return states

    def _check_feedback(self, now: float, ages: np.ndarray) -> None:
        cfg = self.config
        if not cfg.feedback:
            return
        if self._active and self.gate.state is GateState.ACTIVE:
            if self._commanding_since is None:
                self._commanding_since = now
            # Judged over the time spent commanding: a board that reports only once it is
            # commanded has feedback_timeout to start.
            worst = min(float(ages.max()), now - self._commanding_since)
        else:
            self._commanding_since = None
            worst = 0.0
        level = ('ok' if worst <= cfg.feedback_timeout else
                 WARN if worst <= FEEDBACK_ERROR_FACTOR * cfg.feedback_timeout else ERROR)
        if level == self._feedback_level:
            return
        self.urgent = True
        if _LEVELS[level] > _LEVELS[self._feedback_level]:
            self._log(level, f'feedback lost: {self._stale_text(ages)}; /pressure_states '
                      'carries NaN for them')
        elif level == 'ok':
            self._log(INFO, 'feedback back' if self._commanding_since is not None else
                      'feedback not checked: not commanding')
        self._feedback_level = level

    def _stale_text(self, ages: np.ndarray) -> str:
        cfg = self.config
        stale = [i for i, a in enumerate(ages) if a > cfg.feedback_timeout]
        names = ', '.join(cfg.actuators[i] for i in stale[:6]) + (
            f' and {len(stale) - 6} more' if len(stale) > 6 else '')
        worst = max(ages[i] for i in stale) if stale else 0.0
        when = 'never reported' if math.isinf(worst) else f'last reported {worst:.3f} s ago'
        return (f'{names} {when} while commanding (feedback_timeout {cfg.feedback_timeout} s; '
                f'ERROR after {FEEDBACK_ERROR_FACTOR:g} x)')

    def _check_bus(self, now: float, status: BusStatus) -> None:
        cfg = self.config
        if status.feedback_over_limit > self._seen['over']:
            new = status.feedback_over_limit - self._seen['over']
            self._seen['over'], self._since['over'] = status.feedback_over_limit, now
            actuator, value = status.last_over_limit or (0, math.nan)
            self._throttled(now, 'over', WARN, (
                f'regulator feedback above p_max + feedback_tolerance = {cfg.feedback_limit:g} '
                f'MPa: {cfg.actuators[actuator]} reported {value:.4f} MPa ({new} new, '
                f'{status.feedback_over_limit} so far)'))
        if status.foreign_sender_frames > self._seen['foreign']:
            new = status.foreign_sender_frames - self._seen['foreign']
            self._seen['foreign'], self._since['foreign'] = status.foreign_sender_frames, now
            self.urgent = True
            self._throttled(now, 'foreign', ERROR, (
                f'{self._foreign_text(status)} ({new} new): CAN has no authentication, the '
                'regulators obey any sender'))
        if status.receive_errors > self._seen['receive']:
            new = status.receive_errors - self._seen['receive']
            self._seen['receive'], self._since['receive'] = status.receive_errors, now
            self._throttled(now, 'receive', WARN, (
                f'{new} CAN receive error(s), {status.receive_errors} so far (last: '
                f'{status.last_receive_error}); sends are not affected'))

    @staticmethod
    def _foreign_text(status: BusStatus) -> str:
        aid = status.last_foreign_sender_id
        where = f'0x{aid:X}' if aid is not None else 'a command ID'
        return (f'foreign sender on {where}: {status.foreign_sender_frames} frame(s) on this '
                "driver's command IDs that it did not send")

    def diagnostics(self, now: float, status: BusStatus,
                    feedback: Optional[FeedbackSnapshot]) -> Tuple[str, str, list]:
        """Return ``(level, message, key/value pairs)``; level is 'ok', 'warn' or 'error'."""
        cfg, gate = self.config, self.gate
        problems: List[Tuple[str, str]] = []
        if status.health is BusHealth.ERROR or self._down:
            retry = ('; reconnecting' if status.reconnecting else
                     f'; next retry in {max(status.next_retry - now, 0.0):.2f} s'
                     if status.next_retry is not None else '')
            problems.append((ERROR, f'CAN bus error: {status.last_error or self._down_reason}'
                             f'{retry}'))
        if now - self._since['foreign'] <= REPORT_HOLD:
            problems.append((ERROR, self._foreign_text(status)))
        if self._feedback_level in (WARN, ERROR):
            problems.append((self._feedback_level, f'feedback lost ({cfg.feedback_timeout} s)'))
        if gate.state in (GateState.WATCHDOG, GateState.STOPPED) and self._active:
            problems.append((WARN, gate.reason))
        elif gate.state is GateState.STOPPED:
            problems.append((WARN, f'inactive, {gate.reason}'))
        if now - self._since['over'] <= REPORT_HOLD:
            problems.append((WARN, 'regulator feedback above p_max + feedback_tolerance'))
        if now - self._since['receive'] <= REPORT_HOLD:
            problems.append((WARN, f'CAN receive errors ({status.receive_errors} so far; '
                             'sends not affected)'))
        if problems:
            problems.sort(key=lambda p: -_LEVELS[p[0]])
            level = problems[0][0]
            message = '; '.join(text for _, text in problems)
        elif not self._active:
            level, message = 'ok', ('inactive: valves vented, no frames sent (the boards '
                                    'keep them vented: device timeout)')
        else:
            level, message = 'ok', f'{gate.state.value}: {gate.reason}'
        c = gate.counters
        fb_age = now - feedback.latest_stamp if feedback is not None else math.nan
        pairs = [
            ('gate_state', gate.state.value), ('active', self._active),
            ('bus_health', status.health.value), ('bus_down', self._down),
            ('bus_last_error', status.last_error or self._down_reason),
            ('watchdog_trips', c.watchdog_trips), ('stops', c.stops),
            ('commands_accepted', c.accepted),
            ('commands_refused', c.refused + self.counts['label_refused']),
            ('commands_clamped', c.clamped_commands), ('channels_clamped', c.clamped_channels),
            ('frames_sent', status.frames_sent), ('send_failures', status.send_failures),
            ('recoveries', status.recoveries), ('reconnects', status.reconnects),
            ('reconnect_attempts', status.reconnect_attempts),
            ('reconnecting', status.reconnecting),
            ('feedback_frames', status.feedback_frames),
            ('feedback_state', self._feedback_level if cfg.feedback else 'disabled'),
            ('feedback_age_s', fb_age), ('feedback_timeout', cfg.feedback_timeout),
            ('feedback_over_limit', status.feedback_over_limit),
            ('malformed_frames', status.malformed_frames),
            ('foreign_frames', status.foreign_frames),
            ('foreign_sender_frames', status.foreign_sender_frames),
            ('last_foreign_sender_id', '' if status.last_foreign_sender_id is None
             else f'0x{status.last_foreign_sender_id:X}'),
            ('receive_errors', status.receive_errors),
            ('last_receive_error', status.last_receive_error),
            ('receive_filter', status.receive_filter),
            ('stale_check', cfg.reject_stale_commands),
            ('oldest_command_age_s', self._max_age),
            ('stop_latch_file', self._latch.path if self._latch is not None else ''),
            ('stop_latch_problem', self._latch_note),
        ]
        pairs += list(self.counts.items())
        return level, message, pairs
