"""
PidBank (agonist_ros.core.pid) against N independent scalar references (pid_reference.Pid).

The property test drives a bank and N ``Pid`` with the same random gains (every anti-windup
mode, zero / tiny / huge gains, tracking times, filter constants and clamps), the same random
updates (dt = 0, bad dt, non-finite and huge inputs), gain swaps and resets, and requires the
same outputs and states to 1e-12 relative, the same refusals (with the channel named), and
nothing non-finite out of the bank.
"""

import copy
import math

from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.core.pid import ANTIWINDUP_MODES, PidBank, PidGains
from hypothesis import event, given, settings
from hypothesis import strategies as st
import numpy as np
from pid_reference import Pid
import pytest

TINY = 5e-324
HUGE = 1e300
PAPER = {'p': 0.51, 'i': 1.85, 'd': 0.03}
FIELDS = ('error', 'p_term', 'i_term', 'd_term', 'u_unsat', 'u')

gain_values = st.one_of(st.just(0.0), st.just(TINY), st.floats(1e-3, 100.0),
                        st.floats(0.0, 1e6), st.just(HUGE))


@st.composite
def limits(draw, min_width):
    low = draw(st.floats(-1e3, 1e3))
    high = low + draw(st.floats(min_width, 1e3))
    if draw(st.booleans()):
        low = -math.inf
    if draw(st.booleans()):
        high = math.inf
    return low, high


@st.composite
def pid_gains(draw):
    i_min, i_max = draw(limits(0.0))
    u_min, u_max = draw(limits(1e-3))
    return PidGains(
        p=draw(gain_values), i=draw(gain_values), d=draw(gain_values),
        i_min=i_min, i_max=i_max, u_min=u_min, u_max=u_max,
        antiwindup=draw(st.sampled_from(ANTIWINDUP_MODES)),
        tracking_time=draw(st.one_of(st.just(0.0), st.floats(1e-6, 10.0), st.just(HUGE))),
        d_filter_tau=draw(st.one_of(st.just(0.0), st.floats(1e-6, 1.0))))


finite_inputs = st.floats(-1e3, 1e3)
bad_inputs = st.sampled_from([math.nan, math.inf, -math.inf, HUGE, -HUGE])
dts = st.one_of(st.just(0.0), st.floats(1e-6, 1.0), st.floats(1e-6, 0.05),
                st.sampled_from([-0.01, math.nan, math.inf, HUGE]))


def close(a, b):
    return a == b or math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)


def assert_states_match(bank, pids):
    states = bank.states
    assert len(states) == len(pids)
    for k, (got, want) in enumerate(zip(states, pids)):
        for name in FIELDS:
            assert close(getattr(got, name), getattr(want.state, name)), (k, name, got, want.state)
        assert got.saturated == want.state.saturated, (k, got, want.state)
        assert got.integrating == want.state.integrating, (k, got, want.state)
        # nothing non-finite ever comes out of the bank
        assert all(math.isfinite(getattr(got, name)) for name in FIELDS), (k, got)
    assert np.array_equal(bank.i_terms, [s.i_term for s in states])
    assert np.array_equal(bank.outputs, [s.u for s in states])
    assert np.array_equal(bank.errors, [s.error for s in states])


def expected_update_refusal(messages):
    """Return the bank's message for the scalar ones: inputs first, then lowest channel."""
    inputs = [(k, m) for k, m in enumerate(messages) if m and 'non-finite' not in m]
    overflows = [(k, m) for k, m in enumerate(messages) if m and 'non-finite' in m]
    if not (inputs or overflows):
        return None
    k, message = (inputs or overflows)[0]
    rest = message[len('Pid.update: '):]
    if rest.startswith('dt = '):
        return 'PidBank.update: ' + rest
    return f'PidBank.update: channel {k}: {rest}'


def reference_update(pids, sp, meas, dt, ff):
    outputs, messages = [], []
    for k, pid in enumerate(pids):
        try:
            outputs.append(pid.update(sp[k], meas[k], dt, 0.0 if ff is None else ff[k]))
            messages.append(None)
        except ValueError as exc:
            outputs.append(None)
            messages.append(str(exc))
    return outputs, messages


def reference_set_gains(pids, gains):
    """Return the bank's expected refusal message, or None (see PidBank.set_gains)."""
    for k, (pid, g) in enumerate(zip(pids, gains)):
        try:
            pid.set_gains(g)
        except ValueError as exc:
            return f'PidBank.set_gains: channel {k}: ' + str(exc)[len('set_gains: '):]
    return None


