"""shape_world over real DDS: shapes in the arm's frame, stale poses refused, no tf2 here."""
from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from scipy.spatial.transform import Rotation

from ctsdr_shape.path_cdr import serialize_planar_path
from ctsdr_shape.strain_msg import set_stamp_ns
from ctsdr_tools.frames import FramesError
from ros_helpers import spin_until

pytestmark = pytest.mark.ros
T0_NS = 1_800_000_000_000_000_000


class Harness:
    def __init__(self, context, **overrides) -> None:
        from rclpy.node import Node

        from ctsdr_tools.world_shape_node import WorldShapeNode
        self.node = WorldShapeNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = Node('world_test_peer', context=context)
        self.arm = self.peer.create_publisher(PoseStamped, 'arm_pose', 10)
        self.shape = self.peer.create_publisher(Path, 'shape', 10)
        self.tip = self.peer.create_publisher(PoseStamped, 'tip', 10)
        self.shapes_world: list[Path] = []
        self.tips_world: list[PoseStamped] = []
        self.diags: dict[str, str] = {}
        self.peer.create_subscription(Path, 'shape_world', self.shapes_world.append, 10)
        self.peer.create_subscription(PoseStamped, 'tip_world', self.tips_world.append, 10)
        self.peer.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        assert spin_until(self.executor, lambda: self.shape.get_subscription_count() > 0
                          and self.arm.get_subscription_count() > 0
                          and self.peer.count_publishers('shape_world') > 0, 10.0)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.hardware_id == 'shape_world':
                self.diags = {kv.key: kv.value for kv in status.values}

    def publish_arm(self, stamp_ns: int, xyz, quat, frame: str = 'world') -> None:
        msg = PoseStamped()
        set_stamp_ns(msg.header.stamp, stamp_ns)
        msg.header.frame_id = frame
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, xyz)
        (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
         msg.pose.orientation.w) = map(float, quat)
        self.arm.publish(msg)

    def publish_shape(self, stamp_ns: int, x, y, heading) -> None:
        self.shape.publish(serialize_planar_path(stamp_ns=stamp_ns, frame_id='ctsdr_base',
                                                 x_m=np.array(x), y_m=np.array(y),
                                                 heading_rad=np.array(heading)))
        tip = PoseStamped()
        set_stamp_ns(tip.header.stamp, stamp_ns)
        tip.header.frame_id = 'ctsdr_base'
        tip.pose.position.x, tip.pose.position.y = float(x[-1]), float(y[-1])
        tip.pose.orientation.z = math.sin(heading[-1] / 2)
        tip.pose.orientation.w = math.cos(heading[-1] / 2)
        self.tip.publish(tip)

    def spin(self, condition, timeout_s: float = 5.0) -> bool:
        return spin_until(self.executor, condition, timeout_s)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def harness(rclpy_context):
    h = Harness(rclpy_context, base_in_mount_xyz_m=[0.0, 0.0, 0.1])
    try:
        yield h
    finally:
        h.close()


def test_shape_and_tip_in_the_world_frame_at_the_strain_stamp(harness) -> None:
    h = harness
    # mount 0.5 m above the world origin, turned 90 deg about world z; mount moves +z 2 mm
    yaw = Rotation.from_euler('z', 90, degrees=True).as_quat()
    h.publish_arm(T0_NS, (0.0, 0.0, 0.5), yaw)
    h.publish_arm(T0_NS + 20_000_000, (0.0, 0.0, 0.502), yaw)
    assert h.spin(lambda: h.node.counts['arm poses'] == 2)
    # a straight 30 mm then a bend; stamped between the two poses: interpolated mount z
    x, y, heading = [0.0, 0.03, 0.04], [0.0, 0.0, 0.002], [0.0, 0.0, 0.3]
    h.publish_shape(T0_NS + 10_000_000, x, y, heading)
    assert h.spin(lambda: h.shapes_world and h.tips_world)
    world = h.shapes_world[-1]
    assert world.header.frame_id == 'world'
    assert (world.header.stamp.sec, world.header.stamp.nanosec) == divmod(T0_NS + 10_000_000,
                                                                          10**9)
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in world.poses])
    # base = mount + 0.1 m along mount z; base +x along mount z; base +y = mount y -> world -x
    expected = np.array([[0.0, 0.0, 0.601], [0.0, 0.0, 0.631], [-0.002, 0.0, 0.641]])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    for p in world.poses:
        q = np.array([p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                      p.pose.orientation.w])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-9 and q[3] >= 0.0
    tip = h.tips_world[-1]
    np.testing.assert_allclose([tip.pose.position.x, tip.pose.position.y, tip.pose.position.z],
                               expected[-1], atol=1e-9)
    # the tip's heading (0.3 rad about base z = about world -x... ) maps the base x axis
    q = [tip.pose.orientation.x, tip.pose.orientation.y, tip.pose.orientation.z,
         tip.pose.orientation.w]
    direction = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(direction, [-math.sin(0.3), 0.0, math.cos(0.3)], atol=1e-9)


