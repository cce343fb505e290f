"""Benchmark (not a test): per-frame cost of reconstruction and of Path publishing.

    python -m ctsdr_shape.bench [--repeat N]

For 70, 460 and 25,800 gauges it times, in the same run:
- reconstruction: `reconstruct` (vectorised exact arcs) vs the naive baseline, the
  paper's Step IV as a forward-Euler Python loop over the same calibrated curvature;
- Path publishing: numpy-serialized bytes vs one PoseStamped object per pose, both
  through a real rclpy publisher.
Prints median and p95 in milliseconds and the baseline / ours ratio.
"""
from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np

from ctsdr_shape.calibration import paper_calibration
from ctsdr_shape.health import summarize_ms
from ctsdr_shape.path_cdr import serialize_planar_path
from ctsdr_shape.reconstruction import RegionOfInterest, Shape, integrate_forward_euler, reconstruct

SIZES = (70, 460, 25_800)
PITCH_M = 0.00065


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    fn()  # warm-up
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    summary = summarize_ms(samples)
    return summary.median_ms, summary.p95_ms


def measure(repeat: int = 50, sizes: tuple[int, ...] = SIZES) -> list[dict]:
    """One row per (gauges, stage): ours and the in-run baseline, median / p95 [ms].

    Used by `ctsdr bench` (ctsdr_tools/bench.py) and by `main` below.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    from rclpy.context import Context

    calibration = paper_calibration()
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('ctsdr_shape_bench', context=context)
    publisher = node.create_publisher(Path, 'bench_shape', 10)
    rows: list[dict] = []
    try:
        for n in sizes:
            s = np.arange(n) * PITCH_M
            strain = calibration.strain_ue(np.full(n, 1 / 0.039)) + np.random.default_rng(0) \
                .normal(0, 3, n)
            region = RegionOfInterest(base_s_m=0.0, length_m=float(s[-1]))

            # each timed function binds this size's inputs (B023): no late binding to the loop
            def ours_reconstruct(s=s, strain=strain, region=region) -> Shape:
                return reconstruct(s, strain, calibration, region)

            def euler_reconstruct(strain=strain, n=n) -> object:
                kappa = calibration.curvature_per_m(strain)
                return integrate_forward_euler(kappa, np.full(n, PITCH_M))

            shape = ours_reconstruct()
            count = repeat if n < 10_000 else max(5, repeat // 10)

            def ours_publish(shape=shape) -> None:
                publisher.publish(serialize_planar_path(
                    stamp_ns=123, frame_id='ctsdr_base', x_m=shape.x_m, y_m=shape.y_m,
                    heading_rad=shape.heading_rad))

            def naive_publish(shape=shape) -> None:
                path = Path()
                path.header.frame_id = 'ctsdr_base'
                half = 0.5 * shape.heading_rad
                for x, y, qz, qw in zip(shape.x_m, shape.y_m, np.sin(half), np.cos(half)):
                    pose = PoseStamped()
                    pose.header = path.header
                    pose.pose.position.x, pose.pose.position.y = float(x), float(y)
                    pose.pose.orientation.z, pose.pose.orientation.w = float(qz), float(qw)
                    path.poses.append(pose)
                publisher.publish(path)

            for what, ours, baseline, ours_name, base_name in (
                    ('reconstruction', ours_reconstruct, euler_reconstruct,
                     'exact arcs (numpy)', "paper's forward-Euler loop"),
                    ('Path publish', ours_publish, naive_publish,
                     'numpy CDR bytes', 'PoseStamped per pose')):
                mine = timed(ours, count)
                base = timed(baseline, count)
                rows.append({'gauges': n, 'stage': what, 'ours': ours_name,
                             'baseline': base_name, 'ours_median_ms': mine[0],
                             'ours_p95_ms': mine[1], 'baseline_median_ms': base[0],
                             'baseline_p95_ms': base[1], 'samples': count})
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--repeat', type=int, default=50)
    args = parser.parse_args(argv)
    print(f'{"gauges":>7}  {"what":<16} {"ours median/p95 ms":>20}  '
          f'{"baseline median/p95 ms":>24}  {"ratio":>7}')
    for r in measure(args.repeat):
        print(f'{r["gauges"]:>7}  {r["stage"]:<16} {r["ours_median_ms"]:>9.3f} / '
              f'{r["ours_p95_ms"]:>8.3f}  {r["baseline_median_ms"]:>11.3f} / '
              f'{r["baseline_p95_ms"]:>10.3f}  '
              f'{r["baseline_median_ms"] / r["ours_median_ms"]:>6.1f}x', flush=True)
    print('frame period at 31.25 Hz: 32.000 ms')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
