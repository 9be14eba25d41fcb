"""BridgePolicy: sensor_bridge's stream rules stepped through scenarios on a fake clock."""

import math

from agonist_ros.core.bridge_policy import BridgePolicy, MAX_POLL, Refusal, STALE_CHECK_MARGIN
from agonist_ros.core.node_policy import ERROR, OK, WARN
from agonist_ros.devices.channel_map import ChannelMap
from agonist_ros.devices.glove_wire import GloveSample
from agonist_ros.devices.jump_guard import JumpGuard
from agonist_ros.devices.sensor_backend import BackendStats
import pytest

T0 = 1000.0     # activation time on the fake node clock
STALE = 0.1
GRACE = 2.0


def _policy(max_step=0.5, stale=STALE, grace=GRACE):
    cmap = ChannelMap.from_dict({'dip': {'channel': 0}, 'mp': {'channel': 1, 'sign': -1}})
    policy = BridgePolicy(cmap.joints, cmap.apply_list,
                          JumpGuard(max_step) if max_step else None,
                          stale_timeout=stale, startup_grace=grace)
    policy.activate(T0)
    return policy


def _sample(values, device_time=0.0):
    return GloveSample(sequence=0, device_time=device_time, unit='rad', values=tuple(values))


def _report(policy, now, **stats):
    level, message, pairs = policy.diagnostics(now, BackendStats(**stats))
    return level, message, dict(pairs)


def test_a_sample_becomes_the_mapped_angles():
    p = _policy()
    assert p.on_sample(T0 + 0.01, _sample([0.25, 0.5])) == [0.25, -0.5]
    assert p.published == 1


def test_start_up_is_quiet_then_warns_then_errors_after_the_grace_period():
    p = _policy()
    tick = p.on_tick(T0 + 0.05)
    assert (tick.state, tick.log_level, tick.report) == ('waiting', '', False)
    assert _report(p, T0 + 0.05)[:2] == (OK, 'waiting for the first sample')
    # past stale_timeout: WARN in the report, still nothing logged
    for t in (0.2, 1.0, 1.99):
        tick = p.on_tick(T0 + t)
        assert (tick.state, tick.log_level) == ('waiting', ''), t
    level, message, _ = _report(p, T0 + 1.0)
    assert level == WARN and 'no sample yet' in message and 'startup_grace 2 s' in message
    # the grace period is over: ERROR, and one log line
    tick = p.on_tick(T0 + 2.0)
    assert (tick.state, tick.log_level, tick.report) == ('silent', 'error', True)
    assert 'since activation' in tick.log and 'startup_grace 2 s' in tick.log
    assert p.on_tick(T0 + 2.05).log_level == ''          # said once
    assert _report(p, T0 + 2.1)[0] == ERROR


def test_the_first_sample_is_logged_once_at_info():
    p = _policy()
    p.on_tick(T0 + 0.3)
    p.on_sample(T0 + 0.35, _sample([0.0, 0.0]))
    tick = p.on_tick(T0 + 0.36)
    assert (tick.state, tick.log_level, tick.report) == ('flowing', 'info', True)
    assert tick.log == 'first sample 0.350 s after activation'
    assert p.on_tick(T0 + 0.37).log_level == ''


def test_a_flowing_stream_that_stops_is_an_error_at_the_moment_it_turns_stale():
    p = _policy()
    for k in range(10):                                  # 500 Hz
        p.on_sample(T0 + 0.002 * k, _sample([0.0, 0.0]))
    last = T0 + 0.018
    tick = p.on_tick(T0 + 0.02)
    assert tick.state == 'flowing'
    # the next check is when the newest sample turns stale, not a poll
    assert tick.next_wake == pytest.approx(last + STALE + STALE_CHECK_MARGIN)
    tick = p.on_tick(tick.next_wake)
    assert (tick.state, tick.log_level, tick.report) == ('stale', 'error', True)
    assert tick.log == 'no sample for 0.101 s (stale_timeout 0.1 s)'
    level, message, values = _report(p, tick.next_wake)
    assert level == ERROR and message.startswith('stale: no sample for')
    # while stale: a poll for samples coming back, every half stale_timeout (<= 50 ms)
    assert tick.next_wake - (last + STALE + STALE_CHECK_MARGIN) == pytest.approx(
        min(STALE / 2, MAX_POLL))
    p.on_sample(T0 + 0.5, _sample([0.0, 0.0]))
    tick = p.on_tick(T0 + 0.51)
    assert (tick.state, tick.log_level, tick.log) == ('flowing', 'info', 'samples flowing again')


def test_samples_before_the_deadline_move_the_check_later():
    p = _policy()
    p.on_sample(T0, _sample([0.0, 0.0]))
    tick = p.on_tick(T0 + 0.001)
    p.on_sample(T0 + 0.08, _sample([0.0, 0.0]))
    tick = p.on_tick(tick.next_wake)                    # T0 + 0.101: not stale (0.021 old)
    assert tick.state == 'flowing'
    assert tick.next_wake == pytest.approx(T0 + 0.08 + STALE + STALE_CHECK_MARGIN)


def test_a_poll_is_never_slower_than_50_ms_while_not_flowing():
    p = _policy(stale=10.0, grace=60.0)
    tick = p.on_tick(T0 + 1.0)
    assert tick.next_wake == pytest.approx(T0 + 1.0 + MAX_POLL)