@st.composite
def update_inputs(draw, n):
    sp = [draw(finite_inputs) for _ in range(n)]
    meas = [draw(finite_inputs) for _ in range(n)]
    ff = None if draw(st.booleans()) else [draw(finite_inputs) for _ in range(n)]
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2]))):    # poison a few entries
        target = draw(st.sampled_from(['sp', 'meas'] + ([] if ff is None else ['ff'])))
        {'sp': sp, 'meas': meas, 'ff': ff}[target][draw(st.integers(0, n - 1))] = \
            draw(bad_inputs)
    return sp, meas, draw(dts), ff


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(data=st.data(), n=st.integers(1, 5))
def test_bank_equals_independent_scalar_pids(data, n):
    gains = [data.draw(pid_gains()) for _ in range(n)]
    bank, pids = PidBank(gains), [Pid(g) for g in gains]
    assert_states_match(bank, pids)
    for _ in range(data.draw(st.integers(1, 25))):
        op = data.draw(st.sampled_from(['update'] * 6 + ['set_gains', 'reset']))
        before_bank, before_gains = bank.states, bank.gains
        before_pids = [copy.copy(p) for p in pids]    # state is immutable: a shallow copy
        if op == 'update':
            sp, meas, dt, ff = data.draw(update_inputs(n))
            outputs, messages = reference_update(pids, sp, meas, dt, ff)
            expected = expected_update_refusal(messages)
            event('update: ' + ('accepted' if expected is None else 'refused, overflow'
                                if 'non-finite' in expected else 'refused, input'))
            if expected is None:
                u = bank.update(np.array(sp), np.array(meas), dt,
                                None if ff is None else np.array(ff))
                assert u.shape == (n,) and np.all(np.isfinite(u))
                assert all(close(a, b) for a, b in zip(u.tolist(), outputs)), (u, outputs)
            else:
                with pytest.raises(ValueError) as excinfo:
                    bank.update(np.array(sp), np.array(meas), dt,
                                None if ff is None else np.array(ff))
                assert str(excinfo.value) == expected
        elif op == 'set_gains':
            new = [data.draw(pid_gains()) if data.draw(st.booleans()) else g
                   for g in bank.gains]
            expected = reference_set_gains(pids, new)
            event(f'set_gains refused: {expected is not None}')
            if expected is None:
                bank.set_gains(new)
                assert bank.gains == tuple(new)
            else:
                with pytest.raises(ValueError) as excinfo:
                    bank.set_gains(new)
                assert str(excinfo.value) == expected
                assert bank.gains == before_gains
        else:
            keep = data.draw(st.booleans())
            bank.reset(keep_integral=keep)
            for pid in pids:
                pid.reset(keep_integral=keep)
            expected = None
        if expected is not None:
            assert bank.states == before_bank        # a refusal changes nothing
            pids = before_pids
        assert_states_match(bank, pids)
        for s in bank.states:
            event(f'saturated={s.saturated} integrating={s.integrating}')


# --- examples -----------------------------------------------------------------------------

def _bank(n=3, **kwargs):
    return PidBank([PidGains(**{**PAPER, **kwargs})] * n)


def test_paper_gains_bank_matches_scalar_bitwise():
    gains = [PidGains(**PAPER, u_min=-1.5, u_max=1.5, antiwindup=mode)
             for mode in ANTIWINDUP_MODES] + [PidGains(**PAPER)]
    bank, pids = PidBank(gains), [Pid(g) for g in gains]
    rng = np.random.default_rng(7)
    for _ in range(500):
        sp, meas, ff = rng.normal(0.0, 2.0, (3, len(gains)))
        u = bank.update(sp, meas, 0.005, ff)
        assert u.tolist() == [p.update(a, b, 0.005, c) for p, a, b, c in zip(pids, sp, meas, ff)]
    assert [s.saturated for s in bank.states] == [p.state.saturated for p in pids]
    assert any(s.saturated for s in bank.states)


def test_invalid_gains_name_the_channel_and_change_nothing():
    good = PidGains(**PAPER)
    with pytest.raises(ValueError, match=r'PidBank: channel 1: PidGains.p = -1.0 must be'):
        PidBank([good, PidGains(p=-1.0, i=0.0, d=0.0)])
    with pytest.raises(ValueError, match='at least one channel'):
        PidBank([])
    bank = PidBank([good, good])
    bank.update([1.0, 2.0], [0.0, 0.5], 0.01)
    states = bank.states
    with pytest.raises(ValueError, match=r'set_gains: channel 1: PidGains.antiwindup'):
        bank.set_gains([PidGains(p=3.0, i=1.0, d=0.0), PidGains(**PAPER, antiwindup='clamp')])
    with pytest.raises(ValueError, match='expected 2 PidGains, got 1'):
        bank.set_gains([good])
    with pytest.raises(ValueError, match='channel 0: 1.5 is not a PidGains'):
        bank.set_gains([1.5, good])
    assert bank.gains == (good, good)
    assert bank.states == states


def test_wrong_shapes_refused():
    bank = _bank(3)
    with pytest.raises(ValueError, match=r'setpoints must have shape \(3,\), got \(2,\)'):
        bank.update([0.0, 0.0], [0.0, 0.0, 0.0], 0.01)
    with pytest.raises(ValueError, match=r'u_ff must have shape \(3,\), got \(\)'):
        bank.update([0.0] * 3, [0.0] * 3, 0.01, 1.0)


