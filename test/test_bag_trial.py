"""The research loop on the simulated rig: record a live run, replay it, reprocess it.

The rig of `ctsdr demo` (sim_stage on a pty, drive_node, mock_odisi on loopback TCP,
odisi_node, shape_node) runs with bag_recorder over real DDS while the stage inserts
the R39 tube. Then (1) `ctsdr reprocess` on the bag and (2) a fresh shape_node fed by
`ctsdr play` (strain and joint_states) must both give back what the live node published:
bit-identical bytes, frame by frame, on shape_fiber, shape, tip, tip_error, shape_error.

The fiber view depends on the strain alone: every frame must match. The deployed shape
depends on which joint state was the latest when the frame arrived; the recorder and the
live node are two DDS readers, so while the stage moves (a joint state every 20 ms) a
joint state and a strain frame that arrive within a fraction of a millisecond can be seen
in either order. So: every frame at rest must match; while moving, nearly all must.
"""
from __future__ import annotations

import difflib
import struct
import sys
import tempfile
import time
from pathlib import Path

import pytest
from bag_helpers import header_stamp_ns, only_bag, read_topic, wait_for

from ctsdr_bag.info import bag_info
from ctsdr_bag.reprocess import reprocess
from ctsdr_tools.bringup import ProcessGroup

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]

SHAPE_PARAMS = {'planned_enabled': True, 'planned_radius_m': 0.039,
                'planned_straight_m': 0.015, 'length_m': 0.045}


PER_FRAME = ('/shape_fiber', '/shape', '/tip')
SCALARS = ('/tip_error', '/shape_error')


def same_bytes(received: bytes, ours: bytes) -> bool:
    """Equal, allowing the zero padding DDS may append to reach a multiple of 4 bytes."""
    return (received[:len(ours)] == ours and len(received) - len(ours) < 4
            and not received[len(ours):].strip(b'\x00'))


def by_stamp(messages: list[tuple[int, bytes]]) -> dict[int, bytes]:
    return {header_stamp_ns(raw): raw for _, raw in messages}


#: Recorded topics the test reads, i.e. the recorder must be subscribed to them all before
#: the stage moves (the recorder's names, as its `topics` parameter spells them).
NEEDED = {'strain', 'joint_states', 'shape', 'shape_fiber', 'tip', 'tip_error', 'shape_error',
          'planned_shape', '/diagnostics', 'odisi_node/state'}


def rest_stamps(bag: Path, window_ns: int = 500_000_000) -> set[int]:
    """Strain stamps whose frame arrived while the stage stood still (every joint state
    logged within +-window of the frame reads the same insertion). Wide: shape_node
    pairs a frame with the joint state it has when it gets to the frame, which on a loaded
    box can be some 100 ms after the recorder logged it."""
    from ctsdr_bag.reading import deserialize
    joints = [(t, float(deserialize(raw, 'sensor_msgs/msg/JointState').position[0]))
              for t, raw in read_topic(bag, '/joint_states')]
    rest = set()
    for log_ns, raw in read_topic(bag, '/strain'):
        near = {q for t, q in joints if abs(t - log_ns) <= window_ns}
        if len(near) == 1:
            rest.add(header_stamp_ns(raw))
    return rest


def after_first_joint_state(bag: Path) -> set[int]:
    """Strain stamps logged after the bag's first joint state. The recorder subscribes topic
    by topic as it discovers them; frames before its first joint state had an insertion
    live but have none in the bag (offline they are refused as insertion_unknown)."""
    first = min(t for t, _ in read_topic(bag, '/joint_states'))
    return {header_stamp_ns(raw) for t, raw in read_topic(bag, '/strain') if t >= first}


