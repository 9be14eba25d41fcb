"""
Reproduce the paper's experiments offline on the simulator (no ROS): ``reproduce``.

Runs every protocol of :mod:`agonist_ros.experiments.protocols` with the real
ArAcController, the calibration of :mod:`agonist_ros.experiments.calibration`, writes
``report.md``, PNG figures and calibrated parameter files into ``--out`` and prints the
paper-vs-simulation table.
"""

import argparse
import math
import os
import sys
import time
from typing import List, Optional

from agonist_ros.experiments import analysis, calibration, plots, protocols
import numpy as np

DESCRIPTION = """\
Reproduce the experiments of "Angle control of a pneumatically driven musculoskeletal model
based on coordination of agonist-antagonist muscle" on the simulator (agonist_ros.sim), with
the real Ar/Ac controller in the loop:
  * Ar sweep (section 4.2): -90..90 deg, Ac 0.1/0.15/0.2 MPa, 6 trials -> Figs. 8, 9, R^2, P-bar
  * step responses (5.2): -30/-60 deg, Ac 0.15/0.2, feedforward vs PID, 5 trials -> Figs. 10-11
  * index finger (6.2): DIP -25, PIP -30, MP -40 deg, with/without the 0.5 s MP delay
  * beyond the paper: calibration of theta_min/theta_max (1-DOF: Ar sweep; finger: along a
    grasp synergy), feedback on the finger
Writes report.md, fig*.png and calibrated_*.yaml (usable with --params-file) into --out."""


#: A posture off the calibrated synergy (DIP, PIP, MP), deg: shows the calibration's limit.
OFF_SYNERGY_DEG = (-30.0, -30.0, -30.0)


def _line(rows: List[List[str]]) -> str:
    out = ['| ' + ' | '.join(rows[0]) + ' |', '|' + '---|' * len(rows[0])]
    out += ['| ' + ' | '.join(r) + ' |' for r in rows[1:]]
    return '\n'.join(out)


def _mean(values) -> float:
    values = [v for v in values if not math.isnan(v)]
    return float(np.mean(values)) if values else float('nan')


def _ff_errors(params, plant_config, trials, seed, duration):
    steps = protocols.step_response(params, modes=('feedforward',), trials=trials, seed=seed,
                                    duration=duration, plant_config=plant_config)
    fin = steps.result.final(0.5)[:, 0]
    out = {}
    for target in (-30.0, -60.0):
        idx = steps.select(target_deg=target)
        out[target] = float(np.mean(np.abs(np.degrees(fin[idx]) - target)))
    return out


def _finger_errors(params, seed, duration, mode='feedforward', delays=(0.0, 0.5),
                   targets=protocols.FINGER_TARGETS_DEG):
    steps = protocols.finger_step(params, modes=(mode,), delays=delays, seed=seed,
                                  duration=duration, plant_config='index_finger',
                                  targets_deg=targets)
    err = np.degrees(steps.result.final(0.5)) - np.array(targets)
    return steps, err


