"""What shape_node publishes for one strain frame, as serialized bytes per topic, ROS-free.

The one place that turns (pipeline, insertion tracker, strain frame, time) into the
messages of shape_node's per-frame topics. shape_node publishes these bytes as they are
and `ctsdr reprocess` writes them into a bag, so the live node and offline reprocessing
cannot drift apart: the same frames, calibration and joint states give equal bytes.

Per frame (both views from every frame), in this order:
  shape        nav_msgs/Path            the deployed shape at the tracker's insertion
  tip          geometry_msgs/PoseStamped  its last point
  tip_error, shape_error  std_msgs/Float64  deployed shape vs the plan (when one is set)
  shape_fiber  nav_msgs/Path            the fiber-fixed view (`ShapePipeline.process`)
The deployed shape is what RViz, the supervisor and the recorder wait for, so it is made
and handed to `emit` first; the fiber view follows (460 gauges: ~0.3 ms less latency on
`shape` than when the fiber view came first, docs/benchmarks.md).
A view that is refused publishes nothing and says why (`Refusal`). The markers are
RViz decoration built by the node from `deployed`; they are not part of this contract.

Time: `now_ns` is when the frame arrived on the clock the tracker was fed with (live:
the node's clock at reception; offline: the bag's log time), used only for the
staleness of the last joint state. Header stamps are the frame's acquisition stamp.
"""
from __future__ import annotations

import enum
from typing import Callable, NamedTuple

from ctsdr_shape.geometry import InsertionTracker, InsertionUnavailable
from ctsdr_shape.path_cdr import (serialize_float64, serialize_planar_path,
                                  serialize_planar_pose_stamped)
from ctsdr_shape.pipeline import DeployedResult, FrameResult, ShapePipeline
from ctsdr_shape.reconstruction import FrameRefused, Shape
from ctsdr_shape.strain import StrainFrame

INTERNAL_ERROR = 'internal_error'

#: Per-frame output topics (relative names) and their message types, in publish order.
OUTPUT_TOPICS: dict[str, str] = {
    'shape': 'nav_msgs/msg/Path',
    'tip': 'geometry_msgs/msg/PoseStamped',
    'tip_error': 'std_msgs/msg/Float64',
    'shape_error': 'std_msgs/msg/Float64',
    'shape_fiber': 'nav_msgs/msg/Path',
}


class RefusalKind(enum.Enum):
    """Why a view published nothing; the node logs each kind at its own level."""

    REFUSED = 'refused'              # the strain broke a reconstruction rule (FrameRefused)
    NO_INSERTION = 'no_insertion'    # unknown, stale or out-of-travel insertion
    FAILED = 'failed'                # an unexpected error inside reconstruction


class Refusal(NamedTuple):
    kind: RefusalKind
    reason: str          # counter key, e.g. 'implausible_strain', 'insertion_stale'
    detail: str
    error: BaseException


class FrameOutput(NamedTuple):
    """One frame's outputs: `messages` maps topic -> CDR bytes, in publish order."""

    messages: dict[str, bytes]
    fiber: FrameResult | None
    deployed: DeployedResult | None
    fiber_refusal: Refusal | None
    deployed_refusal: Refusal | None

    @property
    def refusal(self) -> tuple[str, str] | None:
        """(reason, detail) the frame counts as refused for, the strain's own problem first."""
        for refusal in (self.fiber_refusal, self.deployed_refusal):
            if refusal is not None:
                return refusal.reason, refusal.detail
        return None


def _path(shape: Shape, stamp_ns: int, frame_id: str) -> bytes:
    return serialize_planar_path(stamp_ns=stamp_ns, frame_id=frame_id, x_m=shape.x_m,
                                 y_m=shape.y_m, heading_rad=shape.heading_rad)


def shape_frame(pipeline: ShapePipeline, tracker: InsertionTracker, frame: StrainFrame,
                now_ns: int, *, frame_id: str, fiber_frame_id: str,
                emit: Callable[[str, bytes], None] | None = None) -> FrameOutput:
    """Both views of one frame, counted in `pipeline.counters`; never raises for a frame.

    `emit(topic, data)`, when given, is called with each message as soon as its bytes
    exist (shape_node publishes from it), so the deployed shape is out before the fiber
    view is computed. An exception from `emit` propagates (a publish that failed is the
    caller's to handle).
    """
    messages: dict[str, bytes] = {}

    def put(topic: str, data: bytes) -> None:
        messages[topic] = data
        if emit is not None:
            emit(topic, data)

    deployed: DeployedResult | None = None
    deployed_refusal: Refusal | None = None
    try:
        insertion_m = tracker.insertion_m(now_ns)
    except InsertionUnavailable as exc:
        pipeline.count_deployed_refusal(exc.problem.value)
        deployed_refusal = Refusal(RefusalKind.NO_INSERTION, exc.problem.value, exc.detail, exc)
    else:
        try:
            deployed = pipeline.process_deployed(frame, insertion_m)
        except InsertionUnavailable as exc:   # out of travel, counted by the pipeline
            deployed_refusal = Refusal(RefusalKind.NO_INSERTION, exc.problem.value,
                                       exc.detail, exc)
        except FrameRefused as exc:
            deployed_refusal = Refusal(RefusalKind.REFUSED, exc.reason.value,
                                       f'deployed: {exc.detail}', exc)
        except Exception as exc:  # noqa: BLE001 - one odd frame must not end shape sensing
            pipeline.count_deployed_refusal(INTERNAL_ERROR)
            deployed_refusal = Refusal(RefusalKind.FAILED, INTERNAL_ERROR, repr(exc), exc)
    if deployed is not None:
        shape = deployed.shape
        put('shape', _path(shape, frame.stamp_ns, frame_id))
        put('tip', serialize_planar_pose_stamped(
            stamp_ns=frame.stamp_ns, frame_id=frame_id, x_m=float(shape.x_m[-1]),
            y_m=float(shape.y_m[-1]), heading_rad=float(shape.heading_rad[-1])))
        if deployed.errors is not None:
            put('tip_error', serialize_float64(deployed.errors.tip_error_m))
            put('shape_error', serialize_float64(deployed.errors.shape_error_m))

    fiber: FrameResult | None = None
    fiber_refusal: Refusal | None = None
    try:
        fiber = pipeline.process(frame)
    except FrameRefused as exc:
        fiber_refusal = Refusal(RefusalKind.REFUSED, exc.reason.value, exc.detail, exc)
    except Exception as exc:  # noqa: BLE001 - one odd frame must not end shape sensing
        pipeline.count_failure(INTERNAL_ERROR)   # process() counted it in already
        fiber_refusal = Refusal(RefusalKind.FAILED, INTERNAL_ERROR, repr(exc), exc)
    else:
        put('shape_fiber', _path(fiber.shape, frame.stamp_ns, fiber_frame_id))
    return FrameOutput(messages, fiber, deployed, fiber_refusal, deployed_refusal)
