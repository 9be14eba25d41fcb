"""
The index finger's experiments of ``reproduce``, and the calibrations.

Each is a function of a :class:`~agonist_ros.experiments.studies_joint.Context` that returns
its numbers (one value, or one row of DIP/PIP/MP values, per seed) and writes its figures:

* :func:`finger` (section 6): the step with and without the MP delay, in feedforward for
  every ablation variant and extensor length, and in the feedback modes;
* :func:`delay_mechanism` (section 6.4): where the delay's benefit comes from;
* :func:`calibration` (the paper's future research (1)): each robot calibrated on itself.
"""

import math
import os
from typing import Any, Dict, List, Mapping

from agonist_ros.experiments import calibration as cal
from agonist_ros.experiments import plots, protocols
from agonist_ros.experiments.ablation import VARIANTS
from agonist_ros.experiments.studies_joint import Context, NO_DRY_FRICTION, seeds_for
import numpy as np

TARGETS = protocols.FINGER_TARGETS_DEG
DELAYS = (0.0, 0.5)
NAMES = ('DIP', 'PIP', 'MP')
#: Extensor lengths (m) of the sensitivity study; the model's is 90 mm.
EXTENSOR_LENGTHS = (0.06, 0.075, 0.09, 0.12)
#: Models of the MP-delay study: name -> simulator overrides.
DELAY_VARIANTS = (
    ('model', {}),
    ('no friction', NO_DRY_FRICTION),
    ('venting 3x slower', {'vent_tau_ratio': 3.0}),
    ('no pressure lag', {'pressure_tau': 0.0, 'transport_delay': 0.0}),
    ('growing flexor arms', {'finger_flexor_arm_slope': 0.6}),
    ('growing flexor arms, no friction', dict(NO_DRY_FRICTION, finger_flexor_arm_slope=0.6)),
)
#: A posture off the calibrated synergy (DIP, PIP, MP), deg: shows the calibration's limit.
OFF_SYNERGY_DEG = (-30.0, -30.0, -30.0)


def _errors(steps: protocols.StepSet, targets=TARGETS, **match) -> np.ndarray:
    """Return theta - desired at the end (mean of the last 0.5 s), (seeds, 3) deg."""
    fin = np.degrees(steps.result.final(0.5))
    return np.array([fin[i] for i in steps.select(**match)]) - np.asarray(targets)


def _ff_step(ctx: Context, overrides, seeds=None):
    """Return ({delay: errors (seeds, 3)}, the StepSet) of the feedforward finger step."""
    steps = protocols.finger_step(delays=DELAYS, seeds=seeds or seeds_for(ctx, overrides),
                                  sim_overrides=overrides)
    return {d: _errors(steps, delay=d) for d in DELAYS}, steps


def finger(ctx: Context) -> Dict[str, Any]:
    """Section 6's step (Figs. 13-15), its ablations, the extensor length, feedback modes."""
    ctx.log('  feedforward, MP delay 0 / 0.5 s; feedforward_feedback and feedback')
    cases = protocols.finger_cases(DELAYS) + protocols.finger_cases(
        (0.5,), ('feedforward_feedback', 'feedback'))
    steps = protocols.run_cases('index_finger', cases, ctx.seeds, 10.0)
    seed = ctx.seeds[0]
    for j, (name, tgt) in enumerate(zip(NAMES, TARGETS)):
        plots.finger_figure(_only(steps, mode='feedforward'), j, tgt,
                            ctx.figure(f'fig{13 + j}_{name.lower()}'), name, seed=seed)
    out: Dict[str, Any] = {
        'ff': {d: _errors(steps, mode='feedforward', delay=d) for d in DELAYS},
        'fb': {m: _errors(steps, mode=m) for m in ('feedforward_feedback', 'feedback')},
        'variants': {}, 'extensor': {}}
    for v in VARIANTS:
        ctx.log(f'  variant {v.name}')
        out['variants'][v.name] = _ff_step(ctx, v.overrides)[0]
    for length in EXTENSOR_LENGTHS:
        ctx.log(f'  extensor {length * 1e3:g} mm')
        out['extensor'][length] = _ff_step(ctx, {'finger_extensor_length': length})[0]
    return out


def _only(steps: protocols.StepSet, **match) -> protocols.StepSet:
    """Return the trials of ``steps`` matching ``match`` as a StepSet of their own."""
    idx = steps.select(**match)
    r = steps.result
    sub = protocols.BatchResult(r.t, r.theta[idx], r.measured[idx], r.commands[idx],
                                r.pressures[idx], r.targets[idx], r.joints, r.actuators)
    return protocols.StepSet(sub, [steps.labels[i] for i in idx])


def _most_flexed(steps: protocols.StepSet, delay: float, until: float = 2.0) -> np.ndarray:
    """Return the most flexed angle of each joint in the first ``until`` s, (seeds, 3) deg."""
    r = steps.result
    early = r.t <= until
    return np.array([np.degrees(r.theta[i, early].min(axis=0))
                     for i in steps.select(delay=delay)])


