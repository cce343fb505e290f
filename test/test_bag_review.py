"""Hostile bags found by an outside review: each gives one error line, never a traceback."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from bag_helpers import ros2_record_layout_bag

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import parse_metadata

GOOD_HEAD = 'rosbag2_bagfile_information:\n  storage_identifier: mcap\n'


@pytest.mark.parametrize('body', [
    '  version: nine\n',
    '  version: 9\n  topics_with_message_count: [text]\n',
    ('  version: 9\n  topics_with_message_count: [{topic_metadata: {name: /a, type: t}, '
     'message_count: many}]\n'),
    '  version: 9\n  custom_data: [a, b]\n',
    '  version: 9\n  files: [a.mcap]\n',
    '  version: 9\n  files: [{path: a.mcap, starting_time: 5}]\n',
])
def test_metadata_with_fields_of_the_wrong_kind_is_a_bag_error(body: str) -> None:
    with pytest.raises(BagError, match='metadata.yaml'):
        parse_metadata(GOOD_HEAD + body, 'x/metadata.yaml')


def test_recover_of_a_bag_whose_metadata_lies_about_its_version_is_no_traceback(
        tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('version: 9', 'version: nine'))
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bag', 'recover', str(bag)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert 'Traceback' not in done.stderr, done.stderr
    assert done.returncode == 0, done.stderr
    assert 'metadata.yaml: missing or unreadable; rebuilt from the files' in done.stdout
    assert 'version: 9' in meta.read_text()


def _bag_with_an_unknown_type(path: Path, frames: int = 10) -> None:
    from bag_helpers import PERIOD_NS, POINTCLOUD2, TYPESTORE, strain_bytes
    from rosbags.rosbag2 import StoragePlugin, Writer
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        weird = writer.add_connection('/weird', 'other_lab_msgs/msg/Weird',
                                      msgdef='int32 a\n', rihs01='RIHS01_' + '0' * 64)
        strain = writer.add_connection('/strain', POINTCLOUD2, typestore=TYPESTORE)
        for i in range(frames):
            stamp = 1_000_000_000 + i * PERIOD_NS
            writer.write(weird, stamp, b'\x00\x01\x00\x00\x05\x00\x00\x00')
            writer.write(strain, stamp + 1, strain_bytes(460, stamp))


@pytest.mark.slow
def test_player_skips_a_topic_of_a_type_not_installed_and_plays_the_others(
        tmp_path: Path, ros_env, rclpy_context) -> None:
    import rclpy
    from bag_helpers import wait_for
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    bag = tmp_path / 'bag'
    _bag_with_an_unknown_type(bag)
    node = rclpy.create_node('review_subscriber', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    got: list = []
    node.create_subscription(PointCloud2, '/strain', got.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE),
                             raw=True)
    proc = subprocess.Popen([sys.executable, '-m', 'ctsdr_tools.cli', 'play', str(bag),
                             '--wait-for-subscribers', '20'], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: proc.poll() is not None and len(got) == 10, 40.0,
                 lambda t: executor.spin_once(timeout_sec=t))
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
        executor.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, output
    assert "/weird not played: message type 'other_lab_msgs/msg/Weird'" in output
    assert len(got) == 10


@pytest.mark.slow
@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_stopping_a_looping_player_is_a_clean_exit(tmp_path: Path, ros_env, rclpy_context,
                                                   sig: str) -> None:
    """--loop never ends by itself: Ctrl-C or a launch's SIGTERM is how it is stopped."""
    import signal

    import rclpy
    from bag_helpers import wait_for
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=20)
    node = rclpy.create_node('review_loop_subscriber', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    got: list = []
    node.create_subscription(PointCloud2, '/strain', got.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE),
                             raw=True)
    # only /strain has a subscriber here: waiting for one on every topic would take the
    # whole 20 s
    proc = subprocess.Popen([sys.executable, '-m', 'ctsdr_tools.cli', 'play', str(bag),
                             '--loop', '--topics', '/strain', '--wait-for-subscribers', '20'],
                            env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_for(lambda: len(got) >= 25, 40.0,      # into the second pass
                        lambda t: executor.spin_once(timeout_sec=t))
        proc.send_signal(getattr(signal, sig))
        output = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
    assert 'Traceback' not in output, output
    assert proc.returncode == 0, output


def test_a_storage_file_missing_from_the_bag_is_named_not_called_a_damaged_sqlite3_file(
        tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    (bag / 'bag_0.mcap').unlink()
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bag', 'info', str(bag)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 1 and 'Traceback' not in done.stderr
    assert 'sqlite3' not in done.stderr, done.stderr
    assert 'not there' in done.stderr and 'bag_0.mcap' in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize('args, expected', [
    (['--topics', '/nope'], "none of the topics ['/nope'] is in the bag"),
    (['--start-offset', 'inf'], 'start offset inf s: expected a finite number'),
    (['--duration', 'nan'], 'duration nan s: expected a finite number'),
    (['--clock', 'nan'], 'clock rate nan Hz'),
])
def test_play_option_and_topic_errors_are_one_line(tmp_path: Path, ros_env, args,
                                                   expected: str) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'play', str(bag), *args],
                          env=ros_env, capture_output=True, text=True, timeout=120, check=False)
    assert 'Traceback' not in done.stderr, done.stderr
    assert done.returncode == 1
    assert expected in done.stderr, done.stderr


