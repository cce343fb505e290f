"""The skeletons of `ctsdr bench --rig` (ctsdr_tools.bench_skeleton): one per ROS node of
the sim profile, with the nodes' entities, rates from config/*.yaml and messages of the
nodes' sizes. ROS-free but for serializing the payloads (no context, no node)."""
from __future__ import annotations

import pytest

from ctsdr_tools.bench_skeleton import (PHASES, RigParameters, SkeletonError, from_json,
                                        payload_bytes, rig_parameters, rig_skeletons,
                                        runner_skeleton, to_json, trial_duty)
from ctsdr_tools.bringup import profile_nodes


def _by_name(nodes):
    return {node.name: node for node in nodes}


def _rates(node):
    return {pub.topic: pub.rate_hz for pub in node.publishers}


@pytest.fixture(scope='module')
def shipped() -> RigParameters:
    return rig_parameters()


def test_every_ros_node_of_the_sim_profile_has_one_skeleton(shipped):
    names = [spec.name for spec in profile_nodes('sim') if spec.ros]
    for phase in PHASES:
        assert [node.name for node in rig_skeletons(shipped, phase)] == names


def test_at_rest_shape_node_publishes_only_its_fiber_view(shipped):
    """Unhomed stage: no deployed shape, so no shape, tip, errors, nor shape_world's."""
    rest = _by_name(rig_skeletons(shipped, 'rest'))
    moving = {topic for topic, rate in _rates(rest['shape_node']).items() if rate > 0}
    assert moving == {'/shape_fiber', '/diagnostics'}
    assert {t for t, r in _rates(rest['shape_world']).items() if r > 0} == {'/diagnostics'}
    trial = _by_name(rig_skeletons(shipped, 'trial', trial_duty(_sim_short(), 5.0)))
    rates = _rates(trial['shape_node'])
    strain_hz = shipped.get('mock_odisi', 'rate_hz', None)
    assert rates['/shape'] == rates['/tip'] == rates['/shape_fiber'] == strain_hz
    assert 0 < rates['/tip_error'] < strain_hz        # only while the tube is out
    assert _rates(trial['shape_world'])['/shape_world'] == strain_hz


def test_rates_follow_the_parameter_files():
    """Changed config values change the skeletons: rates are read, not written in."""
    rig = RigParameters({
        'mock_odisi': {'rate_hz': 100.0, 'gauge_count': 460, 'gauge_pitch_m': 0.001},
        'shape_node': {'length_m': 0.02, 'diagnostics_period_s': 0.5},
        'drive_node': {'status_rate_hz': 40.0, 'idle_status_rate_hz': 80.0,
                       'heartbeat_period_s': 0.25},
        'sim_arm': {'rate_hz': 30.0, 'idle_rate_hz': 5.0},
        'supervisor': {'check_period_s': 0.01},
        'bag_recorder': {'topics': ['strain', 'joint_states'], 'discovery_period_s': 2.0}})
    rest = _by_name(rig_skeletons(rig, 'rest'))
    assert _rates(rest['odisi_node'])['/strain'] == 100.0
    assert _rates(rest['shape_node'])['/shape_fiber'] == 100.0
    assert _rates(rest['shape_node'])['/diagnostics'] == 2.0
    # the idle rate never above the full rate (drive_node's rule)
    assert _rates(rest['drive_node'])['/joint_states'] == 40.0
    assert _rates(rest['drive_node'])['/drive_node/raw_rx'] == 40.0 + 4.0
    assert _rates(rest['sim_arm'])['/arm_pose'] == 5.0
    assert [job.period_s for job in rest['supervisor'].jobs] == [0.1]
    assert [job.period_s for job in rest['bag_recorder'].jobs] == [2.0]
    trial = _by_name(rig_skeletons(rig, 'trial'))
    assert _rates(trial['drive_node'])['/joint_states'] == 40.0
    assert [job.period_s for job in trial['supervisor'].jobs] == [0.01]
    strain = next(p for p in rest['odisi_node'].publishers if p.topic == '/strain')
    fiber = next(p for p in rest['shape_node'].publishers if p.topic == '/shape_fiber')
    assert strain.payload.size == 460 and fiber.payload.size == 21
    with pytest.raises(SkeletonError, match='phase'):
        rig_skeletons(rig, 'soak')


