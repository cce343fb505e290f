"""OdisiSession: the receiving state machine, with counters, policies and sequence tracking."""
from __future__ import annotations

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctsdr_interrogator.checksum import ChecksumMode
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.protocol import SystemStatus
from ctsdr_interrogator.session import (LinkState, MetadataEvent, NotMeasuringPolicy,
                                        OdisiSession, RawFrameEvent, SequenceTracker,
                                        SessionConfig, StateEvent, StrainEvent, TareEvent)
from interrogator_helpers import (FMT, ack_frame, full_sensor, measurement_frame,
                                  metadata_frame, session_stream, strain_values, tare_frame)

S = 1_000_000_000


def strain(events):
    return [e for e in events if isinstance(e, StrainEvent)]


def started(config: SessionConfig | None = None, count: int = 20) -> OdisiSession:
    session = OdisiSession(config)
    session.on_connect()
    session.feed(session_stream(0, count), 0)
    assert session.state is LinkState.MEASURING
    return session


def test_a_session_stream_gives_state_metadata_tare_and_strain():
    session = OdisiSession(SessionConfig(emit_raw=True))
    events = session.on_connect() + session.feed(session_stream(3), 10)
    states = [e.state for e in events if isinstance(e, StateEvent)]
    assert states == [LinkState.CONNECTED, LinkState.ACKNOWLEDGED, LinkState.STOPPED,
                      LinkState.MEASURING]
    assert sum(isinstance(e, MetadataEvent) for e in events) == 2
    tare = [e for e in events if isinstance(e, TareEvent)]
    assert len(tare) == 1 and tare[0].frame.size == 20
    out = strain(events)
    assert [e.sequence for e in out] == [0, 1, 2]
    frame = out[1].frame
    assert frame.frame_id == 'ctsdr_fiber'
    np.testing.assert_allclose(frame.s_m, np.arange(20) * 0.65e-3)
    np.testing.assert_array_equal(frame.strain_ue, strain_values(20, 1))
    assert sum(isinstance(e, RawFrameEvent) for e in events) == 7
    assert session.stats.dropped == 0 and session.stats.checksum_mismatches == 0
    assert session.stats.checksum_checked == 7
    assert len(session.stats.parse_times_s) == 3


def test_identical_periodic_metadata_is_not_re_emitted():
    session = started()
    assert session.feed(metadata_frame(), 1) == []


def test_sequence_tracker_counts_gaps_and_handles_the_uint32_wrap():
    tracker = SequenceTracker()
    for seq in (2**32 - 2, 2**32 - 1, 0, 1):
        assert tracker.update(seq) == 0
    assert tracker.update(4) == 2
    assert tracker.update(2**32 - 1) == 0 and tracker.restarts == 1
    assert tracker.update(2) == 2          # across the wrap: 0 and 1 are missing
    assert (tracker.gaps, tracker.missing) == (2, 4)


def test_session_sequence_gap_over_the_wrap():
    session = started()
    for seq in (2**32 - 2, 2**32 - 1, 1):
        session.feed(measurement_frame(seq), 1)
    assert (session.gaps, session.missing) == (1, 1)


def test_checksum_policies():
    bad = measurement_frame(5).replace(b'\r\n', b'\r\n', 1)
    body, digits = bad[:-5], bad[-5:-1]
    corrupt = body + (b'0000' if digits != b'0000' else b'0001') + b'\x00'
    for mode, published, dropped in ((ChecksumMode.COUNT, 1, 0), (ChecksumMode.DROP, 0, 1),
                                     (ChecksumMode.OFF, 1, 0)):
        session = started(SessionConfig(checksum_mode=mode))
        assert len(strain(session.feed(corrupt, 1))) == published
        assert session.stats.drops['checksum'] == dropped
        assert session.stats.checksum_mismatches == (0 if mode is ChecksumMode.OFF else 1)


def test_a_mismatch_names_the_crc_reading_that_would_have_matched():
    from ctsdr_interrogator.checksum import Coverage
    from ctsdr_interrogator.checksum import FrameFormat

    other = FrameFormat('umts', Coverage.JSON)
    text = split_json(measurement_frame(5))
    session = started()
    session.feed(other.encode(text), 1)
    assert session.stats.checksum_mismatches == 1
    assert dict(session.stats.checksum_candidates) == {'umts/json': 1}


def split_json(frame: bytes) -> bytes:
    return frame[:frame.rindex(b'\r\n')]


def _frame_of(json_text: bytes) -> bytes:
    return FMT.encode(json_text)