def delay_mechanism(ctx: Context) -> Dict[str, Any]:
    """
    Ask where the MP delay's benefit comes from (section 6.4), model by model.

    Per model and seed: the error with and without the delay, the benefit ``|e(no delay)| -
    |e(delay)|`` per joint, and the most flexed angle in the first 2 s (the paper's
    mechanism is the extensor interrupting the flexion: without the delay the distal joints
    should flex less on the way).
    """
    out: Dict[str, Any] = {}
    runs = {}
    for name, overrides in DELAY_VARIANTS:
        ctx.log(f'  {name}')
        errors, steps = _ff_step(ctx, overrides)
        out[name] = {'error': errors, 'benefit': np.abs(errors[0.0]) - np.abs(errors[0.5]),
                     'most_flexed': {d: _most_flexed(steps, d) for d in DELAYS}}
        if name in ('model', 'no friction'):
            runs[name] = (steps, ctx.seeds[0])
    plots.delay_figure(runs, TARGETS, ctx.figure('mp_delay_mechanism'))
    return out


# -- calibration ------------------------------------------------------------------------------
def _one_dof_errors(ctx: Context, per_seed: List[Mapping[str, Any]]) -> Dict[float, np.ndarray]:
    """Feedforward |error| at -30/-60 deg, Ac 0.15, each seed with its own parameters."""
    nominal = protocols.load_config('one_dof')
    ctrls, targets, seeds = [], [], []
    for tg in (-30.0, -60.0):
        for key, prm in zip(ctx.seeds, per_seed):
            ctrls.append(protocols.controller_for(prm, mode='feedforward', ac=0.15))
            targets.append([math.radians(tg)])
            seeds.append(key)
    res = protocols.run_batch(nominal, ctrls, targets, seeds, 10.0, plant_config='one_dof',
                              record_every=20)
    fin = np.degrees(res.final(0.5)[:, 0]).reshape(2, len(ctx.seeds))
    return {tg: np.abs(fin[k] - tg) for k, tg in enumerate((-30.0, -60.0))}


def _finger_errors(ctx: Context, per_seed, delay: float, targets=TARGETS) -> np.ndarray:
    """Feedforward errors (seeds, 3) deg of the finger step, each seed its own parameters."""
    nominal = protocols.load_config('index_finger')
    ctrls = [protocols.controller_for(prm, mode='feedforward', ac=0.2, delay=delay)
             for prm in per_seed]
    res = protocols.run_batch(nominal, ctrls, np.radians(targets), list(ctx.seeds), 10.0,
                              plant_config='index_finger', record_every=20)
    return np.degrees(res.final(0.5)) - np.asarray(targets)


def _calibrated(nominal: Mapping[str, Any], changes: Mapping[str, float]) -> Dict[str, Any]:
    out = dict(nominal)
    out.update(changes)
    return out


def _write_first(ctx: Context, config: str, changes, name: str, note: str = '') -> str:
    return cal.write_params_file(config, changes, os.path.join(ctx.out, name), note=note)


def calibration(ctx: Context) -> Dict[str, Any]:
    """Calibrate every seed's 1-DOF joint and finger on itself; errors before and after."""
    ctx.log('  1-DOF: Ar sweep at Ac 0.15, working range -75..-15 deg, every seed')
    window = (math.radians(-75.0), math.radians(-15.0))
    one = cal.calibrate_seeds('one_dof', ctx.seeds, ac=0.15, ars=np.linspace(0.05, 0.95, 19),
                              window=window)
    _write_first(ctx, 'one_dof', one[0], 'calibrated_one_dof.yaml')
    p1 = protocols.load_config('one_dof')
    out: Dict[str, Any] = {
        'one_dof_before': _one_dof_errors(ctx, [p1] * len(ctx.seeds)),
        'one_dof_after': _one_dof_errors(ctx, [_calibrated(p1, c) for c in one])}
    pf = protocols.load_config('index_finger')
    s_lo, s_hi = min(cal.SYNERGY_SCALES), max(cal.SYNERGY_SCALES)
    note = ('Index finger, feedforward, Ac3 0.2 MPa, from full extension, MP delay {:g} s;\n'
            f'holds for postures s * (-25, -30, -40) deg, {s_lo:g} <= s <= {s_hi:g} (a '
            'per-joint line\ncannot express the shared-extensor coupling off that family); '
            f'robot seed {ctx.seeds[0]}.')
    for delay, name in ((0.0, 'no_delay'), (pf.get('joint.mp.delay', 0.0), 'delay')):
        ctx.log(f'  finger: along the grasp synergy, MP delay {delay:g} s, every seed')
        found = cal.calibrate_synergy_seeds('index_finger', ctx.seeds, delay=delay)
        per_seed = [_calibrated(pf, c) for c, _ in found]
        suffix = '_no_delay' if name == 'no_delay' else ''
        _write_first(ctx, 'index_finger', found[0][0],
                     f'calibrated_index_finger{suffix}.yaml', note.format(delay))
        out[f'finger_{name}'] = {
            'before': _finger_errors(ctx, [pf] * len(ctx.seeds), delay),
            'after': _finger_errors(ctx, per_seed, delay),
            'iterations': found[0][1]['iterations']}
        if name == 'delay':
            out['finger_cross'] = _finger_errors(ctx, per_seed, 0.0)
            out['finger_off'] = {
                'before': _finger_errors(ctx, [pf] * len(ctx.seeds), delay, OFF_SYNERGY_DEG),
                'after': _finger_errors(ctx, per_seed, delay, OFF_SYNERGY_DEG)}
    return out
