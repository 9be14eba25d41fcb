"""The valve driver's rules over time, on a fake clock (no ROS, no bus, no sleeps)."""

import dataclasses
import math

from agonist_ros.devices.can_bus import BusHealth, BusStatus, FeedbackSnapshot
from agonist_ros.devices.valve_driver_core import (
    default_latch_path, DriverConfig, ERROR, FEEDBACK_ERROR_FACTOR, INFO, LatchFile, NOTHING,
    REPORT_HOLD, SLACK, ValveDriverCore, WARN, WARN_PERIOD)
from agonist_ros.devices.valve_safety import GateState
import numpy as np
import pytest

P = 0.01          # period, s (rate_hz 100)
TIMEOUT = 0.1     # command_timeout, s
ACT = ('a', 'b', 'c')


def config(**kwargs):
    values = {'actuators': ACT, 'p_max': 0.2, 'command_timeout': TIMEOUT, 'rate_hz': 1.0 / P}
    values.update(kwargs)
    return DriverConfig(**values)


def status(**kwargs):
    values = {'health': BusHealth.OK, 'last_error': '', 'frames_sent': 0, 'send_failures': 0,
              'feedback_frames': 0, 'malformed_frames': 0, 'foreign_frames': 0}
    values.update(kwargs)
    return BusStatus(**values)


class Driver:
    """A core plus the bus's side of it: every send goes out (``ok``) and is recorded."""

    def __init__(self, latch=None, **kwargs):
        self.core = ValveDriverCore(config(**kwargs), latch)
        self.ok = True
        self.sent = []   # (t, values)

    def send(self, t, values):
        if values:
            if self.ok:
                self.sent.append((t, values))
            self.core.sent(t, values, self.ok, '' if self.ok else 'TX queue full')

    def activate(self, t=0.0):
        self.send(t, self.core.activate(t))

    def command(self, t, values, age=None, label=''):
        out = self.core.on_command(t, values, age, label)
        self.send(t, out)
        if self.core.tick_due(t):
            self.send(t, self.core.on_tick(t, from_timer=False))
        return out

    def tick(self, t):
        self.send(t, self.core.on_tick(t, from_timer=True))

    def events(self):
        out, self.core.events[:] = list(self.core.events), []
        return out


@pytest.fixture
def drv():
    d = Driver()
    d.activate()
    return d


# -- commands ----------------------------------------------------------------------------
def test_a_valid_command_is_sent_at_once_and_clamped(drv):
    assert drv.command(1.0, [0.1, 0.3, -0.1]) == (0.1, 0.2, 0.0)
    assert drv.sent[-1] == (1.0, (0.1, 0.2, 0.0))
    assert drv.core.applied == (0.1, 0.2, 0.0)
    assert any(level == WARN and 'clamped [1]=0.3, [2]=-0.1' in text
               for level, text in drv.events())


@pytest.mark.parametrize('label, accepted', [('', True), ('actuators', True), ('joints', False),
                                             ('Actuators', False)])
def test_a_command_labelled_for_another_topic_is_refused(drv, label, accepted):
    out = drv.command(1.0, [0.1] * 3, label=label)
    assert bool(out) is accepted
    if not accepted:
        (level, text), = drv.events()
        assert level == WARN and f'layout.dim[0].label = {label!r}' in text
        assert "expected 'actuators'" in text
        assert drv.core.counts['label_refused'] == 1
        assert drv.core.gate.state is GateState.WAITING


@pytest.mark.parametrize('state, effect', [
    ('waiting', 'valves stay vented (0 MPa) until a valid command'),
    ('active', 'the previous command stays applied'),
    ('watchdog', 'valves stay vented (0 MPa) (watchdog) until a valid command published after'),
    ('stopped', 'valves vented (0 MPa), latched until ~/reset'),
])
def test_a_refusal_says_what_the_valves_do_meanwhile(drv, state, effect):
    if state != 'waiting':
        drv.command(1.0, [0.1] * 3)
    if state == 'watchdog':
        drv.tick(1.0 + TIMEOUT)
    if state == 'stopped':
        drv.core.stop(1.0, 'stop requested on ~/stop')
    drv.events()
    t = 1.0 + (TIMEOUT + P if state == 'watchdog' else P)
    assert drv.command(t, [math.nan] * 3) == NOTHING
    (level, text), = drv.events()
    assert level == WARN and effect in text, text
    assert 'previous output kept' not in text and 'reset()' not in text


