"""Qualitative facts of the paper reproduced on the simulator, with reduced protocols."""

import math

from agonist_ros.experiments import analysis, protocols, reproduce
import numpy as np
import pytest


@pytest.fixture(scope='module')
def sweep():
    return protocols.ar_sweep(trials=1, duration=8.0)


@pytest.mark.slow
def test_sweep_linear_and_independent_of_ac_above_p_bar(sweep):
    r2 = analysis.r_squared(sweep.ar, sweep.theta[1, 0], sweep.theta_min, sweep.theta_max)
    assert r2 >= 0.98
    assert math.degrees(analysis.max_curve_deviation(sweep.theta[1, 0], sweep.theta[2, 0])) <= 5
    assert math.degrees(analysis.max_curve_deviation(sweep.theta[0, 0], sweep.theta[1, 0])) > 5
    assert 0.1 < protocols.p_bar(duration=4.0) <= 0.15


@pytest.fixture(scope='module')
def steps():
    return protocols.step_response(trials=1, acs=(0.15,), duration=8.0)


def _err(steps, mode, target):
    i = steps.select(mode=mode, target_deg=target)[0]
    return math.degrees(steps.result.final(0.5)[i, 0]) - target


def test_feedforward_misses_pid_halves_error(steps):
    for target in (-30.0, -60.0):
        ff = _err(steps, 'feedforward', target)
        assert ff < -3.0                       # flexor dominant: too flexed by several deg
        assert abs(_err(steps, 'feedback', target)) <= abs(ff) / 2


def test_friction_leaves_a_residual_under_pid():
    def residual(**ov):
        st = protocols.step_response(trials=1, acs=(0.15,), targets_deg=(-30.0,),
                                     modes=('feedback',), duration=8.0, sim_overrides=ov)
        th = np.degrees(st.result.theta[0, st.result.t >= 5.0, 0])
        return float(np.mean(np.abs(th + 30.0)))
    assert residual() > 2 * residual(coulomb=0.0, muscle_friction=0.0) + 0.05


def test_finger_feedforward_less_flexed_and_delay_helps():
    fs = protocols.finger_step(duration=6.0)
    err = np.degrees(fs.result.final(0.5)) - np.array(protocols.FINGER_TARGETS_DEG)
    nodelay, delay = err[fs.select(delay=0.0)[0]], err[fs.select(delay=0.5)[0]]
    assert nodelay[0] > 1.0 and nodelay[1] > 1.0       # DIP, PIP less flexed than desired
    assert delay[0] < nodelay[0] and delay[1] < nodelay[1]


def test_finger_feedback_within_two_degrees():
    fs = protocols.finger_step(modes=('feedforward_feedback', 'feedback'), delays=(0.5,),
                               duration=8.0)
    err = np.degrees(fs.result.final(0.5)) - np.array(protocols.FINGER_TARGETS_DEG)
    assert np.all(np.abs(err) <= 2.0)


def test_step_metrics_of_a_first_order_response():
    t = np.linspace(0, 5, 501)
    theta = -0.5 * (1 - np.exp(-t / 0.5))
    m = analysis.step_metrics(t, theta, -0.5)
    assert m['rise_time'] == pytest.approx(0.5 * math.log(9), abs=0.02)
    assert m['overshoot_pct'] == 0.0
    assert abs(m['steady_error']) < 1e-3


def test_reproduce_help_explains(capsys):
    with pytest.raises(SystemExit):
        reproduce.main(['--help'])
    text = capsys.readouterr().out
    assert '--quick' in text and '--out' in text and 'Ar sweep' in text