@pytest.mark.parametrize('frame, reason', [
    (b'garbage\x00', 'framing'),
    (_frame_of(b'{"message type": "measurement"'), 'malformed_json'),
    (_frame_of(b'[]'), 'framing'),   # no JSON object at all
    (measurement_frame(1)[:40] + b'\x00', 'framing'),
    (measurement_frame(1, count=19), 'metadata_mismatch'),
    (measurement_frame(1, data=[], **{'number of gages': 0, 'quality factor': []}),
     'empty_data'),
    (measurement_frame(1, channel=3), 'other_channel'),
    (measurement_frame(1, **{'number of gages': 21}), 'length_mismatch'),
    (measurement_frame(1, data='x'), 'wrong_type'),
])
def test_every_malformed_frame_is_dropped_and_counted(frame, reason):
    session = started()
    before = session.stats.published[1]
    events = session.feed(frame, 1) + session.feed(measurement_frame(2), 2)
    assert [e.sequence for e in strain(events)] == [2]
    assert session.stats.published[1] == before + 1
    assert dict(session.stats.drops) == {reason: 1}


def test_measurement_before_any_metadata_is_dropped_when_it_cannot_wait():
    session = OdisiSession(SessionConfig(not_measuring_policy=NotMeasuringPolicy.PUBLISH))
    session.on_connect()
    session.feed(ack_frame() + measurement_frame(1), 0)
    assert session.stats.drops['no_metadata'] == 1


def test_hold_keeps_measurements_that_come_before_any_metadata():
    """Connecting to a running instrument: ack, measurements, then (within ~5 s) the
    periodic metadata. Those first measurements have no layout yet; hold keeps them."""
    session = OdisiSession()
    session.on_connect()
    assert strain(session.feed(ack_frame() + measurement_frame(1) + measurement_frame(2),
                               1 * S)) == []
    assert session.held == 2 and session.stats.dropped == 0
    events = session.feed(metadata_frame(SystemStatus.MEASURING), 2 * S)
    out = strain(events)
    assert [e.sequence for e in out] == [1, 2]
    np.testing.assert_allclose(out[0].frame.s_m, np.arange(20) * 0.65e-3)
    np.testing.assert_array_equal(out[1].frame.strain_ue, strain_values(20, 2))
    assert session.stats.dropped == 0


def test_held_measurements_take_the_layout_of_the_metadata_that_releases_them():
    """Reconnected after the set-up changed: the old layout must not be stamped on them."""
    session = started()
    session.on_disconnect()
    session.on_connect()
    moved = (full_sensor(10, start_mm=100.0),)
    session.feed(ack_frame() + measurement_frame(1, count=10), 1 * S)
    out = strain(session.feed(metadata_frame(SystemStatus.MEASURING, moved), 2 * S))
    assert [e.sequence for e in out] == [1]
    np.testing.assert_allclose(out[0].frame.s_m, 0.1 + np.arange(10) * 0.65e-3)
    assert session.stats.dropped == 0


def test_buffer_overflow_counted_as_drop():
    session = started(SessionConfig(max_buffer_bytes=4096))
    session.feed(b'x' * 10_000, 1)
    events = session.feed(b'\x00' + measurement_frame(3), 2)
    assert len(strain(events)) == 1 and session.stats.drops['buffer_overflow'] == 1


def test_disconnect_mid_message_counts_the_partial_frame():
    session = started()
    session.feed(measurement_frame(1) + measurement_frame(2)[:100], 1)
    session.on_disconnect()
    assert session.stats.drops['framing'] == 1 and session.state is LinkState.DISCONNECTED
    session.on_connect()
    events = session.feed(session_stream(0) + measurement_frame(9), 2)
    assert [e.sequence for e in strain(events)] == [9]
    # the tracker continues across links: the measurements missed while away are a gap
    assert (session.gaps, session.missing) == (1, 7)


def test_layout_change_takes_the_new_positions():
    session = started()
    moved = (full_sensor(10, start_mm=100.0),)
    events = session.feed(metadata_frame(SystemStatus.STOPPED, moved)
                          + metadata_frame(SystemStatus.MEASURING, moved)
                          + measurement_frame(1, count=20) + measurement_frame(2, count=10), 1)
    meta = [e for e in events if isinstance(e, MetadataEvent)]
    assert meta[0].layout_changed and not meta[1].layout_changed
    out = strain(events)
    assert [e.sequence for e in out] == [2]
    np.testing.assert_allclose(out[0].frame.s_m, 0.1 + np.arange(10) * 0.65e-3)
    assert session.stats.drops['metadata_mismatch'] == 1
    assert session.stats.layout_changes == 2


def _stopped_then(*frames: bytes) -> bytes:
    return metadata_frame(SystemStatus.STOPPED) + b''.join(frames)