def test_jump_guard_refusals_are_counted_and_logged_at_most_every_two_seconds():
    p = _policy(max_step=0.2)
    assert p.on_sample(T0, _sample([0.0, 0.0])) == [0.0, 0.0]
    first = p.on_sample(T0 + 0.01, _sample([1.0, 0.0]))
    second = p.on_sample(T0 + 0.02, _sample([-1.0, 0.0]))
    assert isinstance(first, Refusal) and first.kind == 'jump' and first.log
    assert 'joint 0: step 1.000 rad > max_step_rad 0.2' in first.reason
    assert isinstance(second, Refusal) and not second.log
    assert p.on_sample(T0 + 2.03, _sample([5.0, 0.0])).log
    values = _report(p, T0 + 2.1)[2]
    assert (values['jump_rejected'], values['published']) == (3, 1)


def test_a_sample_the_map_cannot_read_is_a_mapping_error():
    p = _policy()
    out = p.on_sample(T0, _sample([0.1]))
    assert isinstance(out, Refusal) and out.kind == 'mapping'
    assert 'the channel map needs 2' in out.reason
    assert _report(p, T0)[2]['mapping_errors'] == 1


def test_a_refused_sample_does_not_count_as_fresh():
    p = _policy(max_step=0.2)
    p.on_sample(T0, _sample([0.0, 0.0]))
    p.on_tick(T0 + 0.001)
    for k in range(1, 3):               # inconsistent spikes: never re-acquired
        p.on_sample(T0 + 0.05 * k, _sample([(-1) ** k * 1.0, 0.0]))
    assert p.on_tick(T0 + 0.102).state == 'stale'


def test_packets_from_another_sender_warn_in_the_report_that_saw_them():
    p = _policy()
    p.on_sample(T0, _sample([0.0, 0.0]))
    p.on_tick(T0 + 0.001)
    stats = {'source': '10.0.0.2:5000', 'foreign_source': '10.0.0.9:6000'}
    assert _report(p, T0 + 0.05, foreign_packets=0, **stats)[0] == OK
    p.on_sample(T0 + 0.95, _sample([0.0, 0.0]))
    level, message, values = _report(p, T0 + 1.0, foreign_packets=7, **stats)
    assert level == WARN
    assert message == ('7 packets from another sender (10.0.0.9:6000) refused: the stream is '
                       'bound to 10.0.0.2:5000')
    assert values['foreign_packets'] == 7 and values['source'] == '10.0.0.2:5000'
    p.on_sample(T0 + 1.95, _sample([0.0, 0.0]))
    assert _report(p, T0 + 2.0, foreign_packets=7, **stats)[0] == OK   # none since


def test_report_rate_age_and_clock_offset():
    p = _policy()
    _report(p, T0)
    for k in range(100):                # 100 samples in 1 s, device clock 3 s behind
        p.on_sample(T0 + 0.01 * k, _sample([0.0, 0.0], device_time=T0 + 0.01 * k - 3.0))
    p.on_tick(T0 + 0.995)
    level, message, values = _report(p, T0 + 1.0)
    assert (level, message) == (OK, 'streaming')
    assert values['rate_hz'] == pytest.approx(100.0)
    assert values['age_s'] == pytest.approx(0.01)
    assert values['clock_offset_min_s'] == pytest.approx(3.0)
    assert values['clock_offset_spread_ms'] == pytest.approx(0.0, abs=1e-6)


def test_deactivated_is_inactive_and_activation_starts_afresh():
    p = _policy()
    p.on_sample(T0, _sample([0.0, 0.0]))
    p.on_tick(T0 + 0.001)
    p.deactivate()
    assert _report(p, T0 + 5.0)[:2] == (OK, 'inactive')
    p.activate(T0 + 10.0)
    tick = p.on_tick(T0 + 10.05)
    assert (tick.state, tick.log_level) == ('waiting', '')


@pytest.mark.parametrize('kwargs, words', [
    ({'stale_timeout': 0.0, 'startup_grace': 1.0}, ['stale_timeout', '> 0']),
    ({'stale_timeout': math.nan, 'startup_grace': 1.0}, ['stale_timeout', 'nan']),
    ({'stale_timeout': 0.1, 'startup_grace': -1.0}, ['startup_grace', '-1.0']),
])
def test_timeouts_are_validated(kwargs, words):
    with pytest.raises(ValueError) as err:
        BridgePolicy(['j'], lambda s: [0.0], **kwargs)
    assert all(w in str(err.value) for w in words)


def test_a_backend_problem_is_a_warning_while_the_stream_flows():
    p = _policy()
    p.on_sample(T0, _sample([0.0, 0.0]))
    p.on_tick(T0 + 0.001)
    level, message, values = _report(p, T0 + 0.01)
    assert level == OK
    level, message, pairs = p.diagnostics(
        T0 + 0.02, BackendStats(malformed=2, malformed_by_kind={'frozen': 2}),
        problem='sensor 1: NOT_ATTACHED', refusal_label='refused')
    values = dict(pairs)
    assert (level, message) == (WARN, 'sensor 1: NOT_ATTACHED')
    assert values['refused'] == 2 and values['refused.frozen'] == 2 and 'malformed' not in values
    # stale wins over the problem, from the tick that finds the stream stale
    assert p.diagnostics(T0 + 0.5, BackendStats(), problem='x')[0] == WARN
    p.on_tick(T0 + 0.5)
    assert p.diagnostics(T0 + 0.5, BackendStats(), problem='x')[0] == ERROR


def test_the_report_says_stale_only_once_the_tick_has_found_and_logged_it():
    p = _policy()
    p.on_sample(T0, _sample([0.0, 0.0]))
    p.on_tick(T0 + 0.001)
    level, message, values = _report(p, T0 + 0.5)        # the tick is late: not yet
    assert (level, values['state']) == (OK, 'flowing') and values['age_s'] == pytest.approx(0.5)
    tick = p.on_tick(T0 + 0.5)
    assert tick.log_level == 'error' and _report(p, T0 + 0.5)[0] == ERROR