def recorded_strain(bag: Path) -> set[int]:
    """Stamps of the strain frames in the bag. The recorder subscribes topic by topic as it
    discovers them, so on a loaded machine shape_fiber may be recorded from frames whose
    strain came before the strain subscription: those cannot be reprocessed."""
    return {header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')}


def compare_per_frame(live: dict[int, bytes], other: dict[int, bytes], rest: set[int],
                      topic: str, *, all_frames: bool,
                      reproducible: set[int] | None = None) -> tuple[int, int]:
    """(frames compared, mismatches); asserts the rule in the module docstring."""
    if reproducible is not None:
        live = {s: raw for s, raw in live.items() if s in reproducible}
    common = set(live) & set(other)
    assert len(common) >= len(live) - 2, (topic, len(common), len(live))
    wrong = {s for s in common if not same_bytes(live[s], other[s])}
    assert not (wrong & rest), (topic, 'at rest', sorted(wrong & rest)[:5])
    if all_frames:
        assert not wrong, (topic, len(wrong))
    assert len(wrong) <= 0.1 * len(common), (topic, len(wrong), len(common))
    return len(common), len(wrong)


def compare_sequence(live: list[bytes], other: list[bytes], topic: str) -> None:
    """Scalars carry no stamp: the live sequence must be found in ours, in order."""
    live = [raw[:12] for raw in live]          # Float64: 4 + 8 bytes
    matcher = difflib.SequenceMatcher(None, live, other, autojunk=False)
    matched = sum(block.size for block in matcher.get_matching_blocks())
    assert matched >= 0.9 * len(live) - 2, (topic, matched, len(live))


def wait_for_recorder(rig, needed: set[str], check) -> None:
    """Until bag_recorder's /diagnostics say it records and subscribes to all of `needed`
    (it subscribes topic by topic as it discovers publishers)."""
    from diagnostic_msgs.msg import DiagnosticArray
    waiting: list[set[str] | None] = [None]

    def on_diag(msg) -> None:
        for status in msg.status:
            if status.name.startswith('bag_recorder'):
                values = {kv.key: kv.value for kv in status.values}
                if values.get('state') == 'recording':
                    waiting[0] = set(values['topics waiting for a publisher'].split())
    sub = rig.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    try:
        rig.spin_until(lambda: waiting[0] is not None and not waiting[0] & needed, 30.0,
                       'bag_recorder subscribed to the rig\'s topics', check)
    finally:
        rig.node.destroy_subscription(sub)


def _record_trial(tmp_path: Path, env: dict[str, str], context) -> Path:
    from ctsdr_tools.rig_client import RigClient
    with tempfile.TemporaryDirectory(prefix='ctsdr-bag-') as tmp, \
            ProcessGroup(tmp_path / 'logs', env=env) as group:
        link = Path(tmp) / 'ttyCTSDR'
        group.start('sim_stage', [sys.executable, '-m', 'ctsdr_drive.sim_stage',
                                  '--link', str(link)])
        assert wait_for(link.exists, 15.0)
        group.start_node('drive_node', 'ctsdr_drive.drive_node',
                         {'port': str(link), 'insertion_speed_mps': 0.005, 'watchdog_ms': 1000})
        rig = RigClient(context)
        try:
            rig.wait_for_drive(group.check_alive, booting=True)
            rig.home(group.check_alive)
            # as `ctsdr demo`: the mock binds port 0 and reports the port it got
            started_ns = time.time_ns()
            group.start_node('mock_odisi', 'ctsdr_interrogator.mock_odisi_node',
                             {'port': 0, 'tube_radius_m': 0.039})
            port = rig.wait_for_mock_port(started_ns, group.check_alive)
            group.start_node('odisi_node', 'ctsdr_interrogator.odisi_node',
                             {'host': '127.0.0.1', 'port': port})
            group.start_node('shape_node', 'ctsdr_shape.shape_node', SHAPE_PARAMS)
            rig.wait_for_shapes(group.check_alive)
            recorder = group.start_node('bag_recorder', 'ctsdr_bag.recorder_node', {
                'output_folder': str(tmp_path / 'bags'), 'trial_id': 'R39-1', 'tube': 'R39',
                'protocol': 'free bending', 'discovery_period_s': 0.2,
                'parameter_nodes': ['shape_node']})
            wait_for_recorder(rig, NEEDED, group.check_alive)
            rig.spin_for(1.5)                   # frames at rest at 0 mm (rest_stamps)
            rig.move_to(0.02, 0.005, group.check_alive)
            rig.spin_for(1.5)                   # and at 20 mm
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
    live = {topic: by_stamp(read_topic(bag, topic)) for topic in PER_FRAME}
    assert len(live['/shape']) > 50 and len(live['/shape_fiber']) > 50
    rest = rest_stamps(bag)
    assert len(rest & set(live['/shape'])) > 20   # frames at rest at 0 mm and at 20 mm
    lengths = {struct.unpack_from('<I', raw, 4 + 12 + len('ctsdr_base') + 1 + 1)[0]
               for raw in live['/shape'].values()}
    assert len(lengths) > 5                       # the deployed shape grew with insertion

    # (1) offline: the parameters recorded from shape_node, the same (shipped) calibration
    out = tmp_path / 'reprocessed'
    report = reprocess(bag, out, only_new=True, namespace='/')
    assert report.frames == counts['/strain'] and report.joint_states == counts['/joint_states']
    assert report.fiber_shapes == report.frames and report.shapes > 50
    figures = []
    for topic in PER_FRAME:
        compared, wrong = compare_per_frame(
            live[topic], by_stamp(read_topic(out, topic)), rest, topic,
            all_frames=topic == '/shape_fiber',
            reproducible=recorded_strain(bag) if topic == '/shape_fiber'
            else after_first_joint_state(bag))
        figures.append(f'{topic} {compared - wrong}/{compared}')
    for topic in SCALARS:
        compare_sequence([raw for _, raw in read_topic(bag, topic)],
                         [raw for _, raw in read_topic(out, topic)], topic)
    print(f'\nreprocess: {len(rest & set(live["/shape"]))} shapes at rest; '
          f'{report.frames} frames in {report.seconds:.2f} s '
          f'({report.frames_per_s:.0f} frames/s); identical: {", ".join(figures)}')

    # (2) replay strain and joint_states into a fresh shape_node
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    import rclpy
    node = rclpy.create_node('replay_listener', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    replayed: dict[str, list[bytes]] = {'/shape': [], '/shape_fiber': []}
    for topic, got in replayed.items():
        node.create_subscription(PathMsg, topic, got.append,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
                                 raw=True)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    with ProcessGroup(tmp_path / 'logs_replay', env=ros_env) as group:
        group.start_node('shape_node', 'ctsdr_shape.shape_node', SHAPE_PARAMS)
        assert wait_for(lambda: node.count_publishers('/shape') > 0, 30.0, spin)
        player = group.start('player', [sys.executable, '-m', 'ctsdr_tools.cli', 'play',
                                        str(bag), '--topics', '/strain', '/joint_states',
                                        '--wait-for-subscribers', '20', '--rate', '2'])
        assert wait_for(lambda: player.popen.poll() is not None, 120.0, spin), \
            player.log_tail()
        wait_for(lambda: len(replayed['/shape_fiber']) >= counts['/strain'], 10.0, spin)
        assert player.popen.returncode == 0, player.log_tail()
    node.destroy_node()
    assert len(replayed['/shape_fiber']) == counts['/strain']
    for topic, got in replayed.items():
        compared, wrong = compare_per_frame(
            live[topic], {header_stamp_ns(r): r for r in got}, rest, topic,
            all_frames=topic == '/shape_fiber',
            reproducible=recorded_strain(bag) if topic == '/shape_fiber'
            else after_first_joint_state(bag))
        print(f'replay: {topic} identical {compared - wrong}/{compared}')
