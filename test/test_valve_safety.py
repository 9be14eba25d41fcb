"""SafetyGate: refusal, clamping, watchdog, stop/reset latch; output bounds as a property."""

import array
import math

from agonist_ros.devices.valve_safety import GateState, SafetyGate
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

P_MAX = 0.2
TIMEOUT = 0.5


@pytest.fixture
def gate():
    return SafetyGate(4, P_MAX, safe_pressure=0.0, command_timeout=TIMEOUT)


@pytest.mark.parametrize('kwargs, words', [
    ({'n_channels': 0}, ['n_channels', '0']),
    ({'p_max': 0.0}, ['p_max', '0.0', '(0, 0.2]']),
    ({'p_max': 0.25}, ['p_max', '0.25', '(0, 0.2]']),
    ({'p_max': math.nan}, ['p_max', 'nan']),
    ({'safe_pressure': -0.01}, ['safe_pressure', '-0.01', '[0, 0.2]']),
    ({'safe_pressure': 0.21}, ['safe_pressure', '0.21']),
    ({'command_timeout': 0.0}, ['command_timeout', '0.0', '> 0']),
    ({'command_timeout': math.inf}, ['command_timeout', 'inf']),
    ({'p_max': 0.3, 'full_scale': 0.25}, ['p_max', '0.3', '(0, 0.25]']),
])
def test_validation_names_value_and_rule(kwargs, words):
    args = {'n_channels': 4, 'p_max': P_MAX, 'safe_pressure': 0.0, 'command_timeout': 0.5}
    args.update(kwargs)
    with pytest.raises(ValueError) as err:
        SafetyGate(**args)
    for word in words:
        assert word in str(err.value)


def test_p_max_may_equal_full_scale_and_safe_may_equal_p_max():
    gate = SafetyGate(2, 0.5, safe_pressure=0.5, command_timeout=1.0, full_scale=0.5)
    out, state = gate.output(0.0)
    assert state is GateState.WAITING and out.tolist() == [0.5, 0.5]


def test_waiting_outputs_safe_pressure():
    gate = SafetyGate(3, P_MAX, safe_pressure=0.01, command_timeout=TIMEOUT)
    out, state = gate.output(100.0)
    assert state is GateState.WAITING
    assert out.tolist() == [0.01] * 3


def test_valid_command_passes(gate):
    verdict = gate.submit(1.0, [0.0, 0.05, 0.1, 0.2])
    assert verdict.accepted and verdict.reason == 'ok' and verdict.clamped == ()
    out, state = gate.output(1.1)
    assert state is GateState.ACTIVE
    assert out.tolist() == [0.0, 0.05, 0.1, 0.2]


@pytest.mark.parametrize('bad, words', [
    ([0.1, math.nan, 0.1, 0.1], ['value[1]', 'nan', 'not finite']),
    ([0.1, 0.1, math.inf, 0.1], ['value[2]', 'inf']),
    ([-math.inf, 0.1, 0.1, 0.1], ['value[0]', '-inf']),
    ([math.nan, math.nan, 0.1, 0.1], ['value[0]', '1 more']),
    ([0.1, 0.1, 0.1], ['expected 4', 'got 3']),
    ([0.1] * 5, ['expected 4', 'got 5']),
    ([], ['expected 4', 'got 0']),
    ([[0.1, 0.1], [0.1, 0.1]], ['expected 4', 'shape (2, 2)']),
    (['a', 'b', 'c', 'd'], ['not a list of numbers']),
    (['0.1'] * 4, ['not a list of numbers']),                # numbers as text are not numbers
    ([10 ** 400, 0.1, 0.1, 0.1], ['not a list of numbers']),  # no float holds it
])
def test_malformed_command_refused_whole_previous_output_stays(gate, bad, words):
    assert gate.submit(0.0, [0.1, 0.1, 0.1, 0.1]).accepted
    verdict = gate.submit(0.1, bad)
    assert not verdict.accepted
    for word in words:
        assert word in verdict.reason
    out, state = gate.output(0.2)
    assert state is GateState.ACTIVE
    assert out.tolist() == [0.1] * 4
    assert gate.counters.refused == 1 and gate.counters.accepted == 1


def test_refused_command_does_not_feed_the_watchdog(gate):
    gate.submit(0.0, [0.1] * 4)
    gate.submit(0.4, [math.nan] * 4)
    _, state = gate.output(TIMEOUT)
    assert state is GateState.WATCHDOG


