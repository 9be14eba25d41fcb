"""
Behaviour of the pure PID core (agonist_ros.core.pid.PidBank), one channel, no ROS involved.

Expected values are worked out by hand or from the physics of a simulated plant, not by
re-running the controller's own formulas.
"""

import math
import re

from agonist_ros.core.pid import ANTIWINDUP_MODES, PidBank, PidGains
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

PAPER = {'p': 0.51, 'i': 1.85, 'd': 0.03}   # Table 5 of the paper, eq. 6 gains


class Channel:
    """A one-channel PidBank seen as a scalar PID (the controller's PID on one joint)."""

    def __init__(self, gains):
        self._bank = PidBank([gains])

    @property
    def gains(self):
        return self._bank.gains[0]

    @property
    def state(self):
        return self._bank.states[0]

    def set_gains(self, gains):
        self._bank.set_gains([gains])

    def reset(self, keep_integral=False):
        self._bank.reset(keep_integral=keep_integral)

    def update(self, setpoint, measurement, dt, u_ff=0.0):
        return float(self._bank.update([setpoint], [measurement], dt, [u_ff])[0])


class FirstOrderPlant:
    """Joint angle that follows the command with lag: tau dy/dt = u - y, sampled exactly."""

    def __init__(self, tau=0.5, y0=0.0):
        self.tau = tau
        self.y = y0

    def step(self, u, dt):
        self.y += (u - self.y) * (1.0 - math.exp(-dt / self.tau))
        return self.y


def close_loop(pid, plant, setpoints, dt):
    """Run the loop over a sequence of setpoints; return arrays of u and y (before u)."""
    us, ys = [], []
    for r in setpoints:
        y = plant.y
        u = pid.update(r, y, dt)
        plant.step(u, dt)
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


def replay(gains, inputs, dt=0.01):
    pid = Channel(gains)
    for r, y in inputs:
        pid.update(r, y, dt)
    return pid


# --- proportional and integral action -------------------------------------------------

@pytest.mark.parametrize('kp, setpoint, measurement, expected', [
    (1.0, 1.0, 0.0, 1.0),
    (2.0, 1.5, 0.25, 2.5),
    (0.51, -60.0, 0.0, -30.6),
    (0.0, 5.0, 1.0, 0.0),
    (3.0, 2.0, 2.0, 0.0),
])
def test_p_only_step_gives_kp_times_error(kp, setpoint, measurement, expected):
    pid = Channel(PidGains(p=kp, i=0.0, d=0.0))
    assert pid.update(setpoint, measurement, 0.01) == pytest.approx(expected)
    assert pid.state.error == pytest.approx(setpoint - measurement)
    assert pid.state.d_term == 0.0


@pytest.mark.parametrize('mode', ANTIWINDUP_MODES)
@pytest.mark.parametrize('ki, e, n, dt', [(1.85, 2.0, 100, 0.01), (0.5, -3.0, 37, 0.02)])
def test_integral_ramp_constant_error(mode, ki, e, n, dt):
    pid = Channel(PidGains(p=0.0, i=ki, d=0.0, antiwindup=mode))
    for _ in range(n):
        u = pid.update(e, 0.0, dt)
    assert u == pytest.approx(ki * e * n * dt)
    assert pid.state.i_term == pytest.approx(ki * e * n * dt)


def test_feedforward_is_added():
    pid = Channel(PidGains(p=2.0, i=0.0, d=0.0))
    assert pid.update(1.0, 0.0, 0.01, u_ff=0.5) == pytest.approx(2.5)


def test_integral_clamp():
    pid = Channel(PidGains(p=0.0, i=10.0, d=0.0, i_min=-0.3, i_max=0.2, antiwindup='none'))
    for _ in range(100):
        u = pid.update(1.0, 0.0, 0.01)
    assert u == pytest.approx(0.2)
    for _ in range(100):
        u = pid.update(-1.0, 0.0, 0.01)
    assert u == pytest.approx(-0.3)


# --- closed loop with the paper's gains -----------------------------------------------

