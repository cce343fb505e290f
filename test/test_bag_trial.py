"""The research loop on the simulated rig: record a live run, replay it, reprocess it.

The rig of `ctsdr demo` (sim_stage on a pty, drive_node, mock_odisi on loopback TCP,
odisi_node, shape_node) runs with bag_recorder over real DDS while the stage inserts
the R39 tube. Then (1) `ctsdr reprocess` on the bag and (2) a fresh shape_node fed by
`ctsdr play` must both give back the recorded shapes: bit-identical bytes, frame by frame.
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import pytest
from bag_helpers import header_stamp_ns, only_bag, read_topic, wait_for

from ctsdr_bag.info import bag_info
from ctsdr_bag.reprocess import reprocess
from ctsdr_tools.bringup import ProcessGroup, start_mock_odisi

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SHAPE_PARAMS = {'planned_enabled': True, 'planned_radius_m': 0.039,
                'planned_straight_m': 0.015, 'length_m': 0.045}


def unpadded(raw: bytes) -> bytes:
    """DDS pads payloads to 4 bytes; compare messages without that padding."""
    return raw.rstrip(b'\x00') if raw else raw


def by_stamp(messages: list[tuple[int, bytes]]) -> dict[int, bytes]:
    return {header_stamp_ns(raw): raw for _, raw in messages}


def _home(rig, check) -> None:
    # The drive boots in ALARM (NOT_HOMED) as GRBL does; RigClient.spin_until aborts on any
    # ALARM it saw, so a /diagnostics report from before the homing command can fail the
    # first attempt on a slow machine (a race in demo_rig, reported). One retry.
    from ctsdr_tools.demo_rig import RigError
    try:
        rig.home(check)
    except RigError as exc:
        if 'NOT_HOMED' not in str(exc):
            raise
        rig._device = (float('-inf'), {})
        rig.home(check)


def _record_trial(tmp_path: Path, env: dict[str, str], context) -> Path:
    from ctsdr_tools.demo_rig import RigClient
    with tempfile.TemporaryDirectory(prefix='ctsdr-bag-') as tmp, \
            ProcessGroup(tmp_path / 'logs', env=env) as group:
        link = Path(tmp) / 'ttyCTSDR'
        group.start('sim_stage', [sys.executable, '-m', 'ctsdr_drive.sim_stage',
                                  '--link', str(link)])
        assert wait_for(link.exists, 15.0)
        group.start_node('drive_node', 'ctsdr_drive.drive_node',
                         {'port': str(link), 'insertion_speed_mps': 0.005, 'watchdog_ms': 1000})
        _, port = start_mock_odisi(group, {'tube_radius_m': 0.039})
        group.start_node('odisi_node', 'ctsdr_interrogator.odisi_node',
                         {'host': '127.0.0.1', 'port': port})
        group.start_node('shape_node', 'ctsdr_shape.shape_node', SHAPE_PARAMS)
        rig = RigClient(context)
        try:
            rig.wait_for_drive(group.check_alive)
            _home(rig, group.check_alive)
            rig.wait_for_shapes(group.check_alive)
            recorder = group.start_node('bag_recorder', 'ctsdr_bag.recorder_node', {
                'output_folder': str(tmp_path / 'bags'), 'trial_id': 'R39-1', 'tube': 'R39',
                'protocol': 'free bending', 'discovery_period_s': 0.2,
                'parameter_nodes': ['shape_node']})
            rig.spin_for(3.0)                   # recorder discovers and subscribes
            rig.move_to(0.02, 0.005, group.check_alive)
            rig.spin_for(1.0)
            assert group.stop(recorder) == 0    # SIGINT: closes the bag cleanly
            rig.stop()
        finally:
            rig.destroy()
    return only_bag(tmp_path / 'bags')


def test_record_replay_and_reprocess_reproduce_the_live_shapes(tmp_path: Path, ros_env,
                                                              rclpy_context) -> None:
    bag = _record_trial(tmp_path, ros_env, rclpy_context)
    info = bag_info(bag)
    counts = {t.name: t.count for t in info.topics}
    for topic in ('/strain', '/joint_states', '/shape', '/tip', '/tip_error', '/diagnostics',
                  '/odisi_node/state', '/planned_shape'):
        assert counts.get(topic, 0) > 0, (topic, counts)
    assert info.custom_data['ctsdr.tube'] == 'R39'
    assert 'planned_radius_m: 0.039' in info.custom_data['ctsdr.parameters.shape_node']
    live = {topic: by_stamp(read_topic(bag, topic)) for topic in ('/shape', '/tip')}
    assert len(live['/shape']) > 50

    # (1) offline: the parameters recorded from shape_node, the same (shipped) calibration
    out = tmp_path / 'reprocessed'
    report = reprocess(bag, out, only_new=True, namespace='/')
    assert report.frames == counts['/strain'] and not report.refused
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message
    for topic in ('/shape', '/tip'):
        offline = by_stamp(read_topic(out, topic))
        common = set(offline) & set(live[topic])
        assert len(common) >= len(live[topic]) - 2, (topic, len(common), len(live[topic]))
        if topic == '/shape':     # serialize_planar_path: every byte defined, padding zero
            assert all(unpadded(offline[s]) == unpadded(live[topic][s]) for s in common)
        else:                     # rclpy leaves CDR padding bytes undefined: compare fields
            assert all(deserialize_message(offline[s], PoseStamped)
                       == deserialize_message(live[topic][s], PoseStamped)
                       for s in common), topic
    live_errors = [unpadded(raw) for _, raw in read_topic(bag, '/tip_error')]
    offline_errors = [raw for _, raw in read_topic(out, '/tip_error')]
    assert set(live_errors) <= set(offline_errors) | {live_errors[0], live_errors[-1]}
    print(f'\nreprocess: {report.frames} frames in {report.seconds:.2f} s '
          f'({report.frames_per_s:.0f} frames/s)')

    # (2) replay into a fresh shape_node
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    import rclpy
    node = rclpy.create_node('replay_listener', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    replayed: list[bytes] = []
    node.create_subscription(PathMsg, '/shape', replayed.append,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
                             raw=True)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    with ProcessGroup(tmp_path / 'logs_replay', env=ros_env) as group:
        group.start_node('shape_node', 'ctsdr_shape.shape_node', SHAPE_PARAMS)
        assert wait_for(lambda: node.count_publishers('/shape') > 0, 30.0, spin)
        player = group.start('player', [sys.executable, '-m', 'ctsdr_tools.cli', 'play',
                                        str(bag), '--topics', '/strain',
                                        '--wait-for-subscribers', '20', '--rate', '2'])
        assert wait_for(lambda: player.popen.poll() is not None, 120.0, spin), \
            player.log_tail()
        wait_for(lambda: len(replayed) >= counts['/strain'], 10.0, spin)
        assert player.popen.returncode == 0, player.log_tail()
    node.destroy_node()
    again = {header_stamp_ns(raw): unpadded(raw) for raw in replayed}
    assert len(again) == counts['/strain']
    common = set(again) & set(live['/shape'])
    assert len(common) >= len(live['/shape']) - 2
    assert all(again[s] == unpadded(live['/shape'][s]) for s in common)
