"""`ctsdr demo`: the whole simulated rig end to end, no hardware.

Brings up, each as its own process over real DDS and real transports:
  sim_stage   the drive Arduino, simulated, on a pseudo-terminal
  drive_node  the stage and drill driver, on that pty (exactly as on /dev/ttyUSB0)
  mock_odisi  the interrogator, serving the ODiSI stream on loopback TCP; it learns the
              insertion from drive_node's joint_states and bends the fiber along the
              mounted NiTi tube's J-trajectory (with the paper's sensitivity loss,
              transition ramp, noise and null gauges)
  odisi_node  the ODiSI client, publishing strain
  shape_node  strain + joint_states -> the deployed shape (in ctsdr_base, at the guide's
              exit), with the tip / shape error against the plan's first d
and runs the paper's free-bending protocol for each tube (R117, R50, R39, straight):
home the stage; then in 10 mm steps to the full 50 mm of NiTi out of the guide (the
J's 15 mm straight run is the guide the arm inserts, behind the exit): drill up to
320 rpm, insert at 1.5 mm/s, drill down to 0, record the shape at rest. It prints the
tip and the errors at every step, a Table-I style comparison with the paper's published
errors, and writes a PNG of reconstructed vs planned shapes at every step. Every node's
log goes to OUT/logs.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path as FsPath
from typing import NamedTuple

import numpy as np

from ctsdr_shape.trajectory import JTrajectory
from ctsdr_tools.bringup import BringupError, ProcessGroup

TRAVEL_M = 0.050          # NiTi tube out of the guide at full insertion (paper)
STRAIGHT_M = 0.015        # the J's straight run: the guide, behind its exit
DRILL_RAD_S = 320.0 * 2.0 * math.pi / 60.0


class PaperRow(NamedTuple):
    """One row of the paper's Table I, as printed (its percentages are its own rounding)."""

    label: str
    radius_m: float
    tip_error_mm: float
    tip_error_pct: float
    shape_error_mm: float
    shape_error_pct: float
    condition: str


def _paper_rows() -> tuple[PaperRow, ...]:
    """The tubes the demo mounts, with the paper's Table I row for each (one table:
    ctsdr_bag.evaluate's, figures as printed): free bending for R117, R50, R39; the paper
    has no free-bending straight run, so R-inf compares with its straight drilling result
    in Sawbones."""
    from ctsdr_bag.evaluate import PAPER_TABLE_I, radius_from_label
    rows = {row.label: row for row in PAPER_TABLE_I}
    conditions = {'free bending': 'free bending', 'Sawbones': 'drilled in Sawbones'}
    return tuple(PaperRow(label, radius_from_label(label), rows[label].tip_error_mm,
                          rows[label].tip_error_pct, rows[label].shape_error_mm,
                          rows[label].shape_error_pct, conditions[rows[label].section])
                 for label in ('R117', 'R50', 'R39', 'R-inf'))


PAPER_TABLE = _paper_rows()


class StepResult(NamedTuple):
    """The deployed shape at rest after one insertion step."""

    insertion_mm: float
    frames: int
    tip_error_mm: float
    shape_error_mm: float
    tip_xy_m: np.ndarray
    shape_xy_m: np.ndarray


