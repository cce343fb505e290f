"""shape_world: the drill's shape and tip re-expressed in the arm's world frame.

Thin node over `ctsdr_tools.frames`. It takes the pose of `ctsdr_mount` (the CT-SDR's
mounting frame on the KUKA flange) as geometry_msgs/PoseStamped on `arm_pose`, adds
the fixed transform to `ctsdr_base` (parameters), and publishes every shape and tip in
the pose's parent frame, stamped with the strain stamp. The mount pose used is the one
at the shape's stamp (interpolated in a short history); a shape with no pose within
`max_pose_age_s` of its stamp is refused and counted by reason. Topics (relative):
  in   arm_pose     geometry_msgs/PoseStamped  pose of ctsdr_mount in header.frame_id
  in   shape, tip   nav_msgs/Path, geometry_msgs/PoseStamped in ctsdr_base (shape_node)
  out  shape_world  nav_msgs/Path              same poses in the arm_pose's frame
  out  tip_world    geometry_msgs/PoseStamped
  out  /diagnostics
On native installs (tf2_ros importable) it also publishes the static chain
lbr_link_ee -> ctsdr_mount -> ctsdr_base on /tf_static; in the venv it says that it
cannot (log and /diagnostics) and carries on.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from ctsdr_shape.ros_node import declare, run
from ctsdr_tools.frames import (FramesError, PoseHistory, Poses, RigidTransform,
                                transform_poses)


def static_broadcaster_class() -> tuple[Any, str]:
    """tf2_ros's StaticTransformBroadcaster, or None and why (tf2_ros is not on PyPI)."""
    try:
        from tf2_ros.static_transform_broadcaster import StaticTransformBroadcaster
    except ImportError as exc:
        return None, (f'static TF unavailable: tf2_ros is not importable ({exc}); '
                      'use shape_world / tip_world (a native ROS install publishes /tf_static)')
    return StaticTransformBroadcaster, ''


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pose_arrays(msg_poses) -> Poses:
    n = len(msg_poses)
    positions = np.empty((n, 3))
    quats = np.empty((n, 4))
    for i, stamped in enumerate(msg_poses):
        p, q = stamped.pose.position, stamped.pose.orientation
        positions[i] = (p.x, p.y, p.z)
        quats[i] = (q.x, q.y, q.z, q.w)
    return Poses(positions, quats)