@pytest.mark.parametrize('target', [-60.0, -30.0, 10.0])
def test_paper_gains_converge_with_zero_steady_state_error(target):
    dt = 0.01
    pid = Channel(PidGains(**PAPER))
    plant = FirstOrderPlant(tau=0.5)
    us, ys = close_loop(pid, plant, [target] * 3000, dt)
    assert abs(plant.y - target) < 1e-3 * abs(target)
    # At rest the plant needs u == y == target: all of it comes from the integral.
    assert us[-1] == pytest.approx(target, rel=1e-3)
    assert pid.state.i_term == pytest.approx(target, rel=1e-3)
    # and the response got there without blowing up on the way
    assert np.all(np.isfinite(us))
    assert np.max(np.abs(ys)) < 2.0 * abs(target)


def test_paper_gains_converge_under_constant_disturbance():
    dt = 0.01
    pid = Channel(PidGains(**PAPER))
    plant = FirstOrderPlant(tau=0.5)
    for _ in range(4000):
        u = pid.update(-60.0, plant.y, dt)
        plant.step(u + 7.0, dt)    # an unmodelled offset in the muscle pressure
    assert plant.y == pytest.approx(-60.0, abs=1e-3)
    assert pid.state.i_term == pytest.approx(-67.0, abs=1e-2)


# --- derivative on the measurement, filtered --------------------------------------------

def test_no_derivative_kick_on_setpoint_step():
    dt = 0.01
    gains = PidGains(p=0.0, i=0.0, d=1.0, d_filter_tau=0.0)
    pid = Channel(gains)
    pid.update(0.0, 0.0, dt)
    assert pid.update(1.0, 0.0, dt) == 0.0      # setpoint step: error jumps by +1, D silent
    # the same error step made by the measurement moving is a real motion: D reacts,
    # -Kd * (-1 - 0) / dt = +100
    other = Channel(gains)
    other.update(0.0, 0.0, dt)
    assert other.update(0.0, -1.0, dt) == pytest.approx(100.0)


def test_setpoint_step_with_full_pid_jumps_by_kp_only():
    dt = 0.01
    pid = Channel(PidGains(p=0.51, i=0.0, d=0.03))
    before = pid.update(0.0, 0.0, dt)
    after = pid.update(-60.0, 0.0, dt)
    assert after - before == pytest.approx(0.51 * -60.0)


def test_first_update_has_no_derivative():
    pid = Channel(PidGains(p=0.0, i=0.0, d=5.0, d_filter_tau=0.0))
    assert pid.update(0.0, 123.0, 0.01) == 0.0
    assert pid.state.d_term == 0.0


def test_filtered_derivative_of_a_ramp_reaches_the_slope():
    dt, slope, kd = 0.01, 2.0, 0.5
    pid = Channel(PidGains(p=0.0, i=0.0, d=kd, d_filter_tau=0.05))
    for k in range(200):          # 2 s = 40 filter time constants
        pid.update(0.0, slope * k * dt, dt)
    assert pid.state.d_term == pytest.approx(-kd * slope, rel=1e-6)


def test_low_pass_attenuates_derivative_of_noise():
    dt, sigma, kd = 0.01, 0.1, 0.03
    noise = np.random.default_rng(1).normal(0.0, sigma, 5000)

    def d_terms(tau):
        pid = Channel(PidGains(p=0.0, i=0.0, d=kd, d_filter_tau=tau))
        out = []
        for y in noise:
            pid.update(0.0, float(y), dt)
            out.append(pid.state.d_term)
        return np.array(out[1:])

    raw, filtered = d_terms(0.0), d_terms(0.05)
    # difference quotient of white noise: std = Kd * sigma * sqrt(2) / dt
    assert np.std(raw) == pytest.approx(kd * sigma * math.sqrt(2.0) / dt, rel=0.05)
    assert np.std(filtered) < 0.25 * np.std(raw)


def test_derivative_filter_is_stable_for_large_dt():
    pid = Channel(PidGains(p=0.0, i=0.0, d=1.0, d_filter_tau=0.01))
    for k in range(50):
        u = pid.update(0.0, (-1.0) ** k, 10.0)     # dt 1000 times tau
        assert abs(u) <= 0.21


# --- saturation and anti-windup -----------------------------------------------------------