class TubeResult(NamedTuple):
    label: str
    steps: list[StepResult]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--tubes', default=','.join(r.label for r in PAPER_TABLE),
                        help='comma-separated tubes to run (default: all four)')
    parser.add_argument('--speed-mps', type=float, default=0.0015,
                        help='insertion speed, m/s (paper: 0.0015)')
    parser.add_argument('--steps-mm', default='10,20,30,40,50',
                        help='stage insertion targets in mm (NiTi out of the guide); the '
                        'paper steps 10 mm to the full 50 mm')
    parser.add_argument('--record-s', type=float, default=1.0,
                        help='strain recorded at rest after each step, s')
    parser.add_argument('--watchdog-ms', type=int, default=1000,
                        help='drive communication watchdog for the simulated rig, ms')
    parser.add_argument('--out', type=FsPath, default=FsPath('out/demo'),
                        help='folder for the PNG and the node logs')


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.context import Context

    from ctsdr_tools.demo_rig import RigClient, RigError

    by_label = {row.label: row for row in PAPER_TABLE}
    try:
        tubes = [by_label[label.strip()] for label in args.tubes.split(',') if label.strip()]
        steps_m = [float(v) * 1e-3 for v in args.steps_mm.split(',')]
    except (KeyError, ValueError) as exc:
        print(f'ctsdr demo: bad --tubes or --steps-mm ({exc}); tubes are {", ".join(by_label)}')
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    context = Context()
    rclpy.init(context=context)
    results: list[TubeResult] = []
    with tempfile.TemporaryDirectory(prefix='ctsdr-demo-') as tmp, \
            ProcessGroup(args.out / 'logs') as group:
        link = FsPath(tmp) / 'ttyCTSDR'
        try:
            print(f'[demo] sim_stage on a pty linked at {link}; drive_node on it', flush=True)
            group.start('sim_stage', [sys.executable, '-m', 'ctsdr_drive.sim_stage',
                                      '--link', str(link)])
            _wait_for_path(link, group)
            # Six Python processes share this machine's cores with the simulated Arduino, so
            # heartbeats can be late by more than the real rig's 250 ms; the demo's watchdog
            # is looser so a busy machine does not trip it. The lab config keeps 250 ms.
            group.start_node('drive_node', 'ctsdr_drive.drive_node',
                             {'port': str(link), 'insertion_speed_mps': args.speed_mps,
                              'watchdog_ms': args.watchdog_ms})
            rig = RigClient(context)
            rig.wait_for_drive(group.check_alive)
            print('[demo] homing the stage', flush=True)
            rig.home(group.check_alive)
            for row in tubes:
                results.append(_run_tube(group, rig, row, steps_m, args))
            rig.stop()
        except (RigError, BringupError) as exc:
            print(f'[demo] FAILED: {exc}\n[demo] node logs are in {args.out / "logs"}')
            return 1
        finally:
            rclpy.try_shutdown(context=context)
    print_table(results)
    png = args.out / 'shapes.png'
    plot_shapes(results, png)
    print(f'[demo] shapes plotted to {png}; node logs in {args.out / "logs"}')
    return 0


