"""bag_recorder: record the suite's topics as stored bytes into crash-safe rosbag2 MCAP bags.

Thin node around `ctsdr_bag.recorder.Recorder` (docs/bags.md).
  in   every topic in `topics` that has a publisher (raw=True: bytes, never deserialized),
       subscribed with QoS adapted to what the publishers offer
  out  /diagnostics  diagnostic_msgs/DiagnosticArray: state, bag, error, counters
Services (std_srvs/Trigger): ~/start (new bag for the trial in the parameters; answers
once every publisher on the graph of a recorded topic is matched), ~/stop, ~/split (next
storage file of the same bag).

Idle, it costs almost nothing: a stream (a volatile topic) is subscribed only while a bag is
open, so DDS sends it nothing meanwhile; the latched topics stay subscribed and served, so
their latest message is kept for the next bag; other transient-local topics (event logs)
stay subscribed but parked (DDS keeps their history, Python never wakes; what they kept
is dropped at the start). The graph is looked at by jobs of the subscription thread, not
rclpy's executor, which while idle waits for service calls only.
"""
from __future__ import annotations

import signal
import threading
import time
from typing import Any, Iterable, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterEvent, ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.node import Node
from rclpy.qos import QoSCompatibility, QoSProfile, ReliabilityPolicy, qos_check_compatible
from rclpy.serialization import deserialize_message
from rosbags.interfaces import QosDurability
from std_srvs.srv import Trigger

from ctsdr_bag.errors import BagError
from ctsdr_bag.native_memory import keep_large_buffers_mapped
from ctsdr_bag.parameter_asks import ParameterAsks
from ctsdr_bag.provenance import trial_custom_data
from ctsdr_bag.recorder import Recorder, RecorderState
from ctsdr_bag.ros_types import message_class, qos_from_rclpy, subscription_qos
from ctsdr_bag.writer import WriterOptions
from ctsdr_shape.ros_node import SubscriptionServer, run

#: Everything the suite publishes (docs/bags.md); topics without a publisher are simply waited for.
SUITE_TOPICS = [
    'strain', 'tare', 'odisi_node/metadata', 'odisi_node/state', 'odisi_node/raw',
    'joint_states', 'drive_node/state', 'drive_node/raw_rx', 'shape', 'shape_fiber', 'tip',
    'planned_shape', 'tip_error', 'shape_error', '/diagnostics', 'trial_events',
    '/parameter_events',
]
#: The suite's state topics: published when the state changes, so a bag opened later would
#: otherwise hold none. Only those also in `topics` are recorded.
LATCHED_TOPICS = [
    'tare', 'odisi_node/metadata', 'odisi_node/state', 'drive_node/state', 'planned_shape',
    'supervisor/state', 'supervisor/tripped', 'sim_arm/state',
]
#: '*': every node on the graph that serves its parameters
PARAMETER_NODES = ['*']
#: A message taken this long after DDS received it makes the report WARN: what a kill -9
#: can lose is the flush period plus this delay (docs/bags.md, "Crash safety").
INTAKE_WARN_MS = 1000.0
#: While a bag is open: how often the graph is looked at for nodes to ask [s]
PARAMETER_PERIOD_S = 0.5
MATCH_POLL_S = 0.05


def _parameter_text(values: Iterable[tuple[str, Any]]) -> str:
    """ParameterValue list -> 'name: value' lines, the form `ros2 param dump` readers know."""
    lines = []
    for name, value in values:
        kind = value.type
        field = {ParameterType.PARAMETER_BOOL: 'bool_value',
                 ParameterType.PARAMETER_INTEGER: 'integer_value',
                 ParameterType.PARAMETER_DOUBLE: 'double_value',
                 ParameterType.PARAMETER_STRING: 'string_value',
                 ParameterType.PARAMETER_BYTE_ARRAY: 'byte_array_value',
                 ParameterType.PARAMETER_BOOL_ARRAY: 'bool_array_value',
                 ParameterType.PARAMETER_INTEGER_ARRAY: 'integer_array_value',
                 ParameterType.PARAMETER_DOUBLE_ARRAY: 'double_array_value',
                 ParameterType.PARAMETER_STRING_ARRAY: 'string_array_value'}.get(kind)
        text = repr(getattr(value, field)) if field else 'unset'
        if field and field.endswith('array_value'):
            text = repr(list(getattr(value, field)))
        lines.append(f'{name}: {text}')
    return '\n'.join(lines)


