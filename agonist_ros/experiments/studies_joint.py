"""
The 1-DOF joint's experiments of ``reproduce``.

Each is a function of a :class:`Context` that returns its numbers (per seed: arrays with one
value per seed, in the context's seed order) and writes its figures.

* :func:`feedforward` (sections 4.2, 5.2, 5.4): the Ar sweep, P-bar and the feedforward
  steady-state errors on both sides of 0 deg, for every ablation variant;
* :func:`pid_steps` (5.2-5.4): the step responses in every mode, and the PID's residual per
  variant;
* :func:`proposition` (3.6): eq. 40 in the linearised ideal joint, D of eq. 39 as a number,
  and the closed form of the same balance under eq. 25;
* :func:`stiffness` (beyond the paper): static stiffness against eq. 29, the torque step;
* :func:`tracking` (beyond the paper): sinusoids in every mode and the baselines, whose gains
  are tuned by one rule (:func:`tune_baselines`).
"""

from dataclasses import dataclass, field
import math
import os
from typing import Any, Callable, Dict, List, Tuple

from agonist_ros.core.hand import HandModel
from agonist_ros.experiments import analysis, metrics, plots, protocols
from agonist_ros.experiments.ablation import VARIANTS
from agonist_ros.experiments.baselines import BASELINE_MODES, equivalent_gains
from agonist_ros.sim import muscle
from agonist_ros.sim.plant import BatchPlant
import numpy as np

#: Table 5 (p, i, d), the paper's gains for every Ar/Ac feedback run.
TABLE5 = (0.51, 1.85, 0.03)
#: Step targets (deg): the paper's two, and their mirror images on the extension side.
STEP_TARGETS = (-60.0, -30.0, 30.0, 60.0)
#: Activities of the paper (MPa): the sweep's three, the steps' two.
SWEEP_ACS = (0.1, 0.15, 0.2)
STEP_ACS = (0.15, 0.2)
ARAC_MODES = ('feedforward', 'feedback', 'feedforward_feedback')
#: Within this Ar range neither muscle of the pair is near its free contraction.
MID_AR = (0.2, 0.8)
#: The dry friction off (the stiffness of the muscles alone).
NO_DRY_FRICTION = {'coulomb': 0.0, 'finger_coulomb': 0.0, 'muscle_friction': 0.0}
#: The ideal joint of the proof (section 3.6).
IDEAL = {'force_law': 'linear', 'identical_muscles': True, 'flexor_arm_ratio': 1.0,
         'coulomb': 0.0, 'muscle_friction': 0.0, 'variation': 0.0}
SYMMETRIC_TONDU = dict(IDEAL, force_law='tondu')


@dataclass
class Context:
    """Where a study writes, on which seeds, and how it reports progress."""

    out: str
    seeds: Tuple[int, ...]
    log: Callable[[str], None] = print
    figures: Dict[str, str] = field(default_factory=dict)

    def figure(self, name: str) -> str:
        """Return the path of figure ``name`` (PNG in ``out``) and remember it."""
        path = os.path.join(self.out, f'{name}.png')
        self.figures[name] = path
        return path


def _deg(x):
    return np.degrees(np.asarray(x, dtype=float))


def _per_seed(steps: protocols.StepSet, values, **match) -> np.ndarray:
    """Return ``values[i]`` of the trials matching ``match``, one per seed, in seed order."""
    idx = steps.select(**match)
    if len(idx) != len(steps.seeds()):
        raise ValueError(f'{match}: {len(idx)} trials for {len(steps.seeds())} seeds')
    return np.asarray([values[i] for i in idx])


