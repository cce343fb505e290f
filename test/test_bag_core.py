"""ctsdr_bag without DDS: layout, writer, recover, info, player timing, reprocess, bad bags."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from bag_helpers import (PERIOD_NS, POINTCLOUD2, header_stamp_ns, read_topic,
                         ros2_record_layout_bag, string_bytes, strain_bytes)
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import StoragePlugin, Writer

from ctsdr_bag.errors import BagError
from ctsdr_bag.info import bag_info, format_info, stamp_gaps
from ctsdr_bag.layout import make_qos, qos_from_text, qos_to_text, read_metadata
from ctsdr_bag.player import (PlayOptions, Playback, bag_source, load_qos_overrides,
                              parse_remaps)
from ctsdr_bag.reading import open_bag
from ctsdr_bag.recover import recover_bag
from ctsdr_bag.writer import BagWriter, WriterOptions
from ctsdr_tools.strain_bag import TYPESTORE

# -- layout and writer ---------------------------------------------------------------------

def test_qos_text_round_trips_in_the_jazzy_form() -> None:
    profiles = [make_qos(reliable=False, transient_local=True, depth=5)]
    text = qos_to_text(profiles)
    assert 'durability: transient_local' in text and 'reliability: best_effort' in text
    assert qos_from_text(text) == profiles


def test_writer_bag_reads_with_rosbags_and_keeps_qos(tmp_path: Path) -> None:
    writer = BagWriter(tmp_path / 'b', custom_data={'ctsdr.trial_id': 'T1'})
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    writer.add_topic('/state', 'std_msgs/msg/String', [make_qos(transient_local=True)])
    for i in range(10):
        writer.write('/strain', 10 + i, strain_bytes(460, i))
    writer.write('/state', 5, string_bytes('x'))
    writer.split()
    writer.write('/strain', 100, strain_bytes(460, 100))
    writer.close()
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / 'b') as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {'/strain': 11, '/state': 1}
        state = [c for c in reader.connections if c.topic == '/state'][0]
        assert state.ext.offered_qos_profiles[0].durability == QosDurability.TRANSIENT_LOCAL
    meta = read_metadata(tmp_path / 'b')
    assert meta.custom_data == {'ctsdr.trial_id': 'T1'}
    assert [f.path for f in meta.files] == ['b_0.mcap', 'b_1.mcap']


def test_writer_refuses_an_existing_bag_and_unknown_topics(tmp_path: Path) -> None:
    (tmp_path / 'b').mkdir()
    with pytest.raises(BagError, match='exists'):
        BagWriter(tmp_path / 'b')
    writer = BagWriter(tmp_path / 'c')
    with pytest.raises(BagError, match='not added'):
        writer.write('/x', 0, b'')
    with pytest.raises(BagError, match='compression'):
        WriterOptions(compression='gzip')


def test_flush_puts_complete_chunks_on_disk_before_close(tmp_path: Path) -> None:
    """What a kill -9 leaves: everything flushed is recovered, the rest is not."""
    now = [0.0]
    writer = BagWriter(tmp_path / 'b', options=WriterOptions(flush_period_s=0.2),
                       clock=lambda: now[0])
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    for i in range(50):                      # 50 frames over 1.6 s of fake time
        now[0] = i * 0.032
        writer.write('/strain', i, strain_bytes(460, i))
    # no close(): copy the files as a killed process would leave them
    bag = tmp_path / 'killed'
    bag.mkdir()
    for f in (tmp_path / 'b').iterdir():
        (bag / f.name.replace('b_', 'killed_')).write_bytes(f.read_bytes())
    (bag / 'metadata.yaml').write_text((tmp_path / 'b' / 'metadata.yaml').read_text()
                                       .replace('b_0.mcap', 'killed_0.mcap'))
    with pytest.raises(BagError, match='ctsdr bag recover'):
        with open_bag(bag):
            pass
    report = recover_bag(bag)
    assert any('damaged' in line for line in report.lines)
    stamps = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')]
    # flushes happen every >= 0.2 s of fake time: at most 0.2 s + one frame is lost
    assert stamps == list(range(len(stamps))) and len(stamps) >= 50 - 8
    assert read_metadata(bag).topics['/strain'].message_count == len(stamps)
    assert (bag / 'killed_0.mcap.orig').exists()


def test_recover_of_a_truncated_file_and_missing_metadata(tmp_path: Path) -> None:
    bag = tmp_path / 'b'
    ticks = iter(np.arange(1000) * 0.1)
    writer = BagWriter(bag, options=WriterOptions(flush_period_s=0.2),
                       clock=lambda: float(next(ticks)))
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    for i in range(30):
        writer.write('/strain', i, strain_bytes(460, i))
    writer.close()
    data = (bag / 'b_0.mcap').read_bytes()
    (bag / 'b_0.mcap').write_bytes(data[: len(data) // 2])
    (bag / 'metadata.yaml').unlink()
    report = recover_bag(bag)
    assert any('metadata.yaml: missing' in line for line in report.lines)
    survivors = read_topic(bag, '/strain')
    assert 5 < len(survivors) < 30
    assert read_metadata(bag).topics['/strain'].message_count == len(survivors)


# -- info ----------------------------------------------------------------------------------

def test_stamp_gaps_counts_missing_frames() -> None:
    stamps = np.arange(100) * PERIOD_NS
    stamps = np.delete(stamps, [10, 11, 50])
    gaps = stamp_gaps(stamps)
    assert (gaps.gaps, gaps.missing_frames) == (2, 3)
    assert gaps.period_s == pytest.approx(0.032)
    assert gaps.longest_gap_s == pytest.approx(0.096)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_info_of_a_ros2_bag_record_layout_bag(tmp_path: Path, storage: str) -> None:
    ros2_record_layout_bag(tmp_path / 'b', storage, frames=40, skip=(7, 20, 21))
    info = bag_info(tmp_path / 'b')
    text = format_info(info)
    by_topic = {t.name: t for t in info.topics}
    assert by_topic['/strain'].count == 37
    assert by_topic['/odisi_node/state'].qos == 'reliable, transient_local'
    gaps = info.strain_gaps['/strain']
    assert (gaps.gaps, gaps.missing_frames) == (2, 3)
    assert '2 gap(s), ~3 frame(s) missing' in text


def test_info_reads_the_odisi_raw_sequence(tmp_path: Path) -> None:
    writer = BagWriter(tmp_path / 'b')
    writer.add_topic('/odisi_node/raw', 'std_msgs/msg/UInt8MultiArray', [make_qos()])
    for seq in (1, 2, 3, 6, 7):
        doc = b'{"message type":"measurement","sequence number":%d,"channel":1}\r\n' % seq
        msg = TYPESTORE.types['std_msgs/msg/UInt8MultiArray'](
            layout=TYPESTORE.types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
            data=np.frombuffer(doc, np.uint8))
        writer.write('/odisi_node/raw', seq, bytes(TYPESTORE.serialize_cdr(
            msg, 'std_msgs/msg/UInt8MultiArray')))
    writer.close()
    tracker = bag_info(tmp_path / 'b').raw_sequence[1]
    assert (tracker.gaps, tracker.missing) == (1, 2)


# -- player core ---------------------------------------------------------------------------

def test_remaps_and_qos_overrides_are_validated(tmp_path: Path) -> None:
    assert parse_remaps(['/a:=/b']) == {'/a': '/b'}
    with pytest.raises(BagError, match='OLD:=NEW'):
        parse_remaps(['/a=/b'])
    good = tmp_path / 'q.yaml'
    good.write_text('/strain:\n  reliability: best_effort\n  depth: 5\n')
    assert load_qos_overrides(good)['/strain'].reliability == 'best_effort'
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/strain:\n  reliability: sometimes\n')
    with pytest.raises(BagError, match='reliability'):
        load_qos_overrides(bad)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_playback_keeps_timing_and_window(tmp_path: Path, storage: str) -> None:
    stamps = ros2_record_layout_bag(tmp_path / 'b', storage, frames=20)
    options = PlayOptions(bag=tmp_path / 'b', rate=2.0, start_offset_s=0.1, duration_s=0.3,
                          topics=('strain',))
    got: list[tuple[float, str, bytes]] = []
    with open_bag(options.bag) as reader:
        playback = Playback(options, lambda t, d: got.append((time.monotonic(), t, d)))
        started = time.monotonic()
        playback.run(bag_source(options, reader), reader.start_time)
    window = [s for s in stamps if 1_000_000_000 + 100_000_000 <= s + 1000
              <= 1_000_000_000 + 400_000_000]
    assert [header_stamp_ns(d) for _, _, d in got] == window
    assert {t for _, t, _ in got} == {'/strain'}
    # Never early: each message waits for (bag time - window start) / rate. On a loaded
    # machine it may be late (then the player catches up), so only a loose upper bound.
    window_start = 1_100_000_000
    for wall, _, data in got:
        due = (header_stamp_ns(data) + 1000 - window_start) / 1e9 / 2.0
        assert wall - started >= due - 0.002
    expected_span = (window[-1] - window[0]) / 1e9 / 2.0
    assert got[-1][0] - got[0][0] < 5 * expected_span + 0.5


def test_playback_pause_holds_messages(tmp_path: Path) -> None:
    ros2_record_layout_bag(tmp_path / 'b', 'mcap', frames=5)
    options = PlayOptions(bag=tmp_path / 'b', start_paused=True)
    got: list[float] = []
    import threading
    with open_bag(options.bag) as reader:
        playback = Playback(options, lambda t, d: got.append(time.monotonic()))
        thread = threading.Thread(target=playback.run,
                                  args=(bag_source(options, reader), reader.start_time))
        thread.start()
        time.sleep(0.5)
        assert got == []
        resumed = time.monotonic()
        assert playback.resume()
        thread.join(10)
    assert len(got) == 6 and got[0] >= resumed


def test_clock_advances_with_rate_and_stands_still_while_paused(tmp_path: Path) -> None:
    now = [100.0]
    options = PlayOptions(bag=tmp_path / 'unused', rate=2.0)
    playback = Playback(options, lambda t, d: None, clock=lambda: now[0])
    assert playback.current_bag_time_ns() is None
    playback._timebase = (5_000_000_000, 100.0)       # what run() sets when it starts
    now[0] = 101.0
    assert playback.current_bag_time_ns() == 7_000_000_000
    playback.pause()
    now[0] = 105.0
    assert playback.current_bag_time_ns() == 7_000_000_000
    playback.resume()
    now[0] = 105.5
    assert playback.current_bag_time_ns() == 8_000_000_000


# -- bad bags: one clear line, never a traceback -------------------------------------------

def _ctsdr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', *args],
                          capture_output=True, text=True, timeout=120)


def _bad_bags(tmp_path: Path) -> dict[str, Path]:
    bags = {}
    empty = tmp_path / 'empty'
    empty.mkdir()
    bags['empty folder'] = empty
    zero = tmp_path / 'zero'
    ros2_record_layout_bag(zero, 'mcap', frames=3)
    (zero / 'zero_0.mcap').write_bytes(b'')
    bags['empty storage file'] = zero
    trunc = tmp_path / 'trunc'
    ros2_record_layout_bag(trunc, 'mcap', frames=30)
    data = (trunc / 'trunc_0.mcap').read_bytes()
    (trunc / 'trunc_0.mcap').write_bytes(data[: len(data) // 2])
    bags['truncated'] = trunc
    corrupt = tmp_path / 'corrupt'
    ros2_record_layout_bag(corrupt, 'sqlite3', frames=3)
    (corrupt / 'corrupt_0.db3').write_bytes(b'this is not sqlite' * 100)
    bags['corrupt sqlite3'] = corrupt
    yaml_bad = tmp_path / 'yamlbad'
    ros2_record_layout_bag(yaml_bad, 'mcap', frames=3)
    (yaml_bad / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n')
    bags['bad metadata'] = yaml_bad
    file_bag = tmp_path / 'plain.txt'
    file_bag.write_text('hello')
    bags['a file'] = file_bag
    bags['missing'] = tmp_path / 'nothing_here'
    return bags


def test_bad_bags_give_one_error_line(tmp_path: Path) -> None:
    for what, bag in _bad_bags(tmp_path).items():
        for verb in (['bag', 'info', str(bag)], ['play', str(bag)],
                     ['reprocess', str(bag), '-o', str(tmp_path / 'out_never')]):
            result = _ctsdr(*verb)
            assert result.returncode == 1, (what, verb, result.stdout, result.stderr)
            assert 'Traceback' not in result.stderr, (what, verb, result.stderr)
            lines = result.stderr.strip().splitlines()
            assert len(lines) == 1 and str(bag.name) in lines[0], (what, verb, result.stderr)
    assert not (tmp_path / 'out_never').exists()


def test_truncated_bag_says_recover_and_recover_fixes_it(tmp_path: Path) -> None:
    bag = _bad_bags(tmp_path)['truncated']
    result = _ctsdr('bag', 'info', str(bag))
    assert 'ctsdr bag recover' in result.stderr
    result = _ctsdr('bag', 'recover', str(bag))
    assert result.returncode == 0, result.stderr
    assert 'damaged' in result.stdout and 'rebuilt' in result.stdout
    assert _ctsdr('bag', 'info', str(bag)).returncode == 0


def test_wrong_typed_strain_is_refused_clearly(tmp_path: Path) -> None:
    bag = tmp_path / 'wrong'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/strain', 'std_msgs/msg/String', typestore=TYPESTORE)
        writer.write(conn, 1, string_bytes('not strain'))
    result = _ctsdr('reprocess', str(bag), '-o', str(tmp_path / 'out'))
    assert result.returncode == 1 and 'Traceback' not in result.stderr
    assert 'strain topic' in result.stderr
    # a strain topic whose bytes are not a PointCloud2 is counted as malformed, not a crash
    bag2 = tmp_path / 'wrong2'
    with Writer(bag2, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/strain', POINTCLOUD2, typestore=TYPESTORE)
        writer.write(conn, 1, string_bytes('not a point cloud'))
        writer.write(conn, 2, strain_bytes(460, 2))
    result = _ctsdr('reprocess', str(bag2), '-o', str(tmp_path / 'out2'))
    assert result.returncode == 0, result.stderr
    # no joint_states: the fiber view only, the deployed shape refused for want of insertion
    assert ('2 frames, 0 joint states -> 0 deployed shapes, 1 fiber views' in result.stdout
            and 'malformed_message 1' in result.stdout), result.stdout


def test_reprocess_parameters_layer_and_are_typed(tmp_path: Path) -> None:
    from ctsdr_bag.shape_params import cli_values, params_file_values, recorded_values
    assert cli_values(['smoothing_window=5', 'planned_enabled=true', 'length_m=0.03']) == {
        'smoothing_window': 5, 'planned_enabled': True, 'length_m': 0.03}
    with pytest.raises(BagError, match='not a shape_node parameter'):
        cli_values(['nonsense=1'])
    with pytest.raises(BagError, match='expected int'):
        cli_values(['smoothing_window=wide'])
    with pytest.raises(BagError, match='true or false'):
        cli_values(['planned_enabled=maybe'])
    recorded = recorded_values("use_sim_time: False\nplanned_radius_m: 0.039\n"
                               "calibration_file: '/lab/cal.yaml'\nbase_s_m: 1\n")
    assert recorded == {'planned_radius_m': 0.039, 'calibration_file': '/lab/cal.yaml',
                        'base_s_m': 1.0}
    params = tmp_path / 'shape_node.yaml'
    params.write_text('shape_node:\n  ros__parameters:\n    length_m: 0.04\n')
    assert params_file_values(params) == {'length_m': 0.04}


def test_reprocess_uses_the_recorded_calibration_unless_told(tmp_path: Path) -> None:
    from ctsdr_bag.reprocess import RECORDED_PARAMETERS_KEY, reprocess
    bag = tmp_path / 'b'
    writer = BagWriter(bag, custom_data={
        RECORDED_PARAMETERS_KEY: f"calibration_file: '{tmp_path / 'gone.yaml'}'"})
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    writer.write('/strain', 1, strain_bytes(460, 1))
    writer.close()
    with pytest.raises(BagError, match='gone.yaml'):
        reprocess(bag, tmp_path / 'out')          # the recorded file is not here: said so
    assert not (tmp_path / 'out').exists()
    report = reprocess(bag, tmp_path / 'out', calibration_file='')
    assert report.fiber_shapes == 1 and report.calibration_file == ''
    assert report.shapes == 0 and report.refused == {'insertion_unknown': 1}


def test_reprocess_interrupted_after_frames_leaves_no_output(tmp_path: Path, monkeypatch) -> None:
    """Ctrl-C (or a full disk) mid-run removes the half-written bag, also after frames went out.

    The loop's per-frame result was called `output` and shadowed the output folder, so the
    cleanup handed shutil.rmtree a FrameOutput, which ignore_errors swallowed: the half bag
    stayed whenever the failure came after the first frame (found by mypy).
    """
    from ctsdr_bag import reprocess as module
    bag = tmp_path / 'b'
    writer = BagWriter(bag)
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    for i in range(3):
        writer.write('/strain', 1 + i * PERIOD_NS, strain_bytes(460, 1 + i * PERIOD_NS))
    writer.close()
    real, calls = module.shape_frame, []

    def interrupted_on_second_frame(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(module, 'shape_frame', interrupted_on_second_frame)
    with pytest.raises(KeyboardInterrupt):
        module.reprocess(bag, tmp_path / 'out', calibration_file='')
    assert len(calls) == 2
    assert not (tmp_path / 'out').exists()


def test_metadata_yaml_has_the_shapes_rosbag2_jazzy_decodes(tmp_path: Path) -> None:
    """rosbag2 (v9) decodes offered_qos_profiles as a sequence and custom_data as a map."""
    import yaml
    writer = BagWriter(tmp_path / 'b')
    writer.add_topic('/state', 'std_msgs/msg/String', [make_qos(transient_local=True)])
    writer.write('/state', 1, string_bytes('x'))
    writer.close()
    info = yaml.safe_load((tmp_path / 'b' / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['custom_data'] == {}
    topic = info['topics_with_message_count'][0]['topic_metadata']
    assert isinstance(topic['offered_qos_profiles'], list)
    assert topic['offered_qos_profiles'][0]['durability'] == 'transient_local'
    assert topic['type_description_hash'].startswith('RIHS01_')
    # the storage file keeps the string form, as rosbag2_storage_mcap writes it
    from mcap.reader import make_reader
    with open(tmp_path / 'b' / 'b_0.mcap', 'rb') as handle:
        channel = next(iter(make_reader(handle).get_summary().channels.values()))
    assert isinstance(channel.metadata['offered_qos_profiles'], str)
    assert 'durability: transient_local' in channel.metadata['offered_qos_profiles']


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=12), st.one_of(
    st.text(max_size=40),
    st.sampled_from(['1e3', '-1.5E-3', '0o17', '0x1F', '1_000', '.5', '+.inf', '.NaN', 'null',
                     '~', 'True', 'FALSE', 'yes', 'on', '12:30', '0b101', '', ' lead', 'a: b',
                     '- x', '#c', "it's", 'line\nbreak', '\u00fcml\u00e4ut'])), max_size=6))
def test_metadata_text_reads_back_equal_in_yaml_1_2(custom: dict[str, str]) -> None:
    """metadata.yaml is written by PyYAML (YAML 1.1) and read by YAML 1.2 parsers (ruamel
    here, yaml-cpp in rosbag2): a trial note or parameter that 1.2 would read as a number,
    bool or null must come back as the same string."""
    from ctsdr_bag.layout import BagMetadata, parse_metadata
    metadata = BagMetadata(storage='mcap', custom_data=custom)
    assert parse_metadata(metadata.to_text(), 'test').custom_data == custom


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet='-+_.0179eEoxbn~:', min_size=1, max_size=5))
def test_number_like_strings_read_back_equal_in_yaml_1_2(value: str) -> None:
    """The corner of the previous test that st.text rarely reaches: ruamel's YAML 1.2 int
    pattern `[-+]?[0-9_]+` reads '-_1' as -1 and fails on '-_' (int('')), which PyYAML's
    1.1 resolver writes unquoted."""
    from ctsdr_bag.layout import BagMetadata, parse_metadata
    text = BagMetadata(storage='mcap', custom_data={'k': value, value: 'v'}).to_text()
    assert parse_metadata(text, 'test').custom_data == {'k': value, value: 'v'}


@pytest.mark.parametrize('value', ['-_', '+_1', '-_0', 'caf\udce9', '\ud800 lone'])
def test_a_bag_with_awkward_trial_data_stays_readable(tmp_path: Path, value: str) -> None:
    """A note like '-_' made metadata.yaml unreadable (rosbags, `ctsdr bag info`; recover
    then rebuilt it without any trial data); a lone surrogate (a non-UTF-8 path decoded
    with surrogateescape, e.g. the source bag of `ctsdr reprocess`) made libyaml raise
    UnicodeEncodeError out of BagWriter. It is kept as backslash text: a YAML escape of a
    surrogate is an error in yaml-cpp (rosbag2's parser: 'invalid unicode')."""
    from rosbags.rosbag2 import Reader
    writer = BagWriter(tmp_path / 'b', custom_data={'ctsdr.notes': value})
    writer.add_topic('/state', 'std_msgs/msg/String', [make_qos()])
    writer.write('/state', 1, string_bytes('x'))
    writer.set_custom_data(value, value)
    writer.close()
    # no surrogate comes back: the file holds no "\\uDCE9" escape that yaml-cpp refuses
    kept = value.encode('utf-8', 'backslashreplace').decode('utf-8')
    assert read_metadata(tmp_path / 'b').custom_data == {'ctsdr.notes': kept, kept: kept}
    with Reader(tmp_path / 'b') as reader:
        assert [c.msgcount for c in reader.connections] == [1]


def test_metadata_yaml_cannot_hold_is_a_bag_error(tmp_path: Path) -> None:
    """The recorder catches BagError only: a RepresenterError out of BagWriter would end
    its writer thread or the node instead of failing the bag with a reason."""
    with pytest.raises(BagError, match='cannot write metadata'):
        BagWriter(tmp_path / 'b', custom_data={'ctsdr.notes': object()})  # type: ignore[dict-item]


def test_offline_tools_import_no_rclpy() -> None:
    # reprocess and evaluate run shape_node's code through its ROS-free modules
    code = ('import sys, ctsdr_bag, ctsdr_bag.reprocess, ctsdr_bag.evaluate, ctsdr_bag.plot, '
            'ctsdr_bag.export, ctsdr_bag.insitu, ctsdr_bag.verbs.reprocess, '
            'ctsdr_bag.verbs.evaluate, ctsdr_bag.verbs.insitu; '
            'sys.exit(int(any(m.startswith("rclpy") for m in sys.modules)))')
    assert subprocess.run([sys.executable, '-c', code], timeout=120).returncode == 0


def test_info_tells_a_stopped_interrogator_from_lost_frames(tmp_path: Path) -> None:
    # a demo run with two tubes: the mock and odisi_node restart between them (measured:
    # a 2.7 s gap with disconnected .. measuring on odisi_node/state); one frame lost later
    writer = BagWriter(tmp_path / 'b')
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    writer.add_topic('/odisi_node/state', 'std_msgs/msg/String', [make_qos()])
    stamps = [1_000_000_000 + i * PERIOD_NS for i in range(200) if not 50 <= i < 130 and i != 170]
    for stamp in stamps:
        writer.write('/strain', stamp + 1000, strain_bytes(460, stamp))
    for k, state in enumerate(('disconnected', 'connected', 'measuring')):
        writer.write('/odisi_node/state', 1_000_000_000 + 60 * PERIOD_NS + k, string_bytes(state))
    writer.close()
    gaps = bag_info(tmp_path / 'b').strain_gaps['/strain']
    assert [(g.missing, g.states) for g in gaps.gap_list] == [
        (80, ('disconnected', 'connected', 'measuring')), (1, ())]
    assert gaps.stopped_frames == 80
    text = format_info(bag_info(tmp_path / 'b'))
    assert '2 gap(s), ~81 frame(s) missing' in text and '~80 of them while the interrogator' in text
    assert f'at {49 * 0.032:.3f} s: {81 * 32.0:.1f} ms, ~80 frame(s); interrogator meanwhile: ' \
           'disconnected, connected, measuring (stream stopped, not lost)' in text
    assert f'at {169 * 0.032:.3f} s: 64.0 ms, ~1 frame(s)\n' in text + '\n'


# -- when the recorder asks for parameters ---------------------------------------------------

class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_parameter_asks_settle_time_out_retry_and_give_up() -> None:
    """A response Fast DDS drops (the server had not matched the reader yet) used to leave a
    bag without that node's parameters for good: each node is asked once its services have
    been ready for the settle time, a lost answer is asked again after a timeout with a
    growing wait, a late answer to a dropped request is not taken, and a node that never
    answers is reported after the last attempt."""
    from ctsdr_bag.parameter_asks import AskOptions, ParameterAsks
    clock = _Clock()
    asks = ParameterAsks(AskOptions(settle_s=0.5, timeout_s=2.0, attempts=3, retry_s=1.0),
                         clock)
    asks.begin()
    asks.ready(['/mock_odisi', '/shape_node'])
    assert asks.step().ask == []                          # settling
    clock.now += 0.5
    first = asks.step()
    assert [name for name, _ in first.ask] == ['/mock_odisi', '/shape_node']
    tokens = dict(first.ask)
    assert asks.answered('/shape_node', tokens['/shape_node'])
    clock.now += 2.0                                      # mock_odisi's answer was lost
    timed_out = asks.step()
    assert timed_out.abandon == ['/mock_odisi'] and timed_out.ask == []
    assert not asks.answered('/mock_odisi', tokens['/mock_odisi'])     # late: not taken
    clock.now += 1.0
    retry = asks.step()
    assert [name for name, _ in retry.ask] == ['/mock_odisi']
    clock.now += 2.0
    assert asks.step().abandon == ['/mock_odisi']
    clock.now += 1.9
    assert asks.step().ask == []                          # the second wait is doubled
    clock.now += 0.1
    assert [name for name, _ in asks.step().ask] == ['/mock_odisi']
    clock.now += 2.0
    last = asks.step()
    assert last.failed == ['/mock_odisi'] and asks.unanswered == ['/mock_odisi']
    clock.now += 60.0
    assert asks.step() == ([], [], [])                    # bounded: no more requests
    assert asks.pending == []


def test_parameter_asks_a_restarted_node_again() -> None:
    """A node that restarts during a bag runs with new parameters: it is asked again when
    its services come back, or when it announces new parameters (debounced, since a node
    declares them one by one; an announcement during a request asks once more after it)."""
    from ctsdr_bag.parameter_asks import AskOptions, ParameterAsks
    clock = _Clock()
    asks = ParameterAsks(AskOptions(settle_s=0.5, debounce_s=0.5), clock)
    asks.begin()
    asks.ready(['/mock_odisi'])
    clock.now += 0.5
    (name, token), = asks.step().ask
    asks.announced('/mock_odisi')                         # declared one more while asked
    assert asks.answered(name, token)
    assert asks.step().ask == []
    clock.now += 0.5
    (_, token), = asks.step().ask                         # once more, after the first answer
    assert asks.answered('/mock_odisi', token)
    clock.now += 10.0
    assert asks.step().ask == []                          # answered: not asked again
    asks.ready([])                                        # it stopped ...
    asks.ready(['/mock_odisi'])                           # ... and came back
    clock.now += 0.5
    (_, token), = asks.step().ask
    assert asks.answered('/mock_odisi', token)
    for _ in range(5):                                    # a quick restart, seen as events
        asks.announced('/mock_odisi')
        clock.now += 0.1
        assert asks.step().ask == []
    clock.now += 0.4
    assert [n for n, _ in asks.step().ask] == ['/mock_odisi']
    assert asks.begin() == ['/mock_odisi']                # a new bag drops the request
