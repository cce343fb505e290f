"""Decoder and checksum: each message type, gauge positions, stamps, malformed input."""
from __future__ import annotations

import json
import math

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctsdr_interrogator.checksum import (VARIANTS, Coverage, covered_bytes, crc16_function,
                                         crc16_reference, format_checksum)
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.framer import split_frame
from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.encoding import time_fields
from ctsdr_interrogator.protocol import (Acknowledgement, DecodeError, DropReason, Measurement,
                                         Metadata, SensorConfig, SystemStatus, Tare,
                                         decode_message, float_array, measurement_stamp_ns,
                                         utc_offset_s)
from interrogator_helpers import (STAMP_NS, ack_frame, full_sensor, gages_sensor,
                                  measurement_frame, metadata_frame, strain_values, tare_frame)


def json_of(frame: bytes) -> bytes:
    return split_frame(frame[:-1]).json_text


def doc_of(frame: bytes) -> dict:
    return orjson.loads(json_of(frame))


def decode_doc(doc: dict, loads=orjson.loads):
    return decode_message(orjson.dumps(doc), received_ns=5, loads=loads)


# -- checksum -----------------------------------------------------------------------

@pytest.mark.parametrize('name, check', [('arc', 0xBB3D), ('umts', 0xFEE8), ('modbus', 0x4B37)])
def test_crc16_catalogue_check_values(name, check):
    assert crc16_reference(b'123456789', VARIANTS[name]) == check
    assert crc16_function(name)(b'123456789') == check


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(sorted(VARIANTS)))
def test_fast_crc_equals_reference(data, name):
    assert crc16_function(name)(data) == crc16_reference(data, VARIANTS[name])


def test_checksum_format_and_coverage():
    assert format_checksum(0xab) == b'00AB'
    assert covered_bytes(b'{}', Coverage.JSON_CRLF) == b'{}\r\n'
    assert covered_bytes(b'{}', Coverage.JSON) == b'{}'
    frame = FrameFormat('umts', Coverage.JSON).encode(b'{}')
    assert frame == b'{}\r\n' + format_checksum(crc16_function('umts')(b'{}')) + b'\x00'
    with pytest.raises(InterrogatorError, match="variant 'crc99' is unknown"):
        crc16_function('crc99')


# -- each message type --------------------------------------------------------------

@pytest.mark.parametrize('loads', [orjson.loads, json.loads])
def test_measurement_decoded(loads):
    msg = decode_message(json_of(measurement_frame(4)), received_ns=99, loads=loads)
    assert isinstance(msg, Measurement)
    assert (msg.sequence, msg.channel, msg.gauge_count, msg.received_ns) == (4, 1, 20, 99)
    np.testing.assert_array_equal(msg.strain_ue, strain_values(20, 4))
    assert math.isnan(msg.strain_ue[4])
    np.testing.assert_array_equal(msg.quality, np.full(20, 0.9))
    assert msg.stamp_ns == STAMP_NS + 4 * 32_000_000
    assert msg.product == 'ODiSI 6104' and msg.serial_number == 'MOCK-0001'


def test_metadata_and_acknowledgement_and_tare():
    ack = decode_message(json_of(ack_frame()), received_ns=1)
    assert isinstance(ack, Acknowledgement)
    meta = decode_message(json_of(metadata_frame(SystemStatus.STOPPED)), received_ns=2)
    assert isinstance(meta, Metadata)
    assert meta.status is SystemStatus.STOPPED and meta.measurement_rate_hz == 31.25
    assert meta.sensor(1) == full_sensor() and meta.sensor(2) is None
    tare = decode_message(json_of(tare_frame(6)), received_ns=3)
    assert isinstance(tare, Tare) and tare.gauge_count == 6
    np.testing.assert_array_equal(tare.strain_ue, np.arange(6) * 0.5)
    other = doc_of(metadata_frame())
    other['system status'] = 'Calibrating'
    assert decode_doc(other).status is SystemStatus.OTHER
    rate = doc_of(metadata_frame())
    rate['measurement rate'] = '62.5 Hz'
    assert decode_doc(rate).measurement_rate_hz == 62.5


# -- gauge positions ----------------------------------------------------------------

def test_positions_full_fiber_segment():
    sensor = full_sensor(5, start_mm=10.0)
    np.testing.assert_allclose(sensor.positions_m(), 0.010 + np.arange(5) * 0.65e-3)