# -- feedforward: sweep, P-bar, steady-state errors, per variant ------------------------------
def _sweep_numbers(sw: protocols.SweepResult) -> Dict[str, np.ndarray]:
    a15, a20, a10 = (list(sw.acs).index(a) for a in (0.15, 0.2, 0.1))
    mid = (sw.ar >= MID_AR[0] - 1e-9) & (sw.ar <= MID_AR[1] + 1e-9)
    k = range(sw.theta.shape[1])
    th = sw.theta
    return {
        'r2': np.array([analysis.r_squared(sw.ar, th[a15, s], sw.theta_min, sw.theta_max)
                        for s in k]),
        'dev_015_02': _deg([np.max(np.abs(th[a15, s] - th[a20, s])) for s in k]),
        'dev_015_02_mid': _deg([np.max(np.abs(th[a15, s, mid] - th[a20, s, mid])) for s in k]),
        'dev_015_02_worst_ar': np.array([sw.ar[np.argmax(np.abs(th[a15, s] - th[a20, s]))]
                                         for s in k]),
        'dev_01_015': _deg([np.max(np.abs(th[a10, s] - th[a15, s])) for s in k]),
    }


def _ff_errors(steps: protocols.StepSet) -> Dict[Tuple[float, float], np.ndarray]:
    fin = _deg(steps.result.final(0.5)[:, 0])
    return {(tg, ac): _per_seed(steps, fin, protocol='step', target_deg=tg, ac=ac) - tg
            for tg in STEP_TARGETS for ac in STEP_ACS}


def decompose(errors: Dict[Tuple[float, float], np.ndarray], ac: float = 0.15):
    """
    Split the feedforward errors at +-a into an outward and a shift part, per seed (deg).

    ``outward = (e(+a) - e(-a)) / 2`` (> 0: both steady states beyond their targets, away
    from 0 deg, what a balance steeper than eq. 5 gives) and ``shift = (e(+a) + e(-a)) / 2``
    (< 0: both towards flexion, what a dominant flexor gives).
    """
    out = {}
    for a in (30.0, 60.0):
        plus, minus = errors[(a, ac)], errors[(-a, ac)]
        out[a] = {'outward': 0.5 * (plus - minus), 'shift': 0.5 * (plus + minus)}
    return out


def seeds_for(ctx: Context, overrides) -> Tuple[int, ...]:
    """Return the seeds to run a feedforward variant on: one if it has no spread."""
    return ctx.seeds[:1] if overrides.get('variation', None) == 0.0 else ctx.seeds


def _feedforward_variant(ctx: Context, overrides) -> Dict[str, Any]:
    """Run the sweep and the feedforward steps of one variant (seeds: :func:`seeds_for`)."""
    cases = protocols.sweep_cases(SWEEP_ACS) + protocols.step_cases(
        STEP_TARGETS, STEP_ACS, ('feedforward',))
    seeds = seeds_for(ctx, overrides)
    steps = protocols.run_cases('one_dof', cases, seeds, 10.0, overrides, record_every=20)
    sw = protocols.sweep_result(steps, protocols.load_config('one_dof'))
    res = _sweep_numbers(sw)
    res['p_bar'] = protocols.p_bar(seeds=seeds, sim_overrides=overrides)
    res['ff_error'] = _ff_errors(steps)
    res['decomposition'] = decompose(res['ff_error'])
    return res, sw


def feedforward(ctx: Context) -> Dict[str, Any]:
    """Sweep (Figs. 8-9), P-bar, feedforward errors at +-30/+-60 deg, every variant."""
    out: Dict[str, Any] = {'variants': {}}
    for v in VARIANTS:
        ctx.log(f'  variant {v.name}: sweep 19 angles x 3 Ac, feedforward steps +-30/+-60')
        res, sw = _feedforward_variant(ctx, v.overrides)
        out['variants'][v.name] = res
        if v.name == 'model':
            out['sweep'] = sw
            plots.fig8(sw, 1, ctx.figure('fig8_ar_vs_angle'))
            plots.fig9(sw, ctx.figure('fig9_ac_curves'))
    plots.ff_error_figure(out['variants'], STEP_TARGETS, ctx.figure('ff_error_ablation'))
    return out


