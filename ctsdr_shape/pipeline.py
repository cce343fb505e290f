"""The per-frame shape pipeline without ROS: strain frame -> shape (+ errors vs plan).

`shape_node` is a thin wrapper around this; offline reprocessing of bags and the
benchmarks use it directly, so live and offline results are the same computation.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

from ctsdr_shape.calibration import Calibration
from ctsdr_shape.reconstruction import (FrameRefused, ReconstructionOptions, RegionOfInterest,
                                        Shape, reconstruct)
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.trajectory import JTrajectory, ShapeErrors, shape_errors


@dataclass(frozen=True)
class ShapeConfig:
    """Everything but the calibration that decides how a frame becomes a shape."""

    region: RegionOfInterest
    options: ReconstructionOptions = ReconstructionOptions()
    plan: JTrajectory | None = None


class FrameResult(NamedTuple):
    shape: Shape
    errors: ShapeErrors | None
    processing_s: float


def errors_against_plan(shape: Shape, plan: JTrajectory, length_m: float) -> ShapeErrors:
    """Paper's metrics: the gauge points (not the base) against the plan at equal arc length."""
    truth = plan.points_m(shape.arc_length_m[1:])
    return shape_errors(shape.xy_m[1:], truth, length_m=length_m)


@dataclass
class PipelineCounters:
    frames_in: int = 0
    frames_out: int = 0
    refused: Counter = field(default_factory=Counter)
    bridged_gauges: int = 0


class ShapePipeline:
    """Holds the active calibration and config; both can be swapped between frames."""

    def __init__(self, calibration: Calibration, config: ShapeConfig) -> None:
        self.calibration = calibration
        self.config = config
        self.counters = PipelineCounters()

    def process(self, frame: StrainFrame) -> FrameResult:
        """Reconstruct one frame. Raises FrameRefused (counted) when it cannot."""
        started = time.perf_counter()
        self.counters.frames_in += 1
        config = self.config
        try:
            shape = reconstruct(frame.s_m, frame.strain_ue, self.calibration, config.region,
                                options=config.options)
        except FrameRefused as exc:
            self.counters.refused[exc.reason.value] += 1
            raise
        errors = (errors_against_plan(shape, config.plan, config.region.length_m)
                  if config.plan is not None else None)
        self.counters.frames_out += 1
        self.counters.bridged_gauges += shape.bridged_gauges
        return FrameResult(shape, errors, time.perf_counter() - started)

    def count_refusal(self, reason: str) -> None:
        """Count a frame refused before reconstruction (e.g. a malformed message)."""
        self.counters.frames_in += 1
        self.counters.refused[reason] += 1

    def count_failure(self, reason: str) -> None:
        """Count a frame `process` took in (frames_in) but failed on unexpectedly."""
        self.counters.refused[reason] += 1
