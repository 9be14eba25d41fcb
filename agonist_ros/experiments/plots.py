"""
Matplotlib (Agg) figures analogous to the paper's Figs. 8, 9, 10-11 and 13-15.

Every function takes protocol results and an output path and returns the path written.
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
    ax.plot(sweep.ar, y, 'o', label='simulation (trial 1)')
    k, a = np.polyfit(sweep.ar, y, 1)
    ax.plot([0, 1], [a, a + k], '-', label=f'linear fit (y = {k:.2f} Ar + {a:.2f})')
    ax.plot([0, 1], [0, 1], '--', label='eq. 5')
    ax.set_xlabel('Ar')
    ax.set_ylabel('(θ − θmin) / (θmax − θmin)')
    ax.set_title(f'Fig. 8 analogue, Ac = {sweep.acs[ac_index]:.2f} MPa')
    return _finish(fig, ax, path, legend_size=8)


def fig9(sweep, path: str) -> str:
    """Plot steady-state angle vs Ar for each Ac (paper Fig. 9)."""
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for a, ac in enumerate(sweep.acs):
        ax.plot(sweep.ar, np.degrees(sweep.theta[a, 0]), 'o-', ms=3, label=f'Ac = {ac:.2f} MPa')
    ax.set_xlabel('Ar')
    ax.set_ylabel('steady-state angle (deg)')
    ax.set_title('Fig. 9 analogue (trial 1)')
    return _finish(fig, ax, path, legend_size=8)


def step_figure(steps, target_deg: float, path: str, trial: int = 0, title: str = '') -> str:
    """Plot the step responses to one target, feedforward vs PID per Ac (Figs. 10-11)."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(5, 3.5))
    styles = {'feedforward': '-', 'feedback': ':', 'feedforward_feedback': '-.'}
    for i, lab in enumerate(steps.labels):
        if lab['target_deg'] != target_deg or lab['trial'] != trial:
            continue
        ax.plot(res.t, np.degrees(res.theta[i, :, 0]), styles.get(lab['mode'], '--'),
                label=f"{lab['mode']}, Ac = {lab['ac']:.2f}")
    ax.axhline(target_deg, color='k', lw=0.6, ls='--', label='desired')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('joint angle (deg)')
    ax.set_title(title or f'Step response {target_deg:g} deg (trial {trial + 1})')
    return _finish(fig, ax, path, legend_size=7)


def finger_figure(steps, joint: int, target_deg: float, path: str, name: str) -> str:
    """Plot one finger joint's response with and without the MP delay (Figs. 13-15)."""
    res = steps.result
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for i, lab in enumerate(steps.labels):
        if lab['trial'] != 0:
            continue
        style = '-' if lab['delay'] > 0 else ':'
        ax.plot(res.t, np.degrees(res.theta[i, :, joint]), style,
                label=f"{lab['mode']}, MP delay {lab['delay']:g} s")
    ax.axhline(target_deg, color='k', lw=0.6, ls='--', label='desired')
    ax.set_xlim(0, min(5.0, res.t[-1]))
    ax.set_xlabel('time (s)')
    ax.set_ylabel(f'{name} angle (deg)')
    ax.set_title(f'{name}: {target_deg:g} deg')
    return _finish(fig, ax, path, legend_size=7)


def deg(x) -> float:
    """Return radians as degrees (float)."""
    return float(x) * 180.0 / math.pi
