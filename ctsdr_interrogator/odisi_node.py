"""odisi_node: ROS 2 client of the Luna ODiSI streaming protocol (thin node).

Wires `OdisiSession` (protocol and policies) and `TcpClient` (reader thread with
capped reconnect backoff) to topics. Topics (relative names, remappable):

- `strain` (sensor_msgs/PointCloud2, strain message contract), one per channel:
  `strain` when one channel is configured, `ch<N>/strain` for several.
  QoS: reliable, keep-last `strain_qos_depth` (500: 16 s at 31.25 Hz, 0.5 s at
  1000 Hz, 1.9x the furthest behind `ctsdr bench` measured the chain there), volatile.
  Reliable so a recorder or shape node that keeps up never loses a sample to a
  dropped UDP fragment (a 25,800-gauge frame is ~310 KB on the wire); the depth
  lets a briefly slow subscriber catch up instead of losing frames; keep-last
  (not keep-all) bounds memory if one stalls for good. Best-effort subscribers
  still match.
- `tare` / `ch<N>/tare` (PointCloud2, latched): the instrument's tare per channel.
- `~/metadata` (std_msgs/String, latched): the latest metadata JSON as received.
- `~/state` (std_msgs/String, latched): disconnected | connected | acknowledged |
  stopped | measuring | other.
- `~/raw` (std_msgs/UInt8MultiArray, optional, `publish_raw`): every frame's exact
  bytes (JSON, CRLF, checksum) so a bag can be re-parsed later.
- `/diagnostics` (diagnostic_msgs/DiagnosticArray): link, rate, gaps, drops by
  reason, checksum mismatches, parse time, with the instrument's product and
  serial number as hardware id.
"""
from __future__ import annotations

import array
import collections
import dataclasses
import functools
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String, UInt8MultiArray

from ctsdr_interrogator.checksum import VARIANTS, ChecksumMode, Coverage
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_shape.health import FrameHealth, HealthReport, Level, summarize_ms, worst
from ctsdr_shape.ros_node import declare, diagnostic_status, run
from ctsdr_interrogator.session import (Event, IdentityEvent, LinkState, MetadataEvent,
                                        NotMeasuringPolicy, OdisiSession, RawFrameEvent,
                                        SessionConfig, StateEvent, StrainEvent, TareEvent)
from ctsdr_interrogator.topics import channel_frame_id, channel_topic
from ctsdr_interrogator.transport import TcpClient, TcpClientConfig
from ctsdr_shape.strain_msg import frame_to_msg, serialize_frame

# A policy, not a fault: View-mode data is reported through the link state instead.
_NOT_REFUSALS = {'not_measuring'}

LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def strain_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def _choice(value: str, enum_type, name: str):
    try:
        return enum_type(value)
    except ValueError:
        raise InterrogatorError(f"parameter {name} = {value!r}: expected one of "
                                f'{[e.value for e in enum_type]}') from None


class OdisiNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__('odisi_node', **kwargs)
        p = functools.partial(declare, self)
        ro = functools.partial(declare, self, read_only=True)   # fixed once the node runs
        host = ro('host', '127.0.0.1', 'ODiSI control PC address (streaming server)')
        port = ro('port', 50000, 'ODiSI streaming port (Settings -> Streaming Properties)',
                  int_range=(1, 65535))
        channels = ro('channels', [1], 'active channels 1..8; one strain topic each')
        frame_id = ro('frame_id', 'ctsdr_fiber', 'header.frame_id of strain; _ch<N> appended '
                      'when several channels are configured')
        checksum_mode = p('checksum_mode', 'count', 'off | count (mismatches counted, kept) | '
                          'drop (mismatching messages dropped); runtime-settable')
        variant = ro('checksum_variant', 'arc', f'CRC-16 variant over poly 0x8005: '
                     f'{sorted(VARIANTS)} (unconfirmed; arc = CRC-16-ANSI reflected)')
        coverage = ro('checksum_coverage', 'json_crlf', 'bytes the checksum covers: json | '
                      'json_crlf')
        policy = p('not_measuring_policy', 'hold', 'measurements while the instrument is not '
                   'measuring (View mode): publish | drop | hold (released by a later '
                   'measuring metadata within hold_s); runtime-settable')
        hold_s = ro('hold_s', 6.0, 'hold policy: longest wait for measuring metadata [s]')
        hold_max = ro('hold_max_frames', 400, 'hold policy: most frames kept')
        hold_bytes = ro('hold_max_bytes', 96 * 1024 * 1024, 'hold policy: most bytes of '
                        'strain and quality kept (16 per gauge) [bytes]',
                        int_range=(1, 2**40))
        max_buffer = ro('max_buffer_bytes', 4 * 1024 * 1024, 'framer bound [bytes]; a longer '
                        'unterminated run is discarded and counted')
        honor_tz = ro('honor_time_zone', False, "apply the measurement's 'time zone' offset "
                      '(the guide says stamps are UTC; default ignores the field)')
        self._publish_raw = ro('publish_raw', False, 'publish every frame on ~/raw')
        depth = ro('strain_qos_depth', 500, 'strain topic keep-last depth [messages]',
                   int_range=(1, 10000))
        connect_timeout = ro('connect_timeout_s', 1.0, 'TCP connect timeout [s]')
        backoff_max = ro('reconnect_max_s', 1.0, 'cap of the reconnect backoff [s]')
        stale = ro('stale_timeout_s', 0.0, 'reconnect after this long without bytes [s]; 0 '
                   'disables (a stopped instrument may send nothing)')
        period = ro('diagnostics_period_s', 1.0, '/diagnostics period [s], > 0')
        if not period > 0.0:   # a 0 s timer would keep the executor busy forever
            raise InterrogatorError(f'diagnostics_period_s = {period}: expected > 0')

        # an empty list on the command line arrives as a parameter without a value (None)
        self._channels = tuple(int(c) for c in channels or ())
        frame_ids = tuple(channel_frame_id(frame_id, c, self._channels) for c in self._channels)
        self._lock = threading.Lock()
        self._session = OdisiSession(SessionConfig(
            channels=self._channels, frame_ids=frame_ids,
            checksum_mode=_choice(checksum_mode, ChecksumMode, 'checksum_mode'),
            checksum_variant=variant,
            checksum_coverage=_choice(coverage, Coverage, 'checksum_coverage'),
            not_measuring_policy=_choice(policy, NotMeasuringPolicy, 'not_measuring_policy'),
            hold_s=hold_s, hold_max_frames=hold_max, hold_max_bytes=hold_bytes,
            max_buffer_bytes=max_buffer,
            honor_time_zone=honor_tz, emit_raw=self._publish_raw))
        self._endpoint = f'{host}:{port}'

        self._strain_pubs = {c: self.create_publisher(
            PointCloud2, channel_topic('strain', c, self._channels), strain_qos(depth))
            for c in self._channels}
        self._tare_pubs = {c: self.create_publisher(
            PointCloud2, channel_topic('tare', c, self._channels), LATCHED)
            for c in self._channels}
        self._metadata_pub = self.create_publisher(String, '~/metadata', LATCHED)
        self._state_pub = self.create_publisher(String, '~/state', LATCHED)
        self._raw_pub = (self.create_publisher(UInt8MultiArray, '~/raw', 50)
                         if self._publish_raw else None)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._publish_state(LinkState.DISCONNECTED)
        self._pending_changes: dict[str, Any] = {}
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        # Instrument silence is normal when stopped: the link state reports it, not staleness.
        self.health = FrameHealth(what='messages', stale_timeout_s=None)

        self._publish_times_s: collections.deque[float] = collections.deque(maxlen=512)
        self._internal_errors = 0
        self._drops_logged = 0
        self._last_diag = (time.monotonic(), 0, 0)
        self._client = TcpClient(
            TcpClientConfig(host=host, port=port, connect_timeout_s=connect_timeout,
                            backoff_max_s=max(backoff_max, 0.1), stale_timeout_s=stale),
            on_connect=self._on_connect, on_bytes=self._on_bytes,
            on_disconnect=self._on_disconnect)
        self._diag_timer = self.create_timer(period, self._publish_diagnostics)
        self._client.start()
        self.get_logger().info(f'streaming from ODiSI at {self._endpoint}, channels '
                               f'{list(self._channels)}')

    def _validate_parameters(self, params) -> SetParametersResult:
        """Phase 1 (ros2/demos): check the whole set, change nothing."""
        changes: dict[str, Any] = {}
        for param in params:
            try:
                if param.name == 'checksum_mode':
                    changes['checksum_mode'] = _choice(param.value, ChecksumMode, param.name)
                elif param.name == 'not_measuring_policy':
                    changes['not_measuring_policy'] = _choice(param.value, NotMeasuringPolicy,
                                                              param.name)
            except InterrogatorError as exc:
                self._pending_changes = {}
                return SetParametersResult(successful=False, reason=str(exc))
        self._pending_changes = changes
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        """Phase 2: the set was accepted; apply what phase 1 parsed."""
        changes, self._pending_changes = self._pending_changes, {}
        if changes:
            with self._lock:
                self._session.config = dataclasses.replace(self._session.config, **changes)

    # -- reader thread ---------------------------------------------------------------
    def _on_connect(self) -> None:
        with self._lock:
            events = self._session.on_connect()
        self.get_logger().info(f'connected to ODiSI at {self._endpoint}')
        self._publish(events)

    def _on_disconnect(self, reason: str) -> None:
        with self._lock:
            events = self._session.on_disconnect()
        if not self.context.ok():
            return
        self.get_logger().warning(f'ODiSI link lost ({reason}); reconnecting')
        self._publish(events)

    def _on_bytes(self, data: bytes, received_ns: int) -> None:
        started = time.perf_counter()
        try:
            with self._lock:
                stats = self._session.stats
                drops_before = dict(stats.drops)
                events = self._session.feed(data, received_ns)
                refused = {reason: count - drops_before.get(reason, 0)
                           for reason, count in stats.drops.items()
                           if count != drops_before.get(reason, 0)
                           and reason not in _NOT_REFUSALS}
                last_drop = stats.last_drop
            self._publish(events)
            # latency: from these bytes' arrival to their strain being published
            latency_s = time.perf_counter() - started
            for reason, count in refused.items():
                detail = last_drop.partition(': ')[2] if last_drop.startswith(reason) else ''
                for _ in range(count):
                    self.health.refused(reason, detail)
            now_ns = time.time_ns()   # age: wall clock at publish minus the instrument's stamp
            for event in events:
                if isinstance(event, StrainEvent):
                    self.health.accepted(latency_s, age_s=(now_ns - event.frame.stamp_ns) * 1e-9)
        except Exception as exc:  # noqa: BLE001 - a bug must not end the reader thread
            if not self.context.ok():
                return  # shutting down: the context went away under a publish
            self._internal_errors += 1
            self.get_logger().error(f'receive path failed: {exc!r}', throttle_duration_sec=5.0)

    def _publish(self, events: list[Event]) -> None:
        # SIGINT shuts the context down before main() can stop the reader thread;
        # whatever it still has then is not an error to report.
        if not self.context.ok():
            return
        for event in events:
            if isinstance(event, StrainEvent):
                started = time.perf_counter()
                # CDR bytes, no rclpy message object on the hot path (ctsdr bench)
                self._strain_pubs[event.channel].publish(serialize_frame(event.frame))
                with self._lock:
                    self._publish_times_s.append(time.perf_counter() - started)
            elif isinstance(event, RawFrameEvent) and self._raw_pub is not None:
                self._raw_pub.publish(UInt8MultiArray(data=array.array('B', event.frame)))
            elif isinstance(event, StateEvent):
                self._publish_state(event.state)
            elif isinstance(event, MetadataEvent):
                self._metadata_pub.publish(String(
                    data=event.metadata.json_text.decode('utf-8', errors='replace')))
                if event.layout_changed:
                    self.get_logger().info('ODiSI sensor layout changed; new gauge positions')
            elif isinstance(event, TareEvent):
                self._tare_pubs[event.channel].publish(frame_to_msg(event.frame))
            elif isinstance(event, IdentityEvent):
                self.get_logger().info(f'instrument {event.product} s/n {event.serial_number}')

    def _publish_state(self, state: LinkState) -> None:
        self._state_pub.publish(String(data=state.value))

    # -- diagnostics (executor) --------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        with self._lock:
            s = self._session
            stats = s.stats
            measurements = stats.messages['measurement']
            published = sum(stats.published.values())
            parse = summarize_ms(stats.parse_times_s)
            publish = summarize_ms(self._publish_times_s)
            values: dict[str, object] = {
                'endpoint': self._endpoint, 'state': s.state.value,
                'connected': str(self._client.connected), 'connects': stats.connects,
                'disconnects': stats.disconnects, 'connect attempts': self._client.attempts,
                'last link error': self._client.last_error,
                'product': s.product, 'serial number': s.serial_number,
                'measurements received': measurements, 'strain published': published,
                'sequence gaps': s.gaps, 'sequence missing': s.missing,
                'sequence restarts': sum(t.restarts for t in s.sequences.values()),
                'frames': stats.frames, 'bytes received': stats.bytes_received,
                'dropped': stats.dropped, 'held frames': s.held,
                'held bytes': s.held_bytes,
                'released from hold': stats.released_from_hold,
                'layout changes': stats.layout_changes,
                'checksum mode': s.config.checksum_mode.value,
                'checksum variant':
                    f'{s.config.checksum_variant}/{s.config.checksum_coverage.value}',
                'checksum checked': stats.checksum_checked,
                'checksum mismatches': stats.checksum_mismatches,
                'checksum candidates matching': ', '.join(
                    f'{k} x{v}' for k, v in stats.checksum_candidates.most_common()) or 'none',
                'garbage bytes': stats.leading_garbage_bytes + s.framer.stats.overflow_bytes,
                'buffered bytes': s.framer.buffered_bytes,
                'last drop': stats.last_drop or 'none',
                # same records either way; the general decoder is ~3x slower at 25,800 gauges
                'fast path': 'on' if s.fast_path else 'off (pysimdjson not installed)',
                'fast path declined': stats.fast_path_declined,
            }
            for reason, count in sorted(stats.drops.items()):
                values[f'drop {reason}'] = count
            values['internal errors'] = self._internal_errors
            dropped, drops = stats.dropped, dict(stats.drops)
            state = s.state
            hardware_id = (f'{s.product} s/n {s.serial_number}' if s.serial_number
                           else f'odisi@{self._endpoint}')
        last_t, last_measurements, last_published = self._last_diag
        dt = max(now - last_t, 1e-6)
        rate = (measurements - last_measurements) / dt
        values['message rate [Hz]'] = f'{rate:.2f}'
        values['publish rate [Hz]'] = f'{(published - last_published) / dt:.2f}'
        for name, times in (('parse', parse), ('publish', publish)):
            if times.count:
                values[f'{name} time mean [ms]'] = f'{times.mean_ms:.3f}'
                values[f'{name} time p95 [ms]'] = f'{times.p95_ms:.3f}'
                values[f'{name} time max [ms]'] = f'{times.max_ms:.3f}'
        self._last_diag = (now, measurements, published)
        if dropped > self._drops_logged:
            self._drops_logged = dropped
            self.get_logger().warning(f'dropped ODiSI messages so far: {drops}',
                                      throttle_duration_sec=10.0)

        if state is LinkState.DISCONNECTED:
            level, message = Level.ERROR, 'not connected'
        elif state is not LinkState.MEASURING:
            level, message = Level.WARN, f'connected, instrument {state.value}'
        elif rate == 0.0:
            level, message = Level.WARN, 'measuring but no measurements'
        else:
            level, message = Level.OK, f'measuring at {rate:.1f} Hz'
        frames = self.health.report()
        if frames.level > Level.OK:
            message = f'{message}; {frames.message}'
        report = HealthReport(worst(level, frames.level), message, frames.values)
        msg = DiagnosticArray(status=[diagnostic_status(
            report, name=f'{self.get_name()}: ODiSI stream', hardware_id=hardware_id,
            values=values)])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def destroy_node(self) -> None:
        self._client.stop()
        super().destroy_node()


def main(args=None) -> int:
    return run(OdisiNode, 'odisi_node', (InterrogatorError,), args)


if __name__ == '__main__':
    sys.exit(main())
