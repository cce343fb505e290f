"""Mock Luna ODiSI: a TCP server that speaks the streaming protocol, ROS-free.

Run without ROS:  python -m ctsdr_interrogator.mock_odisi --help
As a ROS node (insertion from joint_states): mock_odisi (mock_odisi_node.py).

Behaviour, as the real instrument (docs/odisi-streaming.md):
binds 127.0.0.1:50000 by default, serves one client at a time; on connect it
sends the acknowledgement. The first client then sees the user press Arm
(metadata `stopped`, a tare per channel) and Start (metadata `measuring`);
measurements follow at `rate_hz`, metadata every `metadata_period_s`. Arm and
Start are not repeated per connection: a client that reconnects gets the
acknowledgement and then the running stream, whose next periodic metadata says
`measuring` (the reported quirk: measurements before any `measuring` metadata).
Frames are JSON + CRLF + 4 hex checksum + NUL. The instrument measures whether
or not a client listens: sequence numbers and stamps follow the wall clock (by
default the sequence number is the count of measurement periods since the Unix
epoch, mod 2^32), so a client that reconnects - or a mock that was restarted -
shows the missed measurements as a sequence gap, as on the real unit.

What it measures comes from a data source (`mock_sources`: the physical model,
or an ODiSI export file replayed through the protocol). Faults on demand (`Fault`), by schedule
(`kind@N`: before the N-th measurement of the run) or at run time (`inject`).
"""
from __future__ import annotations

import argparse
import enum
import math
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ctsdr_interrogator.checksum import Coverage, FrameFormat
from ctsdr_interrogator.encoding import (Instrument, dumps, measurement_document,
                                         metadata_document, tare_document, values_for_json)
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.mock_sources import (DataSource, ExportSource, ModelConfig, ModelSource,
                                             build_model)
from ctsdr_interrogator.protocol import UINT32_MODULUS, SystemStatus
from ctsdr_interrogator.sensing_model import (drilled_radius_from_text, scripted_insertion_m,
                                              tube_radius_m)
from ctsdr_shape.errors import ShapeError


class Fault(enum.Enum):
    DISCONNECT = 'disconnect'            # half a measurement, then the socket closes
    GARBAGE = 'garbage'                  # random bytes ended by NUL, then carry on
    TRUNCATED = 'truncated'              # a measurement cut short, NUL-terminated
    BAD_CHECKSUM = 'bad_checksum'        # a measurement with a wrong checksum
    SEQUENCE_GAP = 'sequence_gap'        # skip `gap_size` sequence numbers
    EMPTY_DATA = 'empty_data'            # a measurement with "data": []
    METADATA_CHANGE = 'metadata_change'  # stop, new layout (fewer gauges), start
    VIEW_MODE = 'view_mode'              # disarm: `view_count` measurements while stopped, then Arm, Start


class ScheduledFault(NamedTuple):
    fault: Fault
    at_measurement: int

    @classmethod
    def parse(cls, text: str) -> 'ScheduledFault':
        name, _, at = text.partition('@')
        try:
            return cls(Fault(name.strip()), int(at) if at else 0)
        except ValueError:
            raise InterrogatorError(f'fault {text!r}: expected <kind>[@<measurement index>] '
                                    f'with kind in {[f.value for f in Fault]}') from None


@dataclass
class MockConfig:
    host: str = '127.0.0.1'
    port: int = 50000
    metadata_period_s: float = 5.0
    sequence_start: int = -1          # -1: periods since the epoch (wall clock)
    decimals: int | None = 2          # strain decimals on the wire (None: full precision)
    checksum_variant: str = 'arc'
    checksum_coverage: Coverage = Coverage.JSON_CRLF
    instrument: Instrument = field(default_factory=Instrument)
    faults: tuple[ScheduledFault, ...] = ()
    gap_size: int = 5
    view_count: int = 10
    test_name: str = 'ctsdr mock'
    seed: int = 1


