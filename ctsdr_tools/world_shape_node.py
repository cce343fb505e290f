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
from rclpy.serialization import deserialize_message

from ctsdr_shape.path_cdr import (PosesCdr, parse_path_cdr, parse_pose_stamped_cdr,
                                  serialize_path, serialize_pose_stamped)
from ctsdr_shape.ros_node import SubscriptionServer, Throttle, declare, run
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
        # Inputs and diagnostics on one thread of their own (SubscriptionServer: a tenth of
        # the executor's CPU per message); the executor only serves the parameter services.
        # Messages are read and written as CDR bytes (path_cdr): no Python object per pose.
        self._served = SubscriptionServer(self, name='shape_world-inputs')
        self._arm_pose_topic = self._served.add(
            PoseStamped, 'arm_pose', self._on_arm_pose, reliable).topic_name
        self._served.add(Path, 'shape', self._on_shape, reliable)
        self._served.add(PoseStamped, 'tip', self._on_tip, reliable)
        self._shape_pub = self.create_publisher(Path, 'shape_world', reliable)
        self._tip_pub = self.create_publisher(PoseStamped, 'tip_world', reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.static_tf = 'disabled (publish_static_tf false)'
        self._broadcaster = None
        if publish_tf:
            self._start_static_tf()
        self._throttle = Throttle(5.0)
        self._served.every(period_s, self._publish_diagnostics)
        self._served.start()

    def destroy_node(self) -> None:
        self._served.stop()
        super().destroy_node()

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
        if self._throttle.due(reason):
            self.get_logger().warning(f'{reason}: {detail}')

    def _read(self, raw: bytes, msg_type: Any, what: str) -> PosesCdr | None:
        """The poses of a raw PoseStamped or Path; a message in another CDR form goes through
        rclpy's deserializer, bytes that are neither are refused."""
        parse = parse_path_cdr if msg_type is Path else parse_pose_stamped_cdr
        try:
            return parse(raw)
        except ValueError:
            pass
        try:
            msg = deserialize_message(raw, msg_type)
        except Exception as exc:  # noqa: BLE001 - rmw raises several types for bad bytes
            self._refuse('bad_input', f'{what}: not a readable {msg_type.__name__}: {exc}')
            return None
        stamped = list(msg.poses) if msg_type is Path else [msg]
        poses = _pose_arrays(stamped)
        return PosesCdr(_stamp_ns(msg.header.stamp), msg.header.frame_id,
                        np.array([_stamp_ns(p.header.stamp) for p in stamped], dtype=np.int64),
                        poses.positions_m, poses.quats_xyzw)

    def _on_arm_pose(self, raw: bytes) -> None:
        self.counts['arm poses'] += 1
        pose = self._read(raw, PoseStamped, 'arm_pose')
        if pose is None:
            return
        try:
            T = RigidTransform.from_xyz_quat(pose.positions_m[0], pose.quats_xyzw[0],
                                             what='arm_pose')
        except FramesError as exc:
            self._refuse('bad_arm_pose', str(exc))
            return
        if not pose.frame_id:
            self._refuse('bad_arm_pose', 'arm_pose without header.frame_id')
            return
        if pose.frame_id != self._world_frame:
            if self._world_frame:
                # counted and throttled: two arm_pose sources (sim_arm beside a lab adapter)
                # change the frame at every message
                self.counts['arm frame changes'] += 1
                if self._throttle.due('frame change'):
                    self.get_logger().warning(f'arm_pose frame changed from {self._world_frame!r}'
                                              f' to {pose.frame_id!r}: history cleared')
            self.history.clear()
            self._world_frame = pose.frame_id
        if not self.history.add(pose.stamp_ns, T):
            self._refuse('arm_pose_out_of_order', 'stamp not newer than the last arm_pose')

    def _world_transform(self, stamp_ns: int, frame_id: str, what: str) -> RigidTransform | None:
        if frame_id != self._base_frame:
            self._refuse('wrong_frame', f'{what} in {frame_id!r}, expected '
                                        f'{self._base_frame!r}')
            return None
        found = self.history.at(stamp_ns, self._max_age_s)
        if found.transform is None:
            self._refuse(found.refusal, f'{what}: nearest arm_pose {found.age_s:.3f} s from its '
                                        f'stamp (max {self._max_age_s:g} s)')
            return None
        return found.transform.compose(self.T_mount_base)

    def _convert(self, raw: bytes, msg_type: Any, what: str,
                 publish: Callable[[PosesCdr, Poses], None]) -> None:
        self.counts[f'{what} in'] += 1
        poses = self._read(raw, msg_type, what)
        if poses is None:
            return
        T = self._world_transform(poses.stamp_ns, poses.frame_id, what)
        if T is None:
            return
        try:
            publish(poses, transform_poses(T, Poses(poses.positions_m, poses.quats_xyzw)))
        except FramesError as exc:
            self._refuse('bad_input', f'{what}: {exc}')
            return
        self.counts[f'{what} out'] += 1

    def _on_shape(self, raw: bytes) -> None:
        def publish(shape: PosesCdr, world: Poses) -> None:
            self._shape_pub.publish(serialize_path(
                stamp_ns=shape.stamp_ns, frame_id=self._world_frame,
                positions_m=world.positions_m, quats_xyzw=world.quats_xyzw,
                pose_stamps_ns=shape.pose_stamps_ns))
        self._convert(raw, Path, 'shapes', publish)

    def _on_tip(self, raw: bytes) -> None:
        def publish(tip: PosesCdr, world: Poses) -> None:
            self._tip_pub.publish(serialize_pose_stamped(
                stamp_ns=tip.stamp_ns, frame_id=self._world_frame,
                position_m=world.positions_m[0], quat_xyzw=world.quats_xyzw[0]))
        self._convert(raw, PoseStamped, 'tips', publish)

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
