"""ArAcController: modes, delays, saturation, stale measurements, live changes, refusals."""

import math

from agonist_ros.core.controller import (
    ArAcController, ControllerConfig, ControllerError, MODES)
from agonist_ros.core.coordination import (
    ar_to_theta, solve_tendon_group, theta_to_ar)
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import config_path, load_parameters
from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

DEG = math.pi / 180.0


def model(name):
    return HandModel.from_parameters(load_parameters(config_path(name)))


def targets_of(m):
    return np.array([s.target for s in m.specs])


def test_no_target_vents_everything():
    c = ArAcController(model('index_finger'))
    r = c.step(0.0, None)
    assert r.waiting and r.pressures.tolist() == [0.0] * 4


def test_index_finger_section_6_with_mp_delay():
    """P1, P2 from t0; P3f and Pe of MP only after the 0.5 s delay (section 6.2)."""
    m = model('index_finger')
    c = ArAcController(m)
    tg = targets_of(m)
    before = c.step(10.0, tg).pressures
    assert before == pytest.approx([5 / 117, 1 / 18, 0.0, 0.0])
    assert c.step(10.49, tg).pressures[2:].tolist() == [0.0, 0.0]
    after = c.step(10.5, tg)
    assert after.pressures == pytest.approx([5 / 117, 1 / 18, 0.8 / 9, 1 / 9])
    assert after.active.tolist() == [True, True, True]
    assert after.ac == pytest.approx([2 / 13, 1 / 6, 0.2])
    # reset restarts the delay clock
    c.reset()
    assert c.step(20.0, tg).pressures[3] == 0.0


def test_no_delay_applies_everything_at_once():
    m = model('index_finger').with_spec('mp', delay=0.0)
    r = ArAcController(m).step(0.0, targets_of(m))
    assert r.pressures == pytest.approx([5 / 117, 1 / 18, 0.8 / 9, 1 / 9])


def _reference(m, thetas):
    """Scalar reference: eq. 5 per joint, eq. 8-17 per group, then clip, one joint at a time."""
    out = np.zeros(len(m.actuators))
    for g in m.groups:
        ars = [theta_to_ar(thetas[k], m.specs[k].theta_min, m.specs[k].theta_max)[0]
               for k in g.joints]
        sol = solve_tendon_group(ars, g.master, m.specs[g.master_joint].ac)
        out[g.extensor] = sol.extensor
        for f, p in zip(g.flexors, sol.flexor):
            out[f] = p
    return np.clip(out, 0.0, m.p_max)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_feedforward_equals_scalar_reference_on_the_hand(data):
    m = model('squse_hand')
    m = HandModel(m.joints, m.actuators, tuple(s.__class__(**{**s.__dict__, 'delay': 0.0})
                                               for s in m.specs), m.p_max)
    thetas = np.array([data.draw(st.floats(s.theta_min - 0.3, s.theta_max + 0.3))
                       for s in m.specs])
    r = ArAcController(m).step(0.0, thetas)
    assert r.pressures == pytest.approx(_reference(m, thetas), rel=1e-12, abs=1e-15)
    assert np.all(np.isfinite(r.pressures))
    assert np.all((r.pressures >= 0.0) & (r.pressures <= m.p_max))


@st.composite
def topologies(draw):
    """Random valid hands: groups of 1-4 joints sharing an extensor, random ranges and Ac."""
    n_groups = draw(st.integers(1, 4))
    params = {'joints': [], 'actuators': [], 'p_max': draw(st.floats(0.05, 0.2))}
    for g in range(n_groups):
        size = draw(st.integers(1, 4))
        master = draw(st.integers(0, size - 1))
        ext = f'e{g}'
        for k in range(size):
            j = f'j{g}_{k}'
            params['joints'].append(j)
            params['actuators'].append(f'f{g}_{k}')
            lo = draw(st.floats(-3.0, 2.9))
            hi = draw(st.floats(lo + 0.05, 3.1))
            params.update({f'joint.{j}.flexor': f'f{g}_{k}', f'joint.{j}.extensor': ext,
                           f'joint.{j}.theta_min': lo, f'joint.{j}.theta_max': hi,
                           f'gains.{j}.p': draw(st.floats(0.0, 3.0)),
                           f'gains.{j}.i': draw(st.floats(0.0, 5.0)),
                           f'gains.{j}.d': draw(st.floats(0.0, 0.1))})
            if k == master:
                params[f'joint.{j}.ac'] = draw(st.floats(0.001, params['p_max']))
        params['actuators'].append(ext)
    return HandModel.from_parameters(params)


@settings(max_examples=80, deadline=None)
@given(m=topologies(), data=st.data(), mode=st.sampled_from(MODES))
def test_outputs_always_finite_and_within_limits(m, data, mode):
    c = ArAcController(m, ControllerConfig(mode=mode))
    angle = st.floats(-10.0, 10.0)
    for i in range(4):
        tg = [data.draw(angle) for _ in m.joints]
        me = [data.draw(angle) for _ in m.joints]
        r = c.step(0.01 * i, tg, me, 0.01 * i)
        assert np.all(np.isfinite(r.pressures))
        assert np.all((r.pressures >= 0.0) & (r.pressures <= m.p_max))
        assert np.all((r.ar >= 0.0) & (r.ar <= 1.0))