def test_a_stale_command_is_refused_and_counted(drv):
    assert drv.command(1.0, [0.1] * 3, age=TIMEOUT) == NOTHING
    assert drv.core.counts['stale_commands'] == 1
    assert drv.command(1.0, [0.1] * 3, age=TIMEOUT / 2)


def test_refusals_are_logged_at_most_every_warn_period_with_the_rest_counted(drv):
    for i in range(10):
        drv.command(1.0 + 0.1 * i, [math.nan] * 3)
    assert len(drv.events()) == 1
    drv.command(1.0 + WARN_PERIOD, [math.nan] * 3)
    (_, text), = drv.events()
    assert '(9 more like it since the last)' in text and '11 refused so far' in text


# -- the schedule ------------------------------------------------------------------------
def test_the_timer_waits_one_and_a_half_periods_after_a_command_then_one(drv):
    assert drv.core.timer_period == P
    drv.command(1.0, [0.1] * 3)
    assert drv.core.timer_period == SLACK * P
    drv.tick(1.0 + SLACK * P)
    assert drv.core.timer_period == P
    assert drv.sent[-1] == (1.0 + SLACK * P, (0.1,) * 3)   # the resend


def test_commands_at_the_rate_feed_the_regulators_without_resends(drv):
    """One frame set per command; the periodic work runs after a command, once per period."""
    t = 1.0
    for i in range(100):
        t = 1.0 + i * P + (0.4 * P if i % 2 else 0.0)   # half a period of jitter
        drv.command(t, [0.1] * 3)
    assert len(drv.sent) == 1 + 100   # the activation's, then one per command


def test_slower_commands_are_resent_at_the_rate():
    d = Driver(command_timeout=1.0)
    d.activate()
    d.command(1.0, [0.1] * 3)
    t = 1.0 + SLACK * P
    while t < 1.5:
        d.tick(t)
        t += P
    resends = [s for s in d.sent if s[0] > 1.0]
    gaps = np.diff([1.0] + [s[0] for s in resends])
    assert gaps[0] == pytest.approx(SLACK * P) and gaps[1:] == pytest.approx(P)


@pytest.mark.parametrize('offset', np.linspace(0.0, P, 7)[:-1])
def test_the_watchdog_vents_at_the_first_tick_after_command_timeout(offset):
    """The bound the graph test measures across processes, here exact: timeout + 1 period."""
    d = Driver()
    d.activate()
    d.command(1.0, [0.1] * 3)
    t = 1.0 + SLACK * P + offset
    while not d.sent[-1][1] == (0.0,) * 3:
        d.tick(t)
        t += P
    t_vent = d.sent[-1][0]
    assert TIMEOUT <= t_vent - 1.0 <= TIMEOUT + P + 1e-9
    assert any(level == WARN and 'watchdog' in text for level, text in d.events())
    d.tick(t)
    assert d.sent[-1][1] == (0.0,) * 3   # held


# -- the output down ---------------------------------------------------------------------
def test_while_the_output_is_down_every_period_tries_the_safe_output(drv):
    drv.command(1.0, [0.1] * 3)
    drv.ok = False
    drv.command(1.0 + P, [0.12] * 3)   # the send fails: down
    assert drv.core.down
    (level, text), = drv.events()
    assert level == ERROR and 'TX queue full' in text
    tried = []
    for i in range(2, 12):            # commands keep coming, sends keep failing
        t = 1.0 + i * P
        assert drv.core.on_command(t, [0.12] * 3) == NOTHING
        assert drv.core.tick_due(t)
        values = drv.core.on_tick(t, from_timer=False)
        tried.append(values)
        drv.send(t, values)
    assert tried == [(0.0,) * 3] * 10
    drv.ok = True
    drv.tick(1.0 + 12 * P)            # the safe output goes out: up again
    assert not drv.core.down and drv.sent[-1][1] == (0.0,) * 3
    assert any(level == INFO and 'CAN bus back' in text for level, text in drv.events())
    assert drv.command(1.0 + 13 * P, [0.12] * 3) == (0.12,) * 3