def run(out: str, quick: bool = False, seed: int = 0, log=print) -> dict:
    """Run everything; return the numbers of the report."""
    os.makedirs(out, exist_ok=True)
    trials_sweep, trials_step = (2, 2) if quick else (6, 5)
    dur = 10.0
    t_start = time.perf_counter()
    res: dict = {}

    def progress(msg):
        log(f'[{time.perf_counter() - t_start:5.1f} s] {msg}', flush=True)

    progress(f'Ar sweep: 19 angles x 3 Ac x {trials_sweep} trials ...')
    sw = protocols.ar_sweep(trials=trials_sweep, duration=dur, seed=seed)
    r2 = [analysis.r_squared(sw.ar, sw.theta[1, k], sw.theta_min, sw.theta_max)
          for k in range(trials_sweep)]
    dev_hi = [math.degrees(analysis.max_curve_deviation(sw.theta[1, k], sw.theta[2, k]))
              for k in range(trials_sweep)]
    dev_lo = [math.degrees(analysis.max_curve_deviation(sw.theta[0, k], sw.theta[1, k]))
              for k in range(trials_sweep)]
    res['r2_mean'], res['r2_min'] = float(np.mean(r2)), float(np.min(r2))
    res['dev_015_02'], res['dev_01_015'] = float(np.max(dev_hi)), float(np.min(dev_lo))
    res['p_bar'] = protocols.p_bar(seed=seed)
    progress(f'  R^2 (Ac 0.15) mean {res["r2_mean"]:.3f}; max |0.15-0.2| '
             f'{res["dev_015_02"]:.1f} deg; P-bar ~ {res["p_bar"]:.3f} MPa')
    plots.fig8(sw, 1, os.path.join(out, 'fig8_ar_vs_angle.png'))
    plots.fig9(sw, os.path.join(out, 'fig9_ac_curves.png'))

    progress(f'step responses: 2 targets x 2 Ac x FF/PID x {trials_step} trials ...')
    st = protocols.step_response(trials=trials_step, duration=dur, seed=seed)
    metrics = []
    for i, lab in enumerate(st.labels):
        m = analysis.step_metrics(st.result.t, st.result.theta[i, :, 0],
                                  math.radians(lab['target_deg']))
        metrics.append(m)
    res['steps'] = {}
    for target in (-30.0, -60.0):
        for ac in (0.15, 0.2):
            for mode in ('feedforward', 'feedback'):
                idx = st.select(target_deg=target, ac=ac, mode=mode)
                ms = [metrics[i] for i in idx]
                res['steps'][(target, ac, mode)] = {
                    key: _mean([m[key] for m in ms]) for key in ms[0]}
                res['steps'][(target, ac, mode)]['abs_err'] = float(np.mean(
                    [abs(math.degrees(m['steady_error'])) for m in ms]))
    trial = min(2, trials_step - 1)
    for target, name in ((-30.0, 'fig10_step_30.png'), (-60.0, 'fig11_step_60.png')):
        plots.step_figure(st, target, os.path.join(out, name), trial=trial)
    progress('  steps done')

    progress('index finger: feedforward with/without MP delay, feedback ...')
    fs, ff_err = _finger_errors('index_finger', seed, dur)
    fb, fb_err = _finger_errors('index_finger', seed, dur, mode='feedforward_feedback',
                                delays=(0.5,))
    res['finger_ff'] = ff_err
    res['finger_fb'] = fb_err[0]
    for j, (name, tgt) in enumerate(zip(('DIP', 'PIP', 'MP'), protocols.FINGER_TARGETS_DEG)):
        plots.finger_figure(fs, j, tgt, os.path.join(out, f'fig{13 + j}_{name.lower()}.png'),
                            name)

    progress('calibration: 1-DOF (Ac 0.15, working range -75..-15 deg) ...')
    ars = np.linspace(0.05, 0.95, 19)
    cal1 = calibration.calibrate('one_dof', ac=0.15, ars=ars, seed=seed,
                                 window=(math.radians(-75.0), math.radians(-15.0)))
    calibration.write_params_file('one_dof', cal1, os.path.join(out, 'calibrated_one_dof.yaml'))
    p1 = protocols.load_config('one_dof')
    p1c = dict(p1)
    p1c.update(cal1)
    res['cal1_before'] = _ff_errors(p1, 'one_dof', trials_step, seed, dur)
    res['cal1_after'] = _ff_errors(p1c, 'one_dof', trials_step, seed, dur)
    progress('calibration: index finger along the grasp synergy s * (-25, -30, -40) deg, '
             f's = {", ".join(f"{x:g}" for x in calibration.SYNERGY_SCALES)} ...')
    note = ('Index finger, feedforward, Ac3 0.2 MPa, from full extension, MP delay {:g} s;\n'
            'holds for postures s * (-25, -30, -40) deg, {:g} <= s <= {:g} (a per-joint line\n'
            'cannot express the shared-extensor coupling off that family).')
    s_lo, s_hi = min(calibration.SYNERGY_SCALES), max(calibration.SYNERGY_SCALES)
    pf0 = protocols.load_config('index_finger')
    res['finger_cal'], res['finger_cal_iters'] = [], []
    for delay, name in ((0.0, 'calibrated_index_finger_no_delay.yaml'),
                        (None, 'calibrated_index_finger.yaml')):
        info: dict = {}
        calf = calibration.calibrate_synergy('index_finger', delay=delay, seed=seed, info=info)
        sched = float(pf0.get('joint.mp.delay', 0.0)) if delay is None else delay
        calibration.write_params_file('index_finger', calf, os.path.join(out, name),
                                      note=note.format(sched, s_lo, s_hi))
        pf = dict(pf0)
        pf.update(calf)
        _, err = _finger_errors(pf, seed, dur, delays=(sched,))
        res['finger_cal'].append(err[0])
        res['finger_cal_iters'].append(info['iterations'])
        if delay is None:
            # the same calibration under the other schedule, and off the synergy
            _, res['finger_cal_cross'] = _finger_errors(pf, seed, dur, delays=(0.0,))
            res['finger_off'] = [_finger_errors(c, seed, dur, delays=(0.5,),
                                                targets=OFF_SYNERGY_DEG)[1][0]
                                 for c in (pf0, pf)]
    res['elapsed'] = time.perf_counter() - t_start
    report = render(res)
    with open(os.path.join(out, 'report.md'), 'w', encoding='utf-8') as f:
        f.write(report)
    log(report)
    progress(f'wrote {out}/report.md')
    return res