def test_unsaturated_pairs_keep_ar_and_ac():
    m = model('squse_hand')
    c = ArAcController(m)
    mid = np.array([(s.theta_min + s.theta_max) / 2 for s in m.specs])
    c.step(100.0, mid)
    r = c.step(101.0, mid)      # after every activation delay
    for g in m.groups:
        for k, f in zip(g.joints, g.flexors):
            pe, pf = r.pressures[g.extensor], r.pressures[f]
            assert pe + pf == pytest.approx(r.ac[k])
            assert pe / (pe + pf) == pytest.approx(r.ar[k])


def test_saturation_is_flagged_per_actuator_and_joint():
    """DIP almost fully flexed: eq. 17 asks P1 = Pe (1 - Ar1)/Ar1 >> p_max."""
    m = model('index_finger').with_spec('mp', delay=0.0)
    r = ArAcController(m).step(0.0, [-88 * DEG, -30 * DEG, -40 * DEG])
    assert r.saturated.tolist() == [True, False, False, False]
    assert r.pressures[0] == m.p_max
    assert r.joint_saturated.tolist() == [True, False, False]


def test_targets_outside_range_clamped_and_flagged():
    m = model('one_dof')
    r = ArAcController(m).step(0.0, [2.0])
    assert r.target_clamped.tolist() == [True]
    assert r.target[0] == pytest.approx(math.pi / 2)
    assert r.pressures == pytest.approx([0.0, 0.15])   # Ar = 1: all extensor


def _closed_loop(c, m, target, steps, plant_gain=1.0, dt=0.005, lag=0.05):
    """Close the loop on a first-order plant settling at plant_gain * (ideal angle of Ar)."""
    theta = 0.0
    for i in range(steps):
        t = i * dt
        r = c.step(t, [target], [theta], t)
        ar = r.ar[0]
        goal = plant_gain * ar_to_theta(ar, m.specs[0].theta_min, m.specs[0].theta_max)
        theta += (goal - theta) * dt / lag
    return theta, r


@pytest.mark.parametrize('mode', ['feedback', 'feedforward_feedback'])
def test_feedback_modes_remove_a_plant_gain_error(mode):
    """Where feedforward misses (plant gain 0.8), both feedback modes converge (eq. 6-7)."""
    m = model('one_dof')
    target = -30 * DEG
    ff, _ = _closed_loop(ArAcController(m), m, target, 2000, plant_gain=0.8)
    assert abs(ff - target) > 5 * DEG
    fb, r = _closed_loop(ArAcController(m, ControllerConfig(mode=mode)), m, target, 4000,
                         plant_gain=0.8)
    assert abs(fb - target) < 0.2 * DEG
    assert r.feedback and not r.stale


def test_feedback_as_written_holds_the_operating_point_in_the_integrator():
    """Check eq. 6-7 as written: at zero error u = PID(0) is the integral, ~ the target."""
    m = model('one_dof')
    c = ArAcController(m, ControllerConfig(mode='feedback'))
    _closed_loop(c, m, -30 * DEG, 4000)
    assert c.pid_states[0].i_term == pytest.approx(-30 * DEG, abs=0.3 * DEG)


def test_stale_measurement_falls_back_to_feedforward_and_holds_integrator():
    m = model('one_dof')
    c = ArAcController(m, ControllerConfig(mode='feedback', stale_timeout=0.1))
    _closed_loop(c, m, -30 * DEG, 1000, plant_gain=0.8)
    i_held = c.pid_states[0].i_term
    r = c.step(10.0, [-30 * DEG], [0.0], measured_stamp=9.8)   # 0.2 s old
    assert r.stale and not r.feedback
    assert np.isnan(r.measured[0]) and np.isnan(r.error[0])  # not shown as the angle
    ff = ArAcController(m).step(0.0, [-30 * DEG])
    assert r.pressures == pytest.approx(ff.pressures)
    r = c.step(10.1, [-30 * DEG], None)                         # no measurement at all
    assert r.stale
    assert c.pid_states[0].i_term == i_held
    r = c.step(10.105, [-30 * DEG], [-0.5], measured_stamp=10.105)
    assert r.feedback and not r.stale
    assert r.u[0] != pytest.approx(ff.u[0])


@pytest.mark.parametrize('policy, expect', [('vent', [0.0, 0.0]), ('hold', None)])
def test_other_stale_policies(policy, expect):
    m = model('one_dof')
    c = ArAcController(m, ControllerConfig(mode='feedback', stale_policy=policy))
    last = c.step(0.0, [-0.3], [0.0], 0.0).pressures
    r = c.step(1.0, [-0.3], [0.0], 0.0)
    assert r.stale
    assert r.pressures.tolist() == (expect if expect is not None else last.tolist())