def test_positions_gages_then_segments_in_metadata_order():
    meta = decode_message(json_of(metadata_frame(sensors=(gages_sensor(),))), received_ns=0)
    sensor = meta.sensor(1)
    expected = np.concatenate([[0.100, 0.2505], 0.400 + np.arange(5) * 0.65e-3,
                               0.5 + np.arange(3) * 0.65e-3])
    np.testing.assert_allclose(sensor.positions_m(), expected, atol=1e-12)
    assert sensor.gauge_count == 10


def test_positions_gages_only():
    sensor = SensorConfig(channel=1, sensor_name='', sensor_type='', length_m=1.0,
                          gage_pitch_m=0.65e-3, units='', gages=gages_sensor().gages)
    np.testing.assert_allclose(sensor.positions_m(), [0.100, 0.2505])


def test_positions_without_gages_or_segments_follow_length_and_pitch():
    sensor = SensorConfig(channel=1, sensor_name='', sensor_type='', length_m=0.0065,
                          gage_pitch_m=0.65e-3, units='')
    np.testing.assert_allclose(sensor.positions_m(), np.arange(10) * 0.65e-3)


# -- time ---------------------------------------------------------------------------

def test_stamp_from_time_fields_and_microsecond_readings():
    fields = time_fields(STAMP_NS)
    assert measurement_stamp_ns(fields) == STAMP_NS
    no_micro = {k: v for k, v in fields.items() if k != 'microseconds'}
    assert measurement_stamp_ns(no_micro) == STAMP_NS - 125_000
    within_ms = dict(no_micro, microseconds=125)
    assert measurement_stamp_ns(within_ms) == STAMP_NS
    with pytest.raises(DecodeError, match='neither reading'):
        measurement_stamp_ns(dict(no_micro, microseconds=999_000))
    with pytest.raises(DecodeError, match='date 2025-2-30'):
        measurement_stamp_ns(dict(fields, month=2, day=30))


def test_time_zone_offset_applied_only_when_asked():
    fields = dict(time_fields(STAMP_NS), **{'time zone': 'UTC-05:00'})
    assert measurement_stamp_ns(fields) == STAMP_NS
    assert measurement_stamp_ns(fields, honor_time_zone=True) == STAMP_NS + 5 * 3600 * 10**9
    assert utc_offset_s('+0130') == 5400
    assert utc_offset_s('Eastern Standard Time') == 0
    assert utc_offset_s(None) == 0


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=0, max_value=(2**31) * 10**9 - 1))
def test_time_fields_round_trip(stamp_ns):
    """Every time a ROS stamp holds (int32 s) survives the wire; later ones are refused
    (test_interrogator_hostile.py)."""
    stamp_us = stamp_ns // 1000 * 1000
    assert measurement_stamp_ns(time_fields(stamp_us)) == stamp_us


# -- malformed: dropped with a reason -----------------------------------------------

def _mutated(**changes) -> dict:
    doc = doc_of(measurement_frame(1, count=4))
    for key, value in changes.items():
        key = key.replace('_', ' ')
        if value is KeyError:
            del doc[key]
        else:
            doc[key] = value
    return doc


@pytest.mark.parametrize('doc, reason', [
    (_mutated(data=[1, 2, 3]), DropReason.LENGTH_MISMATCH),
    (_mutated(quality_factor=[1.0]), DropReason.LENGTH_MISMATCH),
    (_mutated(data=[], number_of_gages=0, quality_factor=[]), DropReason.EMPTY_DATA),
    (_mutated(data=[1, '2', 3, 4]), DropReason.WRONG_TYPE),
    (_mutated(data=[1, True, 3, 4]), DropReason.WRONG_TYPE),
    (_mutated(data=[1, [2], 3, 4]), DropReason.WRONG_TYPE),
    # finite in float64, infinite in the float32 PointCloud2: never published as inf
    (_mutated(data=[1, 1e39, 3, 4]), DropReason.BAD_VALUE),
    (_mutated(quality_factor=[1, 2, -1e300, 4]), DropReason.BAD_VALUE),
    (_mutated(data='1,2,3,4'), DropReason.WRONG_TYPE),
    (_mutated(data=KeyError), DropReason.MISSING_FIELD),
    (_mutated(sequence_number=KeyError), DropReason.MISSING_FIELD),
    (_mutated(sequence_number=2**32), DropReason.BAD_VALUE),
    (_mutated(sequence_number=-1), DropReason.BAD_VALUE),
    (_mutated(sequence_number='7'), DropReason.WRONG_TYPE),
    (_mutated(channel=9), DropReason.BAD_VALUE),
    (_mutated(channel=1.0), DropReason.WRONG_TYPE),
    (_mutated(month=13), DropReason.BAD_VALUE),
    (_mutated(year=KeyError), DropReason.MISSING_FIELD),
    (_mutated(number_of_gages=True), DropReason.WRONG_TYPE),
    (_mutated(message_type='status'), DropReason.UNKNOWN_TYPE),
    (_mutated(message_type=3), DropReason.WRONG_TYPE),
    (_mutated(message_type=KeyError), DropReason.MISSING_FIELD),
])
def test_malformed_measurements_raise_decode_error_with_reason(doc, reason):
    with pytest.raises(DecodeError) as info:
        decode_doc(doc)
    assert info.value.reason is reason


