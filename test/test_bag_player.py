"""bag_player / `ctsdr play` over real DDS: bytes, timing, QoS, remap, /clock, pause/resume."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from bag_helpers import header_stamp_ns, read_topic, ros2_record_layout_bag, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture
def sub_node(rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node('bag_test_subscriber', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()


def unpadded(raw: bytes, length: int) -> bytes:
    assert len(raw) - length < 4 and not raw[length:].strip(b'\x00'), (len(raw), length)
    return raw[:length]


def _play(env, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'ctsdr_tools.cli', 'play', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _collect(node, topic: str, msgtype, *, latched: bool = False) -> list:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    got: list = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                 else DurabilityPolicy.VOLATILE))
    node.create_subscription(msgtype, topic, lambda raw: got.append((time.monotonic(), raw)),
                             qos, raw=True)
    return got


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_plays_a_ros2_bag_record_bag(tmp_path: Path, ros_env, sub_node, storage: str) -> None:
    from rclpy.qos import DurabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String
    node, executor = sub_node
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, storage, frames=30)
    stored = [raw for _, raw in read_topic(bag, '/strain')]
    strain = _collect(node, '/played', PointCloud2)
    state = _collect(node, '/odisi_node/state', String, latched=True)
    clock = _collect(node, '/clock', Clock)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    proc = _play(ros_env, str(bag), '--remap', '/strain:=/played', '--clock', '100',
                 '--wait-for-subscribers', '20', '--rate', '0.5')
    try:
        assert wait_for(lambda: bool(node.get_publishers_info_by_topic('/odisi_node/state')),
                        20.0, spin)
        offered = node.get_publishers_info_by_topic('/odisi_node/state')[0].qos_profile
        assert offered.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert wait_for(lambda: len(strain) == len(stored) or proc.poll() is not None, 30.0,
                        spin)
        wait_for(lambda: proc.poll() is not None, 20.0, spin)
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
    assert proc.returncode == 0, output
    # the stored bytes, in order (DDS pads a payload to a multiple of 4 bytes with zeros)
    assert [unpadded(raw, len(ref)) for (_, raw), ref in zip(strain, stored)] == stored
    assert len(strain) == len(stored)
    assert len(state) == 1
    # 32 ms of bag time between frames at rate 0.5: ~64 ms of wall time
    span = strain[-1][0] - strain[0][0]
    assert 0.5 * 29 * 0.064 < span < 3.0 * 29 * 0.064
    stamps = [header_stamp_ns(raw) for _, raw in clock]
    assert stamps and 1_000_000_000 <= min(stamps) and max(stamps) <= 2_000_000_000
    assert stamps == sorted(stamps) and len(set(stamps)) > 20   # advancing at 100 Hz


def test_pause_resume_services(tmp_path: Path, ros_env, sub_node) -> None:
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger
    node, executor = sub_node
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=10)
    strain = _collect(node, '/strain', PointCloud2)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    proc = _play(ros_env, str(bag), '--start-paused', '--topics', '/strain')
    try:
        client = node.create_client(Trigger, '/bag_player/resume')
        assert wait_for(client.service_is_ready, 20.0, spin)
        wait_for(lambda: False, 1.0, spin)
        assert strain == []                               # paused: nothing played
        future = client.call_async(Trigger.Request())
        assert wait_for(future.done, 10.0, spin) and future.result().success
        assert wait_for(lambda: len(strain) == 10, 20.0, spin)
        assert wait_for(lambda: proc.poll() is not None, 20.0, spin)
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
    assert proc.returncode == 0, output


def test_plays_an_import_odisi_bag(tmp_path: Path, ros_env, sub_node) -> None:
    from sensor_msgs.msg import PointCloud2
    from bag_helpers import strain_frame
    from ctsdr_tools.strain_bag import write_strain_bag
    node, executor = sub_node
    bag = tmp_path / 'imported'
    frames = [strain_frame(460, 1_000_000_000 + i * 32_000_000) for i in range(8)]
    write_strain_bag(bag, {'strain': frames})             # relative name, no offered QoS
    strain = _collect(node, '/strain', PointCloud2)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    proc = _play(ros_env, str(bag), '--wait-for-subscribers', '20')
    try:
        assert wait_for(lambda: proc.poll() is not None, 30.0, spin)
        wait_for(lambda: len(strain) == 8, 5.0, spin)
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
    assert proc.returncode == 0, output
    assert [header_stamp_ns(raw) for _, raw in strain] == [f.stamp_ns for f in frames]


def test_loop_and_qos_override(tmp_path: Path, ros_env, sub_node) -> None:
    import signal
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    node, executor = sub_node
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    overrides = tmp_path / 'qos.yaml'
    overrides.write_text('strain:\n  reliability: best_effort\n  depth: 7\n')
    got: list = []
    node.create_subscription(PointCloud2, '/strain', got.append, QoSProfile(
        depth=100, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    proc = _play(ros_env, str(bag), '--loop', '--rate', '4', '--topics', 'strain',
                 '--qos-profile-overrides-path', str(overrides))
    try:
        assert wait_for(lambda: bool(node.get_publishers_info_by_topic('/strain')), 20.0, spin)
        offered = node.get_publishers_info_by_topic('/strain')[0].qos_profile
        assert offered.reliability == ReliabilityPolicy.BEST_EFFORT
        assert wait_for(lambda: len(got) >= 12, 30.0, spin)   # more than two passes of 5
        assert proc.poll() is None                            # --loop keeps playing
    finally:
        proc.send_signal(signal.SIGINT)
        output = proc.communicate(timeout=20)[0]
    assert proc.returncode == 0, output


def test_an_empty_message_in_a_bag_is_skipped_and_the_stream_goes_on(tmp_path: Path, ros_env,
                                                                   sub_node) -> None:
    # With rmw_fastrtps an empty (0-byte) sample on a reliable topic stalls the writer's
    # stream in every other process for good: before the player skipped it, only the
    # messages before it arrived.
    from rosbags.rosbag2 import StoragePlugin, Writer
    from sensor_msgs.msg import PointCloud2

    from bag_helpers import POINTCLOUD2, strain_bytes
    from ctsdr_bag.layout import make_qos
    from ctsdr_bag.reading import TYPESTORE
    node, executor = sub_node
    bag = tmp_path / 'bag'
    stored = []
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/strain', POINTCLOUD2, typestore=TYPESTORE,
                                     offered_qos_profiles=[make_qos(reliable=True)])
        for i in range(12):
            t = 1_000_000_000 + i * 20_000_000
            data = b'' if i == 4 else strain_bytes(46, t)
            writer.write(conn, t, data)
            if data:
                stored.append(data)
    strain = _collect(node, '/strain', PointCloud2)
    spin = lambda t: executor.spin_once(timeout_sec=t)  # noqa: E731
    proc = _play(ros_env, str(bag), '--wait-for-subscribers', '20')
    try:
        assert wait_for(lambda: len(strain) == len(stored) or proc.poll() is not None, 40.0,
                        spin)
        wait_for(lambda: len(strain) == len(stored), 5.0, spin)
        wait_for(lambda: proc.poll() is not None, 20.0, spin)
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
    assert proc.returncode == 0, output
    assert [unpadded(raw, len(ref)) for (_, raw), ref in zip(strain, stored)] == stored
    assert len(strain) == len(stored) == 11
    assert '1 empty (0-byte) messages not published' in output
