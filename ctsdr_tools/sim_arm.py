"""sim_arm: a simulated KUKA arm that carries the CT-SDR mount along its tool axis.

It serves the arm interface of docs/arm-interface.md (the one the lab's adapter to
lbr_fri_ros2_stack serves on the real arm): it publishes the pose of `ctsdr_mount` on
`arm_pose` and moves it along the tool axis toward the goal of `~/tool_command` at the
commanded speed, reporting `arrived` on `~/state`. The motion itself is
`ctsdr_tools.arm_motion` (no ROS); this node is the wiring and the clock.
"""
from __future__ import annotations

import json
import math
import time
from typing import Any

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ctsdr_shape.ros_node import declare, run
from ctsdr_tools.arm_motion import ArmLimits, ToolAxisMotion, mount_pose_along_axis, unit_axis
from ctsdr_tools.frames import FramesError, RigidTransform

TOOL_JOINT = 'tool_axis'
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class SimArmNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('sim_arm', **kwargs)
        self._world_frame = declare(self, 'world_frame', 'world',
                                    'frame_id of arm_pose (the arm base / world)', read_only=True)
        self.reference = RigidTransform.from_xyz_quat(
            declare(self, 'start_xyz_m', [0.6, 0.0, 0.3],
                    'mount position at start (the reference pose), m', read_only=True),
            declare(self, 'start_quat_xyzw', [0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)],
                    'mount orientation at start (x, y, z, w); default: tool axis along world '
                    '+x', read_only=True), what='start pose')
        self.tool_axis = unit_axis(declare(self, 'tool_axis_in_mount', [0.0, 0.0, 1.0],
                                           'tool (insertion) axis in ctsdr_mount', read_only=True))
        self.motion = ToolAxisMotion(ArmLimits(
            min_position_m=declare(self, 'min_position_m', -0.020,
                                   'lowest tool-axis position accepted, m', read_only=True),
            max_position_m=declare(self, 'max_position_m', 0.060,
                                   'highest tool-axis position accepted, m', read_only=True),
            max_speed_mps=declare(self, 'max_speed_mps', 0.005,
                                  'fastest tool-axis speed accepted, m/s', read_only=True)))
        self._default_speed_mps = declare(self, 'default_speed_mps', 0.0015,
                                          'speed of a goal without velocity, m/s (paper: '
                                          '1.5 mm/s)', read_only=True)
        rate_hz = declare(self, 'rate_hz', 50.0, 'arm_pose and tool_state rate, Hz', read_only=True)
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 1000.0):
            raise FramesError(f'rate_hz = {rate_hz!r}: expected 1 to 1000 Hz')

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, 'arm_pose', reliable)
        self._tool_pub = self.create_publisher(JointState, '~/tool_state', reliable)
        self._state_pub = self.create_publisher(String, '~/state', LATCHED)
        self.create_subscription(JointState, '~/tool_command', self._on_command, reliable)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/zero', self._on_zero)
        self._last_tick = time.monotonic()
        self._published = ''
        self._publish_state()
        self.create_timer(1.0 / rate_hz, self._tick)

    def _on_command(self, msg: JointState) -> None:
        if list(msg.name) != [TOOL_JOINT] or len(msg.position) != 1 or len(msg.velocity) > 1:
            why = (f"tool_command: expected name ['{TOOL_JOINT}'], one position (m) and at "
                   f'most one velocity (m/s); got {list(msg.name)}, {list(msg.position)}, '
                   f'{list(msg.velocity)}')
            self.motion.refusals += 1
            self.motion.last_refusal = why
        else:
            speed = msg.velocity[0] if msg.velocity else self._default_speed_mps
            self._advance()                      # goals start from where the arm is now
            _accepted, why = self.motion.command(float(msg.position[0]), float(speed))
        if why:
            self.get_logger().warning(f'goal refused: {why}', throttle_duration_sec=2.0)
        self._publish_state()

    def _on_stop(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        self._advance()
        self.motion.stop()
        self._publish_state()
        res.success, res.message = True, f'stopped at {self.motion.position_m:.6f} m'
        return res

    def _on_zero(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        self._advance()
        self.reference = self._mount_pose()
        self.motion.zero()
        self._publish_state()
        res.success, res.message = True, 'present mount pose is the reference (0 m)'
        return res

    def _advance(self) -> None:
        now = time.monotonic()
        self.motion.step(now - self._last_tick)
        self._last_tick = now

    def _mount_pose(self) -> RigidTransform:
        return mount_pose_along_axis(self.reference, self.tool_axis, self.motion.position_m)

    def _tick(self) -> None:
        self._advance()
        stamp = self.get_clock().now().to_msg()
        pose = self._mount_pose()
        msg = PoseStamped()
        msg.header.stamp, msg.header.frame_id = stamp, self._world_frame
        p, q = pose.translation_m, pose.quat_xyzw()
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
        (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
         msg.pose.orientation.w) = (float(v) for v in q)
        self._pose_pub.publish(msg)
        tool = JointState(name=[TOOL_JOINT], position=[self.motion.position_m],
                          velocity=[self.motion.velocity_mps])
        tool.header.stamp = stamp
        self._tool_pub.publish(tool)
        self._publish_state()

    def _publish_state(self) -> None:
        m = self.motion
        record = {'state': m.state.value, 'goal_id': m.goal_id, 'goal_m': m.goal_m,
                  'speed_mps': m.speed_mps, 'refusals': m.refusals,
                  'last_refusal': m.last_refusal}
        text = json.dumps(record)
        if text != self._published:            # on change only (position is on tool_state)
            self._published = text
            self._state_pub.publish(String(data=text))


def main(args: list[str] | None = None) -> int:
    return run(SimArmNode, 'sim_arm', (FramesError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