def test_the_recorder_subscribes_like_the_recorder(shipped):
    """Every listed topic someone publishes (messages or not), with the publishers'
    reliability and durability at `subscription_depth`; none for a topic nobody offers."""
    trial = _by_name(rig_skeletons(shipped, 'trial'))
    subs = {sub.topic: sub.qos for sub in trial['bag_recorder'].subscriptions}
    assert '/shape' in subs and '/tip_error' in subs
    assert '/odisi_node/raw' not in subs                        # publish_raw: false
    assert subs['/odisi_node/state'].latched and subs['/odisi_node/state'].reliable
    assert not subs['/drive_node/raw_rx'].reliable             # sensor-data publisher
    depth = shipped.get('bag_recorder', 'subscription_depth', None)
    assert {q.depth for q in subs.values()} == {depth}
    # idle: the transient-local topics only, no parameter clients
    rest = _by_name(rig_skeletons(shipped, 'rest'))
    idle = {sub.topic: sub.qos for sub in rest['bag_recorder'].subscriptions}
    assert idle and all(q.latched for q in idle.values()) and '/odisi_node/state' in idle
    assert '/shape' not in idle and '/strain' not in idle
    assert not rest['bag_recorder'].clients
    from ctsdr_tools.bringup import profile_nodes
    asked = shipped.get('bag_recorder', 'parameter_nodes', [])
    if '*' in asked:
        asked = [spec.name for spec in profile_nodes('sim') if spec.ros]
    assert len(trial['bag_recorder'].clients) == 6 * len(asked)


def _sim_short():
    from ctsdr_tools.bringup import config_dir
    from ctsdr_tools.trial import load_protocol
    return load_protocol(config_dir() / 'protocols' / 'sim_short.yaml')


def test_trial_duty_of_sim_short_from_its_step_plan():
    """At time scale 5 (7.5 mm/s, 0.5 s records): 9.33 s of moves and 4 s of records;
    the arm moves 4 s of them, the tube is out 6.83 s, 5.5 mm on average."""
    duty = trial_duty(_sim_short(), 5.0)
    assert duty.arm_moving == pytest.approx(4.0 / 13.333, rel=1e-3)
    assert duty.deployed == pytest.approx(6.8333 / 13.333, rel=1e-3)
    assert duty.mean_deployed_m == pytest.approx(0.0055, rel=1e-3)


@pytest.mark.parametrize('phase', PHASES)
def test_specs_survive_the_trip_to_their_process(shipped, phase):
    for node in [*rig_skeletons(shipped, phase), runner_skeleton(phase)]:
        assert from_json(to_json(node)) == node
    with pytest.raises(SkeletonError, match='not a skeleton spec'):
        from_json('{"name": 1}')


def test_skeleton_messages_have_the_size_of_the_nodes_messages(shipped):
    """The strain and path payloads are as long as what odisi_node and shape_node send
    (their own serializers), frame ids included."""
    import numpy as np

    from ctsdr_shape.path_cdr import serialize_planar_path
    from ctsdr_shape.strain import StrainFrame
    from ctsdr_shape.strain_msg import serialize_frame
    rest = _by_name(rig_skeletons(shipped, 'rest'))
    strain = next(p for p in rest['odisi_node'].publishers if p.topic == '/strain')
    gauges = strain.payload.size
    real = serialize_frame(StrainFrame.create(stamp_ns=1, frame_id=strain.payload.frame_id,
                                              s_m=np.arange(gauges) * 0.00065,
                                              strain_ue=np.zeros(gauges)))
    assert abs(len(payload_bytes(strain.payload, strain.msg_type)) - len(real)) <= 8
    fiber = next(p for p in rest['shape_node'].publishers if p.topic == '/shape_fiber')
    n = fiber.payload.size
    real = serialize_planar_path(stamp_ns=1, frame_id=fiber.payload.frame_id, x_m=np.zeros(n),
                                 y_m=np.zeros(n), heading_rad=np.zeros(n))
    assert abs(len(payload_bytes(fiber.payload, fiber.msg_type)) - len(real)) <= 8