def test_an_output_that_cannot_be_opened_is_down_until_a_send_goes_out():
    d = Driver()
    d.core.output_down('cannot open CAN interface socketcan channel can0: No such device')
    level, message, pairs = d.core.diagnostics(0.0, status(health=BusHealth.ERROR),
                                               None)
    assert level == ERROR and 'No such device' in message
    d.activate(0.0)
    assert d.sent == [(0.0, (0.0,) * 3)] and not d.core.down


# -- the stop latch ----------------------------------------------------------------------
def test_the_stop_latch_survives_a_restart_until_reset(tmp_path):
    latch = LatchFile(str(tmp_path / 'ros_home' / 'valve_driver.stop_latch'))
    first = Driver(latch)
    first.activate()
    first.command(1.0, [0.1] * 3)
    assert first.core.stop(1.0, 'stop requested on ~/stop') == (0.0,) * 3
    assert first.core.keep_latch() == ''
    # kill -9: nothing more of `first` runs; a new process builds a new core
    second = Driver(LatchFile(latch.path))
    assert second.core.gate.state is GateState.STOPPED
    (level, text), = second.events()
    assert level == WARN and 'stop requested on ~/stop' in text and latch.path in text
    second.activate(5.0)
    assert second.command(5.0, [0.1] * 3) == NOTHING
    assert second.sent[-1][1] == (0.0,) * 3
    previous, problem = second.core.reset(6.0)
    assert previous == 'stopped' and problem == ''
    assert Driver(LatchFile(latch.path)).core.gate.state is GateState.WAITING
    assert second.command(6.0, [0.1] * 3) == (0.1,) * 3


def test_a_latch_file_that_cannot_be_read_still_latches(tmp_path):
    path = tmp_path / 'latch'
    path.write_text('garbage')
    assert 'contents not understood' in LatchFile(str(path)).load()
    assert Driver(LatchFile(str(path))).core.gate.state is GateState.STOPPED


def test_a_latch_that_cannot_be_written_is_reported(tmp_path):
    (tmp_path / 'file').write_text('')
    d = Driver(LatchFile(str(tmp_path / 'file' / 'latch')))   # a directory that is a file
    d.core.stop(0.0, 'stop')
    assert 'cannot write' in d.core.keep_latch()
    assert d.core.gate.state is GateState.STOPPED   # latched in this process all the same


def test_default_latch_path_is_under_ros_home():
    assert default_latch_path('/valve_driver', {'ROS_HOME': '/r'}) == \
        '/r/agonist_ros/valve_driver.stop_latch'
    assert default_latch_path('/left/valve_driver', {'HOME': '/h'}).endswith(
        '/.ros/agonist_ros/left.valve_driver.stop_latch')


def test_deactivate_vents_and_a_reactivation_starts_safe(drv):
    drv.command(1.0, [0.1] * 3)
    assert drv.core.deactivate(1.1) == (0.0,) * 3
    assert drv.core.on_command(1.2, [0.1] * 3) == NOTHING   # inactive
    assert drv.core.on_tick(1.2) == NOTHING
    assert drv.core.activate(1.3) == (0.0,) * 3


# -- reports -----------------------------------------------------------------------------
def feedback(t, values, stamps):
    stamps = np.array(stamps, dtype=float)
    return FeedbackSnapshot(pressures=np.array(values, dtype=float), stamps=stamps,
                            latest_stamp=float(np.nanmax(stamps)),
                            oldest_stamp=float(stamps.min()))


def test_pressure_states_carry_fresh_feedback_only_else_nan(drv):
    assert np.isnan(drv.core.report(1.0, status(), None)).all()
    fb = feedback(1.0, [0.1, 0.2, 0.3], [1.0, 1.0 - 0.2, math.nan])
    states = drv.core.report(1.0, status(), fb)
    assert states[:2].tolist() == [0.1, 0.2] and math.isnan(states[2])
    assert math.isnan(drv.core.report(1.01, status(), fb)[1])   # older than 0.2 s


