"""The paper's claims on every seed of one reproduce run, their causes, and the tools."""

import math

from agonist_ros.core.controller import ArAcController, ControllerConfig
from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import load_parameters
from agonist_ros.experiments import analysis, baselines, metrics, protocols, reproduce
import numpy as np
import pytest


def _all(values):
    return bool(np.all(np.asarray(values)))


# -- the claims, on every seed -----------------------------------------------------------------
@pytest.mark.slow
def test_every_claim_of_the_report_holds_on_every_seed(reproduction):
    claims = reproduction['claims']
    assert len(claims) >= 30
    seeds = len(reproduction['seeds'])
    assert seeds == reproduce.DEFAULT_SEEDS >= 10
    failing = [c.key for c in claims if not _all(c.holds)]
    assert not failing, failing
    report = (reproduction['out'] / 'report.md').read_text()
    for c in claims:
        assert c.text.replace('|', '\\|') in report
    assert report.count(f'| {seeds} / {seeds} |') == sum(len(c.holds) == seeds for c in claims)


@pytest.mark.slow
def test_sweep_is_linear_and_independent_of_ac_above_p_bar(reproduction):
    m = reproduction['feedforward']['variants']['model']
    assert len(m['r2']) == len(reproduction['seeds'])
    assert _all(m['r2'] >= 0.98)
    assert _all(m['dev_015_02_mid'] <= 3.0)             # Ar 0.2-0.8
    assert _all(m['dev_01_015'] > 5.0)                  # Ac 0.1 is below P-bar
    assert _all(m['p_bar'] > 0.1)


@pytest.mark.slow
def test_p_bar_is_the_rubber_threshold(reproduction):
    v = reproduction['feedforward']['variants']
    # without the threshold (b scaled with P, or eq. 26) Ac 0.1 behaves like Ac 0.15
    for name in ('b scaled with P', 'linear force'):
        assert _all(v[name]['p_bar'] < 0.1), name
        assert _all(v[name]['dev_01_015'] < 2.0), name


@pytest.mark.slow
def test_feedforward_error_is_outward_on_both_sides(reproduction):
    v = reproduction['feedforward']['variants']
    ff = v['model']['ff_error']
    for tg in (-30.0, -60.0):
        for ac in (0.15, 0.2):
            assert _all(np.abs(ff[(tg, ac)]) >= 2.0)    # the paper's error remains
    d = v['model']['decomposition']
    assert _all(d[30.0]['outward'] > 0) and _all(d[60.0]['outward'] > 0)
    assert _all(d[60.0]['outward'] > np.abs(d[60.0]['shift']))
    # with equal arms the outward part stays; with b scaled with P it is gone
    assert _all(v['symmetric arms']['decomposition'][60.0]['outward'] > 10.0)
    assert _all(np.abs(v['b scaled with P']['decomposition'][60.0]['outward']) < 5.0)


@pytest.mark.slow
def test_square_root_balance_explains_the_symmetric_joint(reproduction):
    p = reproduction['proposition']
    assert p['linearity_residual'] < 1e-9 and p['ac_spread'] < 1e-9
    assert p['D_deg'] == pytest.approx(p['D_formula_deg'], abs=0.01)
    assert abs(p['D_deg'] - 90.0) > 20.0                 # eq. 39's D = 90 deg does not hold
    assert p['stop_ar'][0] > 0.05 and p['stop_ar'][1] < 0.95
    assert p['sqrt_balance_residual_deg'] < 1e-6
    for tg, err in p['sqrt_balance_error_deg'].items():
        assert err * tg > 0                              # outward, on both sides


@pytest.mark.slow
def test_pid_removes_the_error_and_friction_leaves_the_residual(reproduction):
    r = reproduction['pid_steps']
    for tg in (-60.0, -30.0, 30.0, 60.0):
        for ac in (0.15, 0.2):
            assert _all(np.abs(r['metrics'][(tg, ac, 'feedback')]['error_deg']) <= 1.0)
    res = r['residual']
    for tg in (-30.0, -60.0):
        assert _all(res['no friction'][tg] < 0.05)
        assert _all(res['model'][tg] > 2.0 * res['no friction'][tg])