def render(res: dict) -> str:
    """Return the markdown report (paper vs simulation)."""
    rows = [['quantity', 'paper', 'simulation']]
    rows.append(['R^2 of Fig. 8 fit, Ac 0.15 MPa (mean / min over trials)', '~0.98',
                 f'{res["r2_mean"]:.3f} / {res["r2_min"]:.3f}'])
    rows.append(['max |theta(Ac 0.15) - theta(Ac 0.2)|', 'in accord',
                 f'{res["dev_015_02"]:.1f} deg'])
    rows.append(['max |theta(Ac 0.1) - theta(Ac 0.15)| (least trial)', 'inconsistent',
                 f'{res["dev_01_015"]:.1f} deg'])
    rows.append(['P-bar (eq. 2)', '> 0.1 MPa', f'{res["p_bar"]:.3f} MPa'])
    for (target, ac, mode), m in sorted(res['steps'].items()):
        rows.append([f'step {target:g} deg, Ac {ac:g}, {mode}: |steady error|, rise, '
                     f'overshoot, settling',
                     'FF: error remains; PID: reduced, friction residual',
                     f'{m["abs_err"]:.2f} deg, {m["rise_time"]:.2f} s, '
                     f'{m["overshoot_pct"]:.1f} %, {m["settling_time"]:.2f} s'])
    for d, lab in ((0, 'no delay'), (1, 'MP delay 0.5 s')):
        rows.append([f'finger feedforward, {lab}: error (theta - desired) DIP/PIP/MP',
                     'DIP, PIP less flexed; delay better',
                     ' / '.join(f'{e:+.1f}' for e in res['finger_ff'][d]) + ' deg'])
    rows.append(['finger feedforward, calibrated along the synergy for its schedule: '
                 'no delay ; MP delay 0.5 s',
                 '(future research)',
                 ' / '.join(f'{e:+.1f}' for e in res['finger_cal'][0]) + ' ; ' +
                 ' / '.join(f'{e:+.1f}' for e in res['finger_cal'][1]) + ' deg'])
    rows.append(['finger feedforward, calibrated for the 0.5 s delay, run without it',
                 '(future research)',
                 ' / '.join(f'{e:+.1f}' for e in res['finger_cal_cross'][0]) + ' deg'])
    off = ', '.join(f'{x:g}' for x in OFF_SYNERGY_DEG)
    rows.append([f'finger feedforward off the synergy ({off} deg), delay 0.5 s: before ; '
                 'after calibration', '(future research)',
                 ' / '.join(f'{e:+.1f}' for e in res['finger_off'][0]) + ' ; ' +
                 ' / '.join(f'{e:+.1f}' for e in res['finger_off'][1]) + ' deg'])
    rows.append(['finger feedforward+feedback (PID, delay 0.5 s)', '(future research)',
                 ' / '.join(f'{e:+.2f}' for e in res['finger_fb']) + ' deg'])
    for target in (-30.0, -60.0):
        rows.append([f'1-DOF feedforward |error| {target:g} deg before -> after calibration',
                     '(future research)',
                     f'{res["cal1_before"][target]:.2f} -> {res["cal1_after"][target]:.2f} deg'])
    return ('# Paper vs simulation\n\n' + _line(rows) +
            f'\n\nRun time {res["elapsed"]:.1f} s.\n')


def main(argv: Optional[List[str]] = None) -> int:
    """Parse arguments and run the reproduction."""
    parser = argparse.ArgumentParser(prog='reproduce', description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', default='reproduce_out',
                        help='output folder for report.md, PNGs, YAMLs (default: %(default)s)')
    parser.add_argument('--quick', action='store_true',
                        help='reduced run: 2 trials per protocol instead of 6/5')
    parser.add_argument('--seed', type=int, default=0,
                        help='base seed of actuator spread and sensor noise (default: 0)')
    args = parser.parse_args(argv)
    run(args.out, quick=args.quick, seed=args.seed)
    return 0


if __name__ == '__main__':
    sys.exit(main())
