"""bag_recorder over real DDS: crash loss bound, clean close, QoS and trial data, disk errors."""
from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import (header_stamp_ns, only_bag, read_topic, recorder_status,
                         start_recorder, stop, strain_frame, wait_for, wait_received)
from ros_helpers import ServiceClients

from ctsdr_bag.layout import read_metadata
from ctsdr_bag.recover import recover_bag

pytestmark = pytest.mark.slow


@pytest.fixture
def pub_node(rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node('bag_test_publisher', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()


def _strain_publisher(node, depth: int = 100):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    return node.create_publisher(PointCloud2, 'strain',
                                 QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE))


#: A recorder that records only what these tests publish: its /diagnostics `received`
#: then counts exactly their messages (with the default topics it also counts its own
#: /diagnostics), so a test can wait until all of them were taken before it stops it.
STRAIN_ONLY = {'topics': "['strain']"}


def _publish_strain(pub, gauges: int, rate_hz: float, duration_s: float) -> list[int]:
    """Publish at `rate_hz` for `duration_s`; stamps are wall-clock send times."""
    from rclpy.serialization import serialize_message
    from ctsdr_shape.strain_msg import frame_to_msg, set_stamp_ns
    msg = frame_to_msg(strain_frame(gauges, 0))
    stamps = []
    period = 1.0 / rate_hz
    start = time.monotonic()
    for i in range(int(duration_s * rate_hz)):
        delay = start + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        stamp = time.time_ns()
        set_stamp_ns(msg.header.stamp, stamp)
        pub.publish(serialize_message(msg))
        stamps.append(stamp)
    return stamps


def _wait_matched(pub, executor, timeout_s: float = 20.0) -> None:
    assert wait_for(lambda: pub.get_subscription_count() > 0, timeout_s,
                    spin=lambda t: executor.spin_once(timeout_sec=t)), 'recorder never subscribed'
    time.sleep(0.5)   # reliable matching completes on both sides


@pytest.mark.parametrize('gauges, rate_hz', [(460, 250.0), (25_800, 31.25)])
def test_kill9_loses_only_the_last_moments(tmp_path: Path, ros_env, pub_node, gauges, rate_hz):
    node, executor = pub_node
    # 4 s of history on both sides (at least the recorder's default 100): a recorder starved
    # for 0.4 s at 250 Hz must not make a hole in DDS, which is not what this test is about
    depth = max(100, int(4 * rate_hz))
    pub = _strain_publisher(node, depth)
    proc = start_recorder(ros_env, tmp_path / 'bags', log=tmp_path / 'recorder.log',
                          extra={'subscription_depth': str(depth)})
    try:
        _wait_matched(pub, executor)
        stamps = _publish_strain(pub, gauges, rate_hz, duration_s=6.0)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        stop(proc)
    bag = only_bag(tmp_path / 'bags')
    report = recover_bag(bag)
    assert any('damaged' in line for line in report.lines), report.lines
    recorded = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')]
    assert recorded, 'nothing survived'
    assert read_metadata(bag).topics['/strain'].message_count == len(recorded)
    # No hole: every message published between the first and the last surviving one is there.
    first, last = stamps.index(recorded[0]), stamps.index(recorded[-1])
    assert recorded == stamps[first:last + 1]
    loss_window_s = (killed_ns - recorded[-1]) / 1e9
    lost = len(stamps) - 1 - last
    print(f'\n{gauges} gauges at {rate_hz} Hz: kill -9 lost the last {lost} of {len(stamps)} '
          f'messages, loss window {loss_window_s:.3f} s\n' + '\n'.join(report.lines))
    # The product's bound is 1 s (docs/bags.md, measured 0.01-0.26 s); a pass/fail test on
    # a loaded 2-core box gets a generous one, and it must still fail on a recorder that
    # stops writing after its first chunks: most of the 6 s is on disk.
    assert loss_window_s <= 3.0
    assert len(recorded) >= len(stamps) / 2, (len(recorded), len(stamps))


def test_sigterm_closes_cleanly_with_qos_and_trial_data(tmp_path: Path, ros_env, pub_node):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    node, executor = pub_node
    latched = node.create_publisher(String, 'odisi_node/state', QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    latched.publish(String(data='measuring'))   # before the recorder exists: latched
    pub = _strain_publisher(node)
    calibration = tmp_path / 'cal.yaml'
    calibration.write_text('not read, only hashed\n')
    proc = start_recorder(ros_env, tmp_path / 'bags', log=tmp_path / 'recorder.log',
                          extra={'tube': 'R39', 'protocol': 'free-bending',
                                 'calibration_file': str(calibration),
                                 'topics': "['strain', 'odisi_node/state']"})
    try:
        _wait_matched(pub, executor)
        stamps = _publish_strain(pub, 460, 31.25, duration_s=2.0)
        # every strain message and the latched state taken before SIGTERM: what the bag
        # lacks then is the clean close's fault, not a lagging recorder's
        wait_received(node, executor, len(stamps) + 1)
    finally:
        assert stop(proc, signal.SIGTERM) == 0
    bag = only_bag(tmp_path / 'bags')
    # Closed cleanly: readable as it is, no recovery needed.
    assert [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')] == stamps
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        state = [c for c in reader.connections if c.topic == '/odisi_node/state'][0]
        assert state.msgcount == 1
        assert state.ext.offered_qos_profiles[0].durability == QosDurability.TRANSIENT_LOCAL
    report = recover_bag(bag, dry_run=True)
    assert all('intact' in line or 'agrees' in line for line in report.lines), report.lines
    custom = read_metadata(bag).custom_data
    import hashlib
    assert custom['ctsdr.tube'] == 'R39' and custom['ctsdr.trial_id'] == 'test'
    assert custom['ctsdr.calibration_sha256'] == hashlib.sha256(
        calibration.read_bytes()).hexdigest()
    assert custom['ctsdr.code_version'] != 'unknown'


def test_unwritable_folder_is_reported_and_node_keeps_running(tmp_path: Path, ros_env, pub_node):
    from diagnostic_msgs.msg import DiagnosticStatus
    node, executor = pub_node
    blocker = tmp_path / 'a_file'
    blocker.write_text('')
    proc = start_recorder(ros_env, blocker / 'bags', log=tmp_path / 'recorder.log')
    try:
        ok, seen = recorder_status(node, executor, lambda s: s.level == DiagnosticStatus.ERROR
                                    and 'cannot create' in s.message, 30.0)
        assert ok, [s.message for s in seen]
        assert proc.poll() is None
    finally:
        assert stop(proc) == 0
    assert 'cannot create' in (tmp_path / 'recorder.log').read_text()


def test_full_disk_keeps_what_was_written(tmp_path: Path, ros_env, pub_node):
    """A file-size limit makes writes fail like a full disk (EFBIG instead of ENOSPC)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    node, executor = pub_node
    pub = _strain_publisher(node)
    proc = start_recorder(ros_env, tmp_path / 'bags', log=tmp_path / 'recorder.log',
                          file_size_limit=2_000_000)
    try:
        _wait_matched(pub, executor)
        stamps = _publish_strain(pub, 460, 100.0, duration_s=6.0)   # ~3.3 MB > the limit
        ok, seen = recorder_status(node, executor, lambda s: s.level == DiagnosticStatus.ERROR
                                    and 'write failed' in s.message, 20.0)
        assert ok, [s.message for s in seen]
        values = {kv.key: kv.value for kv in seen[-1].values}
        assert int(values['dropped']) > 0
        assert int(values['dropped write_failed']) > 0      # one counter per reason
        from ctsdr_shape.health import KEY_PATTERN          # the key style of every node
        assert [k for k in values if not KEY_PATTERN.match(k)] == []
        assert {'write rate [msg/s]', 'queued [bytes]', 'queued max [bytes]'} <= set(values)
        assert proc.poll() is None
    finally:
        assert stop(proc) == 0
    bag = only_bag(tmp_path / 'bags')
    recover_bag(bag)
    recorded = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')]
    assert len(recorded) > 100
    first = stamps.index(recorded[0])
    assert recorded == stamps[first:first + len(recorded)]
    assert np.all(np.diff(recorded) > 0)


@pytest.mark.parametrize('scenario', ['suite_streams', 'fast_strain_streams'])
def test_keeps_up_at_the_lab_rates(tmp_path: Path, ros_env, scenario: str) -> None:
    """Nominal rates only; `python -m ctsdr_bag.bench recorder` measures the margin."""
    from ctsdr_bag import bench
    # deeper histories than the bench's (which measures the shipped 100): a starved second
    # on this box must not lose messages in DDS; the drain wait is the bench's own
    result = bench.run_recorder(tmp_path / 'bags', ros_env, getattr(bench, scenario)(1.0),
                                seconds=3.0, depth=1000 if scenario == 'fast_strain_streams'
                                else 200)
    print(f"\n{scenario}: {sum(result['sent'].values())} sent, recorder took them all "
          f"{result['drain_s']:.2f} s after the last")
    assert result['got'] == result['sent']
    assert result['diag']['dropped'] == '0'


def test_services_give_one_bag_per_trial_and_split_files(tmp_path: Path, ros_env, pub_node):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import Trigger
    node, executor = pub_node
    pub = _strain_publisher(node)
    services = ServiceClients(node, executor)

    def call(service: str, srv=Trigger, request=None):
        return services.call(srv, f'/bag_recorder/{service}', request)

    def set_trial(trial: str) -> None:
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=trial)
        result = call('set_parameters', SetParameters, SetParameters.Request(
            parameters=[Parameter(name='trial_id', value=value)]))
        assert result.results[0].successful

    proc = start_recorder(ros_env, tmp_path / 'bags', log=tmp_path / 'recorder.log',
                          extra={'autostart': 'false', **STRAIN_ONLY})
    try:
        assert not call('stop').success                  # idle: nothing to stop
        set_trial('trial-A')
        answer = call('start')
        assert answer.success and 'trial-A' in answer.message
        # ~/start answers once our publisher is matched: what follows is recorded
        assert pub.get_subscription_count() == 1
        # each service call once the recorder has taken what came before it: a lagging
        # recorder would otherwise put the last of trial A's messages in no bag, or the
        # idle ones into trial B's
        first = _publish_strain(pub, 460, 50.0, duration_s=1.0)
        wait_received(node, executor, len(first))
        assert call('split').success
        second = _publish_strain(pub, 460, 50.0, duration_s=1.0)
        wait_received(node, executor, len(first) + len(second))
        assert call('stop').success
        # idle, the recorder is no reader of a stream: DDS sends it nothing
        assert wait_for(lambda: pub.get_subscription_count() == 0, 20.0,
                        spin=lambda t: executor.spin_once(timeout_sec=t))
        _publish_strain(pub, 460, 50.0, duration_s=0.5)         # idle: not recorded
        set_trial('trial-B')
        assert call('start').success
        third = _publish_strain(pub, 460, 50.0, duration_s=1.0)
        wait_received(node, executor, len(first) + len(second) + len(third))
    finally:
        assert stop(proc) == 0
    bags = sorted(p for p in (tmp_path / 'bags').iterdir() if p.is_dir())
    assert [b.name.split('_')[0] for b in bags] == ['trial-A', 'trial-B']
    meta = read_metadata(bags[0])
    assert [f.message_count for f in meta.files if f.path.endswith('_1.mcap')] and \
        len(meta.files) == 2
    stamps_a = [header_stamp_ns(raw) for _, raw in read_topic(bags[0], '/strain')]
    assert stamps_a == first + second
    assert [header_stamp_ns(raw) for _, raw in read_topic(bags[1], '/strain')] == third
    assert read_metadata(bags[1]).custom_data['ctsdr.trial_id'] == 'trial-B'
