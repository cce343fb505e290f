"""`ctsdr reprocess` against a real ShapeNode, without DDS races: bit-identical, every frame.

The node runs in this process and its callbacks are called in a known order with a known
clock; what it publishes is captured at its publishers. A bag holds what it was fed (the
same strain and joint_states bytes, logged at the times the node's clock read when they
arrived). Reprocessing that bag must write exactly the bytes the node published on
shape_fiber, shape, tip, tip_error and shape_error, frame for frame: through moves,
rests, a tie between a joint state and a frame, a stale gap and a NaN insertion.
(test_bag_trial does the same on the live rig over DDS.)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bag_helpers import read_topic
from evaluation_helpers import model, stage_profile
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message

from ctsdr_bag.layout import make_qos
from ctsdr_bag.reprocess import reprocess
from ctsdr_bag.writer import BagWriter
from ctsdr_shape.frame_output import OUTPUT_TOPICS
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg

pytestmark = pytest.mark.ros

PARAMS = {'planned_enabled': True, 'planned_radius_m': 0.039, 'planned_straight_m': 0.015,
          'joint_states_timeout_s': 0.5}
T0_NS = 1_765_000_000_000_000_000
STRAIN_PERIOD_NS = 32_000_000


class Clock:
    """The node's clock, read by its callbacks; set by the test before each delivery."""

    def __init__(self) -> None:
        self.nanoseconds = 0

    def now(self) -> 'Clock':
        return self


class Captured:
    def __init__(self, topic: str, sink: dict[str, list[bytes]]) -> None:
        self.topic, self.sink = topic, sink

    def publish(self, data) -> None:
        assert isinstance(data, bytes), (self.topic, type(data))   # shape_frame's bytes
        self.sink[self.topic].append(data)


def _deliveries() -> list[tuple[int, str, bytes]]:
    """(arrival ns, topic, bytes), in arrival order: what the node is fed."""
    from sensor_msgs.msg import JointState
    sensing = model(0.039, sensitivity=0.9, noise_ue=3.0)
    joint_t, joint_q = stage_profile((0.01, 0.03), rest_s=0.6)
    events: list[tuple[int, int, str, bytes]] = []
    gap = (joint_t > 2.0e9) & (joint_t < 2.8e9)        # 0.8 s without joint states: stale
    for t, q in zip(joint_t[~gap], joint_q[~gap]):
        position = float('nan') if abs(t - 3.0e9) < 1e6 else float(q)   # one NaN insertion
        msg = JointState(name=['ctsdr_insertion', 'ctsdr_drill'], position=[position, 0.0],
                         velocity=[0.0, 0.0])
        events.append((T0_NS + int(t), 0, 'joint_states', bytes(serialize_message(msg))))
    for t in range(0, int(joint_t[-1]), STRAIN_PERIOD_NS):   # t = 0, 160 ms ... tie a joint
        q = float(joint_q[np.searchsorted(joint_t, t, side='right') - 1])
        strain, quality = sensing.measure(q)
        frame = StrainFrame.create(stamp_ns=T0_NS + t, frame_id='ctsdr_fiber_ch1',
                                   s_m=sensing.positions_m, strain_ue=strain, quality=quality)
        events.append((T0_NS + t, 1, 'strain', bytes(serialize_message(frame_to_msg(frame)))))
    # a joint state and a frame at the same time: the joint state first (the bag's rule)
    return [(t, topic, raw) for t, _, topic, raw in sorted(events, key=lambda e: e[:2])]


def test_reprocess_writes_exactly_what_shape_node_published(rclpy_context,
                                                            tmp_path: Path) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from ctsdr_shape.shape_node import ShapeNode
    node = ShapeNode(context=rclpy_context,
                     parameter_overrides=[Parameter(k, value=v) for k, v in PARAMS.items()])
    clock = Clock()
    node.get_clock = lambda: clock
    published: dict[str, list[bytes]] = {topic: [] for topic in OUTPUT_TOPICS}
    for topic in OUTPUT_TOPICS:
        node._publishers_by_topic[topic] = Captured(topic, published)
    deliveries = _deliveries()
    bag = tmp_path / 'fed'
    writer = BagWriter(bag)
    writer.add_topic('/strain', 'sensor_msgs/msg/PointCloud2', [make_qos(reliable=True)])
    writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState', [make_qos(reliable=True)])
    try:
        for t, topic, raw in deliveries:
            clock.nanoseconds = t
            if topic == 'strain':
                node._on_strain(raw)
            else:
                node._on_joint_states(deserialize_message(raw, JointState))
            writer.write('/' + topic, t, raw)
        writer.close()
        refused = dict(node.pipeline.counters.refused_deployed)
    finally:
        node.destroy_node()
    # the run went through every case the tracker knows
    assert {'insertion_stale', 'insertion_unknown'} <= set(refused), refused
    assert len(published['shape']) > 100 and len(published['tip_error']) > 50

    report = reprocess(bag, tmp_path / 'out', only_new=True, namespace='/', params=PARAMS)
    assert report.refused.get('insertion_stale') == refused['insertion_stale']
    for topic in OUTPUT_TOPICS:
        offline = [raw for _, raw in read_topic(tmp_path / 'out', '/' + topic)]
        assert offline == published[topic], (topic, len(offline), len(published[topic]))