def _recovery_time(mode, dt=0.02):
    """Saturate 20 s on an unreachable setpoint, reverse it, time until u leaves u_max."""
    pid = Channel(PidGains(p=0.51, i=1.85, d=0.0, u_min=-1.0, u_max=1.0, antiwindup=mode))
    plant = FirstOrderPlant(tau=0.5)
    us, _ = close_loop(pid, plant, [10.0] * int(20.0 / dt), dt)
    assert np.all(us[-100:] == 1.0)              # it really was saturated
    for k in range(int(400.0 / dt)):
        u = pid.update(0.0, plant.y, dt)
        plant.step(u, dt)
        if u < 1.0:
            return k * dt
    return math.inf


def test_antiwindup_recovers_much_sooner_than_none():
    t_none = _recovery_time('none')
    t_back = _recovery_time('back_calculation')
    t_cond = _recovery_time('conditional_integration')
    # plain integration wound up ~1.85 * 9 * 20 = 333: unwinding at e ~ -1 takes minutes
    assert t_none > 60.0
    assert t_back < 1.0
    assert t_cond < 1.0


def test_conditional_integration_holds_while_saturated():
    pid = Channel(PidGains(p=1.0, i=1.0, d=0.0, u_max=0.5,
                           antiwindup='conditional_integration'))
    for _ in range(100):
        pid.update(1.0, 0.0, 0.01)
    state = pid.state
    assert state.saturated and not state.integrating
    assert state.u == 0.5
    assert state.i_term == 0.0         # P alone already saturates: nothing to add
    # error reversing drives the output out of saturation: integrating again
    pid.update(-1.0, 0.0, 0.01)
    assert pid.state.integrating and pid.state.i_term == pytest.approx(-0.01)


def test_back_calculation_tracks_the_limit():
    # PI, Tt = Ti = Kp / Ki = 1 s; held long in saturation the integral settles where
    # Ki e = (u_unsat - u) / Tt, i.e. u_unsat - u_max = Ki e Tt = 1 * 1 * 1.
    pid = Channel(PidGains(p=1.0, i=1.0, d=0.0, u_max=0.5))
    for _ in range(3000):
        pid.update(1.0, 0.0, 0.01)
    assert pid.state.u == 0.5
    assert pid.state.u_unsat == pytest.approx(1.5, rel=1e-6)


@pytest.mark.parametrize('gains, expected', [
    (PidGains(p=1.0, i=2.0, d=0.0), 0.5),                      # PI: Ti
    (PidGains(p=1.0, i=2.0, d=0.08), 0.2),                     # sqrt(Ti Td) = sqrt(0.5*0.08)
    (PidGains(p=0.0, i=2.0, d=0.08), 0.2),                     # Kp = 0: sqrt(Kd / Ki)
    (PidGains(p=0.0, i=2.0, d=0.0), 0.0),                      # pure I: instant tracking
    (PidGains(p=1.0, i=0.0, d=0.1), math.inf),                 # no integral: no tracking
    (PidGains(p=1.0, i=2.0, d=0.08, tracking_time=3.0), 3.0),  # explicit wins
])
def test_effective_tracking_time(gains, expected):
    assert gains.effective_tracking_time() == pytest.approx(expected)


def test_back_calculation_without_integral_gain_leaves_integral_alone():
    pid = Channel(PidGains(p=10.0, i=0.0, d=0.0, u_max=1.0))
    for _ in range(100):
        pid.update(1.0, 0.0, 0.01)
    assert pid.state.i_term == 0.0
    assert pid.update(0.05, 0.0, 0.01) == pytest.approx(0.5)   # no offset left behind


finite = st.floats(-1e3, 1e3, allow_nan=False)
dts = st.one_of(st.just(0.0), st.floats(1e-6, 1.0))


@settings(max_examples=200, deadline=None)
@given(p=st.floats(0.0, 100.0), i=st.floats(0.0, 100.0), d=st.floats(0.0, 10.0),
       u_lo=finite, width=st.floats(1e-3, 1e3), i_lo=st.floats(-1e3, 0.0),
       i_hi=st.floats(0.0, 1e3), mode=st.sampled_from(ANTIWINDUP_MODES),
       tt=st.floats(0.0, 10.0), tau=st.floats(0.0, 1.0),
       steps=st.lists(st.tuples(finite, finite, dts, finite), min_size=1, max_size=30))