def test_policy_publish_passes_view_mode_data():
    session = started(SessionConfig(not_measuring_policy=NotMeasuringPolicy.PUBLISH))
    assert len(strain(session.feed(_stopped_then(measurement_frame(1)), 1))) == 1


def test_policy_drop_discards_view_mode_data():
    session = started(SessionConfig(not_measuring_policy=NotMeasuringPolicy.DROP))
    assert strain(session.feed(_stopped_then(measurement_frame(1)), 1)) == []
    assert session.stats.drops['not_measuring'] == 1


def test_policy_hold_releases_early_measurements_when_measuring_arrives():
    session = OdisiSession()
    session.on_connect()
    session.feed(ack_frame() + metadata_frame(SystemStatus.STOPPED), 0)
    assert strain(session.feed(measurement_frame(1) + measurement_frame(2), 1 * S)) == []
    assert session.held == 2
    events = session.feed(metadata_frame(SystemStatus.MEASURING), 2 * S)
    assert [e.sequence for e in strain(events)] == [1, 2]
    assert session.stats.released_from_hold == 2 and session.stats.dropped == 0


def test_policy_hold_discards_view_mode_on_stopped_and_on_age():
    session = OdisiSession(SessionConfig(hold_s=1.0, hold_max_frames=3))
    session.on_connect()
    session.feed(metadata_frame(SystemStatus.STOPPED), 0)
    session.feed(b''.join(measurement_frame(i) for i in range(5)), 0)
    assert session.held == 3 and session.stats.drops['not_measuring'] == 2
    session.feed(metadata_frame(SystemStatus.STOPPED), 1)        # Arm after View mode
    assert session.held == 0 and session.stats.drops['not_measuring'] == 5
    session.feed(measurement_frame(7), 2)
    session.feed(b'', 3 * S)                                     # older than hold_s
    assert session.held == 0 and session.stats.drops['not_measuring'] == 6
    assert strain(session.feed(metadata_frame(SystemStatus.MEASURING), 3 * S)) == []


def test_config_validation():
    with pytest.raises(InterrogatorError, match='channel numbers 1..8'):
        SessionConfig(channels=(0,))
    with pytest.raises(InterrogatorError, match='one per channel'):
        SessionConfig(channels=(1, 2))
    with pytest.raises(InterrogatorError, match='hold_s'):
        SessionConfig(hold_s=0.0)


def test_two_channels_each_get_their_frame_id():
    config = SessionConfig(channels=(1, 2), frame_ids=('fiber_a', 'fiber_b'))
    session = OdisiSession(config)
    sensors = (full_sensor(20), full_sensor(8, channel=2))
    events = session.feed(metadata_frame(SystemStatus.MEASURING, sensors)
                          + measurement_frame(1) + measurement_frame(1, count=8, channel=2)
                          + tare_frame(8, channel=2), 0)
    assert [(e.channel, e.frame.frame_id, e.frame.size) for e in strain(events)] == [
        (1, 'fiber_a', 20), (2, 'fiber_b', 8)]
    assert [e.frame.frame_id for e in events if isinstance(e, TareEvent)] == ['fiber_b']


def test_full_size_receive_path_stays_far_inside_a_frame():
    """A regression guard, not a benchmark (python -m ctsdr_interrogator.bench is).

    The bench measures about 3-4 ms; the bound is 100 ms, so a loaded 2-core CI box
    passes and only a real (about 25x) slow-down fails."""
    import time as _time

    from ctsdr_interrogator.bench import make_stream
    from ctsdr_shape.strain_msg import frame_to_msg

    meta, frames = make_stream(25_800, 5)
    session = OdisiSession()
    session.feed(meta, 0)
    times = []
    for frame in frames:
        started = _time.perf_counter()
        (event,) = strain(session.feed(frame, 1))
        frame_to_msg(event.frame)
        times.append(_time.perf_counter() - started)
    assert sorted(times)[2] < 0.100


@settings(max_examples=150, deadline=None)
# map, not filter: random bytes hold a NUL often enough that filtering trips too_slow /
# filter_too_much on a slow box; the garbage must hold none (NUL ends a message)
@given(garbage=st.lists(st.binary(min_size=1, max_size=200).map(lambda b: b.replace(b'\x00', b'\x01')),
                        min_size=1, max_size=6),
       cut=st.integers(min_value=1, max_value=500))