def test_shapes_without_a_recent_pose_are_refused_and_counted(harness) -> None:
    h = harness
    h.publish_shape(T0_NS, [0.0, 0.01], [0.0, 0.0], [0.0, 0.0])          # no pose at all
    assert h.spin(lambda: h.node.counts['refused no_pose'] == 2)
    h.publish_arm(T0_NS, (0.0, 0.0, 0.5), (0, 0, 0, 1))
    assert h.spin(lambda: h.node.counts['arm poses'] == 1)
    h.publish_shape(T0_NS + 300_000_000, [0.0, 0.01], [0.0, 0.0], [0.0, 0.0])   # 0.3 s later
    h.publish_arm(T0_NS + 400_000_000, (0.0, 0.0, 0.5), (0, 0, 0, 0))    # all-zero quaternion
    assert h.spin(lambda: h.node.counts['refused bad_arm_pose'] == 1
                  and h.node.counts['refused pose_too_old'] == 2), h.node.counts
    assert h.shapes_world == [] and h.tips_world == []
    assert h.spin(lambda: h.diags.get('refused') == '5', 3.0), h.diags
    from ctsdr_shape.health import KEY_PATTERN          # the key style of every node
    assert [k for k in h.diags if not KEY_PATTERN.match(k)] == []
    assert 'pose_too_old' in h.diags['last refusal'] or 'bad_arm_pose' in h.diags['last refusal']


def test_static_tf_guard_reports_that_tf2_is_missing(harness) -> None:
    from ctsdr_tools.world_shape_node import static_broadcaster_class
    broadcaster, why = static_broadcaster_class()
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        assert broadcaster is None and 'tf2_ros is not importable' in why
        assert harness.node.static_tf == why
        assert harness.spin(lambda: harness.diags.get('static tf') == why, 3.0)
    else:
        assert broadcaster is not None and harness.node.static_tf.startswith('published')


def test_shape_in_another_frame_is_refused(harness) -> None:
    h = harness
    h.publish_arm(T0_NS, (0.0, 0.0, 0.5), (0, 0, 0, 1))
    h.shape.publish(serialize_planar_path(stamp_ns=T0_NS, frame_id='odd_frame',
                                          x_m=np.zeros(2), y_m=np.zeros(2),
                                          heading_rad=np.zeros(2)))
    assert h.spin(lambda: h.node.counts['refused wrong_frame'] == 1)


def test_zero_mounting_quaternion_is_a_clear_error(rclpy_context) -> None:
    from ctsdr_tools.world_shape_node import WorldShapeNode
    with pytest.raises(FramesError, match=r'base_in_mount quaternion \[0.0, 0.0, 0.0, 0.0\]'):
        WorldShapeNode(context=rclpy_context, parameter_overrides=[
            Parameter('base_in_mount_quat_xyzw', value=[0.0, 0.0, 0.0, 0.0])])


def test_config_file_loads_with_the_declared_types(rclpy_context) -> None:
    import yaml

    from conftest import REPO_ROOT
    from ctsdr_tools.world_shape_node import WorldShapeNode
    config = REPO_ROOT / 'config' / 'shape_world.yaml'
    values = yaml.safe_load(config.read_text())['shape_world']['ros__parameters']
    node = WorldShapeNode(context=rclpy_context,
                          cli_args=['--ros-args', '--params-file', str(config)])
    try:
        for name, value in values.items():
            assert node.get_parameter(name).value == pytest.approx(value), name
        np.testing.assert_allclose(node.T_mount_base.rotation.apply([1.0, 0.0, 0.0]),
                                   [0.0, 0.0, 1.0], atol=1e-12)     # insertion = tool axis
    finally:
        node.destroy_node()


