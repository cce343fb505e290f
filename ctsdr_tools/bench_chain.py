"""End-to-end pieces of `ctsdr bench`: an ODiSI peer, the chain-floor relays, a subscriber.

What is measured: the time from a measurement leaving an independent ODiSI peer (a TCP
server in the bench process writing the wire format of docs/odisi-streaming.md) to its
deployed shape arriving at a subscriber in another process, through odisi_node and
shape_node over real TCP and DDS. The "chain floor" is the same path with the same
processes and transports doing no processing: `floor-odisi` splits the TCP stream at NUL
and publishes a pre-serialized PointCloud2 of the size odisi_node would publish;
`floor-shape` answers each with a pre-serialized Path of the same size as shape_node's.
The ratio end-to-end / floor is what the code costs, on a machine whose absolute times
are not stable.

Stamps: the peer writes the scheduled send time (wall clock, ns) into each measurement's
time fields and sends at that time; the chain keeps it as the header stamp, so the
subscriber's latency is receive time minus stamp (one host, one clock). The floor relays
cannot read JSON, so `floor-odisi` stamps its n-th frame n (ns) and the bench maps n back
to the peer's n-th send time.

    python -m ctsdr_tools.bench_chain sub --topic shape --out FILE
    python -m ctsdr_tools.bench_chain floor-odisi --port P --gauges N
    python -m ctsdr_tools.bench_chain floor-shape --poses N
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np

from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.encoding import (Instrument, dumps, measurement_document,
                                         metadata_document, values_for_json)
from ctsdr_interrogator.mock_sources import ModelConfig, ModelSource, build_model
from ctsdr_interrogator.protocol import SystemStatus

STAMP = struct.Struct('<iI')      # CDR header stamp right after the 4-byte encapsulation
STAMP_OFFSET = 4
DEPTH = 1000                      # the bench's own queues never decide a drop


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc/<pid>/stat)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def rss_bytes(pid: int) -> int:
    """Resident set size of a process (Linux /proc/<pid>/statm)."""
    pages = int(Path(f'/proc/{pid}/statm').read_text().split()[1])
    return pages * os.sysconf('SC_PAGE_SIZE')


def stamp_bytes(stamp_ns: int) -> bytes:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return STAMP.pack(sec, nsec)


def stamp_of(raw: bytes) -> int:
    sec, nsec = STAMP.unpack_from(raw, STAMP_OFFSET)
    return sec * 1_000_000_000 + nsec


class OdisiPeer:
    """A TCP server that acts as one ODiSI: ack, stopped, measuring, then measurements.

    Each measurement is encoded before its scheduled time (wall clock) with that time as
    its stamp, then sent at that time, so encoding costs nothing in the figures.
    `sent_ns[k]` is the stamp of the k-th frame sent (None for metadata), which maps the
    floor relay's frame counter back to a time.
    """

    def __init__(self, gauges: int) -> None:
        # the region (base_s_m 0.400 + 45 mm) inside the sensor, which ends at the tip
        first = max(0.0, 0.45 - gauges * 0.00065)
        model = build_model(ModelConfig(gauge_count=gauges, first_gauge_s_m=first))
        self._source = ModelSource(model, channel=1, rate_hz=31.25, insertion_m=lambda t: 0.045)
        frame = self._source.frame(0.0)
        self._data = values_for_json(frame.strain_ue, 2)
        self._quality = values_for_json(frame.quality, 3)
        self._fmt = FrameFormat()
        self._instrument = Instrument()
        self._server = socket.create_server(('127.0.0.1', 0))
        self.port = self._server.getsockname()[1]
        self._conn: socket.socket | None = None
        self._accepted = threading.Event()
        self._sequence = 0
        self.sent_ns: list[int | None] = []
        self.late_ns: list[int] = []          # actual send time minus scheduled
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        conn, _ = self._server.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        for status in (SystemStatus.ACKNOWLEDGED, SystemStatus.STOPPED, SystemStatus.MEASURING):
            sensors = () if status is SystemStatus.ACKNOWLEDGED else (self._source.sensor,)
            conn.sendall(self._fmt.encode(dumps(metadata_document(
                status=status, sensors=sensors, rate_hz=31.25, instrument=self._instrument))))
            self.sent_ns.append(None)
        self._accepted.set()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._accepted.wait(timeout_s)

    def _encode(self, stamp_ns: int) -> bytes:
        doc = measurement_document(sequence=self._sequence, stamp_ns=stamp_ns, channel=1,
                                   data=self._data, quality=self._quality,
                                   instrument=self._instrument)
        self._sequence += 1
        return self._fmt.encode(dumps(doc))

    def stream(self, rate_hz: float, seconds: float) -> tuple[int, float]:
        """Send at `rate_hz` for `seconds`; returns (frames sent, achieved rate)."""
        assert self._conn is not None
        period_ns = int(1e9 / rate_hz)
        # the wire carries microseconds: whole-microsecond stamps come back unchanged
        start = (time.time_ns() + period_ns) // 1000 * 1000
        period_ns = period_ns // 1000 * 1000
        count = int(seconds * rate_hz)
        for i in range(count):
            due = start + i * period_ns
            frame = self._encode(due)
            while True:
                left = due - time.time_ns()
                if left <= 0:
                    break
                if left > 300_000:
                    time.sleep((left - 200_000) * 1e-9)
            self._conn.sendall(frame)
            self.late_ns.append(time.time_ns() - due)
            self.sent_ns.append(due)
        elapsed = (time.time_ns() - start) * 1e-9
        return count, count / elapsed if elapsed > 0 else 0.0

    def close(self) -> None:
        for s in (self._conn, self._server):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass


# -- the processes ---------------------------------------------------------------------------

def _ros(name: str):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    return rclpy, node, executor


def _reliable(depth: int):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def _stop_on_signal(stop: threading.Event) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())


def run_subscriber(topic: str, out: Path) -> int:
    """Record (stamp, receive time) of every message on `topic` until SIGINT; write JSON."""
    from nav_msgs.msg import Path as PathMsg

    from ctsdr_shape.ros_node import SubscriptionThread
    rclpy, node, executor = _ros('bench_subscriber')
    rows: list[tuple[int, int]] = []
    ready = out.with_suffix('.ready')

    def on_message(raw: bytes) -> None:
        rows.append((stamp_of(raw), time.time_ns()))
        if len(rows) == 1:
            ready.touch()        # the chain is up end to end: the bench may start its clock

    # served like shape_node's strain (its own thread, not the executor), so the bench's
    # own subscriber costs the machine as little as the node it measures
    served = SubscriptionThread(node, PathMsg, topic, on_message, _reliable(DEPTH),
                                name='bench-sub')
    served.start()
    stop = threading.Event()
    _stop_on_signal(stop)
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    served.stop()
    out.write_text(json.dumps(rows))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def run_floor_odisi(port: int, gauges: int) -> int:
    """TCP in, split at NUL, a PointCloud2 of odisi_node's size out, stamped n for frame n."""
    from sensor_msgs.msg import PointCloud2
    from rclpy.serialization import serialize_message

    from ctsdr_shape.strain import StrainFrame
    from ctsdr_shape.strain_msg import frame_to_msg
    rclpy, node, executor = _ros('bench_floor_odisi')
    frame = StrainFrame.create(stamp_ns=0, frame_id='ctsdr_fiber',
                               s_m=np.arange(gauges) * 0.00065, strain_ue=np.zeros(gauges))
    template = bytearray(serialize_message(frame_to_msg(frame)))
    pub = node.create_publisher(PointCloud2, 'strain', _reliable(100))
    stop = threading.Event()
    _stop_on_signal(stop)
    sock = socket.create_connection(('127.0.0.1', port))
    sock.settimeout(0.2)
    buffer = b''
    n = 0
    while not stop.is_set():
        try:
            data = sock.recv(1 << 20)
        except socket.timeout:
            continue
        if not data:
            break
        buffer += data
        *frames, buffer = buffer.split(b'\x00')
        for _ in frames:
            template[STAMP_OFFSET:STAMP_OFFSET + 8] = stamp_bytes(n)
            pub.publish(bytes(template))
            n += 1
    node.destroy_node()
    rclpy.try_shutdown()
    del executor
    return 0