def test_refused_before_any_command_keeps_waiting(gate):
    assert not gate.submit(0.0, [math.nan] * 4).accepted
    out, state = gate.output(0.0)
    assert state is GateState.WAITING and out.tolist() == [0.0] * 4


def test_clamping_reports_channels(gate):
    verdict = gate.submit(0.0, [-0.1, 0.1, 0.3, 1e9])
    assert verdict.accepted
    assert verdict.clamped == (0, 2, 3)
    assert '[0]=-0.1' in verdict.reason and '[0, 0.2]' in verdict.reason
    out, _ = gate.output(0.0)
    assert out.tolist() == [0.0, 0.1, P_MAX, P_MAX]
    counters = gate.counters
    assert counters.clamped_commands == 1 and counters.clamped_channels == 3


def test_watchdog_trips_exactly_at_the_timeout_and_clears_on_valid_command():
    gate = SafetyGate(2, P_MAX, safe_pressure=0.02, command_timeout=0.25)
    gate.submit(10.0, [0.1, 0.15])
    out, state = gate.output(10.0 + 0.25 - 1e-9)
    assert state is GateState.ACTIVE and out.tolist() == [0.1, 0.15]
    out, state = gate.output(10.25)
    assert state is GateState.WATCHDOG and out.tolist() == [0.02, 0.02]
    assert 'watchdog' in gate.reason and '0.25' in gate.reason
    assert gate.counters.watchdog_trips == 1
    # latched: still safe, counted once
    out, state = gate.output(11.0)
    assert state is GateState.WATCHDOG and out.tolist() == [0.02, 0.02]
    assert gate.counters.watchdog_trips == 1
    # a refused command does not clear it
    assert not gate.submit(11.1, [math.nan, 0.1]).accepted
    assert gate.output(11.1)[1] is GateState.WATCHDOG
    # a valid one does
    assert gate.submit(11.2, [0.05, 0.06]).accepted
    out, state = gate.output(11.2)
    assert state is GateState.ACTIVE and out.tolist() == [0.05, 0.06]
    # and the watchdog is re-armed from the new command
    assert gate.output(11.2 + 0.25)[1] is GateState.WATCHDOG
    assert gate.counters.watchdog_trips == 2


def test_steady_commands_keep_the_watchdog_quiet(gate):
    for k in range(100):
        t = k * 0.1
        assert gate.submit(t, [0.1] * 4).accepted
        assert gate.output(t + 0.05)[1] is GateState.ACTIVE
    assert gate.counters.watchdog_trips == 0


def test_watchdog_trip_counted_when_a_late_command_arrives(gate):
    gate.submit(0.0, [0.1] * 4)
    assert gate.submit(5.0, [0.1] * 4).accepted  # the gap is recorded as a trip
    assert gate.counters.watchdog_trips == 1
    assert gate.output(5.0)[1] is GateState.ACTIVE


def test_a_late_delivered_command_cannot_end_a_watchdog_vent(gate):
    """A command published >= command_timeout ago is refused as stale; the vent holds."""
    gate.submit(0.0, [0.1] * 4)
    assert gate.output(TIMEOUT)[1] is GateState.WATCHDOG
    # published before the watchdog tripped, delivered 0.3 s after the trip
    verdict = gate.submit(TIMEOUT + 0.3, [0.15] * 4, age=0.6)
    assert not verdict.accepted
    assert 'stale' in verdict.reason and 'published 0.600 s ago' in verdict.reason
    assert f'command_timeout {TIMEOUT} s' in verdict.reason
    out, state = gate.output(TIMEOUT + 0.3)
    assert state is GateState.WATCHDOG and out.tolist() == [0.0] * 4
    assert gate.counters.refused == 1 and gate.counters.accepted == 1
    # exactly command_timeout old is already stale; a fresh one resumes
    assert not gate.submit(TIMEOUT + 0.4, [0.15] * 4, age=TIMEOUT).accepted
    assert gate.submit(TIMEOUT + 0.5, [0.15] * 4, age=0.01).accepted
    assert gate.output(TIMEOUT + 0.5)[1] is GateState.ACTIVE


