"""What a hostile or broken ODiSI peer can send: nothing raises, nothing absurd is published.

Each case here was found by feeding our own decoder from the outside (issue 8, A-F):
a metadata whose layout overflows, held frames that grow without a byte bound, stamps
the ROS time cannot hold, positions that are infinite or collapse in float32.
"""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import orjson
import pytest

from ctsdr_interrogator.protocol import (DecodeError, DropReason, SystemStatus, decode_message,
                                         measurement_stamp_ns)
from ctsdr_interrogator.session import (LinkState, OdisiSession, SessionConfig, StrainEvent)
from ctsdr_interrogator.transport import TcpClient, TcpClientConfig
from interrogator_helpers import (FMT, ack_frame, full_sensor, measurement_frame,
                                  metadata_frame, session_stream)

S = 1_000_000_000
INT32_MAX = 2**31 - 1


def strain(events):
    return [e for e in events if isinstance(e, StrainEvent)]


def started(config: SessionConfig | None = None, count: int = 20) -> OdisiSession:
    session = OdisiSession(config)
    session.on_connect()
    session.feed(session_stream(0, count), 0)
    assert session.state is LinkState.MEASURING
    return session


def metadata_with(*sensors: dict, status: str = 'measuring') -> bytes:
    return FMT.encode(orjson.dumps({'message type': 'metadata', 'system status': status,
                                    'sensors': list(sensors)}))


# -- B: a metadata that overflows must not take the rest of the TCP read with it ----------

OVERFLOWING_SENSOR = {'channel': 1, 'length (m)': 1e300, 'gage pitch (mm)': 1e-10}


def test_an_overflowing_full_fiber_layout_is_dropped_as_a_bad_value():
    session = started()
    events = session.feed(metadata_with(OVERFLOWING_SENSOR) + measurement_frame(5), 1)
    assert [e.sequence for e in strain(events)] == [5]
    assert dict(session.stats.drops) == {'bad_value': 1}


class OneShotServer:
    """Accepts one client and sends it `payload` in one write, then keeps the link open."""

    def __init__(self, payload: bytes) -> None:
        self._sock = socket.create_server(('127.0.0.1', 0))
        self.port = self._sock.getsockname()[1]
        self._payload = payload
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conn, _ = self._sock.accept()
        with conn:
            conn.sendall(self._payload)
            self._done.wait(20.0)

    def close(self) -> None:
        self._done.set()
        self._thread.join(5.0)
        self._sock.close()


def test_over_tcp_the_measurement_after_a_bad_metadata_in_the_same_read_is_published():
    session = OdisiSession()
    events: list = []
    failures: list[str] = []
    lock = threading.Lock()

    def on_bytes(data: bytes, received_ns: int) -> None:
        with lock:
            events.extend(session.feed(data, received_ns))

    # one sendall: the bad metadata and the good measurement arrive in one recv
    server = OneShotServer(session_stream(1) + metadata_with(OVERFLOWING_SENSOR)
                           + measurement_frame(7))
    client = TcpClient(TcpClientConfig(port=server.port), on_connect=session.on_connect,
                       on_bytes=on_bytes, on_disconnect=failures.append)
    client.start()
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            with lock:
                if len(strain(events)) >= 2 or failures:
                    break
            time.sleep(0.01)
    finally:
        client.stop()
        server.close()
    with lock:
        assert [e.sequence for e in strain(events)] == [0, 7], failures
        assert session.stats.drops['bad_value'] == 1
    assert failures in ([], ['stopped'])   # the link was never torn down by an exception


def test_an_unexpected_error_in_one_frame_is_counted_and_the_rest_is_kept(monkeypatch):
    """Whatever a future bug raises for one frame stays that frame's drop."""
    session = started()
    real = session._metadata

    def broken(metadata):
        raise OverflowError('simulated decoder bug')

    monkeypatch.setattr(session, '_metadata', broken)
    events = session.feed(metadata_frame() + measurement_frame(3), 1)
    monkeypatch.setattr(session, '_metadata', real)
    assert [e.sequence for e in strain(events)] == [3]
    assert dict(session.stats.drops) == {'internal_error': 1}


# -- C: held frames are bounded in bytes and by the metadata's gauge count ----------------

def test_held_measurements_that_disagree_with_this_links_metadata_are_not_held():
    session = OdisiSession()
    session.on_connect()
    session.feed(ack_frame() + metadata_frame(SystemStatus.STOPPED), 0)   # 20 gauges
    session.feed(b''.join(measurement_frame(i, count=2000) for i in range(5)), 1)
    assert session.held == 0 and session.held_bytes == 0
    assert dict(session.stats.drops) == {'metadata_mismatch': 5}
    session.feed(measurement_frame(9), 1)   # View mode data that fits is still held
    assert session.held == 1