def test_output_always_within_clamps_and_finite(p, i, d, u_lo, width, i_lo, i_hi, mode, tt,
                                                tau, steps):
    gains = PidGains(p=p, i=i, d=d, i_min=i_lo, i_max=i_hi, u_min=u_lo, u_max=u_lo + width,
                     antiwindup=mode, tracking_time=tt, d_filter_tau=tau)
    pid = Channel(gains)
    for r, y, dt, ff in steps:
        u = pid.update(r, y, dt, u_ff=ff)
        assert math.isfinite(u)
        assert gains.u_min <= u <= gains.u_max
        assert gains.i_min <= pid.state.i_term <= gains.i_max
        assert pid.state.u == u


# --- gain changes -------------------------------------------------------------------------

def _mid_transient_inputs(gains, n=60, dt=0.01):
    """Return the inputs (setpoint, measurement) of a loop caught mid step response."""
    pid, plant, inputs = Channel(gains), FirstOrderPlant(tau=0.5), []
    for _ in range(n):
        inputs.append((-60.0, plant.y))
        plant.step(pid.update(-60.0, plant.y, dt), dt)
    return inputs


@pytest.mark.parametrize('change', [
    {'i': 5.0},
    {'i': 0.3},
    {'p': 2.0},
    {'d': 0.2},
    {'p': 0.1, 'i': 4.0, 'd': 0.0},
])
def test_gain_change_mid_run_is_bumpless(change):
    dt = 0.01
    old = PidGains(**PAPER)
    new = PidGains(**{**PAPER, **change})
    inputs = _mid_transient_inputs(old, n=61, dt=dt)
    history, (r, y) = inputs[:-1], inputs[-1]
    switched, twin = replay(old, history, dt), replay(old, history, dt)
    u_before = switched.state.u
    switched.set_gains(new)
    assert switched.gains == new
    assert switched.state.u == pytest.approx(u_before, abs=1e-9)
    # The next sample, against a controller that kept the old gains, fed the same inputs.
    bump = abs(switched.update(r, y, dt) - twin.update(r, y, dt))
    # What a naive switch would jump by: the new gains applied to the error integral, the
    # error and the measurement rate as they are at the switch (from the inputs alone).
    errors = [sp - m for sp, m in history]
    y_rate = (history[-1][1] - history[-2][1]) / dt
    naive = (abs(new.i - old.i) * abs(sum(errors) * dt) + abs(new.p - old.p) * abs(errors[-1])
             + abs(new.d - old.d) * abs(y_rate))
    assert naive > 5.0                    # the change is a big one
    assert bump < 0.05 * naive


def test_after_gain_change_the_loop_still_converges():
    dt = 0.01
    pid = Channel(PidGains(**PAPER))
    plant = FirstOrderPlant(tau=0.5)
    close_loop(pid, plant, [-60.0] * 50, dt)
    pid.set_gains(PidGains(p=1.0, i=3.0, d=0.01))
    close_loop(pid, plant, [-60.0] * 3000, dt)
    assert plant.y == pytest.approx(-60.0, abs=1e-3)


@pytest.mark.parametrize('field, value, rule', [
    ('p', -0.1, '>= 0'),
    ('i', math.nan, '>= 0'),
    ('d', math.inf, 'finite'),
    ('tracking_time', -1.0, '>= 0'),
    ('d_filter_tau', math.nan, 'finite'),
    ('i_min', math.nan, 'NaN'),
    ('u_max', math.nan, 'NaN'),
    ('i_min', 2.0, '<= i_max'),
    ('u_min', 1.0, '< u_max'),
    ('antiwindup', 'clamp', 'one of'),
])
def test_invalid_gains_refused_and_old_gains_kept(field, value, rule):
    base = {**PAPER, 'i_min': -1.0, 'i_max': 1.0, 'u_min': 0.0, 'u_max': 1.0}
    bad = PidGains(**{**base, field: value})
    with pytest.raises(ValueError) as excinfo:
        bad.validate()
    message = str(excinfo.value)
    assert f'PidGains.{field} = {value!r}' in message and rule in message
    with pytest.raises(ValueError):
        Channel(bad)

    good = PidGains(**base)
    inputs = [(0.5, 0.1 * k) for k in range(10)]
    pid, twin = replay(good, inputs), replay(good, inputs)
    with pytest.raises(ValueError, match=field):
        pid.set_gains(bad)
    assert pid.gains is good
    assert pid.state == twin.state
    assert pid.update(0.7, 0.2, 0.01) == twin.update(0.7, 0.2, 0.01)