# -- PID steps ---------------------------------------------------------------------------------
def _metrics_table(steps: protocols.StepSet) -> Dict[Tuple, Dict[str, np.ndarray]]:
    r = steps.result
    per_trial = [analysis.step_metrics(r.t, r.theta[i, :, 0], math.radians(lab['target_deg']))
                 for i, lab in enumerate(steps.labels)]
    table = {}
    for tg in STEP_TARGETS:
        for ac in STEP_ACS:
            for mode in ARAC_MODES:
                if not steps.select(target_deg=tg, ac=ac, mode=mode):
                    continue
                rows = _per_seed(steps, per_trial, target_deg=tg, ac=ac, mode=mode)
                entry = {key: np.array([m[key] for m in rows]) for key in rows[0]}
                entry['error_deg'] = _deg(-entry['steady_error'])
                table[(tg, ac, mode)] = entry
    return table


def _residual(steps: protocols.StepSet) -> Dict[float, np.ndarray]:
    """Mean |error| over t >= 5 s of the paper's PID steps at Ac 0.15, per seed (deg)."""
    r = steps.result
    late = r.t >= 5.0
    err = _deg(np.mean(np.abs(r.theta[:, late, 0] - r.targets[:, late, 0]), axis=1))
    return {tg: _per_seed(steps, err, target_deg=tg, ac=0.15, mode='feedback')
            for tg in (-30.0, -60.0)}


def pid_steps(ctx: Context) -> Dict[str, Any]:
    """Run the steps in every mode (Figs. 10-11, the extension side); PID residual per variant."""
    ctx.log('  steps +-30/+-60 deg: feedforward and feedback at Ac 0.15/0.2, '
            'feedforward_feedback at 0.15')
    cases = protocols.step_cases(STEP_TARGETS, STEP_ACS, ('feedforward', 'feedback')) + \
        protocols.step_cases(STEP_TARGETS, (0.15,), ('feedforward_feedback',))
    steps = protocols.run_cases('one_dof', cases, ctx.seeds)
    trial = ctx.seeds[min(2, len(ctx.seeds) - 1)]       # the paper shows its third trial
    for tg, name in ((-30.0, 'fig10_step_30'), (-60.0, 'fig11_step_60')):
        plots.step_figure(steps, tg, ctx.figure(name), seed=trial)
    out = {'metrics': _metrics_table(steps), 'figure_seed': trial,
           'residual': {'model': _residual(steps)}}
    for v in VARIANTS[1:]:
        ctx.log(f'  PID residual, variant {v.name}')
        out['residual'][v.name] = _residual(protocols.step_response(
            targets_deg=(-30.0, -60.0), acs=(0.15,), modes=('feedback',), seeds=ctx.seeds,
            sim_overrides=v.overrides))
    return out


# -- the proposition ----------------------------------------------------------------------------
def _equilibria(ars, ac: float, overrides, seconds: float = 15.0) -> np.ndarray:
    plant = BatchPlant.from_config('one_dof', seeds=[0] * len(ars), **overrides)
    f, e = (plant.model.actuator_index(plant.model.specs[0].flexor),
            plant.model.actuator_index(plant.model.specs[0].extensor))
    cmd = np.zeros((len(ars), 2))
    cmd[:, e], cmd[:, f] = np.asarray(ars) * ac, (1.0 - np.asarray(ars)) * ac
    plant.set_commands(cmd)
    plant.advance(seconds)
    return plant.theta[:, 0]


