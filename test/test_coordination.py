"""The paper's Ar/Ac equations (eq. 1-17): its own cases, edges and properties."""

import math

from agonist_ros.core.coordination import (
    ar_ac_from_pressures, AR_FLOOR, ar_to_theta, CoordinationError, pressures_from_ar_ac,
    saturate, solve_tendon_group, theta_to_ar, u_to_ar)
from hypothesis import given, strategies as st
import numpy as np
import pytest

DEG = math.pi / 180.0


@pytest.mark.parametrize('theta_deg, ar', [(-90, 0.0), (0, 0.5), (90, 1.0), (-45, 0.25)])
def test_section_3_3_correspondence(theta_deg, ar):
    """Ar = 0, 0.5, 1 at theta_min, the middle and theta_max (section 3.3, eq. 5)."""
    got, clamped = theta_to_ar(theta_deg * DEG, -90 * DEG, 90 * DEG)
    assert got == pytest.approx(ar, abs=1e-12)
    assert not clamped
    assert ar_to_theta(ar, -90 * DEG, 90 * DEG) == pytest.approx(theta_deg * DEG)


@pytest.mark.parametrize('ar, ac, pe, pf', [
    (0.0, 0.15, 0.0, 0.15),      # fully flexed: Pe = 0, Pf = Ac
    (0.5, 0.15, 0.075, 0.075),   # straight: equal pressures
    (1.0, 0.2, 0.2, 0.0),        # fully extended: Pf = 0
])
def test_eq_3_4(ar, ac, pe, pf):
    assert pressures_from_ar_ac(ar, ac) == pytest.approx((pe, pf))
    assert ar_ac_from_pressures(pe, pf) == pytest.approx((ar, ac))


def test_targets_outside_range_are_clamped_and_flagged():
    assert theta_to_ar(-100 * DEG, -90 * DEG, 90 * DEG) == (0.0, True)
    assert theta_to_ar(95 * DEG, -90 * DEG, 90 * DEG) == (1.0, True)
    assert u_to_ar(3.0, -1.0, 1.0) == (1.0, True)


@pytest.mark.parametrize('args, words', [
    ((math.nan, -1.0, 1.0), 'theta = nan'),
    ((math.inf, -1.0, 1.0), 'theta = inf'),
    ((0.0, 1.0, 1.0), 'theta_min = 1.0 must be < theta_max = 1.0'),
    ((0.0, 1.0, -1.0), 'must be < theta_max'),
    ((0.0, -math.inf, 1.0), 'theta_min = -inf'),
])
def test_theta_to_ar_refusals_name_the_value(args, words):
    with pytest.raises(CoordinationError, match=words.replace('(', r'\(')):
        theta_to_ar(*args)


@pytest.mark.parametrize('ar, ac, words', [
    (0.5, 0.0, 'Ac = 0.0 MPa must be > 0'),
    (0.5, -0.1, 'Ac = -0.1 MPa must be > 0'),
    (0.5, math.nan, 'Ac = nan'),
    (1.5, 0.1, r'Ar = 1.5 must be within \[0, 1\]'),
    (math.nan, 0.1, 'Ar = nan'),
])
def test_pressures_refusals(ar, ac, words):
    with pytest.raises(CoordinationError, match=words):
        pressures_from_ar_ac(ar, ac)


def test_ar_undefined_when_both_vented():
    with pytest.raises(CoordinationError, match='undefined'):
        ar_ac_from_pressures(0.0, 0.0)
    with pytest.raises(CoordinationError, match='>= 0'):
        ar_ac_from_pressures(-0.1, 0.1)


def test_section_6_index_finger_by_hand():
    """
    DIP -25, PIP -30, MP -40 deg in [-90, 0], Ac3 = 0.2 MPa, solved by hand (eq. 8-17).

    Ar1 = 65/90, Ar2 = 60/90, Ar3 = 50/90; Pe = Ar3 Ac3 = 1/9; P3f = 0.2 - 1/9 = 0.8/9;
    Ac2 = Ar3/Ar2 Ac3 = 1/6; P2 = (1 - Ar2) Ac2 = 1/18; Ac1 = Ar3/Ar1 Ac3 = 2/13;
    P1 = (1 - Ar1) Ac1 = (25/90)(2/13) = 5/117.
    """
    ars = [theta_to_ar(d * DEG, -90 * DEG, 0.0)[0] for d in (-25, -30, -40)]
    sol = solve_tendon_group(ars, master=2, ac_master=0.2)
    assert sol.extensor == pytest.approx(1 / 9)
    assert sol.flexor == pytest.approx((5 / 117, 1 / 18, 0.8 / 9))
    assert sol.ac == pytest.approx((2 / 13, 1 / 6, 0.2))
    assert sol.floored == (False, False, False)