def test_dt_zero_returns_previous_outputs_but_still_checks_inputs():
    bank = _bank(2, u_min=0.2, u_max=5.0)
    assert bank.update([1.0, 1.0], [0.0, 0.0], 0.0).tolist() == [0.2, 0.2]
    u = bank.update([1.0, 2.0], [0.0, 0.0], 0.01)
    states = bank.states
    assert bank.update([9.0, 9.0], [-9.0, 3.0], 0.0).tolist() == u.tolist()
    with pytest.raises(ValueError, match=r'channel 1: measurement = nan must be'):
        bank.update([9.0, 9.0], [0.0, math.nan], 0.0)
    assert bank.states == states


@pytest.mark.parametrize('dt, words', [(-0.01, 'dt = -0.01 must be >= 0'),
                                       (math.nan, 'dt = nan must be a finite number')])
def test_bad_dt_refused_without_a_channel(dt, words):
    bank = _bank(2)
    with pytest.raises(ValueError) as excinfo:
        bank.update([0.0, 0.0], [0.0, 0.0], dt)
    assert str(excinfo.value) == 'PidBank.update: ' + words


def test_overflow_names_the_channel_and_changes_nothing():
    bank = PidBank([PidGains(p=1.0, i=0.0, d=0.0), PidGains(p=1e300, i=0.0, d=0.0)])
    bank.update([1.0, 1.0], [0.0, 0.0], 0.01)
    states = bank.states
    with pytest.raises(ValueError, match=r'channel 1: non-finite u_unsat = inf'):
        bank.update([1.0, 1e300], [0.0, -1e300], 0.01)
    assert bank.states == states


def test_arrays_in_and_out_are_not_shared_with_the_state():
    bank = _bank(2)
    meas = np.array([0.0, 0.0])
    u = bank.update([1.0, 1.0], meas, 0.01)
    u[:] = 99.0
    meas[:] = 50.0                    # would be a huge derivative if the bank kept a view
    assert bank.outputs.tolist() != [99.0, 99.0]
    twin = _bank(2)
    twin.update([1.0, 1.0], [0.0, 0.0], 0.01)
    assert bank.update([1.0, 1.0], [0.1, 0.1], 0.01).tolist() == \
        twin.update([1.0, 1.0], [0.1, 0.1], 0.01).tolist()


def test_set_gains_refuses_a_transfer_to_an_overflowing_output():
    """Ki == 0 and a Kp whose P term overflows: refused, so a dt == 0 update cannot give inf."""
    old, new = PidGains(p=1.0, i=0.0, d=0.0), PidGains(p=1e306, i=0.0, d=0.0)
    bank = PidBank([old])
    bank.update([1e3], [0.0], 0.01)
    with pytest.raises(ValueError, match=r'channel 0: .* non-finite u_unsat inf'):
        bank.set_gains([new])
    assert bank.update([1e3], [0.0], 0.0).tolist() == [1e3]


def test_reset_keep_integral_per_channel():
    bank = PidBank([PidGains(p=0.0, i=1.0, d=0.0), PidGains(p=0.0, i=2.0, d=0.0, i_max=0.01)])
    for _ in range(10):
        bank.update([1.0, 1.0], [0.0, 0.0], 0.01)
    assert bank.i_terms == pytest.approx([0.1, 0.01])
    bank.reset(keep_integral=True)
    assert bank.i_terms == pytest.approx([0.1, 0.01])
    assert [s.integrating for s in bank.states] == [False, False]
    bank.reset()
    assert bank.i_terms.tolist() == [0.0, 0.0]


@pytest.mark.parametrize('mode', ['feedback', 'feedforward_feedback'])
def test_controller_feedback_equals_a_scalar_pid_per_joint(mode):
    """Check that the controller's feedback is one scalar reference PID per joint."""
    m = HandModel.from_parameters(load_parameters(config_path('squse_hand')))
    cfg = ControllerConfig(mode=mode)
    c = ArAcController(m, cfg)
    pids = [Pid(cfg._gains(s.gains.p, s.gains.i, s.gains.d, s.theta_min, s.theta_max))
            for s in m.specs]
    tmin = np.array([s.theta_min for s in m.specs])
    tmax = np.array([s.theta_max for s in m.specs])
    rng = np.random.default_rng(3)
    for pid in pids:
        pid.reset(keep_integral=True)
    for i in range(300):
        t = 0.005 * i
        target = rng.uniform(tmin - 0.2, tmax + 0.2)
        meas = rng.uniform(tmin, tmax)
        r = c.step(t, target, meas, t)
        sp = np.clip(target, tmin, tmax)
        dt = 0.0 if i == 0 else 0.005 * i - 0.005 * (i - 1)
        want = [p.update(a, b, dt, a if mode == 'feedforward_feedback' else 0.0)
                for p, a, b in zip(pids, sp, meas)]
        assert r.u.tolist() == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert [s.i_term for s in c.pid_states] == pytest.approx(
        [p.state.i_term for p in pids], rel=1e-12, abs=1e-15)
