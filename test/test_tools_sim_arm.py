"""sim_arm and shape_world as processes over real DDS: the arm interface of docs/arm-interface.md.

A test node commands the tool axis, waits for `arrived`, and feeds shapes (stamped now,
as shape_node stamps them with the strain time) so that `tip_world` must follow the arm.

The acceptance test of a second implementation (docs/arm-interface.md): run it against an
adapter without editing it, e.g.
`CTSDR_ARM_ADAPTER='python3 my_adapter.py' CTSDR_ARM_NODE=lbr_ctsdr CTSDR_ARM_TOL_M=1e-4
pytest test/test_tools_sim_arm.py -k follows`: the command is started as a process (it must
serve the interface under node CTSDR_ARM_NODE and publish `arm_pose`, tool axis the mount's
+z, at least 5 mm/s accepted); its start pose and frame are then taken as they come.
"""
from __future__ import annotations

import json
import os
import shlex
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from scipy.spatial.transform import Rotation

from ctsdr_shape.path_cdr import serialize_planar_path
from ctsdr_tools.bringup import ProcessGroup
from ros_helpers import ServiceClients, spin_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
ADAPTER = os.environ.get('CTSDR_ARM_ADAPTER', '')          # '' = sim_arm (the reference)
NODE = os.environ.get('CTSDR_ARM_NODE', 'sim_arm')
TOL_M = max(1e-9, float(os.environ.get('CTSDR_ARM_TOL_M', '0')))   # the adapter's tolerance