def test_group_floor_keeps_division_finite():
    sol = solve_tendon_group([0.0, 0.5, 0.0], master=1, ac_master=0.2)
    assert sol.floored == (True, False, True)
    assert sol.ar[0] == AR_FLOOR
    assert all(math.isfinite(v) for v in sol.flexor + sol.ac + (sol.extensor,))
    # The master floored too: Pe never collapses to zero, so P_j = Pe (1-Ar_j)/Ar_j is defined.
    sol = solve_tendon_group([0.5, 0.0], master=1, ac_master=0.2)
    assert sol.extensor == pytest.approx(AR_FLOOR * 0.2)


def test_lone_pair_is_eq_3_4_unfloored():
    sol = solve_tendon_group([0.0], master=0, ac_master=0.15)
    assert (sol.extensor, sol.flexor) == (0.0, (0.15,))
    assert sol.floored == (False,)


@pytest.mark.parametrize('ars, master, ac, words', [
    ([], 0, 0.2, 'at least one joint'),
    ([0.5], 1, 0.2, 'master index 1 outside'),
    ([0.5, math.nan], 0, 0.2, r'Ar\[1\] = nan'),
    ([0.5, 1.2], 0, 0.2, r'Ar\[1\] = 1.2 must be within'),
    ([0.5], 0, 0.0, 'Ac = 0.0 MPa must be > 0'),
])
def test_group_refusals(ars, master, ac, words):
    with pytest.raises(CoordinationError, match=words):
        solve_tendon_group(ars, master, ac)


def test_saturate_flags_per_actuator():
    out, flags = saturate(np.array([0.1, 0.25, -0.01, 0.2]), 0.2)
    assert out.tolist() == [0.1, 0.2, 0.0, 0.2]
    assert flags.tolist() == [False, True, True, False]
    with pytest.raises(CoordinationError, match=r'pressure\[1\] = nan'):
        saturate(np.array([0.1, np.nan]), 0.2)
    with pytest.raises(CoordinationError, match='p_max'):
        saturate(np.array([0.1]), 0.0)


unit = st.floats(0.0, 1.0, allow_nan=False)
activity = st.floats(0.01, 0.2, allow_nan=False)


@given(ar=unit, ac=activity)
def test_pair_properties(ar, ac):
    """Pe + Pf = Ac and Pe / (Pe + Pf) = Ar for every valid (Ar, Ac)."""
    pe, pf = pressures_from_ar_ac(ar, ac)
    assert pe >= 0.0 and pf >= 0.0
    assert pe + pf == pytest.approx(ac, rel=1e-12)
    assert pe / (pe + pf) == pytest.approx(ar, abs=1e-12)


@given(ars=st.lists(unit, min_size=1, max_size=5), data=st.data(), ac=activity)
def test_group_properties(ars, data, ac):
    """Eq. 13 across the group: Pe = Ar_j Ac_j for every joint; each pair obeys eq. 1-2."""
    master = data.draw(st.integers(0, len(ars) - 1))
    sol = solve_tendon_group(ars, master, ac)
    assert sol.ac[master] == ac
    for ar_j, ac_j, pf_j in zip(sol.ar, sol.ac, sol.flexor):
        assert math.isfinite(pf_j) and pf_j >= 0.0
        assert ar_j * ac_j == pytest.approx(sol.extensor, rel=1e-9, abs=1e-15)
        assert sol.extensor + pf_j == pytest.approx(ac_j, rel=1e-9)
    if len(ars) > 1:
        assert min(sol.ar) >= AR_FLOOR
    out, _ = saturate(np.array(sol.flexor + (sol.extensor,)), 0.2)
    assert np.all((out >= 0.0) & (out <= 0.2))
