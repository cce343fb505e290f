"""shape_node as a separate process over real DDS: shapes, bad frames, calibration swap."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path as FsPath

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64

from ctsdr_shape.calibration import (Calibration, LinearBeamModel, Provenance, paper_calibration,
                                     save_calibration)
from ctsdr_shape.reconstruction import RegionOfInterest, reconstruct
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg
from ctsdr_shape.trajectory import JTrajectory
from ros_helpers import spin_until

pytestmark = pytest.mark.ros

PITCH_M = 0.00065
S_M = np.arange(1000) * PITCH_M
REGION = RegionOfInterest(0.400, 0.045)
PLAN = JTrajectory(0.015, 0.050)
LINEAR = Calibration(LinearBeamModel(2e-4), LinearBeamModel(2e-4), Provenance('2026', 'test'))


def strain_frame(stamp_ns: int, calibration: Calibration) -> StrainFrame:
    strain = calibration.strain_ue(PLAN.curvature_per_m(S_M - REGION.base_s_m))
    # f32 on the wire: compute expectations from what the node will actually receive
    strain = strain.astype(np.float32).astype(np.float64)
    return StrainFrame.create(stamp_ns=stamp_ns, frame_id='ctsdr_fiber',
                              s_m=S_M.astype(np.float32).astype(np.float64), strain_ue=strain)


@pytest.fixture
def shape_process(ros_env: dict[str, str]):
    proc = subprocess.Popen(
        [sys.executable, '-m', 'ctsdr_shape.shape_node', '--ros-args',
         '-p', 'planned_enabled:=true', '-p', 'planned_radius_m:=0.05',
         # no stage here: a fixed full insertion, so every good frame makes both views
         '-p', 'insertion_source:=fixed', '-p', 'fixed_insertion_m:=0.05',
         '-p', 'diagnostics_period_s:=0.2'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    print('shape_node output:\n' + proc.stdout.read())  # shown by pytest when a test fails


class Peer:
    """The test's side of the graph: publishes strain, collects outputs."""

    def __init__(self, context) -> None:
        self.node = rclpy.create_node('shape_test_peer', context=context)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.strain_pub = self.node.create_publisher(PointCloud2, 'strain', qos)
        self.shapes: list[Path] = []
        self.tip_errors: list[float] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.node.create_subscription(Path, 'shape_fiber', self.shapes.append, qos)
        self.node.create_subscription(Float64, 'tip_error',
                                      lambda m: self.tip_errors.append(m.data), qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      qos)
        self.set_params = self.node.create_client(SetParameters, '/shape_node/set_parameters')
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def wait(self, condition, timeout_s: float = 20.0) -> bool:
        return spin_until(self.executor, condition, timeout_s)

    def shape_for(self, frame: StrainFrame) -> Path:
        count = len(self.shapes)
        self.strain_pub.publish(frame_to_msg(frame))
        assert self.wait(lambda: len(self.shapes) > count), 'no shape published for the frame'
        return self.shapes[-1]

    def first_shape_for(self, frame: StrainFrame) -> Path:
        """The first frame after discovery, resent until its shape comes back. Until both
        sides have matched, a volatile sample can go to a reader that does not know its
        writer yet, or a shape to no reader (each side sees the other at its own time):
        a clean-clone CI run lost the first frame so once. Repeats of a good frame change
        no refusal count."""
        for _ in range(15):
            count = len(self.shapes)
            self.strain_pub.publish(frame_to_msg(frame))
            if self.wait(lambda count=count: len(self.shapes) > count, timeout_s=2.0):
                return self.shapes[-1]
        raise AssertionError('no shape published for the frame in 30 s')

    def set_calibration_file(self, path: str):
        request = SetParameters.Request(parameters=[ParameterMsg(
            name='calibration_file',
            value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=path))])
        future = self.set_params.call_async(request)
        assert self.wait(future.done), 'set_parameters did not answer'
        return future.result().results[0]

    def diagnostic_value(self, key: str) -> str | None:
        status = self.last_status()
        for kv in status.values if status is not None else ():
            if kv.key == key:
                return kv.value
        return None

    def last_status(self):
        for array in reversed(self.diagnostics):
            for status in array.status:
                if status.name.startswith('shape_node'):
                    return status
        return None

    def level(self) -> int | None:
        status = self.last_status()
        return None if status is None else status.level[0]

    def set_parameter(self, name: str, value: float):
        request = SetParameters.Request(parameters=[ParameterMsg(
            name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=value))])
        future = self.set_params.call_async(request)
        assert self.wait(future.done), 'set_parameters did not answer'
        return future.result().results[0]


