"""Live shape_node (real DDS) and offline `ctsdr evaluate` give the same per-step errors.

The test peer plays a stage (joint_states) and an interrogator (strain) into a running
shape_node, collects the tip_error / shape_error it publishes, and keeps every message it
sent, with its send time, in a bag in the layout `ros2 bag record` writes. Evaluating that
bag offline must reproduce the live errors of every step.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.serialization import serialize_message
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.interfaces import QosReliability
from rosbags.rosbag2 import StoragePlugin, Writer
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64

from ctsdr_bag.evaluate import EvaluationOptions, evaluate_trial
from ctsdr_bag.trial_data import JOINT_STATE, POINTCLOUD2, TYPESTORE, load_trial
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg
from evaluation_helpers import model, qos
from ros_helpers import spin_until

pytestmark = pytest.mark.ros


@pytest.fixture
def shape_process(ros_env: dict[str, str]):
    proc = subprocess.Popen(
        [sys.executable, '-m', 'ctsdr_shape.shape_node', '--ros-args',
         '-p', 'planned_enabled:=true', '-p', 'planned_radius_m:=0.039'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    print('shape_node output:\n' + proc.stdout.read())


def test_live_and_offline_per_step_errors_agree(shape_process, rclpy_context,
                                                tmp_path: Path) -> None:
    node = rclpy.create_node('live_offline_peer', context=rclpy_context)
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    strain_pub = node.create_publisher(PointCloud2, 'strain', reliable)
    joint_pub = node.create_publisher(JointState, 'joint_states', reliable)
    live: dict[str, list[float]] = {'tip_error': [], 'shape_error': []}
    for topic, values in live.items():
        node.create_subscription(Float64, topic, lambda m, v=values: v.append(m.data), reliable)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    assert spin_until(executor, lambda: node.count_subscribers('/joint_states') > 0
                      and node.count_subscribers('/strain') > 0
                      and node.count_publishers('/tip_error') > 0, 30.0)

    sensing = model(0.039, sensitivity=0.9)
    sent: list[tuple[int, str, bytes]] = []     # (send time ns, type, CDR bytes)
    live_by_step: list[tuple[float, list[float], list[float]]] = []

    def send_joint(q: float) -> None:
        msg = JointState(name=['ctsdr_insertion'], position=[q], velocity=[0.0])
        msg.header.stamp = node.get_clock().now().to_msg()
        sent.append((time.time_ns(), JOINT_STATE, bytes(serialize_message(msg))))
        joint_pub.publish(msg)

    def send_strain(q: float) -> None:
        strain, _ = sensing.measure(q)
        frame = StrainFrame.create(stamp_ns=time.time_ns(), frame_id='ctsdr_fiber_ch1',
                                   s_m=sensing.positions_m, strain_ue=strain)
        msg = frame_to_msg(frame)
        sent.append((time.time_ns(), POINTCLOUD2, bytes(serialize_message(msg))))
        strain_pub.publish(msg)

    for q in (0.005, 0.020, 0.040):
        settled = time.monotonic() + 0.4            # the stage settles: 0.4 s of rest
        while time.monotonic() < settled:
            send_joint(q)
            time.sleep(0.02)
            executor.spin_once(timeout_sec=0.0)
        before = (len(live['tip_error']), len(live['shape_error']))
        for _ in range(10):                        # record at rest
            send_joint(q)
            send_strain(q)
            time.sleep(0.03)
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda before=before: len(live['tip_error']) >= before[0] + 10
                          and len(live['shape_error']) >= before[1] + 10, 20.0)
        live_by_step.append((q, live['tip_error'][before[0]:], live['shape_error'][before[1]:]))
        send_joint(q + 0.001)                      # moving on
        executor.spin_once(timeout_sec=0.02)
    node.destroy_node()

    bag = tmp_path / 'live'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        writer.set_custom_data('ctsdr.tube', 'R39')
        conns = {kind: writer.add_connection(topic, kind, typestore=TYPESTORE,
                                             offered_qos_profiles=[qos(QosReliability.RELIABLE)])
                 for topic, kind in (('/joint_states', JOINT_STATE), ('/strain', POINTCLOUD2))}
        for t, kind, data in sorted(sent, key=lambda e: e[0]):
            writer.write(conns[kind], t, data)

    offline = evaluate_trial(load_trial(bag), EvaluationOptions(settle_s=0.0))
    assert [round(s.step.insertion_m, 4) for s in offline.steps] == [0.005, 0.020, 0.040]
    for step, (_, tips, shapes) in zip(offline.steps, live_by_step):
        assert step.frames == 10
        assert step.tip_error_m == pytest.approx(float(np.mean(tips)), abs=1e-12)
        assert step.shape_error_m == pytest.approx(float(np.mean(shapes)), abs=1e-12)
        assert step.tip_error_m > 1e-5             # a real error (sensitivity 0.9), not zero
