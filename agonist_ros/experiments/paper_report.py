"""
The claims of the reproduction over the seeds, and ``report.md`` (pure: no simulation).

:func:`evaluate` states every claim as the seeds show it: per seed the value and whether
the claim holds on that seed (a robot); :func:`render` writes the claims table (mean, min,
max, on how many seeds it holds), then one section per experiment with its tables.
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Dict, List, Mapping, Sequence

from agonist_ros.experiments.ablation import VARIANTS
from agonist_ros.experiments.metrics import fmt_spread
import numpy as np

JOINTS = ('DIP', 'PIP', 'MP')


@dataclass
class Claim:
    """A claim, its value on every seed and where it holds."""

    key: str
    text: str
    paper: str
    values: np.ndarray          # per seed (a value shared by all seeds is repeated)
    holds: np.ndarray           # bool per seed
    digits: int = 1
    unit: str = ''

    def row(self) -> List[str]:
        """Return the claims-table row."""
        return [self.text, self.paper, fmt_spread(self.values, self.digits, self.unit),
                f'{int(np.sum(self.holds))} / {len(self.holds)}']


def _stack(*arrays) -> np.ndarray:
    return np.stack([np.asarray(a, dtype=float) for a in arrays])


def _claims_proposition(r) -> List[Claim]:
    n = 1
    worst = max(r['linearity_residual'], r['ac_spread'])
    return [
        Claim('prop_linear', 'ideal joint (eq. 26, equal muscles, pulley, no friction): theta '
              'linear in Ar and the same for Ac 0.1/0.15/0.2 (largest deviation, rad)',
              'proved (1), (2)', np.full(n, worst), np.full(n, worst < 1e-9), 1, ''),
        Claim('prop_d', 'D of eq. 39-40 in that joint, = (eps_max - eps_bar) x0 / r',
              'D = 90 deg', np.full(n, r['D_deg']),
              np.full(n, abs(r['D_deg'] - r['D_formula_deg']) < 0.01), 1, 'deg'),
        Claim('prop_sqrt', 'symmetric joint under eq. 25: theta = D_T (sqrt(Ar) - sqrt(1-Ar)) '
              '/ (sqrt(Ar) + sqrt(1-Ar)), D_T = (1 - beta eps_bar) x0 / (beta r) (largest '
              'deviation, deg)', '(not derived)', np.full(n, r['sqrt_balance_residual_deg']),
              np.full(n, r['sqrt_balance_residual_deg'] < 1e-6), 1, ''),
    ]


def _claims_feedforward(r) -> List[Claim]:
    m = r['variants']['model']
    ff = m['ff_error']
    paper_steps = _stack(*(ff[(tg, ac)] for tg in (-30.0, -60.0) for ac in (0.15, 0.2)))
    dec = m['decomposition']
    return [
        Claim('r2', "R^2 of Fig. 8's line at Ac 0.15 MPa >= 0.98", '~0.98 (mean of 6 trials)',
              m['r2'], m['r2'] >= 0.98, 3),
        Claim('ac_mid', 'Ac 0.15 and 0.2 curves agree within 3 deg for Ar 0.2-0.8 (largest '
              'difference)', 'in accord', m['dev_015_02_mid'], m['dev_015_02_mid'] <= 3.0, 1,
              'deg'),
        Claim('ac_low', 'the Ac 0.1 curve differs from Ac 0.15 by > 5 deg (largest difference)',
              'inconsistent', m['dev_01_015'], m['dev_01_015'] > 5.0, 1, 'deg'),
        Claim('p_bar', 'P-bar (least Ac reaching both stops) is above 0.1 MPa', '> 0.1 MPa',
              m['p_bar'], m['p_bar'] > 0.1, 3, 'MPa'),
        Claim('ff_error', 'feedforward leaves >= 2 deg (twice what the PID leaves) at -30 and '
              '-60 deg, Ac 0.15 and 0.2 (least |error|)', 'errors remain',
              np.min(np.abs(paper_steps), axis=0), np.all(np.abs(paper_steps) >= 2.0, axis=0),
              1, 'deg'),
        Claim('ff_outward', 'its symmetric part is outward (beyond the target on both sides of '
              '0 deg) at +-30 and +-60 deg (outward part at +-30)', 'flexor arm (one-sided)',
              dec[30.0]['outward'], (dec[30.0]['outward'] > 0) & (dec[60.0]['outward'] > 0),
              1, 'deg'),
        Claim('ff_outward_60', 'at +-60 deg the outward part exceeds the one-sided shift '
              '(outward part)', 'flexor arm (one-sided)', dec[60.0]['outward'],
              dec[60.0]['outward'] > np.abs(dec[60.0]['shift']), 1, 'deg'),
    ]


def _claims_pid(r) -> List[Claim]:
    met = r['metrics']
    paper = _stack(*(met[(tg, ac, 'feedback')]['error_deg'] for tg in (-30.0, -60.0)
                     for ac in (0.15, 0.2)))
    ext = _stack(*(met[(tg, ac, 'feedback')]['error_deg'] for tg in (30.0, 60.0)
                   for ac in (0.15, 0.2)))
    model = _stack(*r['residual']['model'].values()).mean(axis=0)
    bare = _stack(*r['residual']['no friction'].values()).max(axis=0)
    return [
        Claim('pid', 'PID (Table 5, eq. 6-7) ends within 1 deg at -30 and -60 deg, Ac 0.15 '
              'and 0.2 (largest |error|)', 'clearly reduced', np.max(np.abs(paper), axis=0),
              np.all(np.abs(paper) <= 1.0, axis=0), 2, 'deg'),
        Claim('pid_extension', 'and at +30 and +60 deg (largest |error|)', '(not tried)',
              np.max(np.abs(ext), axis=0), np.all(np.abs(ext) <= 1.0, axis=0), 2, 'deg'),
        Claim('pid_friction', "the PID's residual (mean |error| after 5 s) is dry friction: "
              'without it < 0.05 deg and less than half of it with (residual with)',
              'joint friction', model, (bare < 0.05) & (model > 2.0 * bare), 2, 'deg'),
    ]


def _claims_stiffness(r) -> List[Claim]:
    k = r['k']                                   # (Ac 0.1/0.15/0.2, angle, seed)
    zero = 2                                     # index of 0 deg
    ratio = k[:, zero] / k[0, zero]
    tangent = k[:, zero] / r['eq29_tangent'][:, zero, None]
    angle = np.max(np.abs(k[1:, [1, 3]] / k[1:, zero, None] - 1.0), axis=(0, 1))
    ff = r['torque_step']
    fb = _stack(*(ff[(ac, m)]['final'] for ac in (0.1, 0.15, 0.2)
                  for m in ('feedback', 'feedforward_feedback')))
    return [
        Claim('stiff_ac', 'static stiffness at 0 deg proportional to Ac: k(0.2) / k(0.1) = 2 '
              'within 5 % (and k(0.15) / k(0.1) = 1.5)', 'Ac sets stiffness', ratio[2],
              (np.abs(ratio[2] - 2.0) <= 0.1) & (np.abs(ratio[1] - 1.5) <= 0.075), 2, ''),
        Claim('stiff_eq29', "eq. 29 with eq. 25's tangent at the pre-contraction (nominal "
              'muscles) predicts k at 0 deg within 10 %, every Ac (measured / predicted, Ac '
              '0.15)', '(eq. 29)', tangent[1], np.all(np.abs(tangent - 1.0) <= 0.10, axis=0), 3,
              ''),
        Claim('stiff_angle', 'above P-bar (Ac 0.15, 0.2) k at +-30 deg is within 10 % of k at '
              '0 deg (largest relative change)', 'independent of the angle', angle,
              angle <= 0.10, 3, ''),
        Claim('torque_fb', 'under a 10 mN m torque step the PID modes return into the dry-'
              'friction band, 1.5 deg, every Ac (largest |final deflection|)', '(not tried)',
              np.max(np.abs(fb), axis=0), np.all(np.abs(fb) <= 1.5, axis=0), 2, 'deg'),
        Claim('torque_ff', 'feedforward keeps a deflection of tau / k within 20 % above P-bar '
              '(Ac 0.15, 0.2; deflection / (tau / k) at 0.15)', '(not tried)', r['ff_ratio'][1],
              np.all(np.abs(r['ff_ratio'][1:] - 1.0) <= 0.2, axis=0), 2, ''),
    ]


def _claims_tracking(r) -> List[Claim]:
    s = r['sines']
    fb, fffb = 'Ar/Ac feedback', 'Ar/Ac feedforward_feedback'
    better = _stack(*(s[(fffb, hz)]['rms_deg'] < s[(fb, hz)]['rms_deg'] for hz in r['hz']))
    same = np.max(np.abs(_stack(*(s[('pressure_pid', hz)]['rms_deg'] -
                                  s[('Ar/Ac feedback, tuned', hz)]['rms_deg']
                                  for hz in r['hz']))), axis=0)
    st = r['steps']
    single = st[('single_muscle_pid', 'torque')]['peak']
    arac = st[(fb, 'torque')]['peak']
    dead = np.max(_stack(*(s[('single_muscle_pid', hz)]['gain'] for hz in (0.5, 1.0))), axis=0)
    return [
        Claim('track_slow', 'Table 5 feedback at 0.5 Hz, +-20 deg: gain < 0.7 and lag > 45 deg '
              '(gain)', '(not tried)', s[(fb, 0.5)]['gain'],
              (s[(fb, 0.5)]['gain'] < 0.7) & (s[(fb, 0.5)]['phase_deg'] < -45.0), 2, ''),
        Claim('track_fffb', 'feedforward + feedback tracks with a smaller RMS error than '
              'feedback at 0.1, 0.5 and 1 Hz (RMS at 0.5 Hz)', '(not tried)',
              s[(fffb, 0.5)]['rms_deg'], np.all(better, axis=0), 1, 'deg'),
        Claim('baseline_equal', 'a pressure-difference PID at fixed co-contraction is the Ar/Ac '
              'feedback law (gains x 2 Ac / range): the same RMS within 0.1 deg (largest '
              'difference)', '(refs. 6-7)', same, same <= 0.1, 3, 'deg'),
        Claim('baseline_soft', 'the single-muscle PID deflects >= 2x more than Ar/Ac feedback '
              'under the torque step (its peak)', '(ref. 5: invariable stiffness)', single,
              single >= 2.0 * arac, 1, 'deg'),
        Claim('baseline_dead', 'the single-muscle PID does not follow 0.5 and 1 Hz (gain < 0.2: '
              'the rubber threshold is its dead band; largest gain)', '(not tried)', dead,
              dead < 0.2, 2, ''),
    ]


def _claims_finger(r) -> List[Claim]:
    ff, ext = r['ff'], r['extensor']
    benefit = np.abs(ff[0.0]) - np.abs(ff[0.5])
    lengths = sorted(ext)
    pip = _stack(*(ext[x][0.0][:, 1] for x in lengths))
    dip = _stack(*(ext[x][0.0][:, 0] for x in lengths))
    fb = _stack(*(np.abs(e).max(axis=1) for e in r['fb'].values())).max(axis=0)
    return [
        Claim('finger_dip', 'DIP less flexed than desired by > 5 deg, with and without the '
              'delay (least error)', 'less flexed', np.minimum(ff[0.0][:, 0], ff[0.5][:, 0]),
              (ff[0.0][:, 0] > 5.0) & (ff[0.5][:, 0] > 5.0), 1, 'deg'),
        Claim('finger_pip', 'PIP less flexed than desired without the delay (its error)',
              'less flexed', ff[0.0][:, 1], ff[0.0][:, 1] > 0.0, 1, 'deg'),
        Claim('finger_mp', 'MP more flexed than desired, with and without the delay (largest '
              'error)', 'flexor dominance', np.maximum(ff[0.0][:, 2], ff[0.5][:, 2]),
              (ff[0.0][:, 2] < 0.0) & (ff[0.5][:, 2] < 0.0), 1, 'deg'),
        Claim('delay_helps', 'the 0.5 s MP delay brings DIP and PIP closer to their targets '
              '(DIP |error| gained)', 'delay better', benefit[:, 0],
              (benefit[:, 0] > 0.0) & (benefit[:, 1] > 0.0), 1, 'deg'),
        Claim('finger_extensor', 'a longer extensor (120 instead of 60 mm) leaves DIP and PIP '
              'less flexed (PIP error gained)', 'extensor longer -> dominant', pip[-1] - pip[0],
              (pip[-1] > pip[0]) & (dip[-1] > dip[0]), 1, 'deg'),
        Claim('finger_fb', 'feedback modes (delay 0.5 s) within 2 deg on every joint (largest '
              '|error|)', '(future research 2)', fb, fb <= 2.0, 2, 'deg'),
    ]


def _claims_delay(r) -> List[Claim]:
    bare = np.max(np.abs(_stack(r['no friction']['benefit'],
                                r['growing flexor arms, no friction']['benefit'])),
                  axis=(0, 2))
    flexed = r['model']['most_flexed']
    vent = np.max(np.abs(r['venting 3x slower']['error'][0.5] - r['model']['error'][0.5]),
                  axis=1)
    return [
        Claim('delay_friction', 'without dry friction the delay changes no steady state, also '
              'with growing flexor arms (largest |benefit|)', 'extensor interrupts flexion',
              bare, bare < 0.01, 3, 'deg'),
        Claim('delay_transient', 'without the delay the extensor interrupts the flexion: DIP '
              'flexes 30 deg less on the way (most flexed DIP without the delay)',
              'extensor interrupts flexion', flexed[0.0][:, 0],
              flexed[0.0][:, 0] > flexed[0.5][:, 0] + 30.0, 1, 'deg'),
        Claim('delay_venting', 'venting 3x slower changes nothing: no muscle vents in the step '
              '(largest change)', '(not discussed)', vent, vent < 1e-9, 1, 'deg'),
    ]


def _claims_calibration(r) -> List[Claim]:
    before = _stack(r['one_dof_before'][-30.0], r['one_dof_before'][-60.0])
    after = _stack(r['one_dof_after'][-30.0], r['one_dof_after'][-60.0])
    finger = np.maximum(np.abs(r['finger_no_delay']['after']).max(axis=1),
                        np.abs(r['finger_delay']['after']).max(axis=1))
    off = r['finger_off']
    return [
        Claim('cal_one_dof', 'the 1-DOF calibration cuts the feedforward |error| at -30 and -60 '
              'deg to a third or less (largest |error| after)', '(future research 1)',
              after.max(axis=0), np.all(after <= before / 3.0, axis=0), 2, 'deg'),
        Claim('cal_finger', 'the synergy calibration holds the section 6 posture within 1.5 '
              'deg, both schedules (largest |error|)', '(future research 1)', finger,
              finger <= 1.5, 2, 'deg'),
        Claim('cal_off', 'off the synergy, at (-30, -30, -30) deg, it is worse than none '
              '(largest |error| after)', '(future research 1)',
              np.abs(off['after']).max(axis=1),
              np.abs(off['after']).max(axis=1) > np.abs(off['before']).max(axis=1), 1, 'deg'),
    ]


CLAIMS: Dict[str, Callable[[Any], List[Claim]]] = {
    'proposition': _claims_proposition, 'feedforward': _claims_feedforward,
    'pid_steps': _claims_pid, 'stiffness': _claims_stiffness, 'tracking': _claims_tracking,
    'finger': _claims_finger, 'delay': _claims_delay, 'calibration': _claims_calibration,
}


def evaluate(res: Mapping) -> List[Claim]:
    """Return every claim of the experiments present in ``res``."""
    out: List[Claim] = []
    for key, make in CLAIMS.items():
        if key in res:
            out += make(res[key])
    return out


# -- rendering -------------------------------------------------------------------------------
def table(rows: Sequence[Sequence[str]]) -> str:
    """Return a markdown table; the first row is the header; ``|`` in a cell is escaped."""
    def line(cells):
        return '| ' + ' | '.join(str(c).replace('|', '\\|') for c in cells) + ' |'
    return '\n'.join([line(rows[0]), '|' + '---|' * len(rows[0])] +
                     [line(r) for r in rows[1:]])


def _joints(errors, digits: int = 1) -> str:
    """Return 'DIP x; PIP y; MP z' of (seeds, 3) errors, each as mean [min, max]."""
    return '; '.join(f'{n} {fmt_spread(errors[:, j], digits)}' for j, n in enumerate(JOINTS))


def _section_feedforward(r) -> str:
    rows = [['variant (removes)', 'R^2 Ac 0.15', '|0.15-0.2| all Ar', '|0.15-0.2| Ar 0.2-0.8',
             '|0.1-0.15|', 'P-bar MPa']]
    err = [['variant', 'e(-60)', 'e(-30)', 'e(+30)', 'e(+60)', 'outward 30 / 60',
            'shift 30 / 60']]
    for v in VARIANTS:
        m = r['variants'][v.name]
        rows.append([f'{v.name}', fmt_spread(m['r2'], 3), fmt_spread(m['dev_015_02']),
                     fmt_spread(m['dev_015_02_mid']), fmt_spread(m['dev_01_015']),
                     fmt_spread(m['p_bar'], 3)])
        d = m['decomposition']
        err.append([v.name] + [fmt_spread(m['ff_error'][(tg, 0.15)])
                               for tg in (-60.0, -30.0, 30.0, 60.0)] +
                   [f'{fmt_spread(d[30.0][k])} / {fmt_spread(d[60.0][k])}'
                    for k in ('outward', 'shift')])
    return ('### Ar sweep (deg unless noted), per ablation variant\n\n' + table(rows) +
            '\n\n### Feedforward error theta - desired at Ac 0.15 MPa (deg), per variant\n\n'
            'outward = (e(+a) - e(-a)) / 2, shift = (e(+a) + e(-a)) / 2.\n\n' + table(err))


def _section_pid(r) -> str:
    rows = [['target, Ac, mode', 'error (deg)', 'rise (s)', 'overshoot (%)', 'settling (s)']]
    for (tg, ac, mode), m in r['metrics'].items():
        rows.append([f'{tg:+g} deg, {ac:g}, {mode}', fmt_spread(m['error_deg'], 2),
                     fmt_spread(m['rise_time'], 2), fmt_spread(m['overshoot_pct']),
                     fmt_spread(m['settling_time'], 2)])
    res = [['variant', 'residual -30 deg', 'residual -60 deg']]
    for v in VARIANTS:
        x = r['residual'][v.name]
        res.append([v.name, fmt_spread(x[-30.0], 2), fmt_spread(x[-60.0], 2)])
    return ('### Step responses (error = theta - desired at the end)\n\n' + table(rows) +
            f"\n\nFigures 10-11 show seed {r['figure_seed']}.\n\n### PID residual (mean "
            '|error| after 5 s, deg), Ac 0.15, per variant\n\n' + table(res))


def _section_stiffness(r, angles, acs) -> str:
    rows = [['Ac (MPa)'] + [f'{a:+g} deg' for a in angles]]
    for a, ac in enumerate(acs):
        rows.append([f'{ac:g} measured'] + [fmt_spread(r['k'][a, j], 4)
                                            for j in range(len(angles))])
        rows.append([f'{ac:g} eq. 29, tangent at eps_bar'] +
                    [f'{x:.4f}' for x in r['eq29_tangent'][a]])
        rows.append([f'{ac:g} eq. 29, Taylor at eps = 0'] + [f'{x:.4f}' for x in r['eq29'][a]])
    tq = [['Ac, mode', 'peak deflection (deg)', 'final deflection (deg)']]
    for (ac, mode), v in r['torque_step'].items():
        tq.append([f'{ac:g}, {mode}', fmt_spread(v['peak'], 2), fmt_spread(v['final'], 2)])
    return ('### Static stiffness (N m/rad; dry friction off; blank: at a stop)\n\n' +
            table(rows) + '\n\n### Torque step 10 mN m at -30 deg (deflection from rest)\n\n' +
            table(tq))


def _section_tracking(r) -> str:
    rows = [['controller'] + [f'{hz:g} Hz: gain, phase (deg), RMS (deg)' for hz in r['hz']]]
    for c in r['controllers']:
        rows.append([c] + [', '.join((fmt_spread(r['sines'][(c, hz)]['gain'], 2),
                                      fmt_spread(r['sines'][(c, hz)]['phase_deg'], 0),
                                      fmt_spread(r['sines'][(c, hz)]['rms_deg'], 1)))
                           for hz in r['hz']])
    st = [['controller', 'error -30 / -60 (deg)', 'settling -30 / -60 (s)',
           'torque step peak / final (deg)']]
    for c in r['controllers']:
        a, b, t = r['steps'][(c, -30.0)], r['steps'][(c, -60.0)], r['steps'][(c, 'torque')]
        st.append([c, f"{fmt_spread(a['error_deg'], 2)} / {fmt_spread(b['error_deg'], 2)}",
                   f"{fmt_spread(a['settling_time'], 2)} / {fmt_spread(b['settling_time'], 2)}",
                   f"{fmt_spread(t['peak'])} / {fmt_spread(t['final'], 2)}"])
    tuned = [['controller', 'gains (p, i, d)', 'grid x (Kp, Ki)', 'IAE tuned / Table 5']]
    for name, t in r['tuned'].items():
        tuned.append([name, ', '.join(f'{g:.4g}' for g in t['gains']), f"{t['kp']:g}, "
                      f"{t['ki']:g}", f"{t['iae']:.3f} / {t.get('iae_table5', math.nan):.3f}"])
    return ('### Tracking +-20 deg about 0 deg, Ac 0.15 MPa\n\n' + table(rows) +
            '\n\n### Steps and torque step, same controllers\n\n' + table(st) +
            '\n\n### Gains tuned by one rule (least IAE, -60 deg step, first seed)\n\n' +
            table(tuned))


def _section_finger(r) -> str:
    rows = [['case', 'error theta - desired (deg)']]
    for d, e in r['ff'].items():
        rows.append([f'feedforward, MP delay {d:g} s', _joints(e)])
    for m, e in r['fb'].items():
        rows.append([f'{m}, MP delay 0.5 s', _joints(e, 2)])
    for v in VARIANTS:
        for d, e in r['variants'][v.name].items():
            rows.append([f'feedforward, {v.name}, delay {d:g} s', _joints(e)])
    for length, by_delay in sorted(r['extensor'].items()):
        for d, e in by_delay.items():
            rows.append([f'feedforward, extensor {length * 1e3:g} mm, delay {d:g} s',
                         _joints(e)])
    return '### Index finger step (section 6.2), Ac3 0.2 MPa\n\n' + table(rows)


def _section_delay(r) -> str:
    rows = [['model', 'benefit |e(0)| - |e(0.5 s)| (deg)', 'most flexed in 2 s, no delay',
             'most flexed in 2 s, delay 0.5 s']]
    for name, v in r.items():
        rows.append([name, _joints(v['benefit'], 2), _joints(v['most_flexed'][0.0]),
                     _joints(v['most_flexed'][0.5])])
    return '### The MP delay: where its benefit comes from\n\n' + table(rows)


def _section_calibration(r) -> str:
    rows = [['case', 'before', 'after']]
    for tg in (-30.0, -60.0):
        rows.append([f'1-DOF feedforward |error| {tg:g} deg',
                     fmt_spread(r['one_dof_before'][tg], 2),
                     fmt_spread(r['one_dof_after'][tg], 2)])
    for key, label in (('finger_no_delay', 'no delay'), ('finger_delay', 'MP delay 0.5 s')):
        rows.append([f'finger, calibrated for {label}', _joints(r[key]['before']),
                     _joints(r[key]['after'], 2)])
    rows.append(['finger, calibrated for the 0.5 s delay, run without it', '',
                 _joints(r['finger_cross'])])
    rows.append(['finger off the synergy (-30, -30, -30) deg, delay 0.5 s',
                 _joints(r['finger_off']['before']), _joints(r['finger_off']['after'])])
    return '### Calibration, each robot on itself\n\n' + table(rows)


def render(res: Mapping) -> str:
    """Return the markdown report: claims, then one section per experiment."""
    seeds = res['seeds']
    head = (f'# Paper vs simulation\n\nSeeds {seeds[0]}-{seeds[-1]} ({len(seeds)} simulated '
            'robots: actuator spread and sensor noise). Every number: mean [min, max] over '
            'the seeds; "holds" counts the seeds on which the claim holds.\n\n')
    claims = res.get('claims') or evaluate(res)
    out = [head, '## Claims\n\n' + table([['claim', 'paper', 'simulation', 'holds']] +
                                         [c.row() for c in claims])]
    sections = (('feedforward', _section_feedforward), ('pid_steps', _section_pid),
                ('tracking', _section_tracking), ('finger', _section_finger),
                ('delay', _section_delay), ('calibration', _section_calibration))
    if 'stiffness' in res:
        st = res['stiffness']
        out.append(_section_stiffness(st, st['angles'], st['acs']))
    for key, fn in sections:
        if key in res:
            out.append(fn(res[key]))
    times = ', '.join(f'{k} {v:.1f} s' for k, v in res['elapsed'].items())
    out.append(f'Run time: {times}.')
    return '\n\n'.join(out) + '\n'
