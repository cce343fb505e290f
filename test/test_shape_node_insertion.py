"""shape_node over real DDS: the deployed shape follows joint_states; unknown insertion refused."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64

from ctsdr_interrogator.mock_odisi import ModelConfig, build_model
from ctsdr_shape.geometry import plan_points_in_base
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg
from ctsdr_shape.trajectory import JTrajectory
from ros_helpers import spin_until

pytestmark = pytest.mark.ros

PLAN = JTrajectory(0.015, 0.039)
MODEL = build_model(ModelConfig(ideal=True, tube_radius_m=0.039))


def frame_at(insertion_m: float, stamp_ns: int) -> StrainFrame:
    strain, _ = MODEL.measure(insertion_m)
    return StrainFrame.create(stamp_ns=stamp_ns, frame_id='ctsdr_fiber_ch1',
                              s_m=MODEL.positions_m, strain_ue=strain)


@pytest.fixture
def shape_process(ros_env: dict[str, str]):
    proc = subprocess.Popen(
        [sys.executable, '-m', 'ctsdr_shape.shape_node', '--ros-args',
         '-p', 'planned_enabled:=true', '-p', 'planned_radius_m:=0.039',
         '-p', 'joint_states_timeout_s:=1.0', '-p', 'diagnostics_period_s:=0.2'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    print('shape_node output:\n' + proc.stdout.read())


class Peer:
    def __init__(self, context) -> None:
        self.node = rclpy.create_node('insertion_test_peer', context=context)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.strain_pub = self.node.create_publisher(PointCloud2, 'strain', qos)
        # the drive publishes reliable; shape_node subscribes best effort and must match
        self.joint_pub = self.node.create_publisher(JointState, 'joint_states', qos)
        self.shapes: list[Path] = []
        self.fiber: list[Path] = []
        self.tip_errors: list[float] = []
        self.planned: list[Path] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.node.create_subscription(Path, 'shape', self.shapes.append, qos)
        self.node.create_subscription(Path, 'shape_fiber', self.fiber.append, qos)
        self.node.create_subscription(Float64, 'tip_error',
                                      lambda m: self.tip_errors.append(m.data), qos)
        self.node.create_subscription(
            Path, 'planned_shape', self.planned.append,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      qos)
        self.set_params = self.node.create_client(SetParameters, '/shape_node/set_parameters')
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def wait(self, condition, timeout_s: float = 20.0) -> bool:
        return spin_until(self.executor, condition, timeout_s)

    def joint(self, position: float) -> None:
        self.joint_pub.publish(JointState(name=['ctsdr_insertion', 'ctsdr_drill'],
                                          position=[position, 0.0]))

    def set_insertion_at_rest(self, position: float) -> None:
        # the stage at rest publishes at 50 Hz; a few samples so best effort cannot miss it
        for _ in range(5):
            self.joint(position)
            self.wait(lambda: False, timeout_s=0.03)

    def send(self, frame: StrainFrame) -> None:
        self.strain_pub.publish(frame_to_msg(frame))

    def diagnostic_value(self, key: str) -> str | None:
        for array in reversed(self.diagnostics):
            for status in array.status:
                if status.name.startswith('shape_node'):
                    for kv in status.values:
                        if kv.key == key:
                            return kv.value
        return None

    def set_parameters(self, **values) -> bool:
        params = []
        for name, value in values.items():
            if isinstance(value, str):
                pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
            else:
                pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
            params.append(ParameterMsg(name=name, value=pv))
        future = self.set_params.call_async(SetParameters.Request(parameters=params))
        assert self.wait(future.done), 'set_parameters did not answer'
        return all(r.successful for r in future.result().results)


def tip(path: Path) -> np.ndarray:
    p = path.poses[-1].pose.position
    return np.array([p.x, p.y])


def test_deployed_shape_follows_the_stage(shape_process, rclpy_context) -> None:
    peer = Peer(rclpy_context)
    assert peer.wait(lambda: peer.node.count_subscribers('/joint_states') > 0
                     and peer.node.count_subscribers('/strain') > 0
                     and peer.set_params.service_is_ready(), timeout_s=30.0), \
        'shape_node did not come up'
    # the plan in ctsdr_base: the straight run behind the exit, the arc out to full travel
    assert peer.wait(lambda: peer.planned)
    planned = peer.planned[-1]
    assert planned.header.frame_id == 'ctsdr_base'
    assert planned.poses[0].pose.position.x == pytest.approx(-0.015)
    assert planned.poses[-1].pose.position.x == pytest.approx(
        plan_points_in_base(PLAN, np.array([0.050]))[0][0])

    # 1. no joint state yet: no deployed shape, but the fiber view still comes out. Right
    # after discovery a frame can be lost before both sides matched: sent until one is seen
    for stamp in range(1, 11):
        peer.send(frame_at(0.030, stamp))
        if peer.wait(lambda: peer.fiber, timeout_s=2.0):
            break
    assert peer.fiber, 'no shape_fiber'
    # every frame that reached shape_node counted once, each refused for the unknown insertion
    assert peer.wait(lambda: peer.diagnostic_value('frames in') not in (None, '0') and
                     peer.diagnostic_value('deployed refused insertion_unknown')
                     == peer.diagnostic_value('frames in'))
    assert not peer.shapes

    # 2. each insertion step: the tip where the plan's first d puts it, error ~0
    stamp = 10
    for q in (0.010, 0.030, 0.050):
        peer.set_insertion_at_rest(q)
        count, errors = len(peer.shapes), len(peer.tip_errors)
        stamp += 1
        peer.send(frame_at(q, stamp))
        assert peer.wait(lambda count=count, errors=errors: len(peer.shapes) > count
                         and len(peer.tip_errors) > errors), \
            f'no deployed shape at {q} m'
        path = peer.shapes[-1]
        assert path.header.frame_id == 'ctsdr_base' and path.header.stamp.nanosec == stamp
        assert path.poses[0].pose.position.x == 0.0            # starts at the guide's exit
        np.testing.assert_allclose(tip(path), plan_points_in_base(PLAN, np.array([q]))[0],
                                   atol=2e-5)
        assert peer.tip_errors[-1] < 2e-5                     # float32 strain on the wire
    assert peer.wait(lambda: peer.diagnostic_value('insertion [mm]') == '50.000')

    # 3. NaN insertion = unknown: refused, not the last good value
    peer.joint(math.nan)
    peer.wait(lambda: False, timeout_s=0.3)
    count = len(peer.shapes)
    unknown = int(peer.diagnostic_value('deployed refused insertion_unknown'))
    peer.send(frame_at(0.050, 100))
    assert peer.wait(lambda: peer.diagnostic_value('deployed refused insertion_unknown')
                     == str(unknown + 1))
    assert len(peer.shapes) == count

    # 4. stale insertion (older than joint_states_timeout_s = 1 s) is refused
    peer.set_insertion_at_rest(0.020)
    peer.wait(lambda: False, timeout_s=1.5)
    peer.send(frame_at(0.020, 101))
    assert peer.wait(lambda: peer.diagnostic_value('deployed refused insertion_stale') == '1')
    assert len(peer.shapes) == count

    # 5. a fixed insertion replaces joint_states; a bad source is rejected
    assert not peer.set_parameters(insertion_source='guess')
    assert peer.set_parameters(insertion_source='fixed', fixed_insertion_m=0.040)
    peer.send(frame_at(0.040, 102))
    assert peer.wait(lambda: len(peer.shapes) > count)
    np.testing.assert_allclose(tip(peer.shapes[-1]),
                               plan_points_in_base(PLAN, np.array([0.040]))[0], atol=2e-5)
    assert shape_process.poll() is None, 'shape_node exited'
    peer.node.destroy_node()
