"""The demo's own node: feeds strain frames to the rig and collects what comes out."""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64

from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg, stamp_to_ns


class StreamOutcome(NamedTuple):
    frames: int
    tip_error_m: float
    shape_error_m: float
    last_shape_xy_m: np.ndarray


class RigError(RuntimeError):
    """The simulated rig did not behave (a node missing or silent)."""


class ShapeRig:
    def __init__(self, context) -> None:
        self.node = rclpy.create_node('ctsdr_demo', context=context)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self._strain_pub = self.node.create_publisher(PointCloud2, 'strain', qos)
        self.shapes: dict[int, Path] = {}
        self.tip_errors: list[float] = []
        self.shape_errors: list[float] = []
        self._diagnostics: DiagnosticArray | None = None
        self.node.create_subscription(
            Path, 'shape', lambda m: self.shapes.__setitem__(stamp_to_ns(m.header.stamp), m), qos)
        self.node.create_subscription(Float64, 'tip_error',
                                      lambda m: self.tip_errors.append(m.data), qos)
        self.node.create_subscription(Float64, 'shape_error',
                                      lambda m: self.shape_errors.append(m.data), qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, qos)
        self._set_params = self.node.create_client(SetParameters, '/shape_node/set_parameters')
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if any(s.name.startswith('shape_node') for s in msg.status):
            self._diagnostics = msg

    def spin_until(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not condition():
            self._executor.spin_once(timeout_sec=0.02)
        return condition()

    def wait_for_shape_node(self, timeout_s: float) -> None:
        if not self.spin_until(lambda: self.node.count_subscribers('/strain') > 0
                               and self.node.count_publishers('/shape') > 0
                               and self._set_params.service_is_ready(), timeout_s):
            raise RigError(f'shape_node did not appear within {timeout_s} s')

    def set_plan_radius(self, radius_m: float) -> None:
        request = SetParameters.Request(parameters=[ParameterMsg(
            name='planned_radius_m',
            value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=radius_m))])
        future = self._set_params.call_async(request)
        if not self.spin_until(future.done, 10.0) or not future.result().results[0].successful:
            raise RigError(f'shape_node refused planned_radius_m = {radius_m}')

    def stream(self, frames: list[StrainFrame], *, rate_hz: float) -> StreamOutcome:
        """Publish frames at `rate_hz`, wait for their shapes, average the node's errors."""
        tips_before, shapes_before = len(self.tip_errors), len(self.shape_errors)
        period = 1.0 / rate_hz
        start = time.monotonic()
        for index, frame in enumerate(frames):
            self.spin_until(lambda: time.monotonic() >= start + index * period, period + 1.0)
            self._strain_pub.publish(frame_to_msg(frame))
        stamps = [f.stamp_ns for f in frames]
        self.spin_until(lambda: all(s in self.shapes for s in stamps)
                        and len(self.tip_errors) - tips_before >= len(stamps), 10.0)
        received = [s for s in stamps if s in self.shapes]
        if not received:
            raise RigError('shape_node published no shape for the frames sent')
        last = self.shapes[received[-1]]
        xy = np.array([[p.pose.position.x, p.pose.position.y] for p in last.poses])
        return StreamOutcome(frames=len(received),
                             tip_error_m=float(np.mean(self.tip_errors[tips_before:])),
                             shape_error_m=float(np.mean(self.shape_errors[shapes_before:])),
                             last_shape_xy_m=xy)

    def diagnostics_summary(self) -> str:
        self.spin_until(lambda: self._diagnostics is not None, 3.0)
        if self._diagnostics is None:
            return 'no diagnostics received'
        status = next(s for s in self._diagnostics.status if s.name.startswith('shape_node'))
        values = {kv.key: kv.value for kv in status.values}
        keys = ('frames in', 'shapes published', 'frames refused', 'processing time mean (ms)',
                'processing time max (ms)')
        return ', '.join(f'{k} {values.get(k, "?")}' for k in keys)