@pytest.mark.slow
def test_stiffness_is_set_by_ac_and_feedback_rejects_a_torque(reproduction):
    s = reproduction['stiffness']
    k0 = s['k'][:, s['angles'].index(0.0)]               # (Ac, seed) at 0 deg
    assert _all(np.abs(k0[2] / k0[0] - 2.0) <= 0.1)      # Ac 0.2 vs 0.1
    assert _all(np.abs(k0[1] / k0[0] - 1.5) <= 0.075)
    assert _all(np.abs(k0 / s['eq29_tangent'][:, 2, None] - 1.0) <= 0.10)
    for ac in (0.1, 0.15, 0.2):
        for mode in ('feedback', 'feedforward_feedback'):
            assert _all(np.abs(s['torque_step'][(ac, mode)]['final']) <= 1.5)
        assert _all(s['torque_step'][(ac, 'feedforward')]['final'] > 5.0)


@pytest.mark.slow
def test_tracking_and_baselines(reproduction):
    t = reproduction['tracking']
    s = t['sines']
    assert _all(s[('Ar/Ac feedback', 0.5)]['gain'] < 0.7)
    assert _all(s[('Ar/Ac feedback', 0.5)]['phase_deg'] < -45.0)
    for hz in t['hz']:
        assert _all(s[('Ar/Ac feedforward_feedback', hz)]['rms_deg'] <
                    s[('Ar/Ac feedback', hz)]['rms_deg'])
        assert _all(np.abs(s[('pressure_pid', hz)]['rms_deg'] -
                           s[('Ar/Ac feedback, tuned', hz)]['rms_deg']) <= 0.1)
    st = t['steps']
    assert _all(st[('single_muscle_pid', 'torque')]['peak'] >=
                2.0 * st[('Ar/Ac feedback', 'torque')]['peak'])


@pytest.mark.slow
def test_finger_claims_on_every_seed(reproduction):
    f = reproduction['finger']
    ff = f['ff']
    assert _all(ff[0.0][:, 0] > 5.0) and _all(ff[0.5][:, 0] > 5.0)      # DIP less flexed
    assert _all(ff[0.0][:, 1] > 0.0)                                     # PIP, no delay
    assert _all(ff[0.0][:, 2] < 0.0) and _all(ff[0.5][:, 2] < 0.0)      # MP more flexed
    benefit = np.abs(ff[0.0]) - np.abs(ff[0.5])
    assert _all(benefit[:, :2] > 0.0)                                    # the delay helps
    for mode, err in f['fb'].items():
        assert _all(np.abs(err) <= 2.0), mode
    short, long = (f['extensor'][x][0.0] for x in (min(f['extensor']), max(f['extensor'])))
    assert _all(long[:, :2] > short[:, :2])             # longer extensor: less flexed


@pytest.mark.slow
def test_the_delay_benefit_is_friction_and_the_interruption_a_transient(reproduction):
    d = reproduction['delay']
    for name in ('no friction', 'growing flexor arms, no friction'):
        assert _all(np.abs(d[name]['benefit']) < 0.01), name
    flexed = d['model']['most_flexed']
    assert _all(flexed[0.0][:, 0] > flexed[0.5][:, 0] + 30.0)   # DIP flexes less on the way
    assert np.array_equal(d['venting 3x slower']['error'][0.5], d['model']['error'][0.5])


@pytest.mark.slow
def test_calibration_on_every_robot(reproduction):
    c = reproduction['calibration']
    for tg in (-30.0, -60.0):
        assert _all(c['one_dof_after'][tg] <= c['one_dof_before'][tg] / 3.0)
    for key in ('finger_no_delay', 'finger_delay'):
        assert _all(np.abs(c[key]['after']) <= 1.5), key


@pytest.mark.slow
def test_reproduce_writes_every_figure_and_the_calibrated_files(reproduction):
    out = reproduction['out']
    names = {'fig8_ar_vs_angle', 'fig9_ac_curves', 'fig10_step_30', 'fig11_step_60',
             'fig13_dip', 'fig14_pip', 'fig15_mp', 'ff_error_ablation', 'stiffness',
             'torque_step', 'tracking_05hz', 'mp_delay_mechanism'}
    assert names <= set(reproduction['figures'])
    for name in names:
        assert (out / f'{name}.png').stat().st_size > 5000, name
    for name in ('calibrated_one_dof.yaml', 'calibrated_index_finger.yaml',
                 'calibrated_index_finger_no_delay.yaml'):
        HandModel.from_parameters(load_parameters(str(out / name)))