def test_after_a_watchdog_vent_only_a_newer_command_ends_it(gate):
    """A command published before the vent was due, delivered after it, is refused."""
    gate.submit(0.0, [0.1] * 4, age=0.0)
    assert gate.output(TIMEOUT + 0.02)[1] is GateState.WATCHDOG   # vent due at TIMEOUT
    # published 0.01 s before the vent was due (age under the timeout), arriving 0.03 s late
    verdict = gate.submit(TIMEOUT + 0.02, [0.15] * 4, age=0.03)
    assert not verdict.accepted
    assert verdict.reason.startswith('stale command') and '0.010 s before' in verdict.reason
    out, state = gate.output(TIMEOUT + 0.02)
    assert state is GateState.WATCHDOG and out.tolist() == [0.0] * 4
    # published after the vent was due: the controller is alive, commands resume
    assert gate.submit(TIMEOUT + 0.03, [0.15] * 4, age=0.02).accepted
    assert gate.output(TIMEOUT + 0.03)[0].tolist() == [0.15] * 4
    # an unknown age (no source timestamp) counts as published on arrival
    assert gate.output(2 * TIMEOUT + 0.01)[1] is GateState.WATCHDOG
    assert gate.submit(2 * TIMEOUT + 0.02, [0.12] * 4).accepted


def test_a_clock_jumping_back_after_a_vent_does_not_refuse_every_command(gate):
    gate.submit(1000.0, [0.1] * 4, age=0.0)
    assert gate.output(1000.0 + TIMEOUT)[1] is GateState.WATCHDOG
    assert gate.submit(5.0, [0.12] * 4, age=0.001).accepted     # sim time restarted
    assert gate.output(5.0)[0].tolist() == [0.12] * 4


def test_the_watchdog_counts_from_the_publication_of_a_command(gate):
    gate.submit(0.0, [0.1] * 4, age=0.2)     # published at -0.2
    assert gate.output(TIMEOUT - 0.21)[1] is GateState.ACTIVE
    out, state = gate.output(TIMEOUT - 0.2)
    assert state is GateState.WATCHDOG and out.tolist() == [0.0] * 4
    assert 'no valid command for 0.500 s' in gate.reason


def test_an_older_command_does_not_move_the_watchdog_back(gate):
    gate.submit(1.0, [0.1] * 4)
    assert gate.submit(1.1, [0.12] * 4, age=0.3).accepted   # published at 0.8, before 1.0
    assert gate.output(1.0 + TIMEOUT - 0.01)[1] is GateState.ACTIVE
    assert gate.output(1.0 + TIMEOUT)[1] is GateState.WATCHDOG


@pytest.mark.parametrize('age', [-0.3, -1e9])
def test_a_publisher_clock_ahead_counts_as_age_zero(gate, age):
    assert gate.submit(2.0, [0.1] * 4, age=age).accepted
    assert gate.output(2.0 + TIMEOUT - 0.01)[1] is GateState.ACTIVE
    assert gate.output(2.0 + TIMEOUT)[1] is GateState.WATCHDOG


@pytest.mark.parametrize('age', [math.nan, math.inf, -math.inf])
def test_a_non_finite_age_is_refused(gate, age):
    gate.submit(0.0, [0.1] * 4)
    verdict = gate.submit(0.1, [0.2] * 4, age=age)
    assert not verdict.accepted and 'age' in verdict.reason and 'not finite' in verdict.reason
    assert gate.output(0.1)[0].tolist() == [0.1] * 4


def test_clock_jumping_back_restarts_the_timeout_window(gate):
    gate.submit(1000.0, [0.1] * 4)
    assert gate.output(5.0)[1] is GateState.ACTIVE       # sim time restarted
    assert gate.output(5.0 + TIMEOUT)[1] is GateState.WATCHDOG


def test_stop_latches_until_reset(gate):
    gate.submit(0.0, [0.1] * 4)
    gate.stop('operator pressed stop')
    out, state = gate.output(0.1)
    assert state is GateState.STOPPED and out.tolist() == [0.0] * 4
    verdict = gate.submit(0.2, [0.1] * 4)
    assert not verdict.accepted and 'operator pressed stop' in verdict.reason
    assert 'reset' in verdict.reason
    # latched: time passing does not release it, nor does the watchdog override it
    assert gate.output(100.0)[1] is GateState.STOPPED
    gate.reset()
    out, state = gate.output(100.1)
    assert state is GateState.WAITING and out.tolist() == [0.0] * 4  # old command gone
    assert gate.submit(100.2, [0.15] * 4).accepted
    out, state = gate.output(100.3)
    assert state is GateState.ACTIVE and out.tolist() == [0.15] * 4
    assert gate.counters.stops == 1