def run_floor_shape(poses: int) -> int:
    """PointCloud2 in (not parsed), a Path of `poses` poses out with the incoming stamp."""
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import PointCloud2

    from ctsdr_shape.path_cdr import serialize_planar_path
    from ctsdr_shape.ros_node import SubscriptionThread
    rclpy, node, executor = _ros('bench_floor_shape')
    template = bytearray(serialize_planar_path(
        stamp_ns=0, frame_id='ctsdr_base', x_m=np.linspace(0, 0.045, poses),
        y_m=np.zeros(poses), heading_rad=np.zeros(poses)))
    pub = node.create_publisher(PathMsg, 'shape', _reliable(10))

    def relay(raw: bytes) -> None:
        template[STAMP_OFFSET:STAMP_OFFSET + 8] = raw[STAMP_OFFSET:STAMP_OFFSET + 8]
        pub.publish(bytes(template))

    # the same wait as shape_node's strain thread: the floor is that process doing nothing
    served = SubscriptionThread(node, PointCloud2, 'strain', relay, _reliable(10),
                                name='floor-relay')
    served.start()
    stop = threading.Event()
    _stop_on_signal(stop)
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    served.stop()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m ctsdr_tools.bench_chain',
                                     description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='what', required=True)
    s = sub.add_parser('sub')
    s.add_argument('--topic', default='shape')
    s.add_argument('--out', type=Path, required=True)
    o = sub.add_parser('floor-odisi')
    o.add_argument('--port', type=int, required=True)
    o.add_argument('--gauges', type=int, required=True)
    f = sub.add_parser('floor-shape')
    f.add_argument('--poses', type=int, default=70)
    args = parser.parse_args(argv)
    if args.what == 'sub':
        return run_subscriber(args.topic, args.out)
    if args.what == 'floor-odisi':
        return run_floor_odisi(args.port, args.gauges)
    return run_floor_shape(args.poses)


if __name__ == '__main__':
    raise SystemExit(main())