# -- tools ---------------------------------------------------------------------------------------
def test_held_feedforward_trials_give_the_same_run():
    """Feedforward trials held while their target is fixed: bit-identical to stepping them."""
    finger = protocols.load_config('index_finger')
    one = protocols.load_config('one_dof')

    def torque(t):
        return np.array([[0.0], [0.0], [0.005 if t >= 0.4 else 0.0]])
    for hold in (True, False):
        ctrls = [protocols.controller_for(finger, mode='feedforward', delay=d)
                 for d in (0.5, 0.0)]
        targets = np.radians([[-25.0, -30.0, -40.0], [-10.0, -20.0, -30.0]])
        a = protocols.run_batch(finger, ctrls, targets, [0, 1], 1.5, hold_feedforward=hold)
        ctrls = [protocols.controller_for(one, mode=m, ac=ac) for m, ac in
                 (('feedforward', 0.15), ('feedback', 0.15), ('feedforward', 0.2))]
        b = protocols.run_batch(one, ctrls, np.radians([[-30.0], [-60.0], [20.0]]), [3, 4, 5],
                                1.0, torque=torque, hold_feedforward=hold)
        if hold:
            held = (a, b)
    assert np.array_equal(held[0].theta, a.theta)
    assert np.array_equal(held[0].commands, a.commands)
    assert np.array_equal(held[1].theta, b.theta)
    assert b.theta[2, -1, 0] > b.theta[2, b.t <= 0.4][-1, 0]      # the torque acted


def test_sinusoid_and_torque_cases_reach_the_plant():
    steps = protocols.run_cases('one_dof', [
        {'mode': 'feedforward', 'ac': 0.15, 'target_deg': 0.0, 'sine_hz': 0.5,
         'sine_amp_deg': 20.0},
        {'mode': 'feedforward', 'ac': 0.15, 'target_deg': 0.0, 'torque': 0.01,
         'torque_at': 1.0}], [0], 2.0)
    r = steps.result
    sine, torque = steps.select(sine_hz=0.5)[0], steps.select(torque=0.01)[0]
    assert np.degrees(r.targets[sine, :, 0]).max() == pytest.approx(20.0, abs=0.01)
    before = r.theta[torque, r.t <= 1.0][-1, 0]
    assert r.theta[torque, -1, 0] - before > math.radians(5.0)     # pushed towards extension


def test_pressure_pid_is_the_ar_ac_feedback_law_with_scaled_gains():
    params = protocols.load_config('one_dof')
    model = HandModel.from_parameters(params)
    ac = 0.15
    ctrl = ArAcController(model.with_parameters({'joint.hinge.ac': ac}),
                          ControllerConfig(mode='feedback'))
    spec = model.specs[0]
    gains = (model.specs[0].gains.p, model.specs[0].gains.i, model.specs[0].gains.d)
    pid = baselines.BaselineBatch('pressure_pid', model, 1, baselines.equivalent_gains(
        gains, ac, spec.theta_min, spec.theta_max), ac=ac)
    rng = np.random.default_rng(1)
    for k in range(400):
        t = k * 0.005
        target = -0.5 if k < 200 else 0.4
        meas = 0.3 * math.sin(3.0 * t) + 0.01 * rng.standard_normal()
        expected = ctrl.step(t, [target], [meas], t - 0.002).pressures
        got = pid.step_batch(t, np.array([[target]]), np.array([[meas]]), t - 0.002)[0]
        assert got == pytest.approx(expected, abs=1e-12), k