def test_stop_from_waiting_and_double_stop(gate):
    gate.stop('bus error')
    gate.stop('again')
    assert gate.counters.stops == 1
    assert gate.output(0.0)[1] is GateState.STOPPED
    assert 'again' in gate.reason


def test_output_is_a_fresh_array(gate):
    gate.submit(0.0, [0.1] * 4)
    out, _ = gate.output(0.0)
    out[:] = 99.0
    assert gate.output(0.0)[0].tolist() == [0.1] * 4


def test_non_finite_time_is_a_caller_bug(gate):
    with pytest.raises(ValueError, match='now'):
        gate.output(math.nan)
    with pytest.raises(ValueError, match='now'):
        gate.submit(math.inf, [0.0] * 4)


_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, P_MAX, P_MAX + 1e-12, -1e-300, 1e308, -1e308]))
_ops = st.one_of(
    st.tuples(st.just('submit'), st.floats(0.0, 0.6),
              st.lists(_values, min_size=3, max_size=5)),
    st.tuples(st.just('output'), st.floats(0.0, 0.6), st.none()),
    st.tuples(st.just('stop'), st.just(0.0), st.none()),
    st.tuples(st.just('reset'), st.just(0.0), st.none()),
    st.tuples(st.just('jump_back'), st.floats(0.0, 50.0), st.none()),
)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.001, P_MAX), st.floats(0.0, 1.0), st.floats(0.01, 1.0),
       st.lists(_ops, max_size=40))
def test_output_always_finite_and_within_bounds(p_max, safe_frac, timeout, ops):
    gate = SafetyGate(4, p_max, safe_pressure=safe_frac * p_max, command_timeout=timeout)
    now = 0.0
    for op, dt, values in ops:
        if op == 'jump_back':
            now = max(0.0, now - dt)
        else:
            now += dt
        if op == 'submit':
            gate.submit(now, values)
        elif op == 'stop':
            gate.stop('property test')
        elif op == 'reset':
            gate.reset()
        out, state = gate.output(now)
        assert out.shape == (4,)
        assert np.isfinite(out).all()
        assert (out >= 0.0).all() and (out <= p_max).all()
        if state is not GateState.ACTIVE:
            assert (out == gate.safe_pressure).all()


_timed_ops = st.lists(st.tuples(
    st.sampled_from(['submit', 'output']), st.floats(0.0, 0.3),
    st.one_of(st.none(), st.floats(-0.2, 0.6))), max_size=60)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.01, 0.5), _timed_ops)
def test_valves_never_held_on_a_command_older_than_the_timeout(timeout, ops):
    """
    Apply pressure only on a command published less than command_timeout ago.

    Whatever the arrival times and ages; and after a vent, no command published before the
    vent was due is accepted.
    """
    gate = SafetyGate(4, P_MAX, command_timeout=timeout)
    now, newest, vent_due = 0.0, -math.inf, -math.inf
    for op, dt, age in ops:
        now += dt
        if op == 'submit':
            was_vented = gate.output(now)[1] is GateState.WATCHDOG
            if was_vented:
                vent_due = newest + timeout
            if gate.submit(now, [0.1] * 4, age).accepted:
                published = now - max(age or 0.0, 0.0)
                assert age is None or age < timeout
                assert not (was_vented and age is not None and published < vent_due)
                newest = max(newest, published)
        if gate.output(now)[1] is GateState.ACTIVE:
            assert now - newest < timeout


def _reference_submit(values, n, p_max):
    """Validate and clamp one command the numpy way: (accepted, reason, clamped, output)."""
    try:
        v = np.asarray(values)
        if v.dtype.kind not in 'iuf':
            raise TypeError(f'elements of type {v.dtype}')
        v = v.astype(float)
    except (TypeError, ValueError, OverflowError) as exc:
        return False, f'command is not a list of numbers: {exc}', (), None
    if v.ndim != 1 or v.shape[0] != n:
        got = v.shape[0] if v.ndim == 1 else f'shape {v.shape}'
        return False, f'expected {n} values, got {got}', (), None
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        more = f' (and {bad.size - 1} more)' if bad.size > 1 else ''
        return False, f'value[{bad[0]}] = {v[bad[0]]} is not finite{more}', (), None
    out = np.minimum(np.maximum(v, 0.0), p_max)
    clamped = tuple(int(i) for i in np.flatnonzero(out != v))
    if not clamped:
        return True, 'ok', (), out
    detail = ', '.join(f'[{i}]={v[i]:g}' for i in clamped)
    return True, f'clamped {detail} into [0, {p_max}] MPa', clamped, out


