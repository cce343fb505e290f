"""bag_recorder between trials over real DDS: what a bag holds from its first moment, the
rig's parameters, what ~/start guarantees, and what the recorder costs while idle.

Two recorder processes serve the module (each test measures something else): `rig` has
the suite's default topics and asks every node for its parameters; `late` looks at the
graph only every 30 s, so that what it records of a publisher made just before `~/start`
is what `~/start` itself subscribed and matched.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import pytest
from bag_helpers import header_stamp_ns, read_topic, start_recorder, stop, wait_for
from conftest import next_domain_id
from ros_helpers import ServiceClients

from ctsdr_bag.layout import read_metadata

pytestmark = pytest.mark.slow


class Rig(NamedTuple):
    env: dict[str, str]
    node: Any
    executor: Any
    folder: Path
    recorder: subprocess.Popen
    log: Path
    services: ServiceClients

    def spin(self, condition, timeout_s: float) -> bool:
        return wait_for(condition, timeout_s,
                        spin=lambda t: self.executor.spin_once(timeout_sec=t))

    def call(self, service: str) -> tuple[bool, str]:
        from std_srvs.srv import Trigger
        answer = self.services.call(Trigger, f'/bag_recorder/{service}', timeout_s=30.0)
        return answer.success, answer.message

    def start(self) -> Path:
        ok, text = self.call('start')
        assert ok and text.startswith('recording to '), (text, self.log.read_text())
        return Path(text[len('recording to '):])

    def report(self, timeout_s: float, predicate=lambda values: True) -> dict[str, str]:
        """The values of the first bag_recorder report that meets `predicate` ({} if none)."""
        from diagnostic_msgs.msg import DiagnosticArray
        seen: list[dict[str, str]] = []
        sub = self.node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: seen.extend(
            {kv.key: kv.value for kv in s.values} for s in m.status
            if s.name.startswith('bag_recorder')), 10)
        try:
            self.spin(lambda: any(predicate(v) for v in seen), timeout_s)
            return next((v for v in seen if predicate(v)), {})
        finally:
            self.node.destroy_subscription(sub)


def _rig(tmp_path_factory, name: str, extra: dict[str, str]) -> Iterator[Rig]:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger
    domain = next_domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node(f'{name}_peer', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    base = tmp_path_factory.mktemp(name)
    log = base / 'recorder.log'
    proc = start_recorder(env, base / 'bags', log=log, extra={'autostart': 'false', **extra})
    services = ServiceClients(node, executor, [(Trigger, f'/bag_recorder/{s}')
                                              for s in ('start', 'stop', 'split')])
    try:
        yield Rig(env, node, executor, base / 'bags', proc, log, services)
    finally:
        assert stop(proc) == 0, log.read_text()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.fixture(scope='module')
def rig(tmp_path_factory) -> Iterator[Rig]:
    yield from _rig(tmp_path_factory, 'rig', {'parameter_nodes': "['*']"})


@pytest.fixture(scope='module')
def late(tmp_path_factory) -> Iterator[Rig]:
    yield from _rig(tmp_path_factory, 'late', {'topics': "['strain']",
                                               'discovery_period_s': '30.0'})


def _file_messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    """(topic, log time, publish time, bytes) of one storage file, in file order."""
    from mcap.reader import make_reader
    with path.open('rb') as stream:
        return [(channel.topic, m.log_time, m.publish_time, m.data)
                for _, channel, m in make_reader(stream).iter_messages(log_time_order=False)]


def test_latched_state_opens_the_bag_and_every_file_after_a_split(rig: Rig) -> None:
    """The tare, the interrogator's metadata and state, the plan and the drive's state are
    published when they change; every trial bag held none of them (a replay showed no
    plan, `ctsdr export` wrote an empty planned shape). Each storage file now begins with
    the latest of each, at the file's start time, with its original publish time; a
    transient-local event log's history from before the start is not in the bag."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String

    from ctsdr_bag.bench import _path_msg
    from ctsdr_shape.strain_msg import frame_to_msg
    from bag_helpers import strain_frame
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    events_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node = rig.node
    state = {'/tare': (PointCloud2, frame_to_msg(strain_frame(460, 1_000_000_000)), latched),
             '/odisi_node/state': (String, String(data='measuring'), latched),
             '/odisi_node/metadata': (String, String(data='{"gauges": 460}'), latched),
             '/planned_shape': (PathMsg, _path_msg(), latched),
             # volatile, as drive_node publishes it: kept since the recorder subscribed
             '/drive_node/state': (String, String(data='IDLE'), QoSProfile(
                 depth=10, reliability=ReliabilityPolicy.RELIABLE))}
    publishers = {topic: node.create_publisher(cls, topic, qos)
                  for topic, (cls, _, qos) in state.items()}
    events = node.create_publisher(String, '/trial_events', events_qos)
    sent = {}
    for topic, (_, msg, qos) in state.items():
        if qos.durability == DurabilityPolicy.VOLATILE:
            assert rig.spin(lambda p=publishers[topic]: p.get_subscription_count() > 0, 20.0)
        sent[topic] = serialize_message(msg)
        publishers[topic].publish(sent[topic])
    events.publish(String(data='an event of no trial'))
    published_ns = time.time_ns()
    assert rig.spin(lambda: all(p.get_subscription_count() > 0 for p in publishers.values())
                    and events.get_subscription_count() > 0, 20.0)
    # kept in memory while idle (the old recorder has no such report: then this just waits)
    kept = rig.report(10.0, lambda v: len(v.get('latched kept', '').split()) == len(state))
    bag = rig.start()
    events.publish(String(data='trial_start'))
    ok, _ = rig.call('split')
    assert ok
    events.publish(String(data='trial_end'))
    assert events.wait_for_all_acked()
    assert rig.call('stop')[0]
    print(f'\nkept while idle: {kept.get("latched kept")}')
    files = sorted(bag.glob('*.mcap'))
    assert len(files) == 2
    for path in files:
        messages = _file_messages(path)
        first = messages[:len(state)]
        assert sorted(topic for topic, *_ in first) == sorted(state), (path.name, messages)
        start_ns = first[0][1]
        for topic, log_ns, publish_ns, data in first:
            assert log_ns == start_ns and publish_ns <= published_ns
            assert data[:len(sent[topic])] == sent[topic]            # rmw pads to 4 bytes
        assert all(log_ns >= start_ns for _, log_ns, _, _ in messages)
    texts = [raw[8:].rstrip(b'\x00') for _, raw in read_topic(bag, '/trial_events')]
    assert texts == [b'trial_start', b'trial_end']
    counts = {t: r.message_count for t, r in read_metadata(bag).topics.items()}
    assert all(counts[topic] == 2 for topic in state), counts