def test_single_muscle_pid_drives_one_muscle_and_vents_without_measurement():
    model = HandModel.from_parameters(protocols.load_config('one_dof'))
    f, e = model.actuator_index('flexor'), model.actuator_index('extensor')
    pid = baselines.BaselineBatch('single_muscle_pid', model, 2, (0.5, 0.0, 0.0))
    for t in (0.0, 0.005):                  # the first update has no dt: it outputs 0
        out = pid.step_batch(t, np.array([[-0.5], [0.5]]), np.array([[0.0], [0.0]]), t)
    assert out[0, f] == pytest.approx(0.2) and out[0, e] == 0.0    # flex: flexor, clamped
    assert out[1, e] == pytest.approx(0.2) and out[1, f] == 0.0
    stale = pid.step_batch(1.0, np.array([[-0.5], [0.5]]), None, None)
    assert np.all(stale == 0.0)
    with pytest.raises(ValueError, match='one antagonistic pair'):
        baselines.BaselineBatch('pressure_pid', HandModel.from_parameters(
            protocols.load_config('index_finger')), 1, (0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match='baseline mode'):
        baselines.BaselineBatch('bang_bang', model, 1, (0.1, 0.0, 0.0))


def test_sine_response_recovers_gain_and_phase():
    t = np.linspace(0.0, 12.0, 2401)
    theta = 0.1 + 0.7 * 0.3 * np.sin(2 * math.pi * 0.5 * t - math.radians(40.0))
    fit = metrics.sine_response(t, theta, 0.1, 0.3, 0.5, start=2.0)
    assert fit['gain'] == pytest.approx(0.7, abs=1e-3)
    assert fit['phase_deg'] == pytest.approx(-40.0, abs=0.1)
    with pytest.raises(ValueError, match='no whole period'):
        metrics.sine_response(t[:100], theta[:100], 0.1, 0.3, 0.05)


def test_differential_stiffness_cancels_a_friction_offset():
    k, friction = 0.05, 0.0012
    torques = (0.004, 0.008)
    deflections = [(tq - friction) / k for tq in torques]      # each stops short by tau_f / k
    assert float(metrics.differential_stiffness(torques, deflections)) == pytest.approx(k)
    assert np.isinf(metrics.differential_stiffness(torques, (0.0, 0.0)))
    assert metrics.spread([1.0, float('nan'), 3.0]) == (2.0, 1.0, 3.0)
    assert metrics.fmt_spread([1.0, 2.0], 1, 'deg') == '1.5 [1.0, 2.0] deg'


def test_step_metrics_of_a_first_order_response():
    t = np.linspace(0, 5, 501)
    theta = -0.5 * (1 - np.exp(-t / 0.5))
    m = analysis.step_metrics(t, theta, -0.5)
    assert m['rise_time'] == pytest.approx(0.5 * math.log(9), abs=0.02)
    assert m['overshoot_pct'] == 0.0
    assert abs(m['steady_error']) < 1e-3
    assert metrics.iae(t, theta, -0.5) == pytest.approx(0.5 * 0.5, rel=0.02)


def test_reproduce_help_and_refusals(capsys, tmp_path):
    with pytest.raises(SystemExit):
        reproduce.main(['--help'])
    text = capsys.readouterr().out
    for word in ('--seeds', '--first-seed', '--quick', '--only', '--jobs', '--out', 'Ar sweep'):
        assert word in text
    with pytest.raises(SystemExit):
        reproduce.main(['--out', str(tmp_path), '--only', 'nonsense'])
    assert 'unknown experiment' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(['--out', str(tmp_path), '--seeds', '0'])
    assert 'seeds = 0 must be >= 1' in capsys.readouterr().err


@pytest.mark.slow
def test_worker_processes_do_not_change_the_results(tmp_path):
    quiet = {'log': lambda *a, **k: None, 'only': ['proposition', 'delay'], 'seeds': 1}
    one = reproduce.run(str(tmp_path / 'one'), jobs=1, **quiet)
    two = reproduce.run(str(tmp_path / 'two'), jobs=2, **quiet)
    assert one['proposition'] == two['proposition']
    for name, v in one['delay'].items():
        for d in (0.0, 0.5):
            assert np.array_equal(v['error'][d], two['delay'][name]['error'][d]), name
    assert (tmp_path / 'two' / 'mp_delay_mechanism.png').exists()


def test_reproduce_runs_one_experiment(tmp_path):
    res = reproduce.run(str(tmp_path), seeds=1, only=['proposition'], log=lambda *a, **k: None)
    assert [c.key for c in res['claims']] == ['prop_linear', 'prop_d', 'prop_sqrt']
    assert 'D of eq. 39-40' in (tmp_path / 'report.md').read_text()