def test_feedback_lost_while_commanding_is_warn_then_error():
    d = Driver(feedback_timeout=0.2)
    d.activate()
    d.command(1.0, [0.1] * 3)
    d.core.report(1.0, status(), feedback(1.0, [0.1] * 3, [1.0] * 3))
    t = 1.0
    levels = []
    while t < 2.5:
        t += P
        d.command(t, [0.1] * 3)
        d.core.report(t, status(), feedback(t, [0.1] * 3, [1.0] * 3))   # frozen at 1.0
        levels.append(d.core.diagnostics(t, status(), None)[0])
    warn_at = 1.0 + P * (levels.index(WARN) + 1)
    error_at = 1.0 + P * (levels.index(ERROR) + 1)
    assert warn_at - 1.0 == pytest.approx(0.2, abs=1.5 * P)
    assert error_at - 1.0 == pytest.approx(FEEDBACK_ERROR_FACTOR * 0.2, abs=1.5 * P)
    lines = d.events()
    assert any(level == WARN and 'feedback lost: a, b, c last reported' in text
               for level, text in lines)
    assert any(level == ERROR and 'feedback lost' in text for level, text in lines)
    d.core.report(t, status(), feedback(t, [0.1] * 3, [t] * 3))
    assert d.core.diagnostics(t, status(), None)[0] == 'ok'
    assert ('info', 'feedback back') in d.events()


def test_feedback_is_not_judged_while_not_commanding_or_disabled():
    idle = Driver()
    idle.activate()
    idle.core.report(10.0, status(), None)
    assert idle.core.diagnostics(10.0, status(), None)[0] == 'ok'
    blind = Driver(feedback=False)
    blind.activate()
    for i in range(100):
        blind.command(1.0 + i * P, [0.1] * 3)
        blind.core.report(1.0 + i * P, status(), None)
    level, _, pairs = blind.core.diagnostics(2.0, status(), None)
    assert level == 'ok' and dict(pairs)['feedback_state'] == 'disabled'


def test_a_board_that_reports_only_once_commanded_has_feedback_timeout_to_start(drv):
    drv.command(1.0, [0.1] * 3)
    drv.core.report(1.0 + 0.19, status(), None)
    assert drv.core.diagnostics(1.19, status(), None)[0] == 'ok'
    drv.command(1.21, [0.1] * 3)
    drv.core.report(1.21, status(), None)
    assert drv.core.diagnostics(1.21, status(), None)[0] == WARN


def test_feedback_above_p_max_plus_tolerance_is_warned(drv):
    s = status(feedback_over_limit=3, last_over_limit=(1, 0.25))
    drv.core.report(1.0, s, None)
    (level, text), = drv.events()
    assert level == WARN and 'p_max + feedback_tolerance = 0.21 MPa' in text
    assert 'b reported 0.2500 MPa' in text
    assert drv.core.diagnostics(1.0, s, None)[0] == WARN
    assert drv.core.diagnostics(1.0 + REPORT_HOLD + P, s, None)[0] == 'ok'


def test_a_foreign_sender_is_an_error(drv):
    s = status(foreign_sender_frames=4, last_foreign_sender_id=0x200,
               last_foreign_sender_time=1.0)
    drv.core.report(1.0, s, None)
    (level, text), = drv.events()
    assert level == ERROR and text.startswith('foreign sender on 0x200: 4 frame(s)')
    level, message, pairs = drv.core.diagnostics(1.5, s, None)
    assert level == ERROR and 'foreign sender on 0x200' in message
    assert dict(pairs)['foreign_sender_frames'] == 4


def test_receive_errors_are_reported_and_leave_the_sends_alone(drv):
    s = status(receive_errors=200, last_receive_error='CanOperationError: could not unpack')
    drv.core.report(1.0, s, None)
    (level, text), = drv.events()
    assert level == WARN and 'sends are not affected' in text
    assert drv.command(1.0, [0.1] * 3) == (0.1,) * 3
    assert drv.core.diagnostics(1.0, s, None)[0] == WARN


def test_diagnostics_say_inactive_and_down():
    d = Driver()
    level, message, pairs = d.core.diagnostics(0.0, status(), None)
    assert level == 'ok' and message.startswith('inactive')
    assert dict(pairs)['active'] is False
    d.activate()
    d.ok = False
    d.command(1.0, [0.1] * 3)
    level, message, _ = d.core.diagnostics(1.0, status(health=BusHealth.ERROR,
                                                       last_error='TX queue full',
                                                       next_retry=1.5), None)
    assert level == ERROR and 'CAN bus error: TX queue full; next retry in 0.50 s' in message
    level, message, pairs = d.core.diagnostics(1.0, status(health=BusHealth.ERROR,
                                                           last_error='TX queue full',
                                                           next_retry=1.5, reconnecting=True),
                                               None)
    assert level == ERROR and message.startswith('CAN bus error: TX queue full; reconnecting')
    assert dict(pairs)['reconnecting'] is True