def test_held_memory_is_bounded_in_bytes():
    """No metadata on this link yet (connected to a running instrument): bytes bound it."""
    frame_bytes = 2000 * 16            # strain and quality as float64
    session = OdisiSession(SessionConfig(hold_max_bytes=3 * frame_bytes + 100))
    session.on_connect()
    session.feed(ack_frame() + b''.join(measurement_frame(i, count=2000) for i in range(10)), 1)
    assert session.held == 3 and session.held_bytes == 3 * frame_bytes
    assert session.stats.drops['not_measuring'] == 7
    out = strain(session.feed(metadata_frame(sensors=(full_sensor(2000),)), 2))
    assert [e.sequence for e in out] == [7, 8, 9]    # the newest are kept


def test_hold_max_bytes_is_validated():
    from ctsdr_interrogator.errors import InterrogatorError

    with pytest.raises(InterrogatorError, match='hold_max_bytes'):
        SessionConfig(hold_max_bytes=0)


# -- D: stamps the ROS time (int32 seconds) cannot hold are refused ------------------------

def _stamp_doc(year: int, month: int, day: int, hours: int, minutes: int,
               seconds: int) -> dict:
    return {'year': year, 'month': month, 'day': day, 'hours': hours, 'minutes': minutes,
            'seconds': seconds, 'milliseconds': 0}


def test_the_last_second_int32_holds_is_accepted():
    assert measurement_stamp_ns(_stamp_doc(2038, 1, 19, 3, 14, 7)) == INT32_MAX * S


@pytest.mark.parametrize('when', [(2038, 1, 19, 3, 14, 8), (2100, 1, 1, 0, 0, 0),
                                  (9999, 12, 31, 23, 59, 59)])
def test_stamps_past_2038_are_refused(when):
    with pytest.raises(DecodeError) as info:
        measurement_stamp_ns(_stamp_doc(*when))
    assert info.value.reason is DropReason.BAD_STAMP


def test_a_time_zone_offset_that_lands_before_1970_is_refused():
    doc = dict(_stamp_doc(1970, 1, 1, 0, 0, 0), **{'time zone': 'UTC+02:00'})
    with pytest.raises(DecodeError, match='stamp'):
        measurement_stamp_ns(doc, honor_time_zone=True)


def test_a_measurement_dated_2100_is_counted_and_never_published():
    session = started()
    stamp_2100 = 4_102_444_800 * S
    events = session.feed(measurement_frame(4, stamp_ns=stamp_2100) + measurement_frame(5), 1)
    assert [e.sequence for e in strain(events)] == [5]
    assert dict(session.stats.drops) == {'bad_stamp': 1}


def test_the_stamp_writer_refuses_what_int32_seconds_cannot_hold():
    from builtin_interfaces.msg import Time

    from ctsdr_shape.errors import ShapeError
    from ctsdr_shape.strain_msg import set_stamp_ns, split_stamp_ns

    assert split_stamp_ns(INT32_MAX * S + 999_999_999) == (INT32_MAX, 999_999_999)
    for bad in ((INT32_MAX + 1) * S, -1):
        with pytest.raises(ShapeError, match='stamp'):
            set_stamp_ns(Time(), bad)


# -- E: positions that are not finite and strictly increasing in float32 -----------------

@pytest.mark.parametrize('sensor', [
    {'channel': 1, 'gage pitch (mm)': 0.65,
     'segments': [{'segment name': 'a', 'location (mm)': 1e300, 'size': 20}]},
    {'channel': 1, 'gage pitch (mm)': 1e308,
     'segments': [{'segment name': 'a', 'location (mm)': 0, 'size': 20}]},
    {'channel': 1, 'gages': [{'gage name': 'a', 'location (mm)': 1e300}]},
    # two gages at one place: no order along the fiber
    {'channel': 1, 'gages': [{'gage name': 'a', 'location (mm)': 5.0},
                             {'gage name': 'b', 'location (mm)': 5.0}]},
    # 1 km out at 10 nm pitch: distinct in float64, equal in float32
    {'channel': 1, 'gage pitch (mm)': 1e-5,
     'segments': [{'segment name': 'a', 'location (mm)': 1e6, 'size': 20}]},
])
def test_layouts_whose_float32_positions_are_unusable_are_refused(sensor):
    session = started()
    events = session.feed(metadata_with(sensor) + measurement_frame(3), 1)
    assert dict(session.stats.drops) == {'bad_value': 1}
    (event,) = strain(events)      # the layout from before stays in force
    assert np.isfinite(event.frame.s_m.astype(np.float32)).all()


def test_the_decoder_names_the_unusable_position():
    text = orjson.dumps({'message type': 'metadata', 'system status': 'measuring',
                         'sensors': [{'channel': 1, 'gage pitch (mm)': 0.65, 'segments': [
                             {'segment name': 'a', 'location (mm)': 1e300, 'size': 2}]}]})
    with pytest.raises(DecodeError, match='float32'):
        decode_message(text, received_ns=0)
