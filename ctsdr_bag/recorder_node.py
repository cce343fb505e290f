"""bag_recorder: record the suite's topics as stored bytes into crash-safe rosbag2 MCAP bags.

Thin node around `ctsdr_bag.recorder.Recorder` (docs/bags.md).
  in   every topic in `topics` that has a publisher (raw=True: bytes, never deserialized),
       subscribed with QoS adapted to what the publishers offer
  out  /diagnostics  diagnostic_msgs/DiagnosticArray: state, bag, error, counters
Services (std_srvs/Trigger): ~/start (new bag for the trial in the parameters),
~/stop, ~/split (next storage file of the same bag).
"""
from __future__ import annotations

import signal
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

from ctsdr_bag.errors import BagError
from ctsdr_bag.native_memory import keep_large_buffers_mapped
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
PARAMETER_NODES = ['odisi_node', 'shape_node', 'drive_node']
#: A message taken this long after DDS received it makes the report WARN: what a kill -9
#: can lose is the flush period plus this delay (docs/bags.md, "Crash safety").
INTAKE_WARN_MS = 1000.0


def _parameter_text(values) -> str:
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


class BagRecorderNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__('bag_recorder', **kwargs)

        def p(name, default, text, read_only=False):
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=text, read_only=read_only)).value

        self._topics = list(p('topics', SUITE_TOPICS, 'topics to record (relative names '
                              'resolve in this node\'s namespace)', True))
        folder = p('output_folder', 'bags', 'folder that receives one bag directory per '
                   'trial', True)
        autostart = p('autostart', True, 'start a bag when the node starts', True)
        p('trial_id', '', 'trial id; names the bag and goes into custom_data')
        p('tube', '', "tube of the trial, e.g. 'R39'")
        p('protocol', '', 'protocol of the trial (free text)')
        p('calibration_file', '', "calibration YAML in use ('' = the shipped paper one); its "
          'SHA-256 goes into the bag')
        p('notes', '', 'free text for the bag')
        self._parameter_nodes = list(p('parameter_nodes', PARAMETER_NODES,
                                       'nodes whose parameters are stored in the bag at start',
                                       True))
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
        discovery_s = p('discovery_period_s', 0.5, 'how often to look for new publishers [s]',
                        True)
        diag_s = p('diagnostics_period_s', 1.0, 'period of /diagnostics [s]', True)

        self.recorder = Recorder(folder, options=options,
                                 queue_limit_bytes=int(queue_mb) * 1024 * 1024,
                                 log=self.get_logger().info)
        self._recorded: dict[str, object] = {}
        self._parameter_clients: dict[str, AsyncParameterClient] = {}
        self._parameters_asked: set[str] = set()
        self._diag_pub = self.create_publisher(
            DiagnosticArray, '/diagnostics', QoSProfile(depth=10,
                                                        reliability=ReliabilityPolicy.RELIABLE))
        self.create_service(Trigger, '~/start', self._on_start)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/split', self._on_split)
        self._last_error_logged = ''
        self._window = (time.monotonic(), 0)
        # Subscriptions are served by a thread of their own, not the executor (on the
        # executor, with 22 subscriptions and the metadata writes, the recorder spent
        # ~1.8 ms of CPU per message in the simulated rig: docs/bags.md);
        # callbacks only offer() bytes, and timers, services and parameter replies stay on
        # the executor.
        self._served = SubscriptionServer(self, name='bag_recorder-subscriptions')
        self._intake_lock = threading.Lock()
        self._intake_max_ns = 0     # longest DDS receive -> offer() since the last report
        self._full_takes_reported = 0
        self._discover()
        self.create_timer(float(discovery_s), self._discover)
        self.create_timer(float(diag_s), self._publish_diagnostics)
        if autostart:
            self._start()
        self._served.start()

    # -- trials -----------------------------------------------------------------------------
    def _custom_data(self) -> dict[str, str]:
        g = lambda name: str(self.get_parameter(name).value)  # noqa: E731
        return trial_custom_data(trial_id=g('trial_id'), tube=g('tube'), protocol=g('protocol'),
                                 calibration_file=g('calibration_file'), notes=g('notes'),
                                 extra={'ctsdr.recorded_topics': ' '.join(self._topics)})

    def _start(self) -> tuple[bool, str]:
        try:
            bag = self.recorder.start(self._custom_data())
        except BagError as exc:
            self.get_logger().error(f'cannot start a bag: {exc}')
            return False, str(exc)
        self._parameters_asked = set()
        self._snapshot_parameters()
        return True, f'recording to {bag}'

    def _snapshot_parameters(self) -> None:
        """Ask each listed node, once per bag, for its parameters as soon as it is up.

        Called at start and on every discovery tick, so nodes started after the recorder
        (the demo starts shape_node per tube) are captured too; later changes are in the
        recorded /parameter_events.
        """
        if self.recorder.state is not RecorderState.RECORDING:
            return
        for name in self._parameter_nodes:
            if name in self._parameters_asked:
                continue
            client = self._parameter_clients.get(name)
            if client is None:
                client = self._parameter_clients[name] = AsyncParameterClient(self, name)
            if not client.services_are_ready():
                continue
            self._parameters_asked.add(name)
            bag = self.recorder.bag_dir

            def got_list(future, client=client, name=name, bag=bag):
                result = future.result()
                if result is None:
                    return
                names = list(result.result.names)
                client.get_parameters(names, callback=lambda f: self._store_parameters(
                    name, names, f, bag))
            client.list_parameters(callback=got_list)

    def _store_parameters(self, node: str, names: list[str], future, bag) -> None:
        result = future.result()
        if result is not None and bag == self.recorder.bag_dir:
            self.recorder.set_custom_data(f'ctsdr.parameters.{node}',
                                          _parameter_text(zip(names, result.values)))

    def _on_start(self, request, response):
        response.success, response.message = self._start()
        return response

    def _on_stop(self, request, response):
        bag = self.recorder.stop()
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
        try:
            path = self.recorder.split()
        except BagError as exc:
            response.success, response.message = False, str(exc)
        else:
            response.success, response.message = True, f'now writing {path}'
        return response

    # -- topics -----------------------------------------------------------------------------
    def _discover(self) -> None:
        self._snapshot_parameters()
        for topic in self._topics:
            name = self.resolve_topic_name(topic)
            if name in self._recorded:
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue
            msgtype = infos[0].topic_type
            try:
                cls = message_class(msgtype)
            except BagError as exc:
                self.get_logger().warning(f'{name}: {exc}', throttle_duration_sec=30.0)
                continue
            offered = [qos_from_rclpy(info.qos_profile) for info in infos]
            self.recorder.add_topic(name, msgtype, offered)
            recorder = self.recorder

            def on_message(raw: bytes, info, name=name, recorder=recorder) -> None:
                now = time.time_ns()
                received = info.get('received_timestamp') or now
                recorder.offer(name, raw, received, info.get('source_timestamp') or received)
                with self._intake_lock:
                    self._intake_max_ns = max(self._intake_max_ns, now - received)

            self._recorded[name] = self._served.add(
                cls, name, on_message, subscription_qos(offered, int(self._depth)),
                with_info=True)
            self.get_logger().info(f'recording {name} ({msgtype}, {len(infos)} publisher(s))')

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
        else:
            status.level, status.message = DiagnosticStatus.OK, 'recording'
        waiting = [t for t in self._topics if self.resolve_topic_name(t) not in self._recorded]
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
            'topics recorded': str(len(self._recorded)),
            'topics waiting for a publisher': ' '.join(waiting) or 'none',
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