def balance_scales(overrides=None) -> Dict[str, float]:
    """
    Return D of the linearised balance and D_T of eq. 25's, rad (mean muscle, extensor arm).

    Linear law (eq. 26): ``theta = D (2 Ar - 1)``, ``D = (eps_max - eps_bar) x0 / r``.
    Eq. 25, both muscles taut, equal arms: ``b`` cancels, ``Pe (1 - beta eps_e)^2 = Pf (1 -
    beta eps_f)^2``, so ``theta = D_T (sqrt(Ar) - sqrt(1 - Ar)) / (sqrt(Ar) + sqrt(1 - Ar))``
    with ``D_T = (1 - beta eps_bar) x0 / (beta r)``.
    """
    plant = BatchPlant.from_config('one_dof', **dict(SYMMETRIC_TONDU, **(overrides or {})))
    lay, p = plant.layout, plant.params
    x0, r = float(lay.length.mean()), float(np.abs(lay.arms).min())
    eps_max, eps_bar = float(lay.contraction.mean()), p.pre_contraction
    beta = float(plant.coef.beta.mean())
    return {'D': (eps_max - eps_bar) * x0 / r, 'D_T': (1.0 - beta * eps_bar) * x0 / (beta * r)}


def sqrt_balance(ar, d_t: float):
    """Return eq. 25's symmetric balance ``D_T (sqrt Ar - sqrt(1-Ar)) / (sqrt Ar + ...)``."""
    a, b = np.sqrt(ar), np.sqrt(1.0 - np.asarray(ar))
    return d_t * (a - b) / (a + b)


def proposition(ctx: Context) -> Dict[str, Any]:
    """Eq. 40 and D (eq. 39) in the ideal joint; eq. 25's balance in the symmetric joint."""
    ars = np.linspace(0.2, 0.8, 7)
    lin = {ac: _equilibria(ars, ac, IDEAL) for ac in SWEEP_ACS}
    slope, offset = np.polyfit(ars, lin[0.15], 1)
    scales = balance_scales()
    tondu = _equilibria(ars, 0.15, SYMMETRIC_TONDU)
    half = math.pi / 2.0
    return {
        'D_deg': math.degrees(slope / 2.0), 'D_formula_deg': math.degrees(scales['D']),
        'offset_deg': math.degrees(offset + slope / 2.0),
        'linearity_residual': float(np.max(np.abs(np.polyval((slope, offset), ars) - lin[0.15]))),
        'ac_spread': float(max(np.max(np.abs(lin[a] - lin[0.15])) for a in SWEEP_ACS)),
        'stop_ar': (0.5 - half / (2 * scales['D']), 0.5 + half / (2 * scales['D'])),
        'D_T_deg': math.degrees(scales['D_T']),
        'sqrt_balance_residual_deg': float(np.max(np.abs(_deg(
            sqrt_balance(ars, scales['D_T']) - tondu)))),
        'sqrt_balance_error_deg': {tg: float(math.degrees(sqrt_balance(
            (math.radians(tg) + half) / math.pi, scales['D_T'])) - tg) for tg in STEP_TARGETS},
    }


# -- stiffness --------------------------------------------------------------------------------
STIFF_ANGLES = (-60.0, -30.0, 0.0, 30.0, 60.0)
STIFF_TORQUES = (0.001, 0.002)          # N m: two of one sign, both signs
TORQUE_STEP = 0.01                      # N m, towards extension
TORQUE_TARGET = -30.0                   # deg


def eq29_stiffness(ac: float, ar: float, linearised_at: float = 0.0) -> float:
    """
    Return eq. 29's joint stiffness, N m/rad: ``sum r_i^2 k_i`` with ``k = beta P / x0``.

    ``beta`` is the slope of eq. 25 linearised at the contraction ``linearised_at`` (0: the
    paper's Taylor series at eps = 0, eq. 26; the pre-contraction: the tangent where the
    muscles sit at mid-range), for the config's nominal muscles and arms (no spread).
    """
    plant = BatchPlant.from_config('one_dof', variation=0.0)
    model, lay = plant.model, plant.layout
    spec = model.specs[0]
    pressures = np.zeros(len(model.actuators))
    pressures[model.actuator_index(spec.extensor)] = ar * ac
    pressures[model.actuator_index(spec.flexor)] = (1.0 - ar) * ac
    coef = muscle.MuscleCoefficients(plant.coef.gain[0], plant.coef.beta[0],
                                     plant.coef.rubber[0])
    k = muscle.stiffness(pressures, linearised_at, coef) / lay.length
    return float(np.sum(lay.arms[:, 0] ** 2 * k))