@pytest.mark.parametrize('text, reason', [
    (b'{"message type": "measurement", ', DropReason.MALFORMED_JSON),
    (b'[1, 2]', DropReason.NOT_AN_OBJECT),
    (b'\xff\xfe', DropReason.MALFORMED_JSON),
    (b'{"message type": "metadata", "system status": "stopped", "sensors": [3]}',
     DropReason.WRONG_TYPE),
    (b'{"message type": "metadata", "system status": "stopped", "sensors": [{"channel": 1, '
     b'"segments": [{"location (mm)": 0, "size": 3}]}]}', DropReason.BAD_VALUE),
    (b'{"message type": "metadata", "sensors": []}', DropReason.MISSING_FIELD),
    (b'{"message type": "tare", "channel": 1, "number of gages": 2, "data": [1]}',
     DropReason.LENGTH_MISMATCH),
])
def test_malformed_text_dropped_with_reason(text, reason):
    with pytest.raises(DecodeError) as info:
        decode_message(text, received_ns=0)
    assert info.value.reason is reason


def test_data_overflowing_float_is_bad_value():
    with pytest.raises(DecodeError, match='bad_value'):
        float_array([10**400], 'data')


@settings(max_examples=300, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                    lambda kids: st.lists(kids, max_size=4)
                    | st.dictionaries(st.sampled_from(['message type', 'data', 'channel',
                                                       'number of gages', 'sensors', 'x']),
                                      kids, max_size=4), max_leaves=20))
def test_any_json_value_decodes_or_raises_decode_error(value):
    try:
        text = json.dumps(value).encode()
        decode_message(text, received_ns=0, loads=json.loads)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_any_bytes_decode_or_raise_decode_error(data):
    try:
        decode_message(data, received_ns=0)
    except DecodeError:
        pass


@pytest.mark.parametrize('sensor', [
    {'channel': 1, 'length (m)': -5, 'gage pitch (mm)': 0.65},
    {'channel': 1, 'length (m)': 0.065},
    {'channel': 1, 'gage pitch (mm)': 0.65},
    {'channel': 1},
    {'channel': 1, 'length (m)': 0.0001, 'gage pitch (mm)': 0.65},    # shorter than a pitch
])
def test_full_fiber_sensor_without_a_usable_length_and_pitch_is_refused(sensor):
    """A sensor listing neither gages nor segments is read as length / pitch gauges. When
    that is no gauge at all the metadata describes nothing a measurement could match, so
    it is refused and the layout before it stays in force (found from outside: such a
    metadata replaced a good layout, and every good measurement after it was dropped)."""
    doc = {'message type': 'metadata', 'system status': 'measuring', 'sensors': [sensor]}
    with pytest.raises(DecodeError) as info:
        decode_message(json.dumps(doc).encode(), received_ns=0)
    assert info.value.reason is DropReason.BAD_VALUE
    assert 'no gauge' in str(info.value)


@pytest.mark.parametrize('channels', [[1, 1], list(range(1, 9)) * 2 + [1] * 5000])
def test_metadata_with_a_channel_twice_is_refused_before_its_layouts_are_built(channels):
    """The instrument has at most 8 channels, each described once. Found from outside: a
    3 KB metadata repeating one 1,000,000-gauge full-fiber sensor 50 times took 0.7 s of
    the reader thread (13 ms per layout), so a 4 MiB one would have stalled it for minutes;
    and which of the repeated sensors a measurement matched was arbitrary."""
    import time
    doc = {'message type': 'metadata', 'system status': 'measuring',
           'sensors': [{'channel': c, 'length (m)': 649.99, 'gage pitch (mm)': 0.65}
                       for c in channels]}
    started = time.perf_counter()
    with pytest.raises(DecodeError) as info:
        decode_message(json.dumps(doc).encode(), received_ns=0)
    assert info.value.reason is DropReason.BAD_VALUE
    assert 'channel' in str(info.value)
    assert time.perf_counter() - started < 2.0      # at most 8 layouts built (~0.1 s)