# -- configuration -----------------------------------------------------------------------
@pytest.mark.parametrize('kwargs, words', [
    ({'actuators': None}, ["'actuators' is not set"]),
    ({'actuators': []}, ["'actuators' = [] is empty"]),
    ({'actuators': ['a', 'b', 'a']}, ["'actuators' = ['a', 'b', 'a'] names ['a'] more than"]),
    ({'full_scale_mpa': 0.1}, ["'p_max' = 0.2 exceeds 'layout.full_scale_mpa' = 0.1"]),
    ({'safe_pressure': 0.3}, ["'safe_pressure' = 0.3 is outside [0.0, 0.2]"]),
    ({'feedback_timeout': 0.0}, ["'feedback_timeout' = 0.0 is outside (0.0, inf]"]),
])
def test_a_configuration_error_names_the_parameter_value_and_rule(kwargs, words):
    with pytest.raises(ValueError) as err:
        config(**kwargs)
    for word in words:
        assert word in str(err.value)


def test_config_is_immutable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        config().p_max = 0.1


# -- live settings (reconfigure) --------------------------------------------------------------
def test_a_longer_command_timeout_set_live_acts_on_the_running_watchdog():
    d = Driver()
    d.activate(0.0)
    d.command(0.0, [0.1, 0.1, 0.1])
    lines = d.core.reconfigure(0.05, {'command_timeout': 0.3})
    assert lines == ['command_timeout: 0.1 -> 0.3 s']
    assert (INFO, 'live: command_timeout: 0.1 -> 0.3 s') in d.events()
    d.tick(0.2)                                  # 0.2 s without a command: < 0.3 s
    assert d.core.gate.state is GateState.ACTIVE and d.sent[-1][1] == (0.1, 0.1, 0.1)
    d.tick(0.31)
    assert d.core.gate.state is GateState.WATCHDOG and d.sent[-1][1] == (0.0, 0.0, 0.0)


def test_a_safe_pressure_set_live_is_what_a_latched_stop_holds():
    d = Driver()
    d.activate(0.0)
    d.command(0.0, [0.1, 0.1, 0.1])
    d.send(0.01, d.core.stop(0.01, 'test'))
    d.core.reconfigure(0.02, {'safe_pressure': 0.02})
    d.tick(0.03)
    assert d.sent[-1][1] == (0.02, 0.02, 0.02) and d.core.safe_values == (0.02, 0.02, 0.02)
    assert d.core.deactivate(0.04) == (0.02, 0.02, 0.02)


def test_rate_hz_set_live_replans_the_schedule():
    d = Driver()
    d.activate(0.0)
    d.tick(0.0)
    d.core.reconfigure(0.002, {'rate_hz': 200.0})
    assert d.core.period == pytest.approx(0.005) and d.core.timer_period == pytest.approx(0.005)
    assert d.core.tick_due(0.005) and not d.core.tick_due(0.003)
    d.command(0.006, [0.1, 0.1, 0.1])
    assert d.core.timer_period == pytest.approx(SLACK * 0.005)


@pytest.mark.parametrize('changes, reason', [
    ({'safe_pressure': 0.3}, "parameter 'safe_pressure' = 0.3 is outside [0.0, 0.2]"),
    ({'command_timeout': 0.0}, "parameter 'command_timeout' = 0.0 is outside (0.0, inf]"),
    ({'rate_hz': math.nan}, "parameter 'rate_hz' = nan must be a finite number"),
    ({'p_max': 0.1}, "['p_max'] cannot change while the driver runs"),
    ({'feedback_timeout': 'long'}, "parameter 'feedback_timeout' = 'long' must be a number"),
])
def test_a_live_change_the_rules_refuse_names_the_value_and_changes_nothing(changes, reason):
    d = Driver()
    before = d.core.config
    with pytest.raises(ValueError) as err:
        d.core.reconfigure(0.0, changes)
    assert reason in str(err.value), str(err.value)
    assert d.core.config == before and d.core.gate.command_timeout == TIMEOUT