def test_equal_limits_and_infinite_limits():
    assert PidGains(p=1.0, i=0.0, d=0.0, i_min=0.0, i_max=0.0).validate()
    assert PidGains(p=1.0, i=0.0, d=0.0).validate().u_max == math.inf
    with pytest.raises(ValueError, match='u_min'):
        PidGains(p=1.0, i=0.0, d=0.0, u_min=1.0, u_max=1.0).validate()


# --- dt and input edge cases --------------------------------------------------------------

def test_dt_zero_returns_previous_output_and_changes_nothing():
    pid = Channel(PidGains(**PAPER))
    assert pid.update(1.0, 0.0, 0.0) == 0.0             # nothing computed yet
    u = pid.update(1.0, 0.0, 0.01)
    state = pid.state
    assert pid.update(5.0, -3.0, 0.0) == u
    assert pid.state == state


def test_dt_zero_before_any_update_respects_the_output_clamp():
    pid = Channel(PidGains(p=1.0, i=0.0, d=0.0, u_min=0.2, u_max=1.0))
    assert pid.update(0.0, 0.0, 0.0) == 0.2


@pytest.mark.parametrize('dt', [-0.01, math.nan, math.inf, -math.inf])
def test_bad_dt_refused_state_unchanged(dt):
    pid = Channel(PidGains(**PAPER))
    pid.update(1.0, 0.0, 0.01)
    state = pid.state
    with pytest.raises(ValueError, match=r'dt = ' + re.escape(repr(dt))):
        pid.update(1.0, 0.0, dt)
    assert pid.state == state


@pytest.mark.parametrize('name', ['setpoint', 'measurement', 'u_ff'])
@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_refused_state_unchanged(name, value):
    inputs = [(1.0, 0.1 * k) for k in range(5)]
    pid, twin = replay(PidGains(**PAPER), inputs), replay(PidGains(**PAPER), inputs)
    args = {'setpoint': 1.0, 'measurement': 0.6, 'dt': 0.01, 'u_ff': 0.0, name: value}
    with pytest.raises(ValueError, match=f'{name} = {value!r}'):
        pid.update(**args)
    assert pid.state == twin.state
    assert pid.update(1.0, 0.6, 0.01) == twin.update(1.0, 0.6, 0.01)


def test_overflow_refused_state_unchanged():
    pid = Channel(PidGains(p=1e300, i=0.0, d=0.0))
    pid.update(1.0, 0.0, 0.01)
    state = pid.state
    with pytest.raises(ValueError, match='non-finite'):
        pid.update(1e300, -1e300, 0.01)
    assert pid.state == state


# --- reset ----------------------------------------------------------------------------------

def _wound_up():
    pid = Channel(PidGains(p=1.0, i=2.0, d=0.5, d_filter_tau=0.0))
    for k in range(50):
        pid.update(1.0, 0.01 * k, 0.01)
    assert pid.state.i_term != 0.0
    return pid


def test_reset_clears_everything():
    pid = _wound_up()
    pid.reset()
    assert pid.state.i_term == 0.0
    assert pid.update(1.0, 0.0, 0.0) == 0.0            # previous output forgotten
    # behaves exactly like a new controller: no I, and no D from the old measurement
    assert pid.update(1.0, 0.7, 0.01) == pytest.approx(1.0 * 0.3 + 2.0 * 0.3 * 0.01)
    assert pid.state.d_term == 0.0


def test_reset_keep_integral():
    pid = _wound_up()
    kept = pid.state.i_term
    pid.reset(keep_integral=True)
    assert pid.state.i_term == kept
    assert pid.update(1.0, 0.0, 0.0) == 0.0
    assert pid.update(1.0, 0.7, 0.01) == pytest.approx(0.3 + kept + 2.0 * 0.3 * 0.01)
    assert pid.state.d_term == 0.0


def test_tiny_ki_with_overflowing_tracking_time_stays_finite():
    """Kp/Ki overflowing to inf (Ki denormal) must not turn the integral into NaN."""
    pid = Channel(PidGains(p=1.0, i=5e-324, d=0.0, u_min=0.0, u_max=1.0))
    for _ in range(3):
        assert pid.update(5.0, 0.0, 0.01) == 1.0
    assert math.isfinite(pid.state.i_term)