class _Outcome(enum.Enum):
    SENT = 1
    CLOSE = 2
    EXHAUSTED = 3


class MockStats(NamedTuple):
    clients: int
    measurements_sent: int
    faults_done: tuple[str, ...]
    connected: bool = False      # a client is being served now


class MockOdisi:
    """The server. start() binds and serves on a thread; stop() ends it."""

    def __init__(self, source: DataSource, config: MockConfig | None = None, *,
                 on_sent: Callable[[dict], None] | None = None) -> None:
        if not (math.isfinite(source.rate_hz) and source.rate_hz > 0.0):
            raise InterrogatorError(f'rate_hz = {source.rate_hz}: expected a finite rate > 0')
        self.config = config or MockConfig()
        self.source = source
        self.format = FrameFormat(self.config.checksum_variant, self.config.checksum_coverage)
        self._on_sent = on_sent
        self._rng = np.random.default_rng(self.config.seed)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._pending: list[Fault] = []
        self._scheduled = sorted(self.config.faults, key=lambda f: f.at_measurement)
        self._sequence_offset = 0
        self._clients = 0
        self._connected = False
        self._sent = 0
        self._faults_done: list[str] = []
        self._server: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._measuring = False             # the instrument's state, across clients
        self._last_metadata_s = 0.0         # monotonic time of the last `measuring` metadata
        self._start_s = time.time()
        self.port = self.config.port

    # -- control ---------------------------------------------------------------------
    def start(self) -> 'MockOdisi':
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((self.config.host, self.config.port))
        server.listen(1)
        server.settimeout(0.2)
        self._server = server
        self.port = server.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, name='mock-odisi', daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)
        if self._server is not None:
            self._server.close()

    def inject(self, fault: Fault) -> None:
        """Apply `fault` at the next measurement."""
        with self._lock:
            self._pending.append(fault)

    @property
    def stats(self) -> MockStats:
        with self._lock:
            return MockStats(self._clients, self._sent, tuple(self._faults_done),
                             self._connected)

    # -- clock -----------------------------------------------------------------------
    def _tick_now(self) -> int:
        return int(math.floor(time.time() * self.source.rate_hz))

    def _sequence(self, tick: int) -> int:
        start = self.config.sequence_start
        base = tick if start < 0 else start + tick - self._first_tick
        return (base + self._sequence_offset) % UINT32_MODULUS

    # -- serving ---------------------------------------------------------------------
    def _serve(self) -> None:
        self._first_tick = self._tick_now()
        server = self._server
        assert server is not None               # start() binds it before this thread runs
        while not self._stop.is_set():
            try:
                conn, _ = server.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            with self._lock:
                self._clients += 1
                self._connected = True
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    self._session(conn)
                except OSError:
                    pass   # the client left; listen again like the instrument
                finally:
                    with self._lock:
                        self._connected = False

    def _send_doc(self, conn: socket.socket, doc: dict, *, checksum: int | None = None) -> None:
        frame = self.format.encode(dumps(doc), checksum=checksum)
        if self._on_sent is not None:   # before sending, so an observer never lags the client
            self._on_sent(doc)
        conn.sendall(frame)

    def _metadata(self, conn: socket.socket, status: SystemStatus) -> None:
        self._measuring = status is SystemStatus.MEASURING
        if self._measuring:
            self._last_metadata_s = time.monotonic()
        self._send_doc(conn, metadata_document(
            status=status, sensors=(self.source.sensor,), rate_hz=self.source.rate_hz,
            instrument=self.config.instrument, test_name=self.config.test_name))

    def _arm_and_start(self, conn: socket.socket) -> None:
        self._metadata(conn, SystemStatus.STOPPED)
        self._send_doc(conn, tare_document(channel=self.source.sensor.channel,
                                           data=values_for_json(self.source.tare(), 3),
                                           instrument=self.config.instrument))
        self._metadata(conn, SystemStatus.MEASURING)

    def _session(self, conn: socket.socket) -> None:
        self._send_doc(conn, metadata_document(status=SystemStatus.ACKNOWLEDGED, sensors=(),
                                               rate_hz=0, instrument=self.config.instrument))
        if not self._measuring:
            self._arm_and_start(conn)
        period = 1.0 / self.source.rate_hz
        tick = self._tick_now()
        view_left = 0
        while not self._stop.is_set():
            # pace on the wall clock; after a long stall, jump (the instrument measured on)
            wait = (tick + 1) * period - time.time()
            if wait > 0:
                self._stop.wait(wait)
                continue
            now_tick = self._tick_now()
            tick = tick + 1 if now_tick - tick < self.source.rate_hz else now_tick
            fault = self._next_fault()
            if fault is Fault.VIEW_MODE:
                self._metadata(conn, SystemStatus.STOPPED)
                view_left = self.config.view_count
                fault = None
            if fault is Fault.METADATA_CHANGE:
                self._metadata(conn, SystemStatus.STOPPED)
                self.source = self.source.shortened(max(1, self.source.sensor.gauge_count // 10))
                self._metadata(conn, SystemStatus.MEASURING)
                fault = None
            if fault is Fault.SEQUENCE_GAP:
                self._sequence_offset += self.config.gap_size
                fault = None
            outcome = self._measurement(conn, tick, fault)
            if outcome is _Outcome.CLOSE:
                return
            if outcome is _Outcome.EXHAUSTED:
                self._metadata(conn, SystemStatus.STOPPED)
                while not self._stop.wait(0.2):
                    pass
                return
            if view_left:
                view_left -= 1
                if view_left == 0:
                    self._arm_and_start(conn)
            if not view_left and (time.monotonic() - self._last_metadata_s
                                  >= self.config.metadata_period_s):
                self._metadata(conn, SystemStatus.MEASURING)

    def _next_fault(self) -> Fault | None:
        with self._lock:
            if self._pending:
                fault = self._pending.pop(0)
            elif self._scheduled and self._scheduled[0].at_measurement <= self._sent:
                fault = self._scheduled.pop(0).fault
            else:
                return None
            self._faults_done.append(fault.value)
            return fault

    def _measurement(self, conn: socket.socket, tick: int, fault: Fault | None) -> '_Outcome':
        frame = self.source.frame(time.time() - self._start_s)
        if frame is None:
            return _Outcome.EXHAUSTED
        stamp_ns = frame.stamp_ns if frame.stamp_ns is not None else int(
            round(tick * 1e9 / self.source.rate_hz))
        data = values_for_json(frame.strain_ue, self.config.decimals)
        quality = values_for_json(frame.quality, 3)
        doc = measurement_document(sequence=self._sequence(tick), stamp_ns=stamp_ns,
                                   channel=self.source.sensor.channel, data=data,
                                   quality=quality, instrument=self.config.instrument)
        if fault is Fault.EMPTY_DATA:
            doc['data'] = []
        with self._lock:
            self._sent += 1
        if fault is Fault.GARBAGE:
            junk = self._rng.integers(1, 256, 300, dtype=np.uint8).tobytes()
            conn.sendall(junk + b'\x00')
        elif fault in (Fault.TRUNCATED, Fault.DISCONNECT):
            encoded = self.format.encode(dumps(doc))
            half = encoded[:len(encoded) // 2]
            if fault is Fault.DISCONNECT:
                conn.sendall(half)
                return _Outcome.CLOSE
            conn.sendall(half + b'\x00')
            return _Outcome.SENT
        checksum = None
        if fault is Fault.BAD_CHECKSUM:
            checksum = self.format.checksum(dumps(doc)) ^ 0xFFFF
        self._send_doc(conn, doc, checksum=checksum)
        return _Outcome.SENT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = ModelConfig()
    parser.add_argument('--host', default='127.0.0.1')
    parser.add_argument('--port', type=int, default=50000)
    parser.add_argument('--rate-hz', type=float, default=defaults.rate_hz)
    parser.add_argument('--gauges', type=int, default=defaults.gauge_count,
                        help='gauge count (up to 38,500; a 16.8 m ODiSI 6104 sensor is 25,800)')
    parser.add_argument('--tube', default='R50',
                        help='R39 | R50 | R117 | straight, or a radius in metres')
    parser.add_argument('--insertion-m', type=float, default=None,
                        help='fixed stage insertion [m] (default: full travel, 0.050)')
    parser.add_argument('--profile-period-s', type=float, default=0.0,
                        help='> 0: scripted triangle insertion 0 -> full -> 0 with this period')
    parser.add_argument('--ideal', action='store_true',
                        help='no sensitivity loss, transition ramp, noise or null gauges')
    parser.add_argument('--calibration', default='', help='calibration YAML (default: paper)')
    parser.add_argument('--drilling', action='store_true',
                        help='drilling mode: the path past the phantom entry follows the '
                             'drilled radius; vibration and tissue noise while spinning')
    parser.add_argument('--phantom-entry-m', type=float, default=defaults.phantom_entry_m,
                        help='stage insertion at which the tip enters the phantom [m]')
    parser.add_argument('--drilled-radius', default='',
                        help='drilled radius (R46, a radius in metres, 0 = straight); '
                             "default: the paper's for the tube (R117->R121, R50->R53, "
                             'R39->R46)')
    parser.add_argument('--drill-rpm', type=float, default=0.0,
                        help='constant drill speed [rpm] (the node takes it from joint_states)')
    parser.add_argument('--sequence-start', type=int, default=-1)
    parser.add_argument('--fault', action='append', default=[],
                        help=f'kind@N, repeatable; kinds: {", ".join(f.value for f in Fault)}')
    parser.add_argument('--export', type=Path, default=None,
                        help='stream this ODiSI export (.tsv) instead of the model')
    parser.add_argument('--speed', type=float, default=1.0,
                        help='export replay speed factor (2 = twice the file rate)')
    parser.add_argument('--checksum-variant', default='arc')


def build_from_args(args: argparse.Namespace) -> MockOdisi:
    config = MockConfig(host=args.host, port=args.port, sequence_start=args.sequence_start,
                        checksum_variant=args.checksum_variant,
                        faults=tuple(ScheduledFault.parse(f) for f in args.fault))
    if args.export is not None:
        source: DataSource = ExportSource.from_file(args.export, speed=args.speed)
    else:
        cfg = ModelConfig(rate_hz=args.rate_hz, gauge_count=args.gauges, ideal=args.ideal,
                          tube_radius_m=tube_radius_m(args.tube),
                          calibration_file=args.calibration, drilling=args.drilling,
                          phantom_entry_m=args.phantom_entry_m,
                          drilled_radius_m=(drilled_radius_from_text(args.drilled_radius)
                                            if args.drilled_radius else -1.0))
        model = build_model(cfg)
        full = cfg.travel_m
        fixed = full if args.insertion_m is None else args.insertion_m
        period = args.profile_period_s
        source = ModelSource(model, channel=cfg.channel, rate_hz=cfg.rate_hz,
                             insertion_m=(lambda t: scripted_insertion_m(
                                 t, full_m=full, period_s=period)) if period > 0
                             else (lambda t: fixed),
                             drill_rad_s=lambda t: args.drill_rpm * 2.0 * math.pi / 60.0)
    return MockOdisi(source, config)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m ctsdr_interrogator.mock_odisi',
                                     description='Mock Luna ODiSI streaming server (no ROS).')
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        mock = build_from_args(args).start()
    except (InterrogatorError, ShapeError, OSError) as exc:   # e.g. a bad calibration file
        print(f'mock_odisi: {exc}', file=sys.stderr)
        return 2
    print(f'mock_odisi: listening on {args.host}:{mock.port}', flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        mock.stop()
    return 0


if __name__ == '__main__':
    sys.exit(main())