def _static_stiffness(ctx: Context) -> Dict[str, Any]:
    """
    Return k (Ac, angle, seed) N m/rad and the resting angles (deg), dry friction off.

    Per sign, k from the two torques of that sign (:func:`metrics.differential_stiffness`);
    a sign whose torque pushes the joint onto a stop (or that starts there) is left out; k
    is the mean of the signs left, NaN if none.
    """
    spec = HandModel.from_parameters(protocols.load_config('one_dof')).specs[0]
    levels = STIFF_TORQUES + tuple(-x for x in STIFF_TORQUES)
    cases = [{'mode': 'feedforward', 'ac': ac, 'target_deg': a, 'torque': tq, 'torque_at': 3.0}
             for ac in SWEEP_ACS for a in STIFF_ANGLES for tq in levels]
    steps = protocols.run_cases('one_dof', cases, ctx.seeds, 5.0, NO_DRY_FRICTION,
                                record_every=20)
    r = steps.result
    rest = r.theta[:, r.t <= 3.0][:, -1, 0]
    final = r.final(0.2)[:, 0]
    free = (np.minimum(rest, final) > spec.theta_min + 1e-3) & \
        (np.maximum(rest, final) < spec.theta_max - 1e-3)
    k = np.full((len(SWEEP_ACS), len(STIFF_ANGLES), len(ctx.seeds)), np.nan)
    angle = np.full_like(k, np.nan)
    for a, ac in enumerate(SWEEP_ACS):
        for j, tg in enumerate(STIFF_ANGLES):
            def get(values, tq):
                return _per_seed(steps, values, ac=ac, target_deg=tg, torque=tq)
            per_sign = []
            for sign in (1.0, -1.0):
                tqs = tuple(sign * x for x in STIFF_TORQUES)
                ok = np.all([get(free, x) for x in tqs], axis=0)
                kk = metrics.differential_stiffness(tqs, [get(final - rest, x) for x in tqs])
                per_sign.append(np.where(ok, kk, np.nan))
            both = np.array(per_sign)
            count = np.sum(~np.isnan(both), axis=0)
            k[a, j] = np.where(count > 0, np.nansum(both, axis=0) / np.maximum(count, 1), np.nan)
            angle[a, j] = _deg(get(rest, STIFF_TORQUES[0]))
    return {'k': k, 'rest_deg': angle}


def _torque_step(ctx: Context) -> Dict[Tuple[float, str], Dict[str, np.ndarray]]:
    cases = [{'mode': m, 'ac': ac, 'target_deg': TORQUE_TARGET, 'torque': TORQUE_STEP,
              'torque_at': 3.0} for ac in SWEEP_ACS for m in ARAC_MODES]
    steps = protocols.run_cases('one_dof', cases, ctx.seeds, 8.0)
    out = _deflections(steps)
    plots.torque_figure(steps, ctx.figure('torque_step'), seed=ctx.seeds[0])
    return {(lab['ac'], lab['mode']): v for lab, v in out}


def _deflections(steps: protocols.StepSet, t_on: float = 3.0):
    """Return [(case label, {'peak', 'final'} per seed, deg)] of the torque-step cases."""
    r = steps.result
    pre = r.theta[:, (r.t > t_on - 0.5) & (r.t <= t_on), 0].mean(axis=1)
    peak = _deg((r.theta[:, r.t > t_on, 0] - pre[:, None]).max(axis=1))
    final = _deg(r.final(0.5)[:, 0] - pre)
    rows, seen = [], []
    for lab in steps.labels:
        key = {k: v for k, v in lab.items() if k != 'seed'}
        if 'torque' not in key or key in seen:
            continue
        seen.append(key)
        match = {k: v for k, v in key.items() if not isinstance(v, (tuple, list))}
        rows.append((key, {'peak': _per_seed(steps, peak, **match),
                           'final': _per_seed(steps, final, **match)}))
    return rows