def tip_of(path: Path) -> np.ndarray:
    p = path.poses[-1].pose.position
    return np.array([p.x, p.y])


def expected_tip(frame: StrainFrame, calibration: Calibration) -> np.ndarray:
    shape = reconstruct(frame.s_m, frame.strain_ue, calibration, REGION)
    return shape.xy_m[-1]


def test_shape_node_in_another_process(shape_process, rclpy_context, tmp_path: FsPath) -> None:
    peer = Peer(rclpy_context)
    assert peer.wait(lambda: peer.node.count_subscribers('/strain') > 0
                     and peer.node.count_publishers('/shape_fiber') > 0
                     and peer.set_params.service_is_ready(), timeout_s=30.0), \
        'shape_node did not come up'

    # 1. a good frame becomes the Path the core computes, stamped with acquisition time
    # (the fiber-fixed view; the insertion-aware `shape` is test_shape_node_insertion.py's)
    frame = strain_frame(1_765_000_000_000_000_001, paper_calibration())
    path = peer.first_shape_for(frame)
    assert path.header.frame_id == 'ctsdr_fiber_base'
    assert (path.header.stamp.sec, path.header.stamp.nanosec) == (1_765_000_000, 1)
    assert len(path.poses) == 70  # base + 69 gauges in 45 mm
    np.testing.assert_allclose(tip_of(path), expected_tip(frame, paper_calibration()), atol=1e-12)
    assert np.hypot(*(tip_of(path) - PLAN.points_m(np.array([0.045]))[0])) < 1e-4

    # 2. a malformed frame and a frame of NaNs are dropped, counted, and the node goes on
    bad = frame_to_msg(frame)
    bad.fields = bad.fields[:1]
    peer.strain_pub.publish(bad)
    nan_frame = StrainFrame.create(stamp_ns=5, frame_id='f', s_m=S_M,
                                   strain_ue=np.full(S_M.size, np.nan))
    peer.strain_pub.publish(frame_to_msg(nan_frame))
    after = peer.shape_for(strain_frame(1_765_000_000_000_000_002, paper_calibration()))
    assert after.header.stamp.nanosec == 2  # neither bad frame produced a shape
    assert peer.wait(lambda: peer.diagnostic_value('refused malformed_message') == '1'
                     and peer.diagnostic_value('refused too_many_invalid_gauges') == '1')

    # 3. calibration swap at run time: the new model is used from the next frame on
    good_file = tmp_path / 'linear.yaml'
    save_calibration(LINEAR, good_file)
    assert peer.set_calibration_file(str(good_file)).successful
    linear_frame = strain_frame(1_765_000_000_000_000_003, LINEAR)
    np.testing.assert_allclose(tip_of(peer.shape_for(linear_frame)),
                               expected_tip(linear_frame, LINEAR), atol=1e-12)

    # 4. a bad file is rejected with the reason; the last good calibration keeps working
    bad_file = tmp_path / 'bad.yaml'
    bad_file.write_text(good_file.read_text().replace('core_offset_m: 0.0002',
                                                      'core_offset_m: -0.0002'))
    result = peer.set_calibration_file(str(bad_file))
    assert not result.successful
    assert 'core_offset_m' in result.reason and 'flips' in result.reason
    again = strain_frame(1_765_000_000_000_000_004, LINEAR)
    np.testing.assert_allclose(tip_of(peer.shape_for(again)), expected_tip(again, LINEAR),
                               atol=1e-12)
    assert shape_process.poll() is None, 'shape_node exited'
    peer.node.destroy_node()


