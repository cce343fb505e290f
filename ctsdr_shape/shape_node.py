"""shape_node: strain (PointCloud2) -> live shape (nav_msgs/Path), tip, markers, errors.

Thin ROS wrapper around `ctsdr_shape.pipeline` and `ctsdr_shape.geometry`. Topics
(relative, so namespaces and remapping work):
  in   strain        sensor_msgs/PointCloud2  strain message contract (docs/shape.md)
  in   joint_states  sensor_msgs/JointState   stage insertion (joint `insertion_joint`, m)
  out  shape         nav_msgs/Path            deployed shape in `frame_id` (ctsdr_base, at
                                              the guide's exit): exit + one pose per gauge
  out  tip           geometry_msgs/PoseStamped
  out  shape_markers visualization_msgs/MarkerArray (RViz)
  out  shape_fiber   nav_msgs/Path            fiber-fixed view [base_s_m, +length_m], in
                                              `fiber_frame_id` (strain-only uses)
  out  planned_shape nav_msgs/Path (transient local), when a plan is configured
  out  tip_error, shape_error  std_msgs/Float64 [m], deployed shape vs the plan's first d
  out  /diagnostics  diagnostic_msgs/DiagnosticArray
Services: ~/reload_calibration (std_srvs/Trigger) re-reads `calibration_file`.
Setting `calibration_file` (or any shape parameter) at run time swaps it in between
frames; a bad value is rejected with the reason and the old one keeps working.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, NamedTuple

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from ctsdr_shape.calibration import Calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.frame_output import FrameOutput, RefusalKind, shape_frame
from ctsdr_shape.geometry import (InsertionTracker, plan_heading_in_base,
                                  plan_points_in_base)
from ctsdr_shape.health import FrameHealth
from ctsdr_shape.path_cdr import heading_to_quaternion_z_w, serialize_planar_path
from ctsdr_shape.pipeline import ShapeConfig, ShapePipeline
from ctsdr_shape.reconstruction import Shape
from ctsdr_shape.ros_node import (SubscriptionServer, Throttle, describe, diagnostic_status,
                                  run)
# the table and the value conversions are ROS-free, shared with the offline tools
from ctsdr_shape.shape_config import (SHAPE_PARAMETERS, calibration_from_value,
                                      config_from_values, tracker_from_values)
from ctsdr_shape.strain_msg import (OversizeMessage, cdr_to_frame, check_serialized, msg_to_frame,
                                    set_stamp_ns)

MAX_MARKER_POINTS = 256
STRAIN_QOS_DEPTH = 500
MALFORMED = 'malformed_message'
OVERSIZE = 'oversize_message'      # over strain_msg's limits, refused before deserializing


PARAMETERS: tuple[tuple[str, object, ParameterDescriptor], ...] = tuple(
    (name, default, describe(i.description, read_only=i.read_only, float_range=i.float_range,
                             int_range=i.int_range))
    for name, default, i in SHAPE_PARAMETERS)


class _Pending(NamedTuple):
    """A validated parameter set, applied in the post-set phase."""

    config: ShapeConfig
    calibration: Calibration | None   # None: the file did not change
    calibration_file: str
    frame_id: str
    fiber_frame_id: str
    tracker: InsertionTracker
    stale_timeout_s: float


class ShapeNode(Node):
    """Reconstructs the drill's shape from every strain frame."""

    def __init__(self, **kwargs) -> None:
        super().__init__('shape_node', **kwargs)
        self._lock = threading.Lock()     # strain thread vs the executor's callbacks
        for name, default, descriptor in PARAMETERS:
            self.declare_parameter(name, default, descriptor)
        values = self._values()
        self._calibration_file = str(values['calibration_file'])
        self.pipeline = ShapePipeline(calibration_from_value(self._calibration_file),
                                      config_from_values(values))
        self._frame_id = str(values['frame_id'])
        self._fiber_frame_id = str(values['fiber_frame_id'])
        self.insertion = tracker_from_values(values)
        # ros2/demos set_parameters_callback: validate the whole set first, change state
        # only once it is accepted, so the node and its parameters never disagree.
        self._pending: _Pending | None = None
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        # raw=True: we parse the PointCloud2 ourselves and skip rclpy's per-field conversion.
        # Depth from `ctsdr bench` (docs/benchmarks.md, "Queue depths"): at 1000 Hz on an
        # idle 2-core PC the chain fell up to 260 ms behind (260 frames in flight), and
        # keep-last 250 lost 68 of 60,000; 500 is 1.9x that (2 s at 250 Hz, 16 s at
        # 31.25 Hz). This depth is what decides loss while shape_node is behind: a reader's
        # keep-last history drops its oldest untaken sample; odisi_node's writer history,
        # the same depth, only holds samples not yet acknowledged.
        # Memory: only while shape_node is that far behind (25,800 gauges: 500 x 310 KB =
        # 155 MB); taken samples are freed (RSS did not change with the depth).
        strain_qos = QoSProfile(depth=STRAIN_QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        # Strain is served by a thread of its own, not the executor (SubscriptionThread:
        # the executor's per-message cost matched the frame's own work at 460 gauges).
        # Everything it shares with the executor's callbacks (pipeline, tracker, health,
        # frame ids, last results) is touched under self._lock.
        self._strain = SubscriptionServer(self, name='shape_node-strain')
        self._strain_sub = self._strain.add(PointCloud2, 'strain', self._on_strain, strain_qos)
        # best effort matches reliable and best-effort joint_states publishers alike; a lost
        # sample only ages the last one, and staleness is checked per frame. On the same
        # thread as the strain, so a frame and the insertion it is placed at never race.
        self._strain.add(JointState, 'joint_states', self._on_joint_states,
                         qos_profile_sensor_data, raw=False)
        self._shape_pub = self.create_publisher(Path, 'shape', reliable)
        self._fiber_pub = self.create_publisher(Path, 'shape_fiber', reliable)
        self._tip_pub = self.create_publisher(PoseStamped, 'tip', reliable)
        self._marker_pub = self.create_publisher(MarkerArray, 'shape_markers', reliable)
        self._planned_pub = self.create_publisher(Path, 'planned_shape', latched)
        self._tip_error_pub = self.create_publisher(Float64, 'tip_error', reliable)
        self._shape_error_pub = self.create_publisher(Float64, 'shape_error', reliable)
        self._publishers_by_topic = {
            'shape_fiber': self._fiber_pub, 'shape': self._shape_pub, 'tip': self._tip_pub,
            'tip_error': self._tip_error_pub, 'shape_error': self._shape_error_pub}
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', reliable)
        self.create_service(Trigger, '~/reload_calibration', self._on_reload_calibration)

        # The health of what the node is for: deployed shapes. A frame whose fiber view or
        # deployed shape is refused, or that finds no usable insertion, counts as refused.
        self.health = FrameHealth(what='strain frames',
                                  stale_timeout_s=float(values['stale_timeout_s']))
        self._last_errors: tuple[float, float] | None = None
        self._last_deployed: tuple[float, float] | None = None   # (insertion m, deployed m)
        self._publish_plan()
        self._throttle = Throttle(5.0)
        self._strain.every(float(values['diagnostics_period_s']), self._publish_diagnostics)
        self.get_logger().info(
            f'shape_node ready: region {self.pipeline.config.region}, calibration '
            f"{self._calibration_file or 'paper (shipped)'}")
        self._strain.start()

    # -- parameters -------------------------------------------------------------------------
    def _values(self, overrides: list[Parameter] | None = None) -> dict[str, Any]:
        values = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        for param in overrides or []:
            values[param.name] = param.value
        return values

    def _validate_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Phase 1: build everything the set asks for; change nothing."""
        values = self._values(params)
        try:
            config = config_from_values(values)
            with self._lock:      # the strain thread reads the tracker it reconfigures
                tracker = tracker_from_values(values, self.insertion)
            new_file = str(values['calibration_file'])
            calibration = (calibration_from_value(new_file)
                           if new_file != self._calibration_file else None)
        except (ShapeError, TypeError, ValueError) as exc:
            self._pending = None
            self.get_logger().error(f'parameter change rejected: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = _Pending(config, calibration, new_file, str(values['frame_id']),
                                 str(values['fiber_frame_id']), tracker,
                                 float(values['stale_timeout_s']))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        """Phase 2: the set was accepted; swap in what phase 1 built."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        with self._lock:
            self._swap_in(pending)
        self._publish_plan()

    def _swap_in(self, pending: _Pending) -> None:
        if pending.calibration is not None:
            self.pipeline.calibration = pending.calibration
            self._calibration_file = pending.calibration_file
            self.get_logger().info(
                f"calibration swapped to {pending.calibration_file or 'paper (shipped)'}")
        self.pipeline.config = pending.config
        self._frame_id = pending.frame_id
        self._fiber_frame_id = pending.fiber_frame_id
        self.insertion = pending.tracker
        self.health.stale_timeout_s = pending.stale_timeout_s

    def _on_reload_calibration(self, request: Trigger.Request,
                               response: Trigger.Response) -> Trigger.Response:
        try:
            calibration = calibration_from_value(self._calibration_file)
        except ShapeError as exc:
            response.success, response.message = False, f'kept the old calibration: {exc}'
        else:
            with self._lock:
                self.pipeline.calibration = calibration
            response.success = True
            response.message = f"reloaded {self._calibration_file or 'paper (shipped)'}"
        return response

    # -- per frame --------------------------------------------------------------------------
    def _on_strain(self, raw: bytes) -> None:
        """One strain message (its CDR bytes), from the strain thread."""
        with self._lock:
            self._on_strain_frame(raw)

    def _on_strain_frame(self, raw: bytes) -> None:
        started = time.perf_counter()
        try:
            # the declared size and layout first: a hostile 100 MB sample costs O(fields)
            check_serialized(raw)
            # RMWError (a RuntimeError): bytes that are no PointCloud2, e.g. a truncated
            # sample from any participant on the domain. It must not end the node.
            # our own layout read straight from the bytes; anything else the contract
            # allows goes through rclpy
            frame = cdr_to_frame(raw)
            if frame is None:
                frame = msg_to_frame(deserialize_message(raw, PointCloud2))
        except (ShapeError, ValueError, TypeError, RuntimeError) as exc:
            reason = OVERSIZE if isinstance(exc, OversizeMessage) else MALFORMED
            self.pipeline.count_refusal(reason)
            self.health.refused(reason, str(exc))
            if self._throttle.due('dropped'):
                self.get_logger().warning(f'strain frame dropped: {exc}')
            return
        # Both views from every frame; the frame counts once, refused if either view was.
        # frame_output is the one definition of the bytes, shared with `ctsdr reprocess`;
        # each message is published as soon as it is made, the deployed shape first.
        output = shape_frame(self.pipeline, self.insertion, frame,
                             self.get_clock().now().nanoseconds, frame_id=self._frame_id,
                             fiber_frame_id=self._fiber_frame_id, emit=self._emit)
        if output.deployed is not None:
            result = output.deployed
            self._last_deployed = (result.insertion_m, result.deployed_m)
            if result.errors is not None:
                self._last_errors = (result.errors.tip_error_m, result.errors.shape_error_m)
            # ~20 % of the callback at 460 gauges (rclpy Point objects): only when watched
            if self._marker_pub.get_subscription_count():
                self._marker_pub.publish(self._markers(frame.stamp_ns, result.shape))
        self._log_refusals(output)
        refusal = output.refusal   # the strain's own problem first
        if refusal is None:
            # Whole callback, publishing included: this is what must fit in a frame period.
            # age: wall clock at publish minus the acquisition stamp (the instrument's clock)
            self.health.accepted(time.perf_counter() - started,
                                 age_s=(time.time_ns() - frame.stamp_ns) * 1e-9)
        else:
            self.health.refused(*refusal)

    def _emit(self, topic: str, data: bytes) -> None:
        self._publishers_by_topic[topic].publish(data)

    def _on_joint_states(self, msg: JointState) -> None:
        # the node's clock at reception: the same clock `_on_strain` asks the tracker with
        now_ns = self.get_clock().now().nanoseconds
        with self._lock:
            self.insertion.update(msg.name, msg.position, now_ns)

    def _log_refusals(self, output: FrameOutput) -> None:
        """One throttled log line per kind of refusal (each kind throttles on its own)."""
        fiber, deployed = output.fiber_refusal, output.deployed_refusal
        log = self.get_logger()
        if fiber is not None and self._throttle.due(f'fiber {fiber.kind.name}'):
            if fiber.kind is RefusalKind.FAILED:
                log.error(f'strain frame failed: {fiber.error!r}')
            else:
                log.warning(f'strain frame refused: {fiber.error}')
        if deployed is None or not self._throttle.due(f'deployed {deployed.kind.name}'):
            return
        if deployed.kind is RefusalKind.NO_INSERTION:
            log.warning(f'no deployed shape: {deployed.error}')
        elif deployed.kind is RefusalKind.FAILED:
            log.error(f'deployed shape failed: {deployed.error!r}')
        else:
            log.warning(f'deployed shape refused: {deployed.error}')

    def _markers(self, stamp_ns: int, shape: Shape) -> MarkerArray:
        x_m, y_m = shape.x_m, shape.y_m
        header = Header(frame_id=self._frame_id)
        set_stamp_ns(header.stamp, stamp_ns)
        step = max(1, int(math.ceil(x_m.size / MAX_MARKER_POINTS)))
        index = np.unique(np.concatenate((np.arange(0, x_m.size, step), [x_m.size - 1])))
        line = Marker(header=header, ns='ctsdr_shape', id=0, type=Marker.LINE_STRIP,
                      action=Marker.ADD)
        line.pose.orientation.w = 1.0
        line.scale.x = 0.001
        line.color.r, line.color.g, line.color.b, line.color.a = 0.1, 0.6, 1.0, 1.0
        line.points = [Point(x=float(x), y=float(y)) for x, y in zip(x_m[index], y_m[index])]
        tip_marker = Marker(header=header, ns='ctsdr_shape', id=1, type=Marker.SPHERE,
                            action=Marker.ADD)
        tip_marker.pose.position.x, tip_marker.pose.position.y = float(x_m[-1]), float(y_m[-1])
        qz, qw = heading_to_quaternion_z_w(shape.heading_rad[-1])
        tip_marker.pose.orientation.z, tip_marker.pose.orientation.w = float(qz), float(qw)
        tip_marker.scale.x = tip_marker.scale.y = tip_marker.scale.z = 0.002
        tip_marker.color.r, tip_marker.color.a = 1.0, 1.0
        return MarkerArray(markers=[line, tip_marker])

    def _publish_plan(self) -> None:
        plan = self.pipeline.config.plan
        if plan is None:
            return
        # the whole plan in ctsdr_base: its straight run along the guide behind the exit,
        # then the arc out to full travel
        geometry = self.pipeline.config.geometry
        arc = np.linspace(-plan.straight_m, geometry.max_deployed_m, 200)
        xy = plan_points_in_base(plan, arc)
        self._planned_pub.publish(deserialize_message(serialize_planar_path(
            stamp_ns=self.get_clock().now().nanoseconds, frame_id=self._frame_id,
            x_m=xy[:, 0], y_m=xy[:, 1], heading_rad=plan_heading_in_base(plan, arc)), Path))

    # -- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            status = self._diagnostic_status()
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def _diagnostic_status(self) -> DiagnosticStatus:
        counters = self.pipeline.counters
        values: dict[str, object] = {
            'frames in': counters.frames_in,
            'shapes published': counters.frames_out,
            'frames refused': sum(counters.refused.values()),
            'bridged gauges': counters.bridged_gauges,
            'calibration': self._calibration_file or 'paper (shipped)',
        }
        for reason, count in sorted(counters.refused.items()):
            values[f'refused {reason}'] = count
        values['deployed shapes published'] = counters.deployed_out
        for reason, count in sorted(counters.refused_deployed.items()):
            values[f'deployed refused {reason}'] = count
        if self._last_deployed is not None:
            values['insertion [mm]'] = f'{self._last_deployed[0] * 1e3:.3f}'
            values['deployed length [mm]'] = f'{self._last_deployed[1] * 1e3:.3f}'
        if self._last_errors is not None:
            values['tip error [mm]'] = f'{self._last_errors[0] * 1e3:.3f}'
            values['shape error [mm]'] = f'{self._last_errors[1] * 1e3:.3f}'
        if self._strain.failures:
            values['strain thread failures'] = self._strain.failures
        if self._strain.error:
            values['strain thread'] = f'ended: {self._strain.error}'
        return diagnostic_status(self.health.report(),
                                 name=f'{self.get_name()}: shape reconstruction',
                                 hardware_id=self._frame_id, values=values)

    def destroy_node(self) -> None:
        self._strain.stop()       # no frame in flight while the entities go
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run(ShapeNode, 'shape_node', (ShapeError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
