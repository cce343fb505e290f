"""bag_recorder's edges: bag names within one second, a bag that cannot be closed.

Bag directories are named `<trial_id>_<UTC yyyymmdd_hhmmss>`, to the second. A recorder
started with `autostart` and then told `~/start` for the trial (or a trial restarted at
once) asked for the same name twice; the second bag failed with 'exists' and the recorder
went to FAILED, recording nothing for the trial.

Closing a bag writes its summary and metadata.yaml; when that fails (full disk, the folder
gone) the recorder held its write lock while reporting the failure, which takes the same
lock: ~/stop never answered and shutdown hung until bringup's SIGKILL.
"""
from __future__ import annotations

import shutil
import threading
from pathlib import Path

from rosbags.highlevel import AnyReader

from ctsdr_bag.layout import make_qos
from ctsdr_bag.recorder import Recorder, RecorderState

STRING_CDR = b'\x00\x01\x00\x00' + (3).to_bytes(4, 'little') + b'hi\x00'


def test_a_second_bag_in_the_same_second_gets_its_own_directory(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    try:
        recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
        first = recorder.start({'ctsdr.trial_id': 'R39-3'})
        recorder.offer('/trial_events', STRING_CDR, 1_000_000_000)
        second = recorder.start({'ctsdr.trial_id': 'R39-3'})   # closes the first
        recorder.offer('/trial_events', STRING_CDR, 2_000_000_000)
        third = recorder.start({'ctsdr.trial_id': 'R39-3'})
        assert recorder.state is RecorderState.RECORDING, recorder.error
        recorder.offer('/trial_events', STRING_CDR, 3_000_000_000)
        assert recorder.stop() == third
    finally:
        recorder.close()
    assert len({first, second, third}) == 3
    assert all(bag.name.startswith('R39-3_') for bag in (first, second, third))
    for bag in (first, second, third):
        with AnyReader([bag]) as reader:
            assert reader.message_count == 1, bag


def _recording(tmp_path: Path) -> tuple[Recorder, Path]:
    recorder = Recorder(tmp_path / 'bags')
    recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
    bag = recorder.start({'ctsdr.trial_id': 'R39-3'})
    recorder.offer('/trial_events', STRING_CDR, 1_000_000_000)
    return recorder, bag


def test_a_bag_that_cannot_be_closed_fails_the_recorder_without_hanging(tmp_path: Path) -> None:
    recorder, bag = _recording(tmp_path)
    shutil.rmtree(bag)                         # metadata.yaml can no longer be written
    done = threading.Event()
    result: list[Path | None] = []
    thread = threading.Thread(target=lambda: (result.append(recorder.stop()), done.set()),
                              daemon=True)
    thread.start()
    assert done.wait(10.0), 'Recorder.stop() hung after a failed close'
    assert result == [bag]
    assert recorder.state is RecorderState.FAILED
    assert 'metadata' in recorder.error
    recorder.close()                           # returns: nothing left holding the locks
    # the next trial starts a bag again
    recorder = Recorder(tmp_path / 'bags')
    try:
        assert recorder.start({'ctsdr.trial_id': 'R39-4'}).is_dir()
    finally:
        recorder.close()


def test_stop_service_says_when_the_bag_could_not_be_closed(tmp_path: Path) -> None:
    import rclpy
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from ctsdr_bag.recorder_node import BagRecorderNode
    context = rclpy.Context()
    rclpy.init(context=context)
    node = BagRecorderNode(context=context, parameter_overrides=[
        Parameter('output_folder', value=str(tmp_path / 'bags')),
        Parameter('trial_id', value='R39-3'), Parameter('topics', value=['/trial_events'])])
    try:
        bag = node.recorder.bag_dir
        assert bag is not None
        shutil.rmtree(bag)
        response = node._on_stop(Trigger.Request(), Trigger.Response())
        assert not response.success
        assert response.message.startswith(f'closing {bag} failed: ')
        response = node._on_stop(Trigger.Request(), Trigger.Response())
        assert (response.success, response.message) == (False, 'not recording')
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