def _fill_pose(pose, position: np.ndarray, quat: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = (float(v) for v in quat)


def transform_from_pose_msg(pose, what: str) -> RigidTransform:
    p, q = pose.position, pose.orientation
    return RigidTransform.from_xyz_quat((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), what=what)


class WorldShapeNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('shape_world', **kwargs)
        self._base_frame = declare(self, 'base_frame', 'ctsdr_base',
                                   'frame of incoming shape and tip (shape_node frame_id)', read_only=True)
        self._mount_frame = declare(self, 'mount_frame', 'ctsdr_mount',
                                    'frame whose pose arm_pose carries', read_only=True)
        self._flange_frame = declare(self, 'flange_frame', 'lbr_link_ee',
                                     "the arm's flange frame (parent of mount_frame)", read_only=True)
        self.T_mount_base = RigidTransform.from_xyz_quat(
            declare(self, 'base_in_mount_xyz_m', [0.0, 0.0, 0.0],
                    'position of ctsdr_base in ctsdr_mount, m', read_only=True),
            declare(self, 'base_in_mount_quat_xyzw', [0.0, -math.sqrt(0.5), 0.0, math.sqrt(0.5)],
                    'orientation of ctsdr_base in ctsdr_mount (x, y, z, w); default: base +x '
                    "along the mount's +z (the tool axis)", read_only=True), what='base_in_mount')
        self.T_flange_mount = RigidTransform.from_xyz_quat(
            declare(self, 'mount_in_flange_xyz_m', [0.0, 0.0, 0.0],
                    'position of ctsdr_mount in lbr_link_ee, m (CAD or hand-eye)', read_only=True),
            declare(self, 'mount_in_flange_quat_xyzw', [0.0, 0.0, 0.0, 1.0],
                    'orientation of ctsdr_mount in lbr_link_ee (x, y, z, w)', read_only=True),
            what='mount_in_flange')
        self._max_age_s = declare(self, 'max_pose_age_s', 0.1,
                                  'refuse a shape with no arm pose this close to its stamp, s',
                                  read_only=True)
        keep_s = declare(self, 'pose_history_s', 2.0, 'arm poses kept for lookup, s', read_only=True)
        publish_tf = declare(self, 'publish_static_tf', True,
                             'publish the static chain on /tf_static when tf2_ros exists', read_only=True)
        period_s = declare(self, 'diagnostics_period_s', 1.0, '/diagnostics period, s', read_only=True)
        if not (math.isfinite(self._max_age_s) and self._max_age_s > 0.0):
            raise FramesError(f'max_pose_age_s = {self._max_age_s!r}: expected > 0 s')
        self.history = PoseHistory(keep_s=keep_s)
        self._world_frame = ''
        self.counts: Counter[str] = Counter()
        self._last_refusal = ''

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._arm_pose_topic = self.create_subscription(
            PoseStamped, 'arm_pose', self._on_arm_pose, reliable).topic_name
        self.create_subscription(Path, 'shape', self._on_shape, reliable)
        self.create_subscription(PoseStamped, 'tip', self._on_tip, reliable)
        self._shape_pub = self.create_publisher(Path, 'shape_world', reliable)
        self._tip_pub = self.create_publisher(PoseStamped, 'tip_world', reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.static_tf = 'disabled (publish_static_tf false)'
        self._broadcaster = None
        if publish_tf:
            self._start_static_tf()
        self.create_timer(period_s, self._publish_diagnostics)

    # -- static TF ----------------------------------------------------------------------------
    def _start_static_tf(self) -> None:
        broadcaster_class, why = static_broadcaster_class()
        if broadcaster_class is None:
            self.static_tf = why
            self.get_logger().warning(why)
            return
        from geometry_msgs.msg import TransformStamped
        transforms = []
        for parent, child, T in ((self._flange_frame, self._mount_frame, self.T_flange_mount),
                                 (self._mount_frame, self._base_frame, self.T_mount_base)):
            msg = TransformStamped()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id, msg.child_frame_id = parent, child
            t, q = T.translation_m, T.quat_xyzw()
            msg.transform.translation.x, msg.transform.translation.y, \
                msg.transform.translation.z = (float(v) for v in t)
            (msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z,
             msg.transform.rotation.w) = (float(v) for v in q)
            transforms.append(msg)
        broadcaster = broadcaster_class(self)
        broadcaster.sendTransform(transforms)
        self._broadcaster = broadcaster          # kept: it owns the latched publisher
        self.static_tf = (f'published: {self._flange_frame} -> {self._mount_frame} -> '
                          f'{self._base_frame}')
        self.get_logger().info(f'static TF {self.static_tf}')

    # -- inputs -------------------------------------------------------------------------------
    def _refuse(self, reason: str, detail: str) -> None:
        self.counts[f'refused {reason}'] += 1
        self._last_refusal = f'{reason}: {detail}'
        self.get_logger().warning(f'{reason}: {detail}', throttle_duration_sec=5.0)

    def _on_arm_pose(self, msg: PoseStamped) -> None:
        self.counts['arm poses'] += 1
        try:
            T = transform_from_pose_msg(msg.pose, 'arm_pose')
        except FramesError as exc:
            self._refuse('bad_arm_pose', str(exc))
            return
        if not msg.header.frame_id:
            self._refuse('bad_arm_pose', 'arm_pose without header.frame_id')
            return
        if msg.header.frame_id != self._world_frame:
            if self._world_frame:
                # counted and throttled: two arm_pose sources (sim_arm beside a lab adapter)
                # change the frame at every message
                self.counts['arm frame changes'] += 1
                self.get_logger().warning(f'arm_pose frame changed from {self._world_frame!r} '
                                          f'to {msg.header.frame_id!r}: history cleared',
                                          throttle_duration_sec=5.0)
            self.history.clear()
            self._world_frame = msg.header.frame_id
        if not self.history.add(_stamp_ns(msg.header.stamp), T):
            self._refuse('arm_pose_out_of_order', 'stamp not newer than the last arm_pose')

    def _world_transform(self, header, what: str) -> RigidTransform | None:
        if header.frame_id != self._base_frame:
            self._refuse('wrong_frame', f'{what} in {header.frame_id!r}, expected '
                                        f'{self._base_frame!r}')
            return None
        found = self.history.at(_stamp_ns(header.stamp), self._max_age_s)
        if found.transform is None:
            self._refuse(found.refusal, f'{what}: nearest arm_pose {found.age_s:.3f} s from its '
                                        f'stamp (max {self._max_age_s:g} s)')
            return None
        return found.transform.compose(self.T_mount_base)

    def _convert(self, header, poses: Poses, what: str,
                 publish: Callable[[Poses], None]) -> None:
        self.counts[f'{what} in'] += 1
        T = self._world_transform(header, what)
        if T is None:
            return
        try:
            publish(transform_poses(T, poses))
        except FramesError as exc:
            self._refuse('bad_input', f'{what}: {exc}')
            return
        self.counts[f'{what} out'] += 1

    def _on_shape(self, msg: Path) -> None:
        def publish(world: Poses) -> None:
            out = Path()
            out.header.stamp, out.header.frame_id = msg.header.stamp, self._world_frame
            for stamped, position, quat in zip(msg.poses, world.positions_m,
                                               world.quats_xyzw, strict=True):
                pose = PoseStamped()
                pose.header.stamp, pose.header.frame_id = stamped.header.stamp, self._world_frame
                _fill_pose(pose.pose, position, quat)
                out.poses.append(pose)
            self._shape_pub.publish(out)
        self._convert(msg.header, _pose_arrays(msg.poses), 'shapes', publish)

    def _on_tip(self, msg: PoseStamped) -> None:
        def publish(world: Poses) -> None:
            out = PoseStamped()
            out.header.stamp, out.header.frame_id = msg.header.stamp, self._world_frame
            _fill_pose(out.pose, world.positions_m[0], world.quats_xyzw[0])
            self._tip_pub.publish(out)
        self._convert(msg.header, _pose_arrays([msg]), 'tips', publish)

    # -- diagnostics --------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        refused = sum(v for k, v in self.counts.items() if k.startswith('refused'))
        publishers = self.count_publishers(self._arm_pose_topic)
        if publishers > 1:
            # poses of two arms (or two frames) interleave: every output is suspect
            level, message = DiagnosticStatus.WARN, (
                f'{publishers} publishers on arm_pose: poses of more than one source mix '
                '(e.g. sim_arm beside a lab adapter); shape_world follows the last one')
        elif not self.history.stamps_ns:
            level, message = DiagnosticStatus.WARN, 'no arm_pose yet'
        elif self._last_refusal and self.counts['shapes out'] == 0:
            level, message = DiagnosticStatus.WARN, f'refusing: {self._last_refusal}'
        else:
            level, message = DiagnosticStatus.OK, f'shapes in {self._world_frame}'
        values = {'world frame': self._world_frame or 'unknown', 'static tf': self.static_tf,
                  'refused': str(refused), 'last refusal': self._last_refusal or 'none',
                  'max pose age [s]': f'{self._max_age_s:g}',
                  'arm pose history': str(len(self.history.stamps_ns)),
                  'arm pose publishers': str(publishers),
                  'arm frame changes': str(self.counts['arm frame changes'])}
        values.update({k: str(v) for k, v in sorted(self.counts.items())})
        status = DiagnosticStatus(level=level, name='shape_world: shape in the arm frame',
                                  message=message, hardware_id='shape_world',
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    return run(WorldShapeNode, 'shape_world', (FramesError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