def _wait_for_path(path: FsPath, group: ProcessGroup, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        group.check_alive()
        if time.monotonic() > deadline:
            raise BringupError(f'{path} did not appear within {timeout_s} s')
        time.sleep(0.05)


def _run_tube(group: ProcessGroup, rig, row: PaperRow, steps_m: list[float],
              args: argparse.Namespace) -> TubeResult:
    radius = 0.0 if math.isinf(row.radius_m) else row.radius_m
    # The mock binds port 0 and reports the port it got: no free-port-then-bind race.
    started_ns = time.time_ns()
    started = [group.start_node('mock_odisi', 'ctsdr_interrogator.mock_odisi_node',
                                {'port': 0, 'tube_radius_m': radius,
                                 'diagnostics_period_s': 0.2})]
    try:
        port = rig.wait_for_mock_port(started_ns, group.check_alive)
        print(f'[demo] {row.label}: mounting the tube (mock_odisi on 127.0.0.1:{port})',
              flush=True)
        started += [
            group.start_node('odisi_node', 'ctsdr_interrogator.odisi_node',
                             {'host': '127.0.0.1', 'port': port}),
            group.start_node('shape_node', 'ctsdr_shape.shape_node',
                             {'planned_enabled': True, 'planned_radius_m': radius,
                              'planned_straight_m': STRAIGHT_M, 'travel_m': TRAVEL_M}),
        ]
        rig.wait_for_shapes(group.check_alive)
        steps: list[StepResult] = []
        for target in steps_m:
            rig.set_drill(True, group.check_alive)
            rig.wait_drill(DRILL_RAD_S, group.check_alive)
            rig.move_to(target, args.speed_mps, group.check_alive)
            rig.set_drill(False, group.check_alive)
            rig.wait_drill(0.0, group.check_alive)
            recording = rig.record(args.record_s)
            step = StepResult(rig.insertion_m * 1e3, recording.frames,
                              recording.tip_error_m * 1e3, recording.shape_error_m * 1e3,
                              recording.tip_xy_m, recording.shape_xy_m)
            steps.append(step)
            print(f'[demo] {row.label}: insertion {step.insertion_mm:5.2f} mm, tip at '
                  f'({step.tip_xy_m[0] * 1e3:6.2f}, {step.tip_xy_m[1] * 1e3:6.2f}) mm, '
                  f'tip error {step.tip_error_mm:5.2f} mm, shape error '
                  f'{step.shape_error_mm:5.2f} mm, {step.frames} shapes', flush=True)
        print(f'[demo] {row.label}: retracting', flush=True)
        rig.move_to(0.0, max(args.speed_mps, 0.005), group.check_alive)
        return TubeResult(row.label, steps)
    finally:
        for process in reversed(started):
            group.stop(process)


def print_table(results: list[TubeResult]) -> None:
    """Per-step errors (normalised by the deployed length d) and the paper's Table I,
    printed next to the full-insertion step (the paper normalises by 45 mm)."""
    print()
    print("Tip and shape errors at every insertion step (deployed shape vs the plan's first d; "
          "[%] of d), vs the paper's Table I at full insertion (figures as printed, [%] of 45 mm)")
    print(f'{"trajectory":<10} {"step mm":>7} {"frames":>6}  {"tip error mm [%]":>18}  '
          f'{"shape error mm [%]":>19}  {"paper tip":>16}  {"paper shape":>16}  paper condition')
    paper = {row.label: row for row in PAPER_TABLE}
    for result in results:
        row = paper[result.label]
        for index, step in enumerate(result.steps):
            pct = 100.0 / step.insertion_mm if step.insertion_mm > 0 else math.nan
            tip, shape = step.tip_error_mm, step.shape_error_mm
            line = (f'{row.label:<10} {step.insertion_mm:>7.2f} {step.frames:>6}  '
                    f'{tip:>8.2f} [{tip * pct:5.2f} %]  {shape:>9.2f} [{shape * pct:5.2f} %]')
            if index == len(result.steps) - 1:
                line += (f'  {row.tip_error_mm:>6.2f} [{row.tip_error_pct:5.2f} %]  '
                         f'{row.shape_error_mm:>6.2f} [{row.shape_error_pct:5.2f} %]  '
                         f'{row.condition}')
            print(line)
    print()


def plot_shapes(results: list[TubeResult], png: FsPath) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from ctsdr_shape.geometry import plan_points_in_base

    paper = {row.label: row for row in PAPER_TABLE}
    fig, ax = plt.subplots(figsize=(9, 4.2))
    ax.axvspan(-STRAIGHT_M * 1e3, 0.0, color='0.85', label='guide (rigid, straight)')
    arc = np.linspace(-STRAIGHT_M, TRAVEL_M, 300)
    for index, result in enumerate(results):
        color = f'C{index}'
        plan = JTrajectory(STRAIGHT_M, paper[result.label].radius_m)
        planned = plan_points_in_base(plan, arc) * 1e3
        ax.plot(planned[:, 0], planned[:, 1], '--', color=color, lw=1.0,
                label=f'{result.label} planned')
        for n, step in enumerate(result.steps):
            xy = step.shape_xy_m * 1e3
            ax.plot(xy[:, 0], xy[:, 1], '-', color=color, lw=1.6, alpha=0.8,
                    label=f'{result.label} reconstructed (each step)' if n == 0 else None)
            ax.plot(xy[-1, 0], xy[-1, 1], 'o', color=color, ms=3)
    ax.set_xlabel('x [mm] (ctsdr_base: origin at the guide exit)')
    ax.set_ylabel('y [mm]')
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title('CT-SDR deployed shape at every insertion step: reconstructed (live rig) vs '
                 'planned')
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
