"""
Matplotlib (Agg) figures of the paper's experiments and of the ones beyond it.

The paper's Figs. 8, 9, 10-11 and 13-15; the ablations, stiffness, torque step, tracking
and MP-delay study.

Every function takes protocol results and an output path and returns the path written.
Time series show one seed (a robot); spreads over seeds are drawn as bands or error bars.
"""

import math

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402, I100, I202
import numpy as np  # noqa: E402


def _finish(fig, ax, path: str, legend_size: int) -> str:
    """Add legend and grid, save the figure to ``path`` and close it; return ``path``."""
    ax.legend(fontsize=legend_size)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def fig8(sweep, ac_index: int, path: str, fit=None) -> str:
    """Plot normalised angle vs Ar with its linear fit and eq. 5 (paper Fig. 8)."""
    y = (sweep.theta[ac_index, 0] - sweep.theta_min) / (sweep.theta_max - sweep.theta_min)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.plot(sweep.ar, y, 'o', label='simulation (first seed)')
    k, a = np.polyfit(sweep.ar, y, 1)
    ax.plot([0, 1], [a, a + k], '-', label=f'linear fit (y = {k:.2f} Ar + {a:.2f})')
    ax.plot([0, 1], [0, 1], '--', label='eq. 5')
    ax.set_xlabel('Ar')
    ax.set_ylabel('(θ − θmin) / (θmax − θmin)')
    ax.set_title(f'Fig. 8 analogue, Ac = {sweep.acs[ac_index]:.2f} MPa')
    return _finish(fig, ax, path, legend_size=8)


def fig9(sweep, path: str) -> str:
    """Plot steady-state angle vs Ar for each Ac, first seed and band over seeds (Fig. 9)."""
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for a, ac in enumerate(sweep.acs):
        deg = np.degrees(sweep.theta[a])
        line, = ax.plot(sweep.ar, deg[0], 'o-', ms=3, label=f'Ac = {ac:.2f} MPa')
        if deg.shape[0] > 1:
            ax.fill_between(sweep.ar, deg.min(axis=0), deg.max(axis=0), alpha=0.2,
                            color=line.get_color(), lw=0)
    ax.set_xlabel('Ar')
    ax.set_ylabel('steady-state angle (deg)')
    ax.set_title(f'Fig. 9 analogue (first seed; band: {sweep.theta.shape[1]} seeds)',
                 fontsize=9)
    return _finish(fig, ax, path, legend_size=8)


def step_figure(steps, target_deg: float, path: str, seed: int = 0, title: str = '') -> str:
    """Plot the step responses to one target, feedforward vs PID per Ac (Figs. 10-11)."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(5, 3.5))
    styles = {'feedforward': '-', 'feedback': ':', 'feedforward_feedback': '-.'}
    for i, lab in enumerate(steps.labels):
        if lab['target_deg'] != target_deg or lab['seed'] != seed:
            continue
        ax.plot(res.t, np.degrees(res.theta[i, :, 0]), styles.get(lab['mode'], '--'),
                label=f"{lab['mode']}, Ac = {lab['ac']:.2f}")
    ax.axhline(target_deg, color='k', lw=0.6, ls='--', label='desired')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('joint angle (deg)')
    ax.set_title(title or f'Step response {target_deg:g} deg (seed {seed})')
    return _finish(fig, ax, path, legend_size=7)


def finger_figure(steps, joint: int, target_deg: float, path: str, name: str,
                  seed: int = 0) -> str:
    """Plot one finger joint's response with and without the MP delay (Figs. 13-15)."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for i, lab in enumerate(steps.labels):
        if lab['seed'] != seed:
            continue
        style = '-' if lab['delay'] > 0 else ':'
        ax.plot(res.t, np.degrees(res.theta[i, :, joint]), style,
                label=f"{lab['mode']}, MP delay {lab['delay']:g} s")
    ax.axhline(target_deg, color='k', lw=0.6, ls='--', label='desired')
    ax.set_xlim(0, min(5.0, res.t[-1]))
    ax.set_xlabel('time (s)')
    ax.set_ylabel(f'{name} angle (deg)')
    ax.set_title(f'{name}: {target_deg:g} deg (seed {seed})')
    return _finish(fig, ax, path, legend_size=7)


def _bars(ax, groups, series, values, ylabel: str) -> None:
    """Draw grouped bars of ``values[s][g]`` (per-seed arrays): mean, whiskers min..max."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for k, name in enumerate(series):
        v = [np.asarray(values[name][g], dtype=float) for g in groups]
        mean = np.array([np.nanmean(a) for a in v])
        err = np.maximum(np.array([[m - np.nanmin(a) for m, a in zip(mean, v)],
                                   [np.nanmax(a) - m for m, a in zip(mean, v)]]), 0.0)
        ax.bar(x + (k - (len(series) - 1) / 2) * width, mean, width, yerr=err, capsize=2,
               label=name)
    ax.set_xticks(x)
    ax.set_xticklabels([str(g) for g in groups], fontsize=8)
    ax.axhline(0.0, color='k', lw=0.6)
    ax.set_ylabel(ylabel)


def ff_error_figure(variants, targets, path: str, ac: float = 0.15) -> str:
    """Plot the feedforward steady-state error per target for every ablation variant."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    values = {name: {f'{tg:+g}': r['ff_error'][(tg, ac)] for tg in targets}
              for name, r in variants.items()}
    _bars(ax, [f'{tg:+g}' for tg in targets], list(variants), values,
          'feedforward error θ − θd (deg)')
    ax.set_xlabel(f'target (deg), Ac = {ac:g} MPa')
    ax.set_title('Feedforward error per ablation (bar: mean, whisker: min-max over seeds)',
                 fontsize=9)
    return _finish(fig, ax, path, legend_size=6)


