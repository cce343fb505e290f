"""bag_recorder's edges: bag names within one second, a bag that cannot be closed, a topic
discovered while a bag opens.

Bag directories are named `<trial_id>_<UTC yyyymmdd_hhmmss>`, to the second. A recorder
started with `autostart` and then told `~/start` for the trial (or a trial restarted at
once) asked for the same name twice; the second bag failed with 'exists' and the recorder
went to FAILED, recording nothing for the trial.

A topic is added by bag_recorder's discovery thread while `~/start` (the executor) opens a
bag; the bag's topic list changed under start()'s loop, the service callback raised
'dictionary changed size during iteration' and the recorder process died mid-trial
(a restarted recorder, test_trial_faults: the runner's ~/start never answered).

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


def test_a_recorder_thread_behind_by_more_than_its_history_warns(tmp_path: Path) -> None:
    """At 250 Hz a keep-last depth of 100 holds 0.4 s: a subscription thread 1 s behind loses
    messages in DDS, and every message it does take is under 0.4 s old, so the intake delay
    (WARN above 1 s) stayed OK with 157 of 1500 messages missing. A take that found the
    history full is reported."""
    import time

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from ctsdr_bag.recorder_node import BagRecorderNode
    context = rclpy.Context()
    rclpy.init(context=context)
    node = BagRecorderNode(context=context, parameter_overrides=[
        Parameter('output_folder', value=str(tmp_path / 'bags')),
        Parameter('topics', value=['behind']), Parameter('parameter_nodes', value=['none']),
        Parameter('subscription_depth', value=20), Parameter('discovery_period_s', value=0.1)])
    offer, calls = node.recorder.offer, []

    def stalling_offer(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            time.sleep(0.5)          # 0.5 s at 200 Hz: more than the 20 kept
        return offer(*args, **kwargs)

    node.recorder.offer = stalling_offer
    peer = rclpy.create_node('behind_publisher', context=context)
    statuses: list = []
    peer.create_subscription(DiagnosticArray, '/diagnostics', lambda m: statuses.extend(
        s for s in m.status if s.name.startswith('bag_recorder')), 10)
    pub = peer.create_publisher(String, 'behind', QoSProfile(
        depth=200, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(peer)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        for i in range(300):
            pub.publish(String(data=str(i)))
            time.sleep(0.005)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(
                s.level == DiagnosticStatus.WARN for s in statuses):
            time.sleep(0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()
        rclpy.shutdown(context=context)
    assert len(calls) < 300, 'nothing was lost: the stall did not outlast the history'
    warned = [s for s in statuses if s.level == DiagnosticStatus.WARN]
    assert warned, [s.message for s in statuses]
    assert 'subscription history' in warned[0].message
    values = {v.key: v.value for v in warned[0].values}
    assert int(values['history full']) >= 1


def test_an_unexpected_error_in_the_writer_fails_the_bag_and_the_thread_goes_on(
        tmp_path: Path) -> None:
    """A bug in the writer (anything but BagError) used to end the writer thread silently:
    state stayed `recording` while the queue filled. It now fails the bag as a write error
    does: FAILED with the reason, later messages counted as dropped, a new start works."""
    import time

    recorder = Recorder(tmp_path)
    try:
        recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
        recorder.start({'ctsdr.trial_id': 'bug'})
        writer = recorder._writer
        assert writer is not None

        def broken(*_args, **_kwargs) -> None:
            raise RuntimeError('injected bug')
        writer.write = broken                        # type: ignore[method-assign]
        recorder.offer('/trial_events', STRING_CDR, 1_000_000_000)
        deadline = time.monotonic() + 10.0
        while recorder.state is not RecorderState.FAILED and time.monotonic() < deadline:
            time.sleep(0.01)
        assert recorder.state is RecorderState.FAILED
        assert recorder.error == 'unexpected RuntimeError in the writer: injected bug'
        assert recorder.counters.dropped['write_failed'] == 1
        recorder.offer('/trial_events', STRING_CDR, 2_000_000_000)
        assert recorder.counters.dropped['write_failed'] == 2
        assert recorder._thread.is_alive()
        recorder.start({'ctsdr.trial_id': 'after'})
        recorder.offer('/trial_events', STRING_CDR, 3_000_000_000)
        bag = recorder.stop()
        assert recorder.state is RecorderState.IDLE and bag is not None
    finally:
        recorder.close()
    with AnyReader([bag]) as reader:
        assert reader.message_count == 1


def test_a_start_while_recording_switches_bags_without_losing_a_message(tmp_path: Path) -> None:
    """`~/start` while a bag is open (autostart, then the trial's own start): the recorder
    used to go idle while it closed the old bag and opened the next, and every message in
    that window was `ignored while idle` (review: 55 of 800 at 200 Hz over two switches).
    Now each message offered is in exactly one of the bags."""
    import time

    recorder = Recorder(tmp_path)
    offered = 0
    done = threading.Event()

    def publish() -> None:
        nonlocal offered
        while not done.is_set():
            offered += 1
            recorder.offer('/trial_events', STRING_CDR, offered * 1_000_000)
            time.sleep(0.0005)      # ~2 kHz: the switches happen between messages

    try:
        recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
        bags = [recorder.start({'ctsdr.trial_id': 'switch'})]
        thread = threading.Thread(target=publish)
        thread.start()
        try:
            for _ in range(3):
                time.sleep(0.1)
                bags.append(recorder.start({'ctsdr.trial_id': 'switch'}))
        finally:
            done.set()
            thread.join()
        assert recorder.stop() == bags[-1]
    finally:
        recorder.close()
    assert recorder.counters.ignored_while_idle == 0
    assert sum(recorder.counters.dropped.values()) == 0, recorder.counters.dropped
    stamps: list[int] = []
    for bag in bags:
        with AnyReader([bag]) as reader:
            stamps += [timestamp for _, timestamp, _ in reader.messages()]
    assert offered > 0 and sorted(stamps) == [n * 1_000_000 for n in range(1, offered + 1)]


def _messages(bag: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, bytes) of every message, file by file in the bag's order."""
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _string(text: str) -> bytes:
    data = text.encode() + b'\x00'
    return b'\x00\x01\x00\x00' + len(data).to_bytes(4, 'little') + data


def test_latched_messages_open_every_bag_and_every_file_after_a_split(tmp_path: Path) -> None:
    """The tare, the interrogator's state and the plan are published once; a bag opened
    later held none of them (a replay showed no plan). The latest of each is kept, also
    while idle, and written first into each bag and each file of a split, at that file's
    start time with its original publish time."""
    import time

    from mcap.reader import make_reader
    recorder = Recorder(tmp_path)
    try:
        recorder.add_topic('/odisi_node/state', 'std_msgs/msg/String',
                           [make_qos(reliable=True, transient_local=True)], latched=True)
        recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
        recorder.offer('/odisi_node/state', _string('connecting'), 1_000, 500)
        recorder.offer('/odisi_node/state', _string('measuring'), 2_000, 1_500)  # idle: kept
        recorder.offer('/trial_events', _string('idle'), 3_000)                 # idle: not
        assert recorder.latched_kept == ['/odisi_node/state']
        before = time.time_ns()
        first = recorder.start({'ctsdr.trial_id': 'a'})
        assert before <= recorder.bag_started_ns <= time.time_ns()
        recorder.offer('/trial_events', _string('in a'), time.time_ns())
        assert recorder.split().name.endswith('_1.mcap')
        recorder.offer('/odisi_node/state', _string('stopped'), time.time_ns(), 7)
        second = recorder.start({'ctsdr.trial_id': 'b'})           # a switch
        assert recorder.stop() == second
        recorder.offer('/odisi_node/state', _string('idle again'), 9_000, 8_000)
        third = recorder.start({'ctsdr.trial_id': 'c'})
        recorder.stop()
    finally:
        recorder.close()
    assert recorder.counters.ignored_while_idle == 1
    messages = _messages(first)
    assert [(topic, raw) for topic, _, raw in messages] == [
        ('/odisi_node/state', _string('measuring')), ('/trial_events', _string('in a')),
        ('/odisi_node/state', _string('measuring')),     # the split's new file opens with it
        ('/odisi_node/state', _string('stopped'))]
    files = sorted(first.glob('*.mcap'))
    for path in files:                 # each file on its own holds the state, first
        with path.open('rb') as stream:
            records = list(make_reader(stream).iter_messages())
        channel, message = records[0][1], records[0][2]
        assert channel.topic == '/odisi_node/state' and message.data == _string('measuring')
        assert message.publish_time == 1_500 and message.log_time >= before
        assert message.log_time == min(m.log_time for _, _, m in records)
    assert [raw for _, _, raw in _messages(second)] == [_string('stopped')]
    assert [raw for _, _, raw in _messages(third)] == [_string('idle again')]


def test_a_subscription_history_from_before_the_recording_is_not_recorded(
        tmp_path: Path) -> None:
    """A subscription kept while idle hands its history over when served again at the
    start: what DDS received before the recording began is `ignored while idle`, except a
    latched topic's message, which opens the bag; a switch to the next bag loses nothing."""
    import time

    recorder = Recorder(tmp_path)
    try:
        recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
        recorder.add_topic('/tare', 'std_msgs/msg/String', [make_qos()], latched=True)
        before = time.time_ns()
        bag = recorder.start({'ctsdr.trial_id': 'a'})
        since = recorder.recording_since_ns
        recorder.offer('/trial_events', _string('old'), before - 10, received_ns=before - 10)
        recorder.offer('/tare', _string('old tare'), before - 5, 3, received_ns=before - 5)
        now = time.time_ns()
        recorder.offer('/trial_events', _string('new'), now, received_ns=now)
        switched = recorder.start({'ctsdr.trial_id': 'b'})
        assert recorder.recording_since_ns == since          # still the same recording
        late = time.time_ns()
        recorder.offer('/trial_events', _string('late'), late, received_ns=late)
        recorder.stop()
    finally:
        recorder.close()
    assert recorder.counters.ignored_while_idle == 1
    assert [(topic, t, raw) for topic, t, raw in _messages(bag)] == [
        ('/tare', since, _string('old tare')), ('/trial_events', now, _string('new'))]
    assert [raw for _, _, raw in _messages(switched)] == [_string('old tare'), _string('late')]


def test_autostart_records_every_topic_from_its_subscription_on(tmp_path: Path) -> None:
    """With autostart nobody waits for `~/start`'s answer: the bag opens first, so what a
    publisher known at start-up sends once it sees the subscription is all in the bag (a
    wait for the match there would drop what arrives meanwhile as from before the bag), and
    a transient-local history from before the node started is in it too."""
    import time

    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from ctsdr_bag.recorder_node import BagRecorderNode
    context = rclpy.Context()
    rclpy.init(context=context)
    peer = rclpy.create_node('autostart_peer', context=context)
    stream = peer.create_publisher(String, 'stream', QoSProfile(
        depth=200, reliability=ReliabilityPolicy.RELIABLE))
    events = peer.create_publisher(String, 'events', QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    events.publish(String(data='before the recorder'))
    sent: list[str] = []
    done = threading.Event()

    def publish() -> None:
        while stream.get_subscription_count() == 0 and not done.is_set():
            time.sleep(0.001)
        for i in range(100):            # from the moment the recorder subscribed
            sent.append(f'm{i}')
            stream.publish(String(data=sent[-1]))
            time.sleep(0.01)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    node = BagRecorderNode(context=context, parameter_overrides=[
        Parameter('output_folder', value=str(tmp_path / 'bags')),
        Parameter('topics', value=['stream', 'events']), Parameter('parameter_nodes',
                                                                   value=['none'])])
    try:
        thread.join(20.0)
        bag = node.recorder.bag_dir
        assert bag is not None and len(sent) == 100
        deadline = time.monotonic() + 10.0
        while sum(node.recorder.counters.received.values()) < 101 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        done.set()
        node.destroy_node()
        peer.destroy_node()
        rclpy.shutdown(context=context)
    texts = {'/stream': [], '/events': []}
    for topic, _, raw in _messages(bag):
        texts[topic].append(raw[8:].rstrip(b'\x00').decode())
    assert texts['/stream'] == sent
    assert texts['/events'] == ['before the recorder']


def test_a_topic_added_while_a_bag_opens_is_recorded_in_it(tmp_path: Path, monkeypatch) -> None:
    from ctsdr_bag import recorder as recorder_module
    recorder = Recorder(tmp_path)
    recorder.add_topic('/trial_events', 'std_msgs/msg/String', [make_qos()])
    adder = threading.Thread(target=lambda: recorder.add_topic(
        '/late', 'std_msgs/msg/String', [make_qos()]))
    original = recorder_module.BagWriter.add_topic

    def add_topic(self, topic, msgtype, qos):
        original(self, topic, msgtype, qos)
        if topic == '/trial_events' and not adder.is_alive():
            # the discovery thread adds a topic while start() goes through the list; it
            # must wait for the bag to be open (it did not: start() raised RuntimeError)
            adder.start()
            adder.join(0.3)
    monkeypatch.setattr(recorder_module.BagWriter, 'add_topic', add_topic)
    try:
        bag = recorder.start({'ctsdr.trial_id': 'R39-3'})
        adder.join(5.0)
        assert not adder.is_alive()
        recorder.offer('/late', STRING_CDR, 1_000_000_000)
        assert recorder.state is RecorderState.RECORDING, recorder.error
        assert recorder.stop() == bag
    finally:
        recorder.close()
    with AnyReader([bag]) as reader:
        assert {c.topic for c in reader.connections} == {'/trial_events', '/late'}
        assert reader.message_count == 1
