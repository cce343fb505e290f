"""shape_node in this process: counting on the internal-error path, parameter phases."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message

from ctsdr_shape.calibration import (Calibration, LinearBeamModel, Provenance, paper_calibration,
                                     save_calibration)
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg

pytestmark = pytest.mark.ros

S_M = np.arange(1000) * 0.00065


@pytest.fixture
def node(rclpy_context):
    from ctsdr_shape.shape_node import ShapeNode

    shape = ShapeNode(context=rclpy_context)
    yield shape
    shape.destroy_node()


def raw_frame() -> bytes:
    strain = paper_calibration().strain_ue(np.full(S_M.size, 1 / 0.05))
    return serialize_message(frame_to_msg(StrainFrame.create(
        stamp_ns=1, frame_id='f', s_m=S_M, strain_ue=strain)))


class Exploding:
    def curvature_per_m(self, strain):
        raise ArithmeticError('simulated bug')


def test_a_frame_that_fails_inside_the_pipeline_is_counted_in_once(node):
    node.pipeline.calibration = Exploding()
    node._on_strain(raw_frame())
    counters = node.pipeline.counters
    assert counters.frames_in == 1 and counters.refused == {'internal_error': 1}
    assert node.health.report().values['refused total'] == '1'


def test_a_rejected_atomic_set_changes_nothing(node, tmp_path):
    good = tmp_path / 'linear.yaml'
    save_calibration(Calibration(LinearBeamModel(2e-4), LinearBeamModel(2e-4),
                                 Provenance('2026', 'test')), good)
    before = node.pipeline.calibration
    result = node.set_parameters_atomically([Parameter('calibration_file', value=str(good)),
                                             Parameter('tip_direction', value='sideways')])
    assert not result.successful and 'tip_direction' in result.reason
    assert node.pipeline.calibration is before
    assert node.get_parameter('calibration_file').value == ''
    result = node.set_parameters_atomically([Parameter('calibration_file', value=str(good)),
                                             Parameter('stale_timeout_s', value=3.0)])
    assert result.successful
    assert isinstance(node.pipeline.calibration.positive, LinearBeamModel)
    assert node.health.stale_timeout_s == 3.0


def test_the_config_file_matches_the_declared_parameters(rclpy_context):
    import yaml

    from conftest import REPO_ROOT
    from ctsdr_shape.shape_node import ShapeNode

    doc = yaml.safe_load((REPO_ROOT / 'config' / 'shape_node.yaml').read_text())
    params = doc['shape_node']['ros__parameters']
    shape = ShapeNode(context=rclpy_context,
                      parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    try:
        declared = set(shape._parameters) - {'use_sim_time', 'start_type_description_service'}
        assert declared == set(params)
        for key, value in params.items():
            assert shape.get_parameter(key).value == value, key
    finally:
        shape.destroy_node()


def test_markers_are_built_only_while_someone_subscribes(rclpy_context):
    """Markers cost ~20 % of the callback (rclpy objects): skipped when nobody watches."""
    from rclpy.executors import SingleThreadedExecutor
    from visualization_msgs.msg import MarkerArray

    from ctsdr_shape.shape_node import ShapeNode

    shape = ShapeNode(context=rclpy_context, parameter_overrides=[
        Parameter('insertion_source', value='fixed'), Parameter('fixed_insertion_m', value=0.045)])
    built: list[int] = []
    markers = shape._markers
    shape._markers = lambda *a: built.append(1) or markers(*a)
    viewer = shape.create_subscription(MarkerArray, 'shape_markers', lambda m: None, 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(shape)
    try:
        shape._on_strain(raw_frame())
        assert built == [1]
        assert shape.pipeline.counters.frames_out == 1
        shape.destroy_subscription(viewer)
        shape._on_strain(raw_frame())
        assert built == [1] and shape.pipeline.counters.frames_out == 2
    finally:
        executor.shutdown()
        shape.destroy_node()


def test_the_strain_queue_is_deep_enough_for_measured_stalls(node):
    """ctsdr bench measured the chain 260 ms behind at 1000 Hz: 500 frames ride it out."""
    from ctsdr_shape.shape_node import STRAIN_QOS_DEPTH

    strain = [s for s in node.subscriptions if s.topic_name == '/strain']
    assert len(strain) == 1 and strain[0].qos_profile.depth == STRAIN_QOS_DEPTH == 500


def test_strain_is_served_by_its_own_thread_not_the_executor(rclpy_context, node):
    """Nobody spins shape_node here, yet every frame is reconstructed and published: its
    strain thread takes them (the executor's per-message cost is out of the frame path),
    while parameter changes from another thread are applied between frames."""
    import threading
    import time

    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from ctsdr_shape.strain_msg import serialize_frame
    peer = Node('strain_thread_test_peer', context=rclpy_context)
    pub = peer.create_publisher(
        PointCloud2, 'strain', QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    threads: set[str] = set()
    frame = node._on_strain_frame
    node._on_strain_frame = lambda raw: threads.add(threading.current_thread().name) or frame(raw)
    try:
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        strain = paper_calibration().strain_ue(np.full(S_M.size, 1 / 0.05))
        raw = serialize_frame(StrainFrame.create(stamp_ns=1, frame_id='f', s_m=S_M,
                                                 strain_ue=strain))
        count = 60
        for i in range(count):
            pub.publish(raw)
            if i == count // 2:
                assert node.set_parameters([Parameter('max_bridge_gauges', value=4)])[0] \
                    .successful
        deadline = time.monotonic() + 20.0
        # frames_in counts a frame as its reconstruction begins, frames_out as it ends:
        # the last one may be under way when the 60th is counted in
        while node.pipeline.counters.frames_out < count and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.pipeline.counters.frames_in == count
        assert node.pipeline.counters.frames_out == count
        assert threads == {'shape_node-strain'}
        assert node.pipeline.config.options.max_bridge_gauges == 4
        assert node._strain.failures == 0
    finally:
        peer.destroy_node()


def test_the_strain_thread_ends_with_the_node(rclpy_context):
    from ctsdr_shape.shape_node import ShapeNode

    shape = ShapeNode(context=rclpy_context)
    thread = shape._strain._thread
    assert thread.is_alive()
    shape.destroy_node()
    assert not thread.is_alive()


def test_a_huge_strain_message_is_refused_before_deserializing_and_counted(node):
    import time

    from ctsdr_shape.strain_msg import serialize_frame
    n = 8_800_000                           # 105.6 MB: 8.8 million gauges
    raw = serialize_frame(StrainFrame.create(stamp_ns=1, frame_id='f',
                                             s_m=np.arange(n) * 0.00065, strain_ue=np.zeros(n)))
    assert len(raw) > 100e6
    started = time.perf_counter()
    node._on_strain(raw)
    seconds = time.perf_counter() - started
    print(f'\n{len(raw) / 1e6:.1f} MB strain message refused in {seconds * 1e3:.3f} ms')
    assert node.pipeline.counters.refused == {'oversize_message': 1}
    report = node.health.report().values
    assert report['refused total'] == '1' and 'over the limit' in report['last refusal']
    assert seconds < 0.5        # deserializing it first took ~5 s (about 0.01 ms now)
    node._on_strain(raw_frame())           # and the next frame is processed as usual
    assert node.pipeline.counters.frames_in == 2


def test_stopping_the_strain_thread_twice_is_harmless(rclpy_context):
    from ctsdr_shape.shape_node import ShapeNode

    shape = ShapeNode(context=rclpy_context)
    shape._strain.stop()
    shape._strain.stop()
    shape.destroy_node()
    assert not shape._strain._thread.is_alive()