def test_gain_change_takes_effect_next_cycle_without_bump():
    m = model('one_dof')
    c = ArAcController(m, ControllerConfig(mode='feedback'))
    for i in range(200):
        r1 = c.step(i * 0.005, [-0.5], [-0.4], i * 0.005)
    c.set_model(m.with_parameters({'gains.hinge.i': 5.0}))
    r2 = c.step(200 * 0.005, [-0.5], [-0.4], 200 * 0.005)
    # a bigger Ki grows the integral faster from the next cycle on, with no jump
    assert abs(r2.u[0] - r1.u[0]) < 0.02
    c.set_model(m.with_parameters({'gains.hinge.p': 3.0}))
    r3 = c.step(201 * 0.005, [-0.5], [-0.4], 201 * 0.005)
    assert abs(r3.u[0] - r2.u[0]) < 0.02


def test_live_ac_and_limits_apply_next_cycle():
    m = model('one_dof')
    c = ArAcController(m)
    assert c.step(0.0, [0.0]).pressures == pytest.approx([0.075, 0.075])
    c.set_model(m.with_parameters({'joint.hinge.ac': 0.2}))
    assert c.step(0.01, [0.0]).pressures == pytest.approx([0.1, 0.1])
    c.set_model(m.with_parameters({'joint.hinge.theta_min': -1.0, 'joint.hinge.theta_max': 1.0}))
    assert c.step(0.02, [0.5]).ar[0] == pytest.approx(0.75)


def test_topology_change_refused():
    c = ArAcController(model('one_dof'))
    with pytest.raises(ControllerError, match='topology'):
        c.set_model(model('index_finger'))


def test_mode_change_is_validated():
    c = ArAcController(model('one_dof'))
    with pytest.raises(ControllerError, match="mode = 'pid' must be one of"):
        c.set_config(ControllerConfig(mode='pid'))
    assert c.config.mode == 'feedforward'
    c.set_config(ControllerConfig(mode='feedback'))
    assert c.config.mode == 'feedback'


@pytest.mark.parametrize('kwargs, words', [
    ({'stale_timeout': 0.0}, 'stale_timeout = 0.0 s must be > 0'),
    ({'stale_policy': 'panic'}, "stale_policy = 'panic'"),
    ({'antiwindup': 'magic'}, "antiwindup = 'magic'"),
    ({'d_filter_tau': -1.0}, 'd_filter_tau = -1.0'),
])
def test_config_refusals(kwargs, words):
    with pytest.raises(ValueError, match=words):
        ControllerConfig(**kwargs).validate()


@pytest.mark.parametrize('targets, measured, words', [
    ([0.0, 0.0], None, r'targets: expected 1 values \(joints \[.hinge.\]\), got shape \(2,\)'),
    ([], None, 'got shape'),
    ([math.nan], None, r'targets\[hinge\] = nan is not finite'),
    ([0.0], [math.inf], r'measured\[hinge\] = inf is not finite'),
])
def test_bad_inputs_refused_and_state_kept(targets, measured, words):
    m = model('one_dof')
    c = ArAcController(m, ControllerConfig(mode='feedback'))
    c.step(0.0, [0.1], [0.0], 0.0)
    with pytest.raises(ControllerError, match=words):
        c.step(0.005, targets, measured, 0.005)
    r = c.step(0.005, [0.1], [0.0], 0.005)    # the refused cycle did not advance time
    assert r.feedback


def test_time_going_backwards_is_refused():
    c = ArAcController(model('one_dof'))
    c.step(1.0, [0.0])
    with pytest.raises(ControllerError, match='backwards'):
        c.step(0.5, [0.0])


def test_step_result_arrays_match_the_cycle_values_and_are_read_only():
    m = model('squse_hand')
    c = ArAcController(m, ControllerConfig(mode='feedforward_feedback'))
    t = targets_of(m)
    c.step(0.0, t, t, 0.0)
    r = c.step(0.01, t, t + 0.05, 0.01)
    assert isinstance(r.pressures, np.ndarray) and r.pressures.dtype == float
    assert r.pressures is r.pressures                   # built once, then kept
    assert r.pressures.tolist() == list(r.pressure_values)
    assert r.saturated.dtype == bool and r.any_saturated == bool(r.saturated.any())
    assert r.target.shape == r.u.shape == r.active.shape == (len(m.joints),)
    assert r.pressures.shape == (len(m.actuators),)
    assert r.feedback and not r.stale and not r.waiting
    with pytest.raises(AttributeError, match='read-only'):
        r.stale = True
    assert 'StepResult(t=0.01, pressures=' in repr(r)


@pytest.mark.parametrize('kind', ['list', 'tuple', 'array', 'ints'])
def test_inputs_of_any_sequence_type_give_the_same_cycle(kind):
    m = model('index_finger')
    convert = {'list': list, 'tuple': tuple, 'array': np.array,
               'ints': lambda v: [int(round(x)) for x in v]}[kind]
    t = targets_of(m)
    if kind == 'ints':
        t = np.round(t)
    want = ArAcController(m).step(1.0, np.array(t, dtype=float)).pressures.tolist()
    assert ArAcController(m).step(1.0, convert(t)).pressures.tolist() == want