PARAMETER_NODE = '''
import sys, threading
import rclpy
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rcl_interfaces.srv import GetParameters, ListParameters

name, radius, deaf = sys.argv[1], float(sys.argv[2]), sys.argv[3] == 'deaf'
rclpy.init()
node = rclpy.create_node(name, start_parameter_services=not deaf)
node.declare_parameter('radius_m', radius)
if deaf:
    # its own parameter services, which never answer the first request: as a response
    # Fast DDS drops (the server had not matched the client's response reader yet)
    never, asked = threading.Event(), []
    group = ReentrantCallbackGroup()

    def list_parameters(request, response):
        asked.append(1)
        if len(asked) == 1:
            never.wait()
        response.result = node.list_parameters(list(request.prefixes), request.depth)
        return response

    def get_parameters(request, response):
        response.values = [node.get_parameter(n).get_parameter_value() for n in request.names]
        return response
    node.create_service(ListParameters, '~/list_parameters', list_parameters,
                        callback_group=group)
    node.create_service(GetParameters, '~/get_parameters', get_parameters, callback_group=group)
executor = MultiThreadedExecutor(num_threads=3)
executor.add_node(node)
try:
    executor.spin()
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''


def _parameter_node(rig: Rig, name: str, radius_m: float, mode: str = 'normal'):
    return subprocess.Popen([sys.executable, '-c', PARAMETER_NODE, name, repr(radius_m), mode],
                            env=rig.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stored(rig: Rig, bag: Path, key: str, text: str, timeout_s: float) -> bool:
    """Until metadata.yaml's custom_data[key] holds `text` (the recorder writes it there as
    soon as an answer comes), spinning our node so that it answers for itself."""
    def holds() -> bool:
        try:
            return text in read_metadata(bag).custom_data.get(key, '')
        except Exception:  # noqa: BLE001 - a metadata.yaml being replaced: look again
            return False
    return rig.spin(holds, timeout_s)


def test_parameters_of_every_node_on_the_graph_and_of_a_restarted_one(rig: Rig) -> None:
    """custom_data held the parameters of a fixed list of nodes only (none of shape_world
    or of the recorder itself). Every node on the graph is asked, the recorder's own are
    stored, and a node restarted during the bag is asked again: its new ones replace them."""
    probe = _parameter_node(rig, 'probe_params', 0.039)
    try:
        assert rig.spin(lambda: ('probe_params', '/') in rig.node.get_node_names_and_namespaces(),
                        30.0)
        bag = rig.start()
        key = 'ctsdr.parameters.probe_params'
        assert _stored(rig, bag, key, 'radius_m: 0.039', 30.0), read_metadata(bag).custom_data
        probe.send_signal(signal.SIGINT)
        probe.wait(20)
        probe = _parameter_node(rig, 'probe_params', 0.046)
        assert _stored(rig, bag, key, 'radius_m: 0.046', 30.0), read_metadata(bag).custom_data
        assert _stored(rig, bag, 'ctsdr.parameters.rig_peer', 'use_sim_time: False', 30.0)
        assert rig.call('stop')[0]
    finally:
        stop(probe)
    custom = read_metadata(bag).custom_data
    own = custom.get('ctsdr.parameters.bag_recorder', '')
    assert "parameter_nodes: ['*']" in own and "trial_id: 'test'" in own, sorted(custom)
    assert 'radius_m: 0.046' in custom['ctsdr.parameters.probe_params']


def test_a_parameter_request_left_unanswered_is_asked_again(rig: Rig) -> None:
    """A response Fast DDS drops is never answered; the recorder asked once per bag and a
    restarted mock_odisi's parameters were missing now and then. It asks again after a
    timeout (bounded attempts) and gets them."""
    deaf = _parameter_node(rig, 'probe_deaf', 0.041, 'deaf')
    try:
        assert rig.spin(lambda: ('probe_deaf', '/') in rig.node.get_node_names_and_namespaces(),
                        30.0)
        started = time.monotonic()
        bag = rig.start()
        assert _stored(rig, bag, 'ctsdr.parameters.probe_deaf', 'radius_m: 0.041', 40.0), \
            read_metadata(bag).custom_data
        print(f'\nparameters of a node that ignored the first request stored '
              f'{time.monotonic() - started:.1f} s after ~/start')
        assert rig.call('stop')[0]
    finally:
        stop(deaf, signal.SIGKILL)        # a thread of it waits for ever


@pytest.mark.parametrize('gauges, rate_hz', [(460, 250.0), (25_800, 31.25)])
def test_everything_published_after_start_answered_is_in_the_bag(late: Rig, gauges: int,
                                                                 rate_hz: float) -> None:
    """A client that publishes once `~/start` returned success must find every message in
    the bag: the publisher below is made just before the start and publishes all along,
    and this recorder looks at the graph by itself only every 30 s, so `~/start` must
    subscribe to it and wait for the match before it answers (it used to answer at once and
    subscribe at its next look, losing what came in between)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2

    from ctsdr_shape.strain_msg import frame_to_msg, set_stamp_ns
    from bag_helpers import strain_frame
    node = late.node
    pub = node.create_publisher(PointCloud2, 'strain', QoSProfile(
        depth=max(100, int(4 * rate_hz)), reliability=ReliabilityPolicy.RELIABLE))
    msg = frame_to_msg(strain_frame(gauges, 0))
    sent: list[int] = []
    done = threading.Event()

    def publish() -> None:
        period, start, i = 1.0 / rate_hz, time.monotonic(), 0
        while not done.is_set():
            delay = start + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp = time.time_ns()
            set_stamp_ns(msg.header.stamp, stamp)
            pub.publish(serialize_message(msg))
            sent.append(stamp)
            i += 1

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        # the recorder's graph shows the publisher (its report counts the graph's
        # publishers; the old recorder listed a topic until it subscribed: this waits)
        late.report(5.0, lambda v: 'strain' not in v.get('topics waiting for a publisher',
                                                         'strain').split())
        bag = late.start()
        answered = time.time_ns()
        assert late.spin(lambda: time.time_ns() - answered > 2e9, 5.0)
    finally:
        done.set()
        thread.join()
    assert pub.wait_for_all_acked()
    assert late.call('stop')[0]
    node.destroy_publisher(pub)      # the next case's publisher is a new one again
    after = [stamp for stamp in sent if stamp > answered]
    recorded = {header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')}
    missing = [stamp for stamp in after if stamp not in recorded]
    print(f'\n{gauges} gauges at {rate_hz} Hz: {len(missing)} of {len(after)} messages '
          f'published after ~/start answered missing; {len(recorded) - len(after) + len(missing)}'
          ' from before the answer recorded')
    assert after and not missing


def test_the_idle_recorder_costs_almost_nothing(rig: Rig) -> None:
    """Idle, the recorder took every message of its ~150 msg/s of streams in the rig at rest
    and dropped it: 3.8-8.6 % of a core. A stream is not subscribed while idle, so DDS sends
    it nothing. Measured with this box's load beside it, the bound is generous (measured
    0.2-0.8 %); it still fails the recorder that took and dropped everything (~3.8 %)."""
    from ctsdr_bag.bench import _cpu_s, publish_for, rig_at_rest_streams
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    streams = rig_at_rest_streams()
    assert rig.recorder.poll() is None, rig.log.read_text()
    publishers = [rig.node.create_publisher(cls, topic, QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
        else ReliabilityPolicy.BEST_EFFORT)) for topic, cls, _, _, reliable in streams]
    try:
        publish_for(streams, publishers, 2.0)        # discovered, matched where it matches
        before, started = _cpu_s(rig.recorder.pid), time.monotonic()
        publish_for(streams, publishers, 10.0)
        share = (_cpu_s(rig.recorder.pid) - before) / (time.monotonic() - started)
        readers = [pub.get_subscription_count() for pub in publishers]
        assert rig.recorder.poll() is None, rig.log.read_text()
    finally:
        for pub in publishers:
            rig.node.destroy_publisher(pub)
    rate = sum(rate for _, _, _, rate, _ in streams)
    print(f'\nidle bag_recorder with {rate:.0f} msg/s on its topics: {100 * share:.2f} % of a '
          f'core (load average {os.getloadavg()[0]:.1f}); readers per stream {readers}')
    assert share < 0.02