class ArmClient:
    def __init__(self, context) -> None:
        from rclpy.node import Node
        self.node = Node('arm_test_client', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.services = ServiceClients(self.node, self.executor, [(Trigger, f'{NODE}/stop')])
        self.state: dict = {}
        self.poses: list[PoseStamped] = []
        self.tips: list[PoseStamped] = []
        self.tool: JointState | None = None
        self.node.create_subscription(String, f'{NODE}/state',
                                      lambda m: setattr(self, 'state', json.loads(m.data)),
                                      LATCHED)
        self.node.create_subscription(PoseStamped, 'arm_pose', self.poses.append, 10)
        self.node.create_subscription(PoseStamped, 'tip_world', self.tips.append, 10)
        self.node.create_subscription(JointState, f'{NODE}/tool_state',
                                      lambda m: setattr(self, 'tool', m), 10)
        self.command = self.node.create_publisher(JointState, f'{NODE}/tool_command', 10)
        self.shape = self.node.create_publisher(Path, 'shape', 10)
        self.tip = self.node.create_publisher(PoseStamped, 'tip', 10)
        self.node.create_timer(1.0 / 30.0, self._publish_shape)

    def _publish_shape(self) -> None:
        # a straight 45 mm instrument along the base's +x, stamped now (the strain time)
        x = np.linspace(0.0, 0.045, 10)
        now = self.node.get_clock().now()
        self.shape.publish(serialize_planar_path(
            stamp_ns=now.nanoseconds, frame_id='ctsdr_base', x_m=x,
            y_m=np.zeros_like(x), heading_rad=np.zeros_like(x)))
        tip = PoseStamped()
        tip.header.stamp, tip.header.frame_id = now.to_msg(), 'ctsdr_base'
        tip.pose.position.x = 0.045
        self.tip.publish(tip)

    def spin(self, condition, timeout_s: float, what: str, check=None) -> None:
        def done() -> bool:
            if check is not None:
                check()
            return condition()
        assert spin_until(self.executor, done, timeout_s), f'timed out waiting for {what}'

    def goal(self, goal_m: float, speed_mps: float | None = None) -> None:
        self.command.publish(JointState(name=['tool_axis'], position=[goal_m],
                                        velocity=[] if speed_mps is None else [speed_mps]))

    def call(self, name: str):
        return self.services.call(Trigger, name, timeout_s=10.0)

    def destroy(self) -> None:
        self.node.destroy_node()
        self.executor.shutdown()


def position(msg: PoseStamped) -> np.ndarray:
    p = msg.pose.position
    return np.array([p.x, p.y, p.z])


def test_arm_moves_the_mount_along_the_tool_axis_and_the_world_shape_follows(
        rclpy_context, ros_env, tmp_path) -> None:
    arm = ArmClient(rclpy_context)
    try:
        with ProcessGroup(tmp_path / 'logs', env=ros_env) as group:
            if ADAPTER:
                group.start(NODE, shlex.split(ADAPTER))
            else:
                group.start_node('sim_arm', 'ctsdr_tools.sim_arm', {})
            # this test's base frame sits 0.1 m out along the tool axis
            group.start_node('shape_world', 'ctsdr_tools.world_shape_node',
                             {'base_in_mount_xyz_m': [0.0, 0.0, 0.1]})
            check = group.check_alive
            arm.spin(lambda: arm.state.get('state') == 'idle' and arm.poses and arm.tips, 60.0,
                     'sim_arm idle and tip_world flowing', check)
            start, tip0 = position(arm.poses[-1]), position(arm.tips[-1])
            frame = arm.poses[-1].header.frame_id
            assert arm.tips[-1].header.frame_id == frame
            o = arm.poses[-1].pose.orientation
            axis = Rotation.from_quat([o.x, o.y, o.z, o.w]).apply([0.0, 0.0, 1.0])
            if not ADAPTER:
                # default start pose: tool axis along world +x
                assert frame == 'world'
                np.testing.assert_allclose(start, [0.6, 0.0, 0.3], atol=1e-9)
                np.testing.assert_allclose(axis, [1.0, 0.0, 0.0], atol=1e-9)
            # the tip 0.1 + 0.045 m out along the tool axis (base +x = mount +z)
            np.testing.assert_allclose(tip0, start + 0.145 * axis, atol=1e-9)

            # The first command after discovery can be lost before sim_arm's subscription
            # matched ours (a volatile sample): sent until the arm takes a goal. The move
            # started at the earliest at the first send and at the latest at the last.
            first_sent = time.monotonic()
            for _ in range(10):
                last_sent = time.monotonic()
                arm.goal(0.010, 0.005)
                if spin_until(arm.executor, lambda: arm.state.get('goal_id', 0) >= 1, 1.0):
                    break
            arm.spin(lambda: arm.state.get('state') == 'moving', 5.0, 'moving', check)
            goal_id = arm.state['goal_id']
            assert goal_id >= 1 and arm.state['goal_m'] == 0.010
            arm.spin(lambda: arm.state.get('state') == 'arrived', 10.0, 'arrived', check)
            arrived = time.monotonic()
            # 10 mm at 5 mm/s = 2 s
            assert arrived - first_sent > 1.5 and arrived - last_sent < 6.0, \
                (arrived - first_sent, arrived - last_sent)
            arm.spin(lambda: arm.tool is not None and abs(arm.tool.position[0] - 0.010) < TOL_M,
                     2.0, 'tool_state at the goal')
            count = len(arm.tips)
            arm.spin(lambda: len(arm.tips) > count + 5, 5.0, 'tips after arrival', check)
            np.testing.assert_allclose(position(arm.poses[-1]), start + 0.010 * axis,
                                       atol=TOL_M)
            np.testing.assert_allclose(position(arm.tips[-1]), tip0 + 0.010 * axis,
                                       atol=TOL_M)

            # refused: beyond the travel; the arm stays and says why
            arm.goal(0.5, 0.001)
            arm.spin(lambda: arm.state.get('refusals') == 1, 5.0, 'refusal', check)
            assert '0.5' in arm.state['last_refusal']          # names the value
            assert ADAPTER or 'outside the travel' in arm.state['last_refusal']
            assert arm.state['state'] == 'arrived' and arm.state['goal_id'] == goal_id

            # stop mid-move: stays where it stopped
            arm.goal(0.0, 0.002)
            arm.spin(lambda: arm.tool.position[0] < 0.009, 5.0, 'moving back', check)
            assert arm.call(f'{NODE}/stop').success
            arm.spin(lambda: arm.state.get('state') == 'stopped', 5.0, 'stopped', check)
            held = arm.tool.position[0]
            spin_until(arm.executor, lambda: False, 0.3)
            assert arm.tool.position[0] == pytest.approx(held, abs=1e-4) and 0.0 < held < 0.009
    finally:
        arm.destroy()


def test_bad_start_pose_exits_1_with_the_reason(ros_env) -> None:
    import subprocess
    import sys
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.sim_arm', '--ros-args', '-p',
                             'start_quat_xyzw:=[0.0, 0.0, 0.0, 0.0]'], env=ros_env,
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 1
    assert 'sim_arm: start pose quaternion [0.0, 0.0, 0.0, 0.0]' in result.stderr