def stiffness(ctx: Context) -> Dict[str, Any]:
    """Measure static stiffness vs eq. 29 (several angles and Ac); the torque step per mode."""
    ctx.log('  static stiffness: 3 Ac x 5 angles x +-1/+-2 mN m, dry friction off')
    out = _static_stiffness(ctx)
    ars = [(math.radians(tg) + math.pi / 2) / math.pi for tg in STIFF_ANGLES]    # eq. 5
    out['eq29'] = np.array([[eq29_stiffness(ac, ar) for ar in ars] for ac in SWEEP_ACS])
    eps_bar = BatchPlant.from_config('one_dof').params.pre_contraction
    out['eq29_tangent'] = np.array([[eq29_stiffness(ac, ar, eps_bar) for ar in ars]
                                    for ac in SWEEP_ACS])
    plots.stiffness_figure(out, SWEEP_ACS, STIFF_ANGLES, ctx.figure('stiffness'))
    ctx.log(f'  torque step {TORQUE_STEP * 1e3:g} mN m at {TORQUE_TARGET:g} deg, every mode')
    out['torque_step'] = _torque_step(ctx)
    j = STIFF_ANGLES.index(TORQUE_TARGET)
    out['ff_ratio'] = np.array([out['torque_step'][(ac, 'feedforward')]['final'] /
                                _deg(TORQUE_STEP / out['k'][a, j])
                                for a, ac in enumerate(SWEEP_ACS)])
    out['angles'], out['acs'] = STIFF_ANGLES, SWEEP_ACS
    return out


# -- tracking and baselines --------------------------------------------------------------------
SINE_HZ = (0.1, 0.5, 1.0)
SINE_AMP = 20.0
SINE_SETTLE = 5.0
#: Multipliers of the tuning grid (Kp and Ki each; Kd follows Kp).
TUNE_GRID = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
TUNE_TARGET, TUNE_AC, TUNE_TIME = -60.0, 0.15, 5.0


def sine_duration(hz: float) -> float:
    """Return the run length of a sinusoid: settling, then whole periods, >= 4 s and >= 1."""
    return SINE_SETTLE + max(1.0, math.ceil(4.0 * hz - 1e-9)) / hz


def _base_gains(mode: str) -> Tuple[float, float, float]:
    if mode in BASELINE_MODES:       # Table 5 in MPa/rad at the tuning Ac
        return equivalent_gains(TABLE5, TUNE_AC, -math.pi / 2, math.pi / 2)
    return TABLE5


def tune_baselines(seed: int) -> Dict[str, Dict[str, Any]]:
    """
    Tune every controller's gains by one rule, as the paper tuned Table 5 (section 5.2).

    The least IAE over the first 5 s of the -60 deg step at Ac 0.15 MPa, on one robot
    (``seed``), over Kp and Ki each scaled by :data:`TUNE_GRID` from Table 5 (for the
    baselines: Table 5 in MPa/rad, :func:`equivalent_gains`), Kd scaled with Kp.
    """
    modes = ('feedback',) + BASELINE_MODES
    cases = []
    for mode in modes:
        p, i, d = _base_gains(mode)
        cases += [{'mode': mode, 'ac': TUNE_AC, 'target_deg': TUNE_TARGET, 'kp': a, 'ki': b,
                   'gains': (p * a, i * b, d * a)} for a in TUNE_GRID for b in TUNE_GRID]
    steps = protocols.run_cases('one_dof', cases, [seed], TUNE_TIME)
    r = steps.result
    best: Dict[str, Dict[str, Any]] = {}
    for i, lab in enumerate(steps.labels):
        score = metrics.iae(r.t, r.theta[i, :, 0], math.radians(TUNE_TARGET))
        if lab['mode'] not in best or score < best[lab['mode']]['iae']:
            best[lab['mode']] = {'iae': score, 'gains': lab['gains'], 'kp': lab['kp'],
                                 'ki': lab['ki']}
    table5 = [i for i, lab in enumerate(steps.labels) if lab['kp'] == 1.0 == lab['ki']]
    for i in table5:
        best[steps.labels[i]['mode']]['iae_table5'] = metrics.iae(
            r.t, r.theta[i, :, 0], math.radians(TUNE_TARGET))
    return best