def test_garbage_frames_between_messages_are_dropped_and_the_rest_comes_through(garbage, cut):
    frames = [measurement_frame(i) for i in range(len(garbage))]
    stream = session_stream(0) + b''.join(g + b'\x00' + f for g, f in zip(garbage, frames))
    session = OdisiSession()
    session.on_connect()
    out = []
    for i in range(0, len(stream), cut):
        out += strain(session.feed(stream[i:i + cut], 1))
    assert [e.sequence for e in out] == list(range(len(garbage)))
    assert session.stats.dropped == len(garbage)


def _metadata_with(*sensors: dict) -> bytes:
    return FMT.encode(orjson.dumps({'message type': 'metadata', 'system status': 'measuring',
                                    'sensors': list(sensors)}))


def test_a_sensor_without_layout_or_pitch_is_survived():
    """No gages, no segments, no pitch: it describes no gauge, so the metadata is dropped
    like any other bad layout and the layout from before stays in force (it used to
    replace the layout and make every good measurement after it a metadata_mismatch)."""
    session = started()
    events = session.feed(_metadata_with({'channel': 1}) + measurement_frame(2), 1)
    assert len(strain(events)) == 1
    assert dict(session.stats.drops) == {'bad_value': 1}


@pytest.mark.parametrize('sensor', [
    {'channel': 1, 'length (m)': 1e9, 'gage pitch (mm)': 0.65},
    {'channel': 1, 'gage pitch (mm)': 0.65,
     'segments': [{'segment name': 'a', 'location (mm)': 0, 'size': 5_000_000}]},
])
def test_a_metadata_describing_absurdly_many_gauges_is_dropped(sensor):
    """A hostile metadata must not make the node allocate gigabytes of positions."""
    session = started()
    assert session.feed(_metadata_with(sensor), 1) == []
    assert dict(session.stats.drops) == {'bad_value': 1}
    # the layout from before stays in force
    assert len(strain(session.feed(measurement_frame(3), 2))) == 1


def test_gages_placed_after_the_segments_are_published_in_increasing_s():
    """The wire orders gages first, then segments; the strain contract wants s increasing."""
    from ctsdr_interrogator.protocol import Gage, Segment, SensorConfig

    sensor = SensorConfig(channel=1, sensor_name='f', sensor_type='HD65', length_m=1.0,
                          gage_pitch_m=0.65e-3, units='microstrain',
                          gages=(Gage('far', 0.9, 0), Gage('near', 0.05, 1)),
                          segments=(Segment('tip', 0.4, 3, 2),))
    session = OdisiSession()
    events = session.feed(metadata_frame(SystemStatus.MEASURING, (sensor,))
                          + tare_frame(5) + measurement_frame(1, count=5), 0)
    (event,) = strain(events)
    order = [1, 2, 3, 4, 0]          # near, tip[0..2], far
    np.testing.assert_allclose(event.frame.s_m, sensor.positions_m()[order])
    assert np.all(np.diff(event.frame.s_m) > 0)
    np.testing.assert_array_equal(event.frame.strain_ue, strain_values(5, 1)[order])
    np.testing.assert_array_equal(event.frame.quality, np.full(5, 0.9))
    (tare,) = [e for e in events if isinstance(e, TareEvent)]
    np.testing.assert_array_equal(tare.frame.strain_ue, (np.arange(5) * 0.5)[order])


_ANY_NUMBER = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
               | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=3))
_ENTRY = st.fixed_dictionaries({}, optional={
    'gage name': st.text(max_size=3), 'segment name': st.text(max_size=3),
    'location (mm)': _ANY_NUMBER, 'size': _ANY_NUMBER, 'index': _ANY_NUMBER})
_SENSOR = st.fixed_dictionaries({'channel': st.sampled_from([1, 1, 2, 0]) | _ANY_NUMBER}, optional={
    'length (m)': _ANY_NUMBER, 'gage pitch (mm)': _ANY_NUMBER,
    'gages': st.lists(_ENTRY, max_size=3) | _ANY_NUMBER,
    'segments': st.lists(_ENTRY, max_size=3) | _ANY_NUMBER})


@settings(max_examples=300, deadline=None)
@given(sensors=st.lists(_SENSOR, max_size=3),
       status=st.sampled_from(['measuring', 'stopped', '', 'x']))
def test_any_metadata_then_a_measurement_never_raises_out_of_the_session(sensors, status):
    """Whatever the metadata says, the session drops or keeps it; it never raises."""
    session = started()
    doc = {'message type': 'metadata', 'system status': status, 'sensors': sensors}
    try:
        text = orjson.dumps(doc)
    except TypeError:   # an integer orjson cannot write: not a wire message
        return
    session.feed(FMT.encode(text) + measurement_frame(4) + tare_frame(), 1)
    for layout in session._layouts.values():
        assert layout.positions_m.size <= 1_000_000
