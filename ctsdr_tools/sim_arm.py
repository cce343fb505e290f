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
import threading
import time
from typing import Any

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ctsdr_shape.path_cdr import serialize_pose_stamped
from ctsdr_shape.ros_node import SubscriptionServer, declare, run
from ctsdr_shape.strain_msg import set_stamp_ns
from ctsdr_tools.arm_motion import (ArmLimits, ArmState, MountAlongAxis, ToolAxisMotion,
                                   mount_pose_along_axis, unit_axis)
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
        rate_hz = declare(self, 'rate_hz', 50.0, 'arm_pose and tool_state rate while the mount '
                          'moves, Hz', read_only=True)
        idle_rate_hz = declare(self, 'idle_rate_hz', 20.0, 'arm_pose and tool_state rate '
                               'while the mount rests, Hz (at most rate_hz)', read_only=True)
        for name, value in (('rate_hz', rate_hz), ('idle_rate_hz', idle_rate_hz)):
            if not (math.isfinite(value) and 1.0 <= value <= 1000.0):
                raise FramesError(f'{name} = {value!r}: expected 1 to 1000 Hz')
        self._moving_period_s = 1.0 / rate_hz
        self._resting_period_s = 1.0 / min(idle_rate_hz, rate_hz)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, 'arm_pose', reliable)
        self._tool_pub = self.create_publisher(JointState, '~/tool_state', reliable)
        self._state_pub = self.create_publisher(String, '~/state', LATCHED)
        # The tick and the goals run on one thread of their own (SubscriptionServer: a 50 Hz
        # job there costs a fifth of an executor timer); ~/stop and ~/zero stay on the
        # executor, so `_lock` guards the motion they share.
        self._lock = threading.Lock()
        self._served = SubscriptionServer(self, name='sim_arm-motion')
        self._served.add(JointState, '~/tool_command', self._on_command, reliable, raw=False)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/zero', self._on_zero)
        self._last_tick = time.monotonic()
        self._along: tuple[RigidTransform, MountAlongAxis] | None = None   # for a reference
        self._published = ''
        self._publish_state()
        self._tick_job = self._served.every(self._resting_period_s, self._tick)
        self._served.start()

    def destroy_node(self) -> None:
        self._served.stop()
        super().destroy_node()

    def _on_command(self, msg: JointState) -> None:
        with self._lock:
            self._command(msg)

    def _command(self, msg: JointState) -> None:
        if list(msg.name) != [TOOL_JOINT] or len(msg.position) != 1 or len(msg.velocity) > 1:
            why = (f"tool_command: expected name ['{TOOL_JOINT}'], one position (m) and at "
                   f'most one velocity (m/s); got {list(msg.name)}, {list(msg.position)}, '
                   f'{list(msg.velocity)}')
            self.motion.refusals += 1
            self.motion.last_refusal = why
        else:
            speed = msg.velocity[0] if msg.velocity else self._default_speed_mps
            self._advance()                      # goals start from where the arm is now
            accepted, why = self.motion.command(float(msg.position[0]), float(speed))
            if accepted and self.motion.state is ArmState.MOVING:
                self._tick_job.set_period(self._moving_period_s)
                self._tick_job.run_soon()
        if why:
            self.get_logger().warning(f'goal refused: {why}', throttle_duration_sec=2.0)
        self._publish_state()

    def _on_stop(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        with self._lock:
            self._advance()
            self.motion.stop()
            self._publish_state()
            res.success, res.message = True, f'stopped at {self.motion.position_m:.6f} m'
        return res

    def _on_zero(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        with self._lock:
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
        with self._lock:
            self._tick_locked()

    def _tick_locked(self) -> None:
        self._advance()
        now_ns = self.get_clock().now().nanoseconds
        if self._along is None or self._along[0] is not self.reference:
            self._along = (self.reference, MountAlongAxis.of(self.reference, self.tool_axis))
        along = self._along[1]
        # CDR bytes straight from the arrays (path_cdr): a Python PoseStamped per tick cost
        # more than publishing it
        self._pose_pub.publish(serialize_pose_stamped(
            stamp_ns=now_ns, frame_id=self._world_frame,
            position_m=along.position_m(self.motion.position_m), quat_xyzw=along.quat_xyzw))
        if self._tool_pub.get_subscription_count():       # read by clients that move the arm
            tool = JointState(name=[TOOL_JOINT], position=[self.motion.position_m],
                              velocity=[self.motion.velocity_mps])
            set_stamp_ns(tool.header.stamp, now_ns)
            self._tool_pub.publish(tool)
        self._publish_state()
        # the rate follows the motion: full while moving (from the goal on), idle at rest
        period = (self._moving_period_s if self.motion.state is ArmState.MOVING
                  else self._resting_period_s)
        if period != self._tick_job.period_s:
            self._tick_job.set_period(period)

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