def comparison_cases(tuned) -> List[Dict[str, Any]]:
    """Return the controllers of the comparison: Ar/Ac with Table 5, the tuned baselines."""
    rows = [{'mode': m, 'ac': TUNE_AC, 'controller': f'Ar/Ac {m}'} for m in ARAC_MODES]
    rows.append({'mode': 'feedback', 'ac': TUNE_AC, 'gains': tuned['feedback']['gains'],
                 'controller': 'Ar/Ac feedback, tuned'})
    rows += [{'mode': m, 'ac': TUNE_AC, 'gains': tuned[m]['gains'], 'controller': m}
             for m in BASELINE_MODES]
    return rows


def _sines(ctx: Context, controllers) -> Dict[Tuple[str, float], Dict[str, np.ndarray]]:
    out = {}
    for hz in SINE_HZ:
        cases = [dict(c, target_deg=0.0, sine_hz=hz, sine_amp_deg=SINE_AMP)
                 for c in controllers]
        steps = protocols.run_cases('one_dof', cases, ctx.seeds, sine_duration(hz),
                                    record_every=2)
        if hz == 0.5:
            plots.sine_figure(steps, hz, ctx.figure('tracking_05hz'), seed=ctx.seeds[0])
        r = steps.result
        for c in controllers:
            idx = steps.select(controller=c['controller'])
            fits = [metrics.sine_response(r.t, r.theta[i, :, 0], 0.0, math.radians(SINE_AMP),
                                          hz, start=SINE_SETTLE) for i in idx]
            out[(c['controller'], hz)] = {
                'gain': np.array([f['gain'] for f in fits]),
                'phase_deg': np.array([f['phase_deg'] for f in fits]),
                'rms_deg': _deg([f['rms_error'] for f in fits])}
    return out


def _controller_steps(ctx: Context, controllers):
    cases = [dict(c, target_deg=tg) for c in controllers for tg in (-30.0, -60.0)]
    cases += [dict(c, target_deg=TORQUE_TARGET, torque=TORQUE_STEP, torque_at=3.0)
              for c in controllers]
    steps = protocols.run_cases('one_dof', cases, ctx.seeds, 10.0)
    r = steps.result
    out = {}
    for c in controllers:
        for tg in (-30.0, -60.0):
            idx = steps.select(controller=c['controller'], target_deg=tg, torque=None)
            ms = [analysis.step_metrics(r.t, r.theta[i, :, 0], math.radians(tg)) for i in idx]
            entry = {key: np.array([m[key] for m in ms]) for key in ms[0]}
            entry['error_deg'] = _deg(-entry['steady_error'])
            out[(c['controller'], tg)] = entry
    for key, v in _deflections(steps):
        out[(key['controller'], 'torque')] = v
    return out


def tracking(ctx: Context) -> Dict[str, Any]:
    """Sinusoids in every mode; the baselines tuned, then on the steps, sines, torque step."""
    ctx.log(f'  tuning: {len(TUNE_GRID) ** 2} gain pairs x 3 controllers, seed {ctx.seeds[0]}')
    tuned = tune_baselines(ctx.seeds[0])
    controllers = comparison_cases(tuned)
    ctx.log(f'  sinusoids {", ".join(f"{h:g}" for h in SINE_HZ)} Hz, +-{SINE_AMP:g} deg, '
            f'{len(controllers)} controllers')
    sines = _sines(ctx, controllers)
    ctx.log('  steps -30/-60 deg and the torque step, every controller')
    steps = _controller_steps(ctx, controllers)
    return {'tuned': tuned, 'controllers': [c['controller'] for c in controllers],
            'sines': sines, 'steps': steps, 'hz': SINE_HZ}