def parameters_key(node: str) -> str:
    """custom_data key of a node's parameters: `ctsdr.parameters.shape_node` for /shape_node,
    `ctsdr.parameters.lab/shape_node` for /lab/shape_node."""
    return 'ctsdr.parameters.' + node.lstrip('/')


class _Recorded(NamedTuple):
    """A recorded topic the node subscribes to now."""

    subscription: Any
    msgtype: str
    qos: QoSProfile
    latched: bool           # its latest message opens every bag (served also while idle)
    kept_idle: bool         # subscribed also while idle (latched, or transient-local)
    created_s: float        # time.monotonic() when subscribed


class BagRecorderNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__('bag_recorder', **kwargs)

        def p(name, default, text, read_only=False):
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=text, read_only=read_only)).value

        self._topics = list(p('topics', SUITE_TOPICS, 'topics to record (relative names '
                              'resolve in this node\'s namespace)', True))
        latched = list(p('latched_topics', LATCHED_TOPICS, 'of the recorded topics, those that '
                         'carry state: the latest message of each opens every bag and every '
                         'file after a split', True))
        folder = p('output_folder', 'bags', 'folder that receives one bag directory per '
                   'trial', True)
        autostart = p('autostart', True, 'start a bag when the node starts', True)
        p('trial_id', '', 'trial id; names the bag and goes into custom_data')
        p('tube', '', "tube of the trial, e.g. 'R39'")
        p('protocol', '', 'protocol of the trial (free text)')
        p('calibration_file', '', "calibration YAML in use ('' = the shipped paper one); its "
          'SHA-256 goes into the bag')
        p('notes', '', 'free text for the bag')
        self._parameter_nodes = set(p('parameter_nodes', PARAMETER_NODES,
                                      "nodes whose parameters are stored in each bag ('*': "
                                      'every node on the graph)', True))
        options = WriterOptions(
            flush_period_s=p('flush_period_s', 0.2, 'longest time a received message waits '
                             'before it is on disk [s] (bounds the loss after kill -9)', True),
            chunk_size_bytes=p('chunk_size_bytes', 4 * 1024 * 1024, 'MCAP chunk size cap '
                               '[bytes]', True),
            compression=p('compression', 'none', "MCAP chunk compression: none|lz4|zstd", True))
        queue_mb = p('queue_limit_mb', 512, 'memory for messages waiting for the disk [MiB]; '
                     'beyond it messages are dropped and counted', True)
        self._depth = p('subscription_depth', 100, 'keep-last depth of each subscription',
                        True)
        self._match_timeout_s = float(p('match_timeout_s', 5.0, 'longest time ~/start waits for '
                                        'the publishers of the recorded topics to match [s]',
                                        True))
        self._match_settle_s = float(p('match_settle_s', 0.5, 'how long a new subscription must '
                                       'have existed before ~/start answers [s] (its publishers '
                                       'match it a little later than it matches them)', True))
        discovery_s = p('discovery_period_s', 0.5, 'how often to look for new publishers [s]',
                        True)
        diag_s = p('diagnostics_period_s', 1.0, 'period of /diagnostics [s]', True)

        self.recorder = Recorder(folder, options=options,
                                 queue_limit_bytes=int(queue_mb) * 1024 * 1024,
                                 log=self.get_logger().info)
        self._latched = {self.resolve_topic_name(t) for t in latched}
        # the topics subscribed now, and those with publishers left unsubscribed (a stream
        # while idle, a type not installed) with the publisher count they had then
        self._recorded: dict[str, _Recorded] = {}
        self._skipped: dict[str, tuple[int, str]] = {}
        self._graph_lock = threading.RLock()   # _recorded, _skipped, _active
        self._active = False                   # a bag was started and not stopped since
        self._diag_pub = self.create_publisher(
            DiagnosticArray, '/diagnostics', QoSProfile(depth=10,
                                                        reliability=ReliabilityPolicy.RELIABLE))
        self.create_service(Trigger, '~/start', self._on_start)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/split', self._on_split)
        self._last_error_logged = ''
        self._window = (time.monotonic(), 0)
        # Subscriptions and the periodic jobs (discovery, diagnostics) are served by a
        # thread of their own, not the executor (on the executor, with 22 subscriptions and
        # the metadata writes, the recorder spent ~1.8 ms of CPU per message in the
        # simulated rig, and each timer wake ~1 ms: docs/bags.md); callbacks only offer()
        # bytes. Services and the parameter clients stay on the executor.
        self._served = SubscriptionServer(self, name='bag_recorder-subscriptions')
        self._intake_lock = threading.Lock()
        self._intake_max_ns = 0     # longest DDS receive -> offer() since the last report
        self._full_takes_reported = 0
        # parameters of the rig's nodes, asked per bag (ctsdr_bag.parameter_asks)
        self._asks = ParameterAsks()
        self._parameter_clients: dict[str, tuple[Any, Any]] = {}
        self._pending: dict[str, tuple[Any, Any]] = {}      # node -> (client, future)
        self._announced: set[str] = set()                  # from /parameter_events
        self._announced_lock = threading.Lock()
        # replaced, never mutated: the diagnostics job reads them on the subscription thread
        self._parameters_stored: frozenset[str] = frozenset()
        self._parameters_unanswered: tuple[str, ...] = ()
        self._parameter_timer = self.create_timer(PARAMETER_PERIOD_S, self._ask_parameters)
        self._parameter_timer.cancel()                     # runs while a bag is open
        self._served.every(float(discovery_s), self._discover_job)
        self._served.every(float(diag_s), self._publish_diagnostics)
        if autostart:
            # the bag first: what is discovered then (a transient-local history too) is in it
            self._start(answering=False)
        else:
            with self._graph_lock:
                self._discover()
        self._served.start()

    # -- trials -----------------------------------------------------------------------------
    def _custom_data(self) -> dict[str, str]:
        g = lambda name: str(self.get_parameter(name).value)  # noqa: E731
        own = _parameter_text((name, param.get_parameter_value())
                              for name, param in sorted(self._parameters.items()))
        return trial_custom_data(trial_id=g('trial_id'), tube=g('tube'), protocol=g('protocol'),
                                 calibration_file=g('calibration_file'), notes=g('notes'),
                                 extra={'ctsdr.recorded_topics': ' '.join(self._topics),
                                        parameters_key(self.get_fully_qualified_name()): own})

    def _start(self, *, answering: bool = True) -> tuple[bool, str]:
        """Subscribe every recorded topic that has publishers, wait until they all match,
        then open the bag: once this returns success, whatever those publishers publish
        is recorded (docs/bags.md, "What ~/start guarantees").

        Not `answering` (autostart, as the node starts): nobody waits for that guarantee,
        so the bag opens first and each topic is recorded from its subscription on (a
        wait for the match would only drop what arrives meanwhile)."""
        with self._graph_lock:
            was_active, self._active = self._active, True
            if answering:
                self._discover()
        if answering:
            unmatched = self._wait_matched(time.monotonic() + self._match_timeout_s)
            if unmatched:
                text = (f'not started: publishers not matched within '
                        f'{self._match_timeout_s:g} s: ' + ', '.join(unmatched))
                self.get_logger().error(text)
                if not was_active:
                    self._go_idle()
                return False, text
        try:
            bag = self.recorder.start(self._custom_data())
        except BagError as exc:
            self.get_logger().error(f'cannot start a bag: {exc}')
            if answering and not was_active:
                self._go_idle()
            return False, str(exc)
        with self._graph_lock:
            if not answering:
                self._discover()
            self._served.serve(r.subscription for r in self._recorded.values())
        self._begin_parameters()
        return True, f'recording to {bag}'

    def _wait_matched(self, deadline_s: float) -> list[str]:
        """Until every recorded topic's subscription has matched all the publishers on the
        graph that it can match (same type, compatible QoS) and exists for the settle time;
        the ones still missing at the deadline, as text."""
        while True:
            missing = []
            now = time.monotonic()
            with self._graph_lock:
                recorded = list(self._recorded.items())
            for name, rec in recorded:
                expected = self.count_publishers(name)
                matched = rec.subscription.get_publisher_count()
                if matched < expected:      # which of them can it match at all?
                    expected = sum(
                        1 for info in self.get_publishers_info_by_topic(name)
                        if info.topic_type == rec.msgtype and qos_check_compatible(
                            info.qos_profile, rec.qos)[0] != QoSCompatibility.ERROR)
                if matched < expected or (expected and now - rec.created_s < self._match_settle_s):
                    missing.append(f'{name} ({matched} of {expected} publishers)')
            if not missing or now >= deadline_s:
                return missing
            time.sleep(MATCH_POLL_S)

    def _go_idle(self) -> None:
        """No bag: streams unsubscribed, transient-local event logs parked, latched served."""
        with self._graph_lock:
            self._active = False
            for name, rec in list(self._recorded.items()):
                if not rec.kept_idle:
                    del self._recorded[name]
                    self._served.remove(rec.subscription)
            self._served.park(r.subscription for r in self._recorded.values() if not r.latched)
            self._skipped.clear()
        self._parameter_timer.cancel()
        for node in list(self._pending):
            self._drop_pending(node)

    def _on_start(self, request, response):
        response.success, response.message = self._start()
        return response

    def _on_stop(self, request, response):
        # what DDS received before the request is in the bag: the thread takes it first
        self._served.flush()
        bag = self.recorder.stop()
        self._go_idle()
        if bag is None:
            response.success, response.message = False, 'not recording'
        elif self.recorder.state is RecorderState.FAILED:
            # summary or metadata.yaml not written: `ctsdr bag recover` completes the bag
            response.success = False
            response.message = f'closing {bag} failed: {self.recorder.error}'
        else:
            response.success, response.message = True, f'closed {bag}'
        return response

    def _on_split(self, request, response):
        self._served.flush()        # what came before the request goes to the old file
        try:
            path = self.recorder.split()
        except BagError as exc:
            response.success, response.message = False, str(exc)
        else:
            response.success, response.message = True, f'now writing {path}'
        return response

    # -- parameters of the rig's nodes --------------------------------------------------------
    def _begin_parameters(self) -> None:
        for node in self._asks.begin():
            self._drop_pending(node)
        self._parameters_stored, self._parameters_unanswered = frozenset(), ()
        self._parameter_timer.reset()
        self._ask_parameters()

    def _parameter_candidates(self) -> list[str]:
        """Full names of the nodes on the graph whose parameters this bag stores."""
        own = self.get_fully_qualified_name()
        names = []
        for name, namespace in self.get_node_names_and_namespaces():
            full = f'{namespace.rstrip("/")}/{name}'
            if name.startswith('_') or full == own:
                continue        # hidden (the ros2 CLI daemon) or ourselves (in custom_data)
            if '*' in self._parameter_nodes or {name, full} & self._parameter_nodes:
                names.append(full)
        return names

    def _ask_parameters(self) -> None:
        """Executor timer while a bag is open: which nodes to ask, which requests to drop."""
        if not self._active:
            return
        ready = []
        for node in self._parameter_candidates():
            clients = self._parameter_clients.get(node)
            if clients is None:
                clients = self._parameter_clients[node] = (
                    self.create_client(ListParameters, f'{node}/list_parameters'),
                    self.create_client(GetParameters, f'{node}/get_parameters'))
            if all(c.service_is_ready() for c in clients):
                ready.append(node)
        for node in self._asks.ready(ready):
            self._drop_pending(node)
        with self._announced_lock:
            announced, self._announced = self._announced, set()
        for node in announced:
            self._asks.announced(node)
        step = self._asks.step()
        for node in step.abandon:
            self._drop_pending(node)
        for node in step.failed:
            self.get_logger().warning(f'{node} did not answer for its parameters '
                                      f'({self._asks.options.attempts} requests); the bag '
                                      'has none of them')
        self._parameters_unanswered = tuple(self._asks.unanswered)
        for node, token in step.ask:
            self._request_names(node, token)

    def _request_names(self, node: str, token: int) -> None:
        client = self._parameter_clients[node][0]
        future = client.call_async(ListParameters.Request(
            depth=ListParameters.Request.DEPTH_RECURSIVE))
        self._pending[node] = (client, future)
        future.add_done_callback(lambda f: self._got_names(node, token, f))

    def _got_names(self, node: str, token: int, future) -> None:
        if self._pending.get(node, (None, None))[1] is not future:
            return                                  # dropped meanwhile: a late answer
        names = list(future.result().result.names)
        client = self._parameter_clients[node][1]
        values = client.call_async(GetParameters.Request(names=names))
        self._pending[node] = (client, values)
        values.add_done_callback(lambda f: self._got_values(node, token, names, f))

    def _got_values(self, node: str, token: int, names: list[str], future) -> None:
        if self._pending.get(node, (None, None))[1] is not future:
            return
        del self._pending[node]
        if not self._asks.answered(node, token) or not self._active:
            return
        self.recorder.set_custom_data(parameters_key(node),
                                      _parameter_text(zip(names, future.result().values)))
        self._parameters_stored = self._parameters_stored | {node}

    def _drop_pending(self, node: str) -> None:
        client, future = self._pending.pop(node, (None, None))
        if client is not None:
            client.remove_pending_request(future)

    def _note_parameter_event(self, raw: bytes) -> None:
        """From the recorded /parameter_events: a node that declares parameters is starting
        (or restarting): ask it again."""
        event = deserialize_message(raw, ParameterEvent)
        if event.new_parameters and event.node != self.get_fully_qualified_name():
            with self._announced_lock:
                self._announced.add(event.node)

    # -- topics -----------------------------------------------------------------------------
    def _discover_job(self) -> None:
        with self._graph_lock:
            self._discover()

    def _discover(self) -> None:
        """Subscribe what is to be subscribed now (caller holds _graph_lock). While idle a
        stream is only counted; its publishers' QoS is looked up again when that count
        changes, so an idle look at the graph is one count per topic."""
        recording = self._active
        for topic in self._topics:
            name = self.resolve_topic_name(topic)
            if name in self._recorded:
                continue
            count = self.count_publishers(name)
            if count == 0:
                self._skipped.pop(name, None)
                continue
            skipped = self._skipped.get(name)
            if skipped is not None and skipped[0] == count and (
                    not recording or skipped[1] == 'type'):
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue
            msgtype = infos[0].topic_type
            infos = [info for info in infos if info.topic_type == msgtype]
            try:
                cls = message_class(msgtype)
            except BagError as exc:
                self.get_logger().warning(f'{name}: {exc}', throttle_duration_sec=30.0)
                self._skipped[name] = (count, 'type')
                continue
            offered = [qos_from_rclpy(info.qos_profile) for info in infos]
            latched = name in self._latched
            kept_idle = latched or all(q.durability == QosDurability.TRANSIENT_LOCAL
                                       for q in offered)
            if not recording and not kept_idle:
                self._skipped[name] = (count, 'stream')
                continue
            self._subscribe(name, msgtype, cls, offered, latched=latched, kept_idle=kept_idle,
                            parked=not recording and not latched)
            self.get_logger().info(f'recording {name} ({msgtype}, {len(infos)} publisher(s)'
                                   f'{", latched" if latched else ""})')

    def _subscribe(self, name: str, msgtype: str, cls: Any, offered: list, *, latched: bool,
                   kept_idle: bool, parked: bool) -> None:
        qos = subscription_qos(offered, int(self._depth))
        self.recorder.add_topic(name, msgtype, offered, latched=latched)
        recorder = self.recorder
        parameter_events = name == '/parameter_events'

        def on_message(raw: bytes, info) -> None:
            now = time.time_ns()
            received = info.get('received_timestamp') or now
            recorder.offer(name, raw, received, info.get('source_timestamp') or received,
                           received_ns=received)
            if received >= recorder.recording_since_ns:    # not an idle history
                with self._intake_lock:
                    self._intake_max_ns = max(self._intake_max_ns, now - received)
            if parameter_events:
                self._note_parameter_event(raw)

        subscription = self._served.add(cls, name, on_message, qos, with_info=True,
                                        parked=parked)
        self._recorded[name] = _Recorded(subscription, msgtype, qos, latched, kept_idle,
                                         time.monotonic())
        self._skipped.pop(name, None)

    # -- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        rec = self.recorder
        counters = rec.counters
        received, written = sum(counters.received.values()), sum(counters.written.values())
        dropped = sum(counters.dropped.values())
        now = time.monotonic()
        started, written_before = self._window
        rate = (written - written_before) / max(now - started, 1e-9)
        self._window = (now, written)
        with self._intake_lock:
            intake_ms, self._intake_max_ns = self._intake_max_ns / 1e6, 0
        served = self._served
        full_takes = served.full_takes
        new_full_takes, self._full_takes_reported = (full_takes - self._full_takes_reported,
                                                     full_takes)
        unanswered = list(self._parameters_unanswered) if self._active else []
        status = DiagnosticStatus(name=f'{self.get_name()}: recording',
                                  hardware_id=str(rec.folder))
        if served.error:
            status.level = DiagnosticStatus.ERROR
            status.message = f'not receiving: the subscription thread ended ({served.error})'
        elif rec.state is RecorderState.FAILED:
            status.level, status.message = DiagnosticStatus.ERROR, f'not recording: {rec.error}'
            if rec.error != self._last_error_logged:
                self.get_logger().error(f'recording failed: {rec.error}')
                self._last_error_logged = rec.error
        elif rec.state is RecorderState.IDLE:
            status.level, status.message = DiagnosticStatus.OK, 'idle (call ~/start)'
        elif dropped:
            status.level, status.message = DiagnosticStatus.WARN, f'recording, {dropped} dropped'
        elif intake_ms > INTAKE_WARN_MS:
            status.level = DiagnosticStatus.WARN
            status.message = f'recording, {intake_ms:.0f} ms behind the topics'
        elif new_full_takes:
            # the intake delay cannot show this: what DDS kept is at most depth messages old
            status.level = DiagnosticStatus.WARN
            status.message = (f'recording, behind the topics: a subscription history was full '
                              f'{new_full_takes} time(s); older messages may be lost')
        elif unanswered:
            status.level = DiagnosticStatus.WARN
            status.message = f'recording, no parameters of {" ".join(unanswered)} (no answer)'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'recording'
        with self._graph_lock:
            recorded = len(self._recorded)
        # as this node's graph sees them now: a topic not listed here is subscribed by the
        # next ~/start (or is being recorded)
        waiting = [t for t in self._topics if self.count_publishers(self.resolve_topic_name(t)) == 0]
        values = {
            'state': rec.state.value,
            'bag': str(rec.bag_dir or ''),
            'error': rec.error or 'none',
            'received': str(received),
            'written': str(written),
            'dropped': str(dropped),
            'write rate [msg/s]': f'{rate:.1f}',
            'queued [bytes]': str(rec.queue_bytes),
            'queued max [bytes]': str(counters.max_queue_bytes),
            'ignored while idle': str(counters.ignored_while_idle),
            'intake delay max [ms]': f'{intake_ms:.1f}',
            'callback failures': str(served.failures),
            'history full': str(full_takes),
            'topics recorded': str(recorded),
            'topics waiting for a publisher': ' '.join(waiting) or 'none',
            'latched kept': ' '.join(rec.latched_kept) or 'none',
            'latched repeated': str(counters.latched_repeated),
            'parameters stored': ' '.join(sorted(self._parameters_stored)) or 'none',
            'parameters not answered': ' '.join(unanswered) or 'none',
        }
        for reason, count in sorted(counters.dropped.items()):
            values[f'dropped {reason}'] = str(count)
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def destroy_node(self) -> None:
        # SIGINT/SIGTERM end up here through `run`: the bag gets its summary and metadata
        # (after the last message in flight has been offered).
        self._served.stop()
        self.recorder.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    # A file-size limit must become an error we report, not a signal that kills the recorder.
    if hasattr(signal, 'SIGXFSZ'):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    # 310 KiB messages would otherwise fragment the heap for good (native_memory.py).
    keep_large_buffers_mapped()
    return run(BagRecorderNode, 'bag_recorder', (BagError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
