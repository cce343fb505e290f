"""`ctsdr demo`: the whole simulated rig end to end, no hardware.

Brings up, each as its own process over real DDS and real transports:
  sim_stage   the drive Arduino, simulated, on a pseudo-terminal
  drive_node  the stage and drill driver, on that pty (exactly as on /dev/ttyUSB0)
  mock_odisi  the interrogator, serving the ODiSI stream on loopback TCP; it learns the
              insertion from drive_node's joint_states and bends the fiber along the
              mounted NiTi tube's J-trajectory (with the paper's sensitivity loss,
              transition ramp, noise and null gauges)
  odisi_node  the ODiSI client, publishing strain
  shape_node  strain -> shape, with the tip / shape error against the plan
and runs the paper's free-bending protocol for each tube (R117, R50, R39, straight):
home the stage; then in steps to 45 mm: drill up to 320 rpm, insert at 1.5 mm/s, drill
down to 0, record the shape at rest. It prints the tip progression and a Table-I style
comparison with the paper's published errors and writes a PNG of reconstructed vs
planned shapes. Every node's log goes to OUT/logs.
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

LENGTH_M = 0.045
STRAIGHT_M = 0.015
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


# Table I of the paper, figures as printed: free-space bending (R117, R50, R39); the
# paper has no free-bending straight run, so R-inf compares with its straight drilling
# result in Sawbones (R_inf, "w/ Sawbones").
PAPER_TABLE = (
    PaperRow('R117', 0.117, 0.97, 2.14, 0.59, 1.31, 'free bending'),
    PaperRow('R50', 0.050, 0.78, 1.73, 0.67, 1.49, 'free bending'),
    PaperRow('R39', 0.039, 1.32, 2.92, 0.41, 0.92, 'free bending'),
    PaperRow('R-inf', math.inf, 0.20, 0.44, 0.07, 0.16, 'drilled in Sawbones'),
)


class TubeResult(NamedTuple):
    label: str
    tip_error_mm: float
    shape_error_mm: float
    frames: int
    shape_xy_m: np.ndarray


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--tubes', default=','.join(r.label for r in PAPER_TABLE),
                        help='comma-separated tubes to run (default: all four)')
    parser.add_argument('--speed-mps', type=float, default=0.0015,
                        help='insertion speed, m/s (paper: 0.0015)')
    parser.add_argument('--steps-mm', default='10,20,30,40,45',
                        help='insertion targets in mm; the last is the full 45 mm')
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
                              'planned_straight_m': STRAIGHT_M, 'length_m': LENGTH_M}),
        ]
        rig.wait_for_shapes(group.check_alive)
        recording = None
        for target in steps_m:
            rig.set_drill(True, group.check_alive)
            rig.wait_drill(DRILL_RAD_S, group.check_alive)
            rig.move_to(target, args.speed_mps, group.check_alive)
            rig.set_drill(False, group.check_alive)
            rig.wait_drill(0.0, group.check_alive)
            recording = rig.record(args.record_s)
            print(f'[demo] {row.label}: insertion {rig.insertion_m * 1e3:5.2f} mm, tip at '
                  f'({recording.tip_xy_m[0] * 1e3:6.2f}, {recording.tip_xy_m[1] * 1e3:6.2f}) mm, '
                  f'{recording.frames} shapes', flush=True)
        print(f'[demo] {row.label}: retracting', flush=True)
        rig.move_to(0.0, max(args.speed_mps, 0.005), group.check_alive)
        return TubeResult(row.label, recording.tip_error_m * 1e3, recording.shape_error_m * 1e3,
                          recording.frames, recording.shape_xy_m)
    finally:
        for process in reversed(started):
            group.stop(process)


def print_table(results: list[TubeResult]) -> None:
    pct = 100.0 / (LENGTH_M * 1e3)
    print()
    print('Tip and shape errors at full insertion (L = 45 mm), vs the paper\'s Table I')
    print(f'{"trajectory":<10} {"frames":>6}  {"tip error mm [%]":>18}  {"shape error mm [%]":>19}'
          f'  {"paper tip":>16}  {"paper shape":>16}  paper condition')
    paper = {row.label: row for row in PAPER_TABLE}
    for result in results:
        row = paper[result.label]
        tip, shape = result.tip_error_mm, result.shape_error_mm
        print(f'{row.label:<10} {result.frames:>6}  {tip:>8.2f} [{tip * pct:5.2f} %]  '
              f'{shape:>9.2f} [{shape * pct:5.2f} %]  {row.tip_error_mm:>6.2f} '
              f'[{row.tip_error_pct:5.2f} %]  {row.shape_error_mm:>6.2f} '
              f'[{row.shape_error_pct:5.2f} %]  {row.condition}')
    print()


def plot_shapes(results: list[TubeResult], png: FsPath) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    paper = {row.label: row for row in PAPER_TABLE}
    fig, ax = plt.subplots(figsize=(9, 3.8))
    arc = np.linspace(0.0, LENGTH_M, 200)
    for index, result in enumerate(results):
        color = f'C{index}'
        planned = JTrajectory(STRAIGHT_M, paper[result.label].radius_m).points_m(arc) * 1e3
        ax.plot(planned[:, 0], planned[:, 1], '--', color=color, lw=1.2,
                label=f'{result.label} planned')
        xy = result.shape_xy_m * 1e3
        ax.plot(xy[:, 0], xy[:, 1], '-', color=color, lw=1.8, alpha=0.8,
                label=f'{result.label} reconstructed')
    ax.set_xlabel('x [mm]')
    ax.set_ylabel('y [mm]')
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title('CT-SDR shape at full insertion: reconstructed (live rig) vs planned')
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
