"""`ctsdr demo`: the simulated rig end to end, no hardware.

Strain is synthesized along the paper's trajectories (15 mm straight + arc of R39, R50,
R117; straight R-infinity) from the inverse calibration, with the effects the paper
reports: a linear strain ramp over the transition instead of a step, a loss of
sensitivity from the loose fit (reconstructed radii come out larger), a few microstrain
of noise and occasional invalid gauges. The frames go at the interrogator's 31.25 Hz
through a live `shape_node` in its own process over DDS; the demo collects the shapes
and the node's tip / shape errors, prints a Table-I style comparison with the paper's
published numbers and writes a PNG of reconstructed vs planned shapes.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import NamedTuple

import numpy as np

from ctsdr_shape.calibration import Calibration, load_calibration, paper_calibration
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.trajectory import JTrajectory

GAUGE_PITCH_M = 0.00065
RATE_HZ = 31.25
BASE_S_M = 0.400
LENGTH_M = 0.045
STRAIGHT_M = 0.015


class PaperRow(NamedTuple):
    label: str
    radius_m: float
    tip_error_mm: float
    shape_error_mm: float


# Table I of the paper (free-space bending above the line, drilling in Sawbones below).
PAPER_TABLE = (
    PaperRow('R117', 0.117, 0.97, 0.59),
    PaperRow('R50', 0.050, 0.78, 0.67),
    PaperRow('R39', 0.039, 1.32, 0.41),
    PaperRow('R-inf', math.inf, 0.20, 0.07),
)


@dataclass(frozen=True)
class SensingEffects:
    """What the loose fit of the fiber in the drill does to the measured strain."""

    transition_ramp_m: float = 0.008
    sensitivity: float = 0.93
    noise_ue: float = 3.0
    invalid_fraction: float = 0.005


def synthesize_strain(s_m: np.ndarray, plan: JTrajectory, calibration: Calibration, *,
                      base_s_m: float, effects: SensingEffects,
                      rng: np.random.Generator) -> np.ndarray:
    """Strain [ue] the fiber would report when the instrument lies along `plan`."""
    arc = s_m - base_s_m
    kappa = plan.curvature_per_m(arc)
    if effects.transition_ramp_m > 0.0:
        ramp = np.clip((arc - plan.straight_m) / effects.transition_ramp_m + 0.5, 0.0, 1.0)
        kappa = plan.curvature_of_arc_per_m * ramp * (arc >= 0.0)
    strain = calibration.strain_ue(effects.sensitivity * kappa)
    strain = strain + rng.normal(0.0, effects.noise_ue, strain.size)
    strain[rng.random(strain.size) < effects.invalid_fraction] = np.nan
    return strain


class TrialResult(NamedTuple):
    label: str
    tip_error_mm: float
    shape_error_mm: float
    frames: int
    shape_xy_m: np.ndarray


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--calibration', type=FsPath, default=None,
                        help='calibration YAML (default: the paper calibration)')
    parser.add_argument('--trials', type=int, default=3, help='trials per trajectory')
    parser.add_argument('--frames', type=int, default=16, help='frames per trial')
    parser.add_argument('--out', type=FsPath, default=FsPath('out/demo'),
                        help='folder for the PNG')
    parser.add_argument('--seed', type=int, default=7)


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.context import Context

    calibration = load_calibration(args.calibration) if args.calibration else paper_calibration()
    args.out.mkdir(parents=True, exist_ok=True)
    node_cmd = [sys.executable, '-m', 'ctsdr_shape.shape_node', '--ros-args',
                '-p', f'base_s_m:={BASE_S_M}', '-p', f'length_m:={LENGTH_M}',
                '-p', 'planned_enabled:=true', '-p', f'planned_straight_m:={STRAIGHT_M}']
    if args.calibration:
        node_cmd += ['-p', f'calibration_file:={args.calibration.resolve()}']
    print(f'[demo] starting shape_node: {" ".join(node_cmd[2:])}', flush=True)
    shape_node = subprocess.Popen(node_cmd)
    context = Context()
    rclpy.init(context=context)
    try:
        from ctsdr_tools.demo_rig import ShapeRig
        rig = ShapeRig(context)
        rig.wait_for_shape_node(timeout_s=30.0)
        results = []
        rng = np.random.default_rng(args.seed)
        s_m = np.arange(1000) * GAUGE_PITCH_M
        for row in PAPER_TABLE:
            plan = JTrajectory(STRAIGHT_M, row.radius_m)
            rig.set_plan_radius(0.0 if math.isinf(row.radius_m) else row.radius_m)
            for trial in range(args.trials):
                frames = [StrainFrame.create(
                    stamp_ns=time.time_ns(), frame_id='ctsdr_fiber', s_m=s_m,
                    strain_ue=synthesize_strain(s_m, plan, calibration, base_s_m=BASE_S_M,
                                                effects=SensingEffects(), rng=rng))
                    for _ in range(args.frames)]
                outcome = rig.stream(frames, rate_hz=RATE_HZ)
                results.append(TrialResult(row.label, outcome.tip_error_m * 1e3,
                                           outcome.shape_error_m * 1e3, outcome.frames,
                                           outcome.last_shape_xy_m))
        print_table(results)
        png = args.out / 'shapes.png'
        plot_shapes(results, png)
        print(f'[demo] shapes plotted to {png}')
        print(f'[demo] shape_node: {rig.diagnostics_summary()}')
        return 0
    finally:
        rclpy.try_shutdown(context=context)
        shape_node.terminate()
        try:
            shape_node.wait(timeout=10)
        except subprocess.TimeoutExpired:
            shape_node.kill()


def print_table(results: list[TrialResult]) -> None:
    print()
    print('Tip and shape errors, mean over trials (L = 45 mm), vs the paper\'s Table I')
    print(f'{"trajectory":<10} {"frames":>6}  {"tip error mm [%]":>18}  {"shape error mm [%]":>19}'
          f'  {"paper tip":>16}  {"paper shape":>16}')
    for row in PAPER_TABLE:
        mine = [r for r in results if r.label == row.label]
        tip = float(np.mean([r.tip_error_mm for r in mine]))
        shape = float(np.mean([r.shape_error_mm for r in mine]))
        frames = sum(r.frames for r in mine)
        pct = 100.0 / (LENGTH_M * 1e3)
        print(f'{row.label:<10} {frames:>6}  {tip:>8.2f} [{tip * pct:5.2f} %]  '
              f'{shape:>9.2f} [{shape * pct:5.2f} %]  {row.tip_error_mm:>6.2f} '
              f'[{row.tip_error_mm * pct:5.2f} %]  {row.shape_error_mm:>6.2f} '
              f'[{row.shape_error_mm * pct:5.2f} %]')
    print()


def plot_shapes(results: list[TrialResult], png: FsPath) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.8))
    arc = np.linspace(0.0, LENGTH_M, 200)
    for index, row in enumerate(PAPER_TABLE):
        color = f'C{index}'
        planned = JTrajectory(STRAIGHT_M, row.radius_m).points_m(arc) * 1e3
        ax.plot(planned[:, 0], planned[:, 1], '--', color=color, lw=1.2,
                label=f'{row.label} planned')
        for n, result in enumerate(r for r in results if r.label == row.label):
            xy = result.shape_xy_m * 1e3
            ax.plot(xy[:, 0], xy[:, 1], '-', color=color, lw=1.8, alpha=0.7,
                    label=f'{row.label} reconstructed' if n == 0 else None)
    ax.set_xlabel('x [mm]')
    ax.set_ylabel('y [mm]')
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title('CT-SDR shape: reconstructed (live shape_node) vs planned')
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