_number = st.one_of(
    st.floats(-0.1, 0.3), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, P_MAX, math.nan, math.inf, -math.inf, 1e308, -1e308]),
    st.integers(-2, 2), st.booleans())


def _forms(values):
    forms = [list(values), tuple(values), np.array(values, dtype=object)]
    if all(isinstance(x, float) for x in values):
        forms += [array.array('d', values), np.array(values)]
    return forms


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 6), st.floats(0.001, P_MAX),
       st.lists(st.tuples(st.integers(-1, 1), st.lists(_number, min_size=7, max_size=7),
                          st.integers(0, 4)), min_size=1, max_size=10))
def test_submit_matches_the_numpy_reference_for_every_input_form(n, p_max, commands):
    gate = SafetyGate(n, p_max, safe_pressure=0.0, command_timeout=1e9)
    accepted = refused = clamped_channels = 0
    previous = np.zeros(n)
    for t, (extra, numbers, form) in enumerate(commands):
        values = _forms(numbers[:max(0, n + extra)])
        values = values[form % len(values)]
        ok, reason, clamped, expected = _reference_submit(values, n, p_max)
        verdict = gate.submit(float(t), values)
        assert (verdict.accepted, verdict.reason, verdict.clamped) == (ok, reason, clamped)
        out, state = gate.output(float(t))
        if ok:
            accepted += 1
            clamped_channels += len(clamped)
            previous = np.minimum(np.maximum(expected, 0.0), p_max)
            assert state is GateState.ACTIVE
        else:
            refused += 1
        assert out.dtype == np.float64 and out.tobytes() == previous.tobytes()
    counters = gate.counters
    assert (counters.accepted, counters.refused, counters.clamped_channels) == (
        accepted, refused, clamped_channels)


def test_rclpy_array_command_is_accepted(gate):
    verdict = gate.submit(0.0, array.array('d', [0.0, 0.05, 0.25, -0.01]))
    assert verdict.accepted and verdict.clamped == (2, 3)
    assert verdict.reason == 'clamped [2]=0.25, [3]=-0.01 into [0, 0.2] MPa'
    out, _ = gate.output(0.0)
    assert type(out) is np.ndarray and out.tolist() == [0.0, 0.05, P_MAX, 0.0]


def test_finite_values_whose_sum_overflows_are_clamped_not_refused(gate):
    verdict = gate.submit(0.0, [1e308, 1e308, 1e308, 0.1])
    assert verdict.accepted and verdict.clamped == (0, 1, 2)
    assert gate.output(0.0)[0].tolist() == [P_MAX, P_MAX, P_MAX, 0.1]
    verdict = gate.submit(0.0, array.array('d', [1e308, -1e308, math.nan, math.inf]))
    assert not verdict.accepted and verdict.reason == 'value[2] = nan is not finite (and 1 more)'


def test_negative_zero_is_not_clamped_and_comes_out_as_zero():
    gate = SafetyGate(2, P_MAX, safe_pressure=-0.0, command_timeout=TIMEOUT)
    out, _ = gate.output(0.0)
    assert not np.signbit(out).any()
    verdict = gate.submit(0.0, [-0.0, 0.1])
    assert verdict.accepted and verdict.reason == 'ok' and verdict.clamped == ()
    out, _ = gate.output(0.0)
    assert out.tolist() == [0.0, 0.1] and not np.signbit(out).any()


def test_odd_number_types_keep_the_numpy_conversion(gate):
    assert gate.submit(0.0, [True, False, np.float32(0.125), 0]).clamped == (0,)
    assert gate.output(0.0)[0].tolist() == [P_MAX, 0.0, 0.125, 0.0]
    # text is not a number, even where numpy would parse it: refused, the output stays
    assert not gate.submit(0.0, ('0.1', '0.2', '0', '0.05')).accepted
    assert gate.output(0.0)[0].tolist() == [P_MAX, 0.0, 0.125, 0.0]


def test_output_values_is_output_as_a_tuple(gate):
    gate.submit(0.0, [0.1, -0.0, 0.3, 0.05])
    values, state = gate.output_values(0.0)
    out, state_array = gate.output(0.0)
    assert type(values) is tuple and all(type(v) is float for v in values)
    assert list(values) == out.tolist() == [0.1, 0.0, P_MAX, 0.05]
    assert state is state_array is GateState.ACTIVE
    assert gate.output_values(10.0)[0] == (0.0,) * 4      # watchdog: the safe pressure