def stiffness_figure(res, acs, angles, path: str) -> str:
    """Plot measured static stiffness vs resting angle per Ac, with eq. 29's predictions."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for a, ac in enumerate(acs):
        k, rest = res['k'][a], res['rest_deg'][a]
        ok = ~np.all(np.isnan(k), axis=1)          # angles where the joint is off the stops
        k, rest = k[ok], rest[ok]
        mean = np.nanmean(k, axis=1)
        line = ax.errorbar(np.nanmean(rest, axis=1), mean,
                           yerr=np.maximum([mean - np.nanmin(k, axis=1),
                                            np.nanmax(k, axis=1) - mean], 0.0),
                           fmt='o-', ms=4, capsize=2, label=f'measured, Ac = {ac:g}')
        color = line[0].get_color()
        ax.plot(angles, res['eq29'][a], ':', color=color, lw=1)
        ax.plot(angles, res['eq29_tangent'][a], '--', color=color, lw=1)
    ax.plot([], [], 'k:', lw=1, label='eq. 29, Taylor at ε = 0')
    ax.plot([], [], 'k--', lw=1, label='eq. 29, tangent at ε̄')
    ax.set_xlabel('resting angle (deg)')
    ax.set_ylabel('static stiffness (N m/rad)')
    ax.set_title('Static stiffness (dry friction off; NaN at a stop)', fontsize=9)
    return _finish(fig, ax, path, legend_size=7)


def torque_figure(steps, path: str, seed: int = 0) -> str:
    """Plot the deflection under the external torque step per Ac and mode."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    styles = {'feedforward': '-', 'feedback': ':', 'feedforward_feedback': '-.'}
    pre = res.theta[:, (res.t > 2.5) & (res.t <= 3.0), 0].mean(axis=1)
    for i, lab in enumerate(steps.labels):
        if lab['seed'] != seed:
            continue
        ax.plot(res.t, np.degrees(res.theta[i, :, 0] - pre[i]), styles.get(lab['mode'], '--'),
                label=f"{lab['mode']}, Ac = {lab['ac']:g}")
    ax.set_xlim(2.5, res.t[-1])
    ax.set_xlabel('time (s)')
    ax.set_ylabel('deflection from rest (deg)')
    ax.set_title(f"Torque step {lab['torque'] * 1e3:g} mN m at 3 s (seed {seed})", fontsize=9)
    return _finish(fig, ax, path, legend_size=6)


def sine_figure(steps, hz: float, path: str, seed: int = 0) -> str:
    """Plot the sinusoidal target and every controller's response (one seed)."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(6, 3.8))
    first = True
    for i, lab in enumerate(steps.labels):
        if lab['seed'] != seed:
            continue
        if first:
            ax.plot(res.t, np.degrees(res.targets[i, :, 0]), 'k--', lw=0.8, label='desired')
            first = False
        ax.plot(res.t, np.degrees(res.theta[i, :, 0]), lw=1, label=lab['controller'])
    ax.set_xlim(res.t[-1] - 2.0 / hz, res.t[-1])
    ax.set_xlabel('time (s)')
    ax.set_ylabel('joint angle (deg)')
    ax.set_title(f'Tracking {hz:g} Hz (seed {seed})', fontsize=9)
    return _finish(fig, ax, path, legend_size=6)


def delay_figure(runs, targets_deg, path: str, names=('DIP', 'PIP', 'MP')) -> str:
    """Plot the finger joints with and without the MP delay for each model variant."""
    fig, axes = plt.subplots(1, len(runs), figsize=(4.0 * len(runs), 3.6), squeeze=False)
    for ax, (title, (steps, seed)) in zip(axes[0], runs.items()):
        res = steps.result
        for i, lab in enumerate(steps.labels):
            if lab['seed'] != seed:
                continue
            style = '-' if lab['delay'] > 0 else ':'
            for j, name in enumerate(names):
                ax.plot(res.t, np.degrees(res.theta[i, :, j]), style, color=f'C{j}',
                        label=f"{name}, delay {lab['delay']:g} s")
        for j, tg in enumerate(targets_deg):
            ax.axhline(tg, color=f'C{j}', lw=0.5, ls='--')
        ax.set_xlim(0, 3.0)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('time (s)')
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel('joint angle (deg)')
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def deg(x) -> float:
    """Return radians as degrees (float)."""
    return float(x) * 180.0 / math.pi
