"""The paper's figures from trial bags, as PNG and SVG (`ctsdr plot BAG...`).

- `strain_steps`: strain along the sensor at each insertion step against the position from
  the guide's exit (the paper's Fig. 6A / 7B axis: negative = behind the exit, in the rigid
  straight section; 0 .. d = the deployed, bending section), the mean over trials with
  +-1 SD across trials shaded; one panel per tube.
- `shapes`: reconstructed deployed shapes at every step against the truth (plan,
  measured radius or digitized centerline) in ctsdr_base (Figs. 6B / 7C).
- `errors`: tip and shape error per step, mean +- SD across trials, per tube.
Each figure is evaluated exactly as `ctsdr evaluate` does (same options). ROS-free and
CLI-free; the command line is `ctsdr_bag.verbs.plot`.
"""
from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import TrialEvaluation, Truth, summarize
from ctsdr_shape.geometry import plan_points_in_base
from ctsdr_shape.shape_config import config_from_values
from ctsdr_shape.trajectory import JTrajectory

FIGURES = ('strain_steps', 'shapes', 'errors')


def _step_key(insertion_m: float) -> float:
    return round(insertion_m * 1e3, 1)


def _save(fig, folder: Path, name: str) -> list[Path]:
    paths = [folder / f'{name}.png', folder / f'{name}.svg']
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    return paths


def _by_tube(trials: list[TrialEvaluation]) -> dict[str, list[TrialEvaluation]]:
    groups: dict[str, list[TrialEvaluation]] = defaultdict(list)
    for trial in trials:
        groups[f'{trial.tube} ({trial.truth})'].append(trial)
    return dict(sorted(groups.items()))


def plot_strain_steps(trials: list[TrialEvaluation], folder: Path, plt) -> list[Path]:
    groups = _by_tube(trials)
    fig, axes = plt.subplots(len(groups), 1, figsize=(8, 3.2 * len(groups)), squeeze=False)
    for ax, (label, group) in zip(axes[:, 0], groups.items()):
        geometry = config_from_values(group[0].values).geometry
        deepest = max((s.deployed_m for t in group for s in t.steps), default=0.0)
        grid = np.linspace(-0.030, deepest + 0.005, 600)
        profiles: dict[float, list[np.ndarray]] = defaultdict(list)
        for trial in group:
            for step in trial.steps:
                x = geometry.position_from_exit_m(step.s_m, step.step.insertion_m)
                order = np.argsort(x)
                profiles[_step_key(step.step.insertion_m)].append(np.interp(
                    grid, x[order], step.strain_mean_ue[order], left=np.nan, right=np.nan))
        ax.axvspan(grid[0] * 1e3, 0.0, color='0.88', label='behind the exit (rigid, straight)')
        ax.axvspan(0.0, deepest * 1e3, color='#dcebf7', label='deployed (flexible, bending)')
        for index, (step_mm, curves) in enumerate(sorted(profiles.items())):
            stack = np.vstack(curves)
            mean = np.nanmean(stack, axis=0)
            color = f'C{index}'
            ax.plot(grid * 1e3, mean, color=color, lw=1.4,
                    label=f'{step_mm:g} mm (n={len(curves)})')
            if len(curves) > 1:
                sd = np.nanstd(stack, axis=0, ddof=1)
                ax.fill_between(grid * 1e3, mean - sd, mean + sd, color=color, alpha=0.25,
                                lw=0)
        ax.set_title(f'{label}: strain along the sensor at each insertion step')
        ax.set_xlabel('position from the guide exit along the fiber [mm]')
        ax.set_ylabel('strain [µε]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    paths = _save(fig, folder, 'strain_steps')
    plt.close(fig)
    return paths


def _truth_curve(trial: TrialEvaluation, truth: Truth, straight_m: float,
                 deepest_m: float) -> list[np.ndarray]:
    if truth.kind == 'auto':
        truth = trial.truth_used         # resolved per trial (drilled radius or plan)
    if truth.kind == 'centerline':
        return list(truth.centerlines.values())
    if not trial.values.get('planned_enabled'):
        return []
    # the trajectory this trial was evaluated against (evaluate_trial put it in its
    # values), so trials evaluated against different truths each draw their own
    radius = float(trial.values['planned_radius_m'])
    plan = JTrajectory(straight_m, math.inf if radius == 0.0 else radius)
    return [plan_points_in_base(plan, np.linspace(-straight_m, deepest_m, 300))]


def plot_shapes(trials: list[TrialEvaluation], folder: Path, plt, truth: Truth,
                straight_m: float) -> list[Path]:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.axvspan(-straight_m * 1e3, 0.0, color='0.88', label='guide (behind the exit)')
    for index, (label, group) in enumerate(_by_tube(trials).items()):
        color = f'C{index}'
        deepest = max((s.deployed_m for t in group for s in t.steps), default=0.0)
        for n, curve in enumerate(_truth_curve(group[0], truth, straight_m, deepest)):
            ax.plot(curve[:, 0] * 1e3, curve[:, 1] * 1e3, '--', color=color, lw=1.0,
                    label=f'{label} truth' if n == 0 else None)
        first = True
        for trial in group:
            for step in trial.steps:
                xy = step.shape_xy_m * 1e3
                ax.plot(xy[:, 0], xy[:, 1], '-', color=color, lw=1.2, alpha=0.7,
                        label=f'{label} reconstructed' if first else None)
                ax.plot(*step.tip_xy_m * 1e3, 'o', color=color, ms=3)
                first = False
    ax.set_xlabel('x [mm] (ctsdr_base: origin at the guide exit, +x along the guide)')
    ax.set_ylabel('y [mm]')
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title('Deployed shape at every insertion step: reconstructed vs truth')
    fig.tight_layout()
    paths = _save(fig, folder, 'shapes')
    plt.close(fig)
    return paths


def plot_errors(trials: list[TrialEvaluation], folder: Path, plt) -> list[Path]:
    rows = summarize(trials)
    fig, (tip_ax, shape_ax) = plt.subplots(1, 2, figsize=(9, 3.6))
    groups: dict[str, list] = defaultdict(list)
    for row in rows:
        groups[f'{row.tube} ({row.truth})'].append(row)
    for index, (label, group) in enumerate(sorted(groups.items())):
        steps = [r.insertion_mm for r in group]
        for ax, mean, sd in ((tip_ax, [r.tip_error_mm for r in group],
                              [r.tip_error_sd_mm for r in group]),
                             (shape_ax, [r.shape_error_mm for r in group],
                              [r.shape_error_sd_mm for r in group])):
            sd = [0.0 if not math.isfinite(v) else v for v in sd]
            ax.errorbar(steps, mean, yerr=sd, color=f'C{index}', marker='o', ms=4, capsize=3,
                        label=label)
    for ax, what in ((tip_ax, 'tip error'), (shape_ax, 'shape error')):
        ax.set_xlabel('stage insertion [mm]')
        ax.set_ylabel(f'{what} [mm]')
        ax.grid(True, alpha=0.3)
        ax.set_title(f'{what} per step (mean ± SD over trials)')
    tip_ax.legend(fontsize=7)
    fig.tight_layout()
    paths = _save(fig, folder, 'errors')
    plt.close(fig)
    return paths


def make_figures(trials: list[TrialEvaluation], folder: Path, truth: Truth,
                 straight_m: float) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    if not any(t.steps for t in trials):
        raise BagError('no insertion step with a deployed shape to plot')
    folder.mkdir(parents=True, exist_ok=True)
    return (plot_strain_steps(trials, folder, plt)
            + plot_shapes(trials, folder, plt, truth, straight_m)
            + plot_errors(trials, folder, plt))
