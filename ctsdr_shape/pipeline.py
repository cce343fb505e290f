"""The per-frame shape pipeline without ROS: strain frame -> shape (+ errors vs plan).

Two views of one frame:
- `process`: the fiber-fixed view, the region [base_s_m, +length_m] of the fiber
  reconstructed from its own start (rides with the drill; for strain-only uses).
- `process_deployed`: the insertion-aware view (`ctsdr_shape.geometry`): the part past
  the guide's exit at insertion q, in the body-fixed `ctsdr_base` frame at the exit, with
  errors against the plan's first d past the exit.

`shape_node` is a thin wrapper around this; offline reprocessing and evaluation of bags
and the benchmarks use it directly, so live and offline results are the same computation.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ctsdr_shape.calibration import Calibration
from ctsdr_shape.geometry import (InsertionGeometry, InsertionProblem, InsertionUnavailable,
                                  plan_points_in_base)
from ctsdr_shape.reconstruction import (FrameRefused, ReconstructionOptions, RefusalReason,
                                        RegionLayout, RegionOfInterest, Shape, reconstruct,
                                        region_layout)
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.trajectory import JTrajectory, ShapeErrors, shape_errors


@dataclass(frozen=True)
class ShapeConfig:
    """Everything but the calibration that decides how a frame becomes a shape."""

    region: RegionOfInterest
    options: ReconstructionOptions = ReconstructionOptions()
    plan: JTrajectory | None = None
    geometry: InsertionGeometry = InsertionGeometry()


class FrameResult(NamedTuple):
    shape: Shape
    errors: ShapeErrors | None
    processing_s: float


class DeployedResult(NamedTuple):
    """The deployed shape at one insertion, in `ctsdr_base` (origin at the guide's exit).

    With nothing deployed (d = 0) the shape is the single point at the exit and
    `errors` is None.
    """

    shape: Shape
    errors: ShapeErrors | None
    insertion_m: float
    deployed_m: float
    processing_s: float


def errors_against_plan(shape: Shape, plan: JTrajectory, length_m: float) -> ShapeErrors:
    """Paper's metrics: the gauge points (not the base) against the plan at equal arc length."""
    truth = plan.points_m(shape.arc_length_m[1:])
    return shape_errors(shape.xy_m[1:], truth, length_m=length_m)


def errors_against_plan_deployed(shape: Shape, plan: JTrajectory) -> ShapeErrors:
    """Paper's metrics at one insertion step: the deployed gauge points against the plan's
    first d past the guide's exit, at equal arc length; normalised by d."""
    truth = plan_points_in_base(plan, shape.arc_length_m[1:])
    return shape_errors(shape.xy_m[1:], truth, length_m=float(shape.arc_length_m[-1]))


def straight_shape(length_m: float) -> Shape:
    """A straight deployed stretch of `length_m` along +x from the exit."""
    arc = np.array([0.0, length_m])
    zero = np.zeros(2)
    return Shape(arc_length_m=arc, x_m=arc.copy(), y_m=zero.copy(), heading_rad=zero.copy(),
                 curvature_per_m=zero.copy(), gauge_s_m=np.zeros(0), bridged_gauges=0)


def too_short_to_resolve(s_m: np.ndarray, deployed_m: float, min_gauges: int) -> bool:
    """Whether `deployed_m` is shorter than `min_gauges` gauge spacings of this fiber.

    Such a stretch cannot hold enough gauges to resolve its curvature: it leaves the guide
    at every insertion's start, so refusing it would blank the shape (and trip the
    supervisor's shape timeout) each time the stage starts. It is drawn straight: over
    2 mm even the tightest tube (R39) bends the tip only 2^2 / (2 * 39) = 0.05 mm.
    """
    if s_m.size < 2:
        return False
    spacing = float(np.median(np.diff(s_m)))
    return np.isfinite(spacing) and 0.0 < deployed_m < min_gauges * spacing


def exit_point_shape() -> Shape:
    """The deployed shape when nothing is deployed: the tip sits at the exit."""
    zero = np.zeros(1)
    return Shape(arc_length_m=zero, x_m=zero.copy(), y_m=zero.copy(), heading_rad=zero.copy(),
                 curvature_per_m=zero.copy(), gauge_s_m=np.zeros(0), bridged_gauges=0)


@dataclass
class PipelineCounters:
    frames_in: int = 0
    frames_out: int = 0
    refused: Counter = field(default_factory=Counter)
    bridged_gauges: int = 0
    deployed_in: int = 0
    deployed_out: int = 0
    refused_deployed: Counter = field(default_factory=Counter)


class ShapePipeline:
    """Holds the active calibration and config; both can be swapped between frames."""

    def __init__(self, calibration: Calibration, config: ShapeConfig) -> None:
        self.calibration = calibration
        self.config = config
        self.counters = PipelineCounters()
        # per view: (positions, region, options, layout) of the last frame shaped
        self._layouts: dict[str, tuple[np.ndarray, RegionOfInterest, ReconstructionOptions,
                                       RegionLayout]] = {}

    def _layout(self, view: str, s_m: np.ndarray, region: RegionOfInterest,
                options: ReconstructionOptions) -> RegionLayout:
        """The region's layout on these positions, reused while they and the region stay.

        A sensor's positions are the same in every frame; checking them, finding the
        region's gauges and its cells cost as much as the strain's own work at 460 gauges.
        Comparing the positions with the last frame's costs one pass over them.
        """
        cached = self._layouts.get(view)
        if (cached is not None and cached[1] == region and cached[2] == options
                and np.array_equal(cached[0], s_m)):
            return cached[3]
        layout = region_layout(s_m, region, options=options)   # FrameRefused: not kept
        self._layouts[view] = (np.array(s_m, dtype=np.float64), region, options, layout)
        return layout

    def process(self, frame: StrainFrame) -> FrameResult:
        """Reconstruct one frame. Raises FrameRefused (counted) when it cannot."""
        started = time.perf_counter()
        self.counters.frames_in += 1
        config = self.config
        try:
            layout = self._layout('fiber', frame.s_m, config.region, config.options)
            shape = reconstruct(frame.s_m, frame.strain_ue, self.calibration, config.region,
                                options=config.options, layout=layout)
        except FrameRefused as exc:
            self.counters.refused[exc.reason.value] += 1
            raise
        errors = (errors_against_plan(shape, config.plan, config.region.length_m)
                  if config.plan is not None else None)
        self.counters.frames_out += 1
        self.counters.bridged_gauges += shape.bridged_gauges
        return FrameResult(shape, errors, time.perf_counter() - started)

    def process_deployed(self, frame: StrainFrame, insertion_m: float) -> DeployedResult:
        """The deployed shape at insertion q; raises FrameRefused or InsertionUnavailable
        (both counted under their reason)."""
        started = time.perf_counter()
        config = self.config
        self.counters.deployed_in += 1
        if not config.geometry.in_travel(insertion_m):
            self.counters.refused_deployed[InsertionProblem.OUT_OF_TRAVEL.value] += 1
            raise InsertionUnavailable(
                InsertionProblem.OUT_OF_TRAVEL,
                f'insertion {insertion_m * 1e3:.2f} mm is outside the stage travel 0 .. '
                f'{config.geometry.travel_m * 1e3:.1f} mm')
        region = config.geometry.deployed_region(insertion_m)
        deployed = config.geometry.deployed_m(insertion_m)
        if region is None:
            self.counters.deployed_out += 1
            return DeployedResult(exit_point_shape(), None, insertion_m, 0.0,
                                  time.perf_counter() - started)
        try:
            layout = self._layout('deployed', frame.s_m, region, config.options)
            shape = reconstruct(frame.s_m, frame.strain_ue, self.calibration, region,
                                options=config.options, layout=layout)
        except FrameRefused as exc:
            if not (exc.reason is RefusalReason.TOO_FEW_GAUGES and too_short_to_resolve(
                    frame.s_m, deployed, config.options.min_gauges)):
                self.counters.refused_deployed[exc.reason.value] += 1
                raise
            shape = straight_shape(deployed)
        errors = (errors_against_plan_deployed(shape, config.plan)
                  if config.plan is not None else None)
        self.counters.deployed_out += 1
        return DeployedResult(shape, errors, insertion_m, deployed,
                              time.perf_counter() - started)

    def count_deployed_refusal(self, reason: str) -> None:
        """Count a deployed shape not made for want of an insertion (unknown, stale)."""
        self.counters.deployed_in += 1
        self.counters.refused_deployed[reason] += 1

    def count_refusal(self, reason: str) -> None:
        """Count a frame refused before reconstruction (e.g. a malformed message)."""
        self.counters.frames_in += 1
        self.counters.refused[reason] += 1

    def count_failure(self, reason: str) -> None:
        """Count a frame `process` took in (frames_in) but failed on unexpectedly."""
        self.counters.refused[reason] += 1