def test_static_chain_messages_where_tf2_exists(rclpy_context, monkeypatch) -> None:
    """The native-install branch, here with a stand-in for tf2_ros (not on PyPI).

    Only the broadcaster is replaced; what is checked is the TransformStamped list the node
    builds from its parameters: frames, parent before child, unit quaternions with w >= 0.
    """
    import sys
    import types

    from ctsdr_tools.world_shape_node import WorldShapeNode
    sent: list = []

    class Broadcaster:
        def __init__(self, node) -> None:
            self.node = node

        def sendTransform(self, transforms) -> None:  # tf2_ros's name
            sent.extend(transforms)

    module = types.ModuleType('tf2_ros.static_transform_broadcaster')
    module.StaticTransformBroadcaster = Broadcaster
    monkeypatch.setitem(sys.modules, 'tf2_ros', types.ModuleType('tf2_ros'))
    monkeypatch.setitem(sys.modules, 'tf2_ros.static_transform_broadcaster', module)
    node = WorldShapeNode(context=rclpy_context, parameter_overrides=[
        Parameter('mount_in_flange_xyz_m', value=[0.0, 0.0, 0.05]),
        Parameter('mount_in_flange_quat_xyzw', value=[0.0, 0.0, 0.0, -2.0])])
    try:
        assert [(t.header.frame_id, t.child_frame_id) for t in sent] == [
            ('lbr_link_ee', 'ctsdr_mount'), ('ctsdr_mount', 'ctsdr_base')]
        flange = sent[0].transform
        assert (flange.translation.z, flange.rotation.w) == (0.05, 1.0)   # -2 w: normalised
        base = sent[1].transform.rotation
        assert base.y == pytest.approx(-math.sqrt(0.5)) and base.w == pytest.approx(
            math.sqrt(0.5))
        assert node.static_tf == 'published: lbr_link_ee -> ctsdr_mount -> ctsdr_base'
    finally:
        node.destroy_node()


def test_two_arm_pose_publishers_are_reported_not_silently_mixed(rclpy_context) -> None:
    """Found by review (rv10b): a lab adapter run beside the sim profile's sim_arm gives
    /arm_pose two publishers in two frames; shape_world cleared its history at every
    message and tip_world flipped between the frames while /diagnostics said OK (and the
    log had one unthrottled warning per pose: 2569 lines in a 30 s trial)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.node import Node
    h = Harness(rclpy_context, diagnostics_period_s=0.2)
    other = Node('second_arm', context=rclpy_context)
    statuses: list = []
    h.peer.create_subscription(DiagnosticArray, '/diagnostics', lambda m: statuses.extend(
        s for s in m.status if s.hardware_id == 'shape_world'), 10)
    try:
        arm2 = other.create_publisher(PoseStamped, 'arm_pose', 10)
        h.executor.add_node(other)
        assert h.spin(lambda: arm2.get_subscription_count() > 0)
        for i in range(6):
            msg = PoseStamped()
            set_stamp_ns(msg.header.stamp, T0_NS + (2 * i + 1) * 10_000_000)
            msg.header.frame_id = 'lbr_link_0'
            msg.pose.orientation.w = 1.0
            # one at a time, so the frames alternate at the node (its inputs are taken on a
            # thread of their own, in arrival order)
            h.publish_arm(T0_NS + 2 * i * 10_000_000, (0.0, 0.0, 0.5), (0, 0, 0, 1))
            assert h.spin(lambda n=2 * i + 1: h.node.counts['arm poses'] == n)
            arm2.publish(msg)
            assert h.spin(lambda n=2 * i + 2: h.node.counts['arm poses'] == n)

        def reported() -> bool:
            # the report after the last pose (inputs and diagnostics share that thread)
            return bool(statuses) and statuses[-1].level == DiagnosticStatus.WARN \
                and '2 publishers on arm_pose' in statuses[-1].message \
                and {kv.key: kv.value for kv in statuses[-1].values}['arm poses'] == '12'
        assert h.spin(reported, 3.0), [(s.level, s.message) for s in statuses[-3:]]
        values = {kv.key: kv.value for kv in statuses[-1].values}
        assert values['arm pose publishers'] == '2'
        assert int(values['arm frame changes']) >= 10
    finally:
        h.close()
        other.destroy_node()
