"""Two bags of one trial id started within the same second both get recorded.

Bag directories are named `<trial_id>_<UTC yyyymmdd_hhmmss>`, to the second. A recorder
started with `autostart` and then told `~/start` for the trial (or a trial restarted at
once) asked for the same name twice; the second bag failed with 'exists' and the recorder
went to FAILED, recording nothing for the trial. ROS-free: the Recorder core and rosbags.
"""
from __future__ import annotations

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