def test_truncated_serialized_sample_is_counted_and_the_node_goes_on(shape_process,
                                                                      rclpy_context) -> None:
    """Any participant can publish bytes that do not deserialize: count them, never exit."""
    from rclpy.serialization import serialize_message

    peer = Peer(rclpy_context)
    assert peer.wait(lambda: peer.node.count_subscribers('/strain') > 0
                     and peer.node.count_publishers('/shape') > 0, timeout_s=30.0), \
        'shape_node did not come up'
    peer.first_shape_for(strain_frame(1_765_000_000_000_000_008, paper_calibration()))
    whole = serialize_message(frame_to_msg(strain_frame(1_765_000_000_000_000_001,
                                                        paper_calibration())))
    for cut in (len(whole) // 2, 40, 7):
        peer.strain_pub.publish(whole[:cut])   # bytes: rclpy publishes them raw
    after = peer.shape_for(strain_frame(1_765_000_000_000_000_009, paper_calibration()))
    assert after.header.stamp.nanosec == 9
    assert peer.wait(lambda: peer.diagnostic_value('refused malformed_message') == '3')
    assert shape_process.poll() is None, 'shape_node exited'
    peer.node.destroy_node()


def test_diagnostics_say_error_when_every_frame_is_refused_and_warn_when_some_are(
        shape_process, rclpy_context) -> None:
    """A node that publishes nothing must not look healthy (issue 8, review finding 1)."""
    from ctsdr_shape.health import KEY_PATTERN

    peer = Peer(rclpy_context)
    assert peer.wait(lambda: peer.node.count_subscribers('/strain') > 0
                     and peer.set_params.service_is_ready(), timeout_s=30.0)
    assert peer.set_parameter('base_s_m', 5.0).successful      # off the 0.65 m fiber
    shapes_before = len(peer.shapes)

    def refused() -> int:
        return int(peer.diagnostic_value('refused too_few_gauges') or 0)
    # Frames right after discovery can be lost before both sides matched, so they are sent
    # until 10 were seen refused, and the counts are compared with what shape_node got.
    for i in range(100):
        if refused() >= 10:
            break
        peer.strain_pub.publish(frame_to_msg(strain_frame(1_765_000_000_000_000_000 + i,
                                                          paper_calibration())))
        peer.wait(lambda: refused() >= 10, timeout_s=0.05)
    assert peer.wait(lambda: refused() >= 10 and peer.level() == 2
                     and peer.diagnostic_value('frames in') == str(refused())), \
        'all refused did not become ERROR'
    status = peer.last_status()
    in_window = int(peer.diagnostic_value('refused in window'))
    assert in_window >= 10 and peer.diagnostic_value('accepted in window') == '0'
    assert f'all {in_window} strain frames' in status.message, status.message
    assert 'too_few_gauges' in status.message
    assert len(peer.shapes) == shapes_before
    assert all(KEY_PATTERN.match(kv.key) for kv in status.values), \
        [kv.key for kv in status.values]

    assert peer.set_parameter('base_s_m', 0.400).successful
    peer.shape_for(strain_frame(1_765_000_000_000_000_100, paper_calibration()))
    assert peer.wait(lambda: peer.level() == 1 and peer.diagnostic_value('shapes published')
                     == '1'), 'some refused did not become WARN'
    # the one good frame among the refused ones of the window (some may have aged out)
    in_window = int(peer.diagnostic_value('refused in window'))
    assert in_window >= 1 and peer.diagnostic_value('accepted in window') == '1'
    assert f'{in_window} of {in_window + 1} strain frames' in peer.last_status().message
    # its data is a year old at publish (a 2025 stamp): the age is shown and flagged
    assert peer.diagnostic_value('age clock') == 'disagrees'
    assert float(peer.diagnostic_value('age p95 [ms]')) > 1e9
    peer.node.destroy_node()