_EXPORT_UNDER_A_SIZE_LIMIT = '''
import resource, signal, sys
from ctsdr_tools.cli import main
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # a size limit is then EFBIG, not death
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
sys.exit(main(sys.argv[2:]))
'''


@pytest.mark.parametrize('target', ['--csv', '--mat'])
def test_export_on_a_full_disk_leaves_no_half_written_output(tmp_path: Path,
                                                             target: str) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=20)     # strain.csv alone is ~100 kB
    out = tmp_path / ('csv' if target == '--csv' else 'trial.mat')
    limit = '20000' if target == '--csv' else '3000'   # the .mat is ~6 kB
    done = subprocess.run([sys.executable, '-c', _EXPORT_UNDER_A_SIZE_LIMIT, limit, 'export',
                           str(bag), target, str(out)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 1 and 'Traceback' not in done.stderr, done.stderr
    assert 'ctsdr export:' in done.stderr
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ['bag'], left                     # no table, no scratch file or folder


def test_export_mat_to_a_folder_is_one_clear_line(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'export', str(bag), '--mat',
                           str(tmp_path)], capture_output=True, text=True, timeout=120,
                          check=False)
    assert done.returncode == 1
    assert done.stderr.strip() == (f'ctsdr export: {tmp_path}: is a folder; --mat takes a '
                                   'file name (e.g. trial.mat)')


def test_plot_on_a_full_disk_leaves_no_truncated_figure(tmp_path: Path) -> None:
    from evaluation_helpers import write_trial_bag
    bag = write_trial_bag(tmp_path / 'R39-0', radius_m=0.039, sensitivity=0.9,
                          steps_m=(0.01, 0.03), trial_id='R39-0')
    out = tmp_path / 'plot'
    out.mkdir()
    done = subprocess.run([sys.executable, '-c', _EXPORT_UNDER_A_SIZE_LIMIT, '40000', 'plot',
                           str(bag), '--out', str(out)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 1 and 'Traceback' not in done.stderr, done.stderr
    for path in out.iterdir():              # what is there is whole; no scratch is left
        data = path.read_bytes()
        assert path.suffix in ('.png', '.svg'), path.name
        assert data.endswith(b'IEND\xaeB`\x82') if path.suffix == '.png' else \
            data.rstrip().endswith(b'</svg>'), path.name


def test_reprocess_takes_a_strain_topic_listed_twice_as_one_topic(tmp_path: Path) -> None:
    """evaluate and export already did; reprocess refused it as 'several strain topics'."""
    import yaml
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    meta = bag / 'metadata.yaml'
    data = yaml.safe_load(meta.read_text())
    topics = data['rosbag2_bagfile_information']['topics_with_message_count']
    topics.append(next(t for t in topics if t['topic_metadata']['name'] == '/strain'))
    meta.write_text(yaml.safe_dump(data))
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'reprocess', str(bag),
                           '--calibration', '', '--param', 'insertion_source=fixed',
                           '--param', 'fixed_insertion_m=0.045', '-o', str(tmp_path / 'out')],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert '/strain: 5 frames' in done.stdout, done.stdout
