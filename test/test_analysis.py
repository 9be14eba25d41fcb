"""Step and tracking metrics: the definitions a user reads in every table (pure numpy)."""

import math

from agonist_ros.experiments.analysis import step_metrics, tracking_metrics
import numpy as np
import pytest

DEG = math.pi / 180.0


def test_a_monotonic_rise_to_a_steady_offset_has_no_overshoot():
    """First order to -40 deg for a -30 deg target: 10 deg past the target, but monotonic."""
    t = np.linspace(0.0, 6.0, 601)
    theta = -40 * DEG * (1 - np.exp(-t / 0.3))
    m = step_metrics(t, theta, -30 * DEG)
    assert m['overshoot_pct'] == 0.0
    # target - final: past a flexion target is positive, short of it negative
    assert math.degrees(m['steady_error']) == pytest.approx(10.0, abs=0.01)
    short = step_metrics(t, -25 * DEG * (1 - np.exp(-t / 0.3)), -30 * DEG)
    assert math.degrees(short['steady_error']) == pytest.approx(-5.0, abs=0.01)
    assert short['overshoot_pct'] == 0.0


def test_overshoot_is_measured_past_the_final_value():
    """A damped oscillation settling at -28 deg, peaking 20 % of its travel beyond it."""
    t = np.linspace(0.0, 10.0, 2001)
    zeta = 0.456    # exp(-pi zeta / sqrt(1 - zeta^2)) = 0.2: a 20 % peak of a 2nd-order step
    wn = 6.0
    wd = wn * math.sqrt(1 - zeta ** 2)
    phi = math.acos(zeta)
    unit = 1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta ** 2)
    m = step_metrics(t, -28 * DEG * unit, -30 * DEG)
    assert m['overshoot_pct'] == pytest.approx(20.0, abs=0.2)
    assert math.degrees(m['final']) == pytest.approx(-28.0, abs=0.01)
    # the step from a non-zero start: travel is final - start
    m2 = step_metrics(t, -10 * DEG + -18 * DEG * unit, -30 * DEG, start=-10 * DEG)
    assert m2['overshoot_pct'] == pytest.approx(20.0, abs=0.2)


def test_tracking_metrics_find_the_lag_of_a_delayed_sinusoid():
    t = np.arange(0.0, 8.0, 0.01)
    target = -30 * DEG + 15 * DEG * np.sin(2 * math.pi * 0.5 * t)
    theta = -30 * DEG + 15 * DEG * np.sin(2 * math.pi * 0.5 * (t - 0.12))
    m = tracking_metrics(t, target, theta)
    assert m['lag'] == pytest.approx(0.12, abs=0.011)
    assert m['rms_error_lag'] < 0.1 * m['rms_error']
    assert m['rms_error'] == pytest.approx(
        float(np.sqrt(np.mean((theta - target) ** 2))), rel=1e-12)
    # a ramp to -60 deg in 4 s, then held, followed 0.2 s late: on the ramp the joint is
    # 3 deg behind (less flexed: target - theta < 0)
    ramp = np.clip(-15 * DEG * t, -60 * DEG, 0.0)
    m = tracking_metrics(t, ramp, np.clip(-15 * DEG * (t - 0.2), -60 * DEG, 0.0))
    assert m['lag'] == pytest.approx(0.2, abs=0.011)
    assert math.degrees(m['max_error']) == pytest.approx(3.0, abs=1e-6)
    assert m['mean_error'] < 0.0
    assert m['rms_error_lag'] == pytest.approx(0.0, abs=1e-9)


def test_tracking_metrics_refuse_too_few_samples():
    with pytest.raises(ValueError, match='>= 3 samples'):
        tracking_metrics([0.0, 1.0], [0.0, 0.0], [0.0, 0.0])
