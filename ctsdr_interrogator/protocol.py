"""ODiSI Measurement Streaming Protocol: message records and decoding, no ROS.

Decoding follows docs/odisi-streaming.md. Plain functions with an
explicit receive time (nmea_navsat_driver style): `decode_message(json_text,
received_ns=...)` returns one of `Acknowledgement`, `Metadata`, `Measurement`,
`Tare` or raises `DecodeError` carrying a `DropReason`, so the caller can count
what it drops by reason. The encoding side (the instrument's `*_document`s, for
the mock, the tests and the benchmark) is `encoding.py`.

Two decoders, one result. The general path (orjson, or any `loads=`) builds Python
objects and checks every value's type. Measurements, the messages that arrive at up
to 1000 Hz with up to ~38,500 gauges, first take a fast path (`fast_measurement`,
pysimdjson) that parses the numbers straight into float64 arrays without a Python
object per gauge; whenever it meets anything it cannot vouch for, the general path
decodes the same bytes, so the fast path never accepts, refuses or words an error
differently (test/test_interrogator_decode_paths.py).

Units: the wire carries mm (locations, pitch), m (length) and microstrain; the
records here carry metres and microstrain.
"""
from __future__ import annotations

import calendar
import datetime as _dt
import enum
import math
import re
import threading
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Union

import numpy as np
import orjson

try:   # optional like fastcrc: without it measurements take the general path (slower)
    import simdjson
except ImportError:   # pragma: no cover - requirements.txt installs it
    simdjson = None  # type: ignore[assignment]

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.strain import NS_PER_S, split_stamp_ns

UINT32_MODULUS = 1 << 32
MAX_CHANNEL = 8
MEASUREMENT_VERSION = 2
# Gauges one sensor may describe: 26x the largest legal sensor (~38,500), so a hostile
# metadata cannot make the receiver allocate more than 8 MB of positions per channel.
MAX_GAUGES_PER_SENSOR = 1_000_000
# Strain leaves as float32 (PointCloud2): larger magnitudes would be published as inf.
FLOAT32_MAX = float(np.finfo(np.float32).max)

JsonLoads = Callable[[Union[bytes, str]], Any]


class DropReason(enum.Enum):
    """Why a frame or message was not turned into output."""

    BUFFER_OVERFLOW = 'buffer_overflow'
    FRAMING = 'framing'
    CHECKSUM = 'checksum'
    MALFORMED_JSON = 'malformed_json'
    NOT_AN_OBJECT = 'not_an_object'
    UNKNOWN_TYPE = 'unknown_type'
    MISSING_FIELD = 'missing_field'
    WRONG_TYPE = 'wrong_type'
    BAD_VALUE = 'bad_value'
    LENGTH_MISMATCH = 'length_mismatch'
    METADATA_MISMATCH = 'metadata_mismatch'
    NO_METADATA = 'no_metadata'
    EMPTY_DATA = 'empty_data'
    NOT_MEASURING = 'not_measuring'
    OTHER_CHANNEL = 'other_channel'
    BAD_STAMP = 'bad_stamp'               # a time the ROS stamp (int32 s) cannot hold
    INTERNAL_ERROR = 'internal_error'     # a bug met by one frame; the rest goes on


class DecodeError(InterrogatorError):
    """A message that must be dropped; `reason` says which counter it goes to."""

    def __init__(self, reason: DropReason, detail: str) -> None:
        super().__init__(f'{reason.value}: {detail}')
        self.reason = reason
        self.detail = detail


class SystemStatus(enum.Enum):
    ACKNOWLEDGED = ''            # the empty metadata sent on connect
    STOPPED = 'stopped'
    MEASURING = 'measuring'
    OTHER = 'other'


@dataclass(frozen=True)
class Gage:
    name: str
    location_m: float
    index: int


@dataclass(frozen=True)
class Segment:
    """`size` gauges evenly spaced at the sensor's pitch from `location_m`."""

    name: str
    location_m: float
    size: int
    index: int


@dataclass(frozen=True)
class SensorConfig:
    channel: int
    sensor_name: str
    sensor_type: str
    length_m: float
    gage_pitch_m: float
    units: str
    gages: tuple[Gage, ...] = ()
    segments: tuple[Segment, ...] = ()

    @property
    def gauge_count(self) -> int:
        if not self.gages and not self.segments:
            return self.fallback_gauge_count()
        return len(self.gages) + sum(seg.size for seg in self.segments)

    def positions_m(self) -> np.ndarray:
        """Gauge positions in measurement order: gages first, then each segment's vector.

        A sensor listing neither gages nor segments is read as one full-fiber segment
        from 0 m at the gage pitch over `length (m)` (the metadata's own layout words).
        """
        if not self.gages and not self.segments:
            return self._fallback_positions()
        parts = [np.array([g.location_m for g in self.gages], dtype=np.float64)]
        for seg in self.segments:
            parts.append(seg.location_m + np.arange(seg.size, dtype=np.float64)
                         * self.gage_pitch_m)
        return np.concatenate(parts)

    def fallback_gauge_count(self) -> int:
        """Gauges of the full-fiber reading; 0 when length or pitch is missing or unusable.

        Saturates at MAX_GAUGES_PER_SENSOR + 1 (length / pitch may be infinite or beyond
        any integer worth allocating), so the decoder's bound check refuses it.
        """
        pitch, length = self.gage_pitch_m, self.length_m
        if not (math.isfinite(pitch) and pitch > 0.0 and math.isfinite(length) and length > 0.0):
            return 0
        ratio = length / pitch
        if not ratio <= MAX_GAUGES_PER_SENSOR:   # also inf
            return MAX_GAUGES_PER_SENSOR + 1
        return int(math.floor(ratio + 1e-9))

    def _fallback_positions(self) -> np.ndarray:
        return np.arange(self.fallback_gauge_count(), dtype=np.float64) * self.gage_pitch_m


@dataclass(frozen=True)
class Acknowledgement:
    json_text: bytes
    received_ns: int


@dataclass(frozen=True)
class Metadata:
    status: SystemStatus
    system_status: str
    measurement_rate_hz: float
    sensors: tuple[SensorConfig, ...]
    test_name: str
    notes: str
    product: str
    file_type: str
    software_version: str
    hardware_version: str
    json_text: bytes
    received_ns: int

    def sensor(self, channel: int) -> SensorConfig | None:
        for sensor in self.sensors:
            if sensor.channel == channel:
                return sensor
        return None


@dataclass(frozen=True)
class Measurement:
    message_version: int
    product: str
    serial_number: str
    sequence: int
    stamp_ns: int
    channel: int
    gauge_count: int
    strain_ue: np.ndarray
    quality: np.ndarray
    received_ns: int


@dataclass(frozen=True)
class Tare:
    message_version: int
    product: str
    serial_number: str
    channel: int
    gauge_count: int
    strain_ue: np.ndarray
    received_ns: int


Message = Union[Acknowledgement, Metadata, Measurement, Tare]


# ---------------------------------------------------------------------------- decoding

def decode_message(json_text: bytes, *, received_ns: int, loads: JsonLoads | None = None,
                   honor_time_zone: bool = False) -> Message:
    """Decode one message's JSON text. Raises DecodeError (with a DropReason) when bad.

    `loads=None` (the default) tries the fast measurement path, then orjson. A given
    `loads` (the benchmark passes the stdlib's) decodes every message with it alone.
    """
    return decode_with_path(json_text, received_ns=received_ns, loads=loads,
                            honor_time_zone=honor_time_zone)[0]


def fast_path_available() -> bool:
    """Whether `decode_message(loads=None)` can take the fast measurement path at all."""
    return simdjson is not None


def decode_with_path(json_text: bytes, *, received_ns: int, loads: JsonLoads | None = None,
                     honor_time_zone: bool = False) -> tuple[Message, bool]:
    """`decode_message`, and whether the fast path gave the record (False: orjson did).

    The answer is the same either way; the path only costs time (about 3x at 25,800
    gauges), so a session counts measurements the fast path declined.
    """
    if loads is None:
        if simdjson is not None and type(json_text) is bytes:
            fast = fast_measurement(json_text, received_ns=received_ns,
                                    honor_time_zone=honor_time_zone)
            if fast is not None:
                return fast, True
        loads = orjson.loads
    return _decode_general(json_text, received_ns, loads, honor_time_zone), False


def _decode_general(json_text: bytes, received_ns: int, loads: JsonLoads,
                    honor_time_zone: bool) -> Message:
    try:
        doc = loads(json_text)
    except (ValueError, TypeError, RecursionError) as exc:  # orjson.JSONDecodeError is ValueError
        raise DecodeError(DropReason.MALFORMED_JSON, f'{exc}') from None
    if not isinstance(doc, dict):
        raise DecodeError(DropReason.NOT_AN_OBJECT,
                          f'message is a JSON {type(doc).__name__}; expected an object')
    kind = _get(doc, 'message type', str).strip().lower()
    if kind == 'measurement':
        return _measurement(doc, received_ns, honor_time_zone)
    if kind == 'metadata':
        status = doc.get('system status', None)
        if status == '' and not doc.get('sensors'):
            return Acknowledgement(json_text=bytes(json_text), received_ns=received_ns)
        return _metadata(doc, json_text, received_ns)
    if kind in ('acknowledgement', 'acknowledgment', 'ack'):
        return Acknowledgement(json_text=bytes(json_text), received_ns=received_ns)
    if kind == 'tare':
        return _tare(doc, received_ns)
    raise DecodeError(DropReason.UNKNOWN_TYPE, f"'message type' = {kind!r}; expected "
                      "'metadata', 'measurement' or 'tare'")


_NoneType = type(None)
_NUMBER_TYPES = {int, float}
_NULLABLE_NUMBER_TYPES = {int, float, _NoneType}


def _get(doc: Mapping[str, Any], key: str, kind: type | tuple[type, ...],
         default: Any = ...) -> Any:
    if key not in doc:
        if default is not ...:
            return default
        raise DecodeError(DropReason.MISSING_FIELD, f"no field '{key}'")
    value = doc[key]
    # bool is an int in Python, never a number on this wire
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise DecodeError(DropReason.WRONG_TYPE, f"field '{key}' = {_short(value)} is "
                          f'{type(value).__name__}; expected {_kind_name(kind)}')
    return value


def _get_int(doc: Mapping[str, Any], key: str, lo: int, hi: int, default: Any = ...) -> int:
    if key not in doc and default is not ...:
        return default
    value = _get(doc, key, int)
    if not lo <= value <= hi:
        raise DecodeError(DropReason.BAD_VALUE, f"field '{key}' = {value}; expected "
                          f'{lo}..{hi}')
    return value


def _get_number(doc: Mapping[str, Any], key: str, default: Any = ...) -> float:
    if key not in doc and default is not ...:
        return default
    value = _get(doc, key, (int, float))
    if not math.isfinite(value):
        raise DecodeError(DropReason.BAD_VALUE, f"field '{key}' = {value}; expected finite")
    return float(value)


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return ' or '.join(k.__name__ for k in kinds)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + '...'


def float_array(values: Any, key: str) -> np.ndarray:
    """A JSON list of numbers/null -> float64 array with NaN for null; strict about types."""
    if not isinstance(values, list):
        raise DecodeError(DropReason.WRONG_TYPE, f"field '{key}' is {type(values).__name__}; "
                          'expected a list of numbers')
    # numpy would quietly accept '1.5' and True; the wire carries neither
    kinds = set(map(type, values))
    if not kinds <= _NULLABLE_NUMBER_TYPES:
        bad = sorted(k.__name__ for k in kinds - _NULLABLE_NUMBER_TYPES)
        raise DecodeError(DropReason.WRONG_TYPE, f"field '{key}' holds {', '.join(bad)}; "
                          'expected numbers or null')
    try:
        array = np.array(values, dtype=np.float64)
    except (OverflowError, ValueError, TypeError) as exc:
        raise DecodeError(DropReason.BAD_VALUE, f"field '{key}': {exc}") from None
    check_float32(array, key)
    return array


def check_float32(array: np.ndarray, key: str) -> None:
    """Refuse values the float32 PointCloud2 would publish as inf; NaN (null) passes."""
    if array.size and (np.abs(array) > FLOAT32_MAX).any():
        raise DecodeError(DropReason.BAD_VALUE, f"field '{key}' holds a value beyond "
                          f'+-{FLOAT32_MAX:.3g}; expected a float32 number')


def measurement_stamp_ns(doc: Mapping[str, Any], *, honor_time_zone: bool = False) -> int:
    """UTC acquisition time from the time fields, integer ns since the epoch.

    `microseconds`, when present, is read as the full sub-second value if its
    thousands equal `milliseconds` (e.g. ms 123, us 123456), else as the
    microseconds within the millisecond (ms 123, us 456 -> .123456 s).
    """
    year = _get_int(doc, 'year', 1970, 9999)
    month = _get_int(doc, 'month', 1, 12)
    day = _get_int(doc, 'day', 1, 31)
    hours = _get_int(doc, 'hours', 0, 23)
    minutes = _get_int(doc, 'minutes', 0, 59)
    seconds = _get_int(doc, 'seconds', 0, 60)
    millis = _get_int(doc, 'milliseconds', 0, 999)
    micros = _get_int(doc, 'microseconds', 0, 999_999, default=None)
    if micros is None:
        sub_us = millis * 1000
    elif micros // 1000 == millis:
        sub_us = micros
    elif micros < 1000:
        sub_us = millis * 1000 + micros
    else:
        raise DecodeError(DropReason.BAD_VALUE, f"'microseconds' = {micros} agrees with "
                          f"neither reading of 'milliseconds' = {millis}")
    try:
        _dt.date(year, month, day)
    except ValueError as exc:
        raise DecodeError(DropReason.BAD_VALUE, f'date {year}-{month}-{day}: {exc}') from None
    epoch_s = calendar.timegm((year, month, day, hours, minutes, seconds, 0, 0, 0))
    if honor_time_zone:
        epoch_s -= utc_offset_s(doc.get('time zone'))
    stamp_ns = epoch_s * NS_PER_S + sub_us * 1000
    try:
        split_stamp_ns(stamp_ns)
    except ShapeError as exc:
        raise DecodeError(DropReason.BAD_STAMP, f'{year}-{month:02d}-{day:02d} '
                          f'{hours:02d}:{minutes:02d}:{seconds:02d}: {exc}') from None
    return stamp_ns


_OFFSET = re.compile(r'^\s*(?:UTC|GMT)?\s*([+-])\s*(\d{1,2})(?::?(\d{2}))?\s*$', re.IGNORECASE)


def utc_offset_s(zone: Any) -> int:
    """'UTC-05:00', '+0200', '-5' -> offset east of UTC in seconds; names/unknown -> 0."""
    if not isinstance(zone, str):
        return 0
    match = _OFFSET.match(zone)
    if not match:
        return 0
    sign = -1 if match.group(1) == '-' else 1
    return sign * (int(match.group(2)) * 3600 + int(match.group(3) or 0) * 60)


def _channel(doc: Mapping[str, Any]) -> int:
    return _get_int(doc, 'channel', 1, MAX_CHANNEL)


def _gauge_data(doc: Mapping[str, Any]) -> tuple[int, np.ndarray]:
    count = _get_int(doc, 'number of gages', 0, MAX_GAUGES_PER_SENSOR)
    data = float_array(_get(doc, 'data', list), 'data')
    if data.size == 0:
        raise DecodeError(DropReason.EMPTY_DATA, f"'data' is empty; 'number of gages' = {count}")
    if data.size != count:
        raise DecodeError(DropReason.LENGTH_MISMATCH, f"'data' holds {data.size} values; "
                          f"'number of gages' = {count}")
    return count, data


def _measurement(doc: dict, received_ns: int, honor_time_zone: bool) -> Measurement:
    count, data = _gauge_data(doc)
    quality = float_array(_get(doc, 'quality factor', list), 'quality factor')
    if quality.size != count:
        raise DecodeError(DropReason.LENGTH_MISMATCH, f"'quality factor' holds {quality.size} "
                          f"values; 'number of gages' = {count}")
    return _measurement_record(doc, count, data, quality, received_ns, honor_time_zone)


def _measurement_record(doc: Mapping[str, Any], count: int, data: np.ndarray,
                        quality: np.ndarray, received_ns: int,
                        honor_time_zone: bool) -> Measurement:
    """The scalar fields' checks and the record, shared by both decoding paths."""
    return Measurement(
        message_version=_get_int(doc, 'message version', 0, 1_000_000, default=MEASUREMENT_VERSION),
        product=_get(doc, 'product', str, default=''),
        serial_number=str(_get(doc, 'system serial number', (str, int), default='')),
        sequence=_get_int(doc, 'sequence number', 0, UINT32_MODULUS - 1),
        stamp_ns=measurement_stamp_ns(doc, honor_time_zone=honor_time_zone),
        channel=_channel(doc), gauge_count=count, strain_ue=data, quality=quality,
        received_ns=received_ns)


# ---------------------------------------------------------------------------- fast path

# `null` has no float64 form in simdjson's buffers, so each null token is read as this
# number and turned back into NaN. It is beyond float32 (a real one must be refused) and
# starts with '-', so it can never join a neighbouring character into another valid
# number: `1null`, `1enull`, `0.null` stay invalid JSON, `null5` overflows.
_NULL_STANDIN = b'-7e77'
_NULL_STANDIN_VALUE = -7e77
_NULL_STANDIN_TEXT = _NULL_STANDIN.decode()
_UTF8_BOM = b'\xef\xbb\xbf'        # simdjson skips one, orjson refuses it
_MEASUREMENT_ARRAYS = ('data', 'quality factor')
# Every field a version 2 measurement carries (docs/odisi-streaming.md); any other key
# sends the message to the general path, which reads the same subset and ignores the rest.
_MEASUREMENT_KEYS = frozenset((
    'message type', 'message version', 'product', 'system serial number',
    'sequence number', 'year', 'month', 'day', 'hours', 'minutes', 'seconds',
    'milliseconds', 'microseconds', 'time zone', 'channel', 'number of gages')
    + _MEASUREMENT_ARRAYS)
_parsers = threading.local()   # a simdjson.Parser is not to be shared between threads


def fast_measurement(json_text: bytes, *, received_ns: int,
                     honor_time_zone: bool = False) -> Measurement | None:
    """The measurement in `json_text`, or None when the general path must decide.

    None covers every message that is not a well-formed measurement (metadata, tare,
    anything bad) and every corner where simdjson and orjson differ: duplicate keys
    (simdjson's lookup finds the first, orjson keeps the last), keys outside the
    documented set, nested arrays (simdjson's buffers flatten them), integers beyond
    64 bits (orjson reads them as floats), a byte order mark, a string holding the
    null stand-in. The general path then gives the one answer, error text included.
    """
    if json_text.startswith(_UTF8_BOM):
        return None
    standins = with_null_standins(json_text)
    if standins is None:
        return None
    text, nulls = standins
    read = _simd_read(text)
    if read is None:
        return None
    fields, data, quality = read
    kind = fields.get('message type')
    if not isinstance(kind, str) or kind.strip().lower() != 'measurement':
        return None
    if nulls:
        hits = 0
        for array in (data, quality):
            standin = array == _NULL_STANDIN_VALUE
            found = int(np.count_nonzero(standin))
            if found:
                array[standin] = np.nan
                hits += found
        if hits != nulls:      # a null elsewhere, or a real -7e77 (beyond float32)
            return None
    try:
        count = _get_int(fields, 'number of gages', 0, MAX_GAUGES_PER_SENSOR)
        check_float32(data, 'data')
        check_float32(quality, 'quality factor')
        if data.size == 0 or data.size != count or quality.size != count:
            return None
        return _measurement_record(fields, count, data, quality, received_ns,
                                   honor_time_zone)
    except DecodeError:
        return None


_OPEN, _N, _U, _L = b'[nul'    # byte values
_STANDIN_BYTES = np.frombuffer(_NULL_STANDIN, dtype=np.uint8)


# Below this size bytes' own search wins (numpy's fixed cost is ~10 us), above it numpy.
_NUMPY_SEARCH_BYTES = 16 * 1024


def with_null_standins(json_text: bytes) -> tuple[bytes, int] | None:
    """(`json_text` with every `null` replaced by the stand-in, how many), or None when
    the text holds other than two `[` (a measurement has two arrays and nothing nested).
    """
    if len(json_text) < _NUMPY_SEARCH_BYTES:
        return _standins_by_bytes(json_text)
    return _standins_by_numpy(json_text)


def _standins_by_bytes(json_text: bytes) -> tuple[bytes, int] | None:
    if json_text.count(b'[') != 2:
        return None
    text = json_text.replace(b'null', _NULL_STANDIN)
    return text, len(text) - len(json_text)    # each replacement adds one byte


def _standins_by_numpy(json_text: bytes) -> tuple[bytes, int] | None:
    """The same in numpy: bytes' search walks a 285 KiB text twice (~0.5 ms), numpy's
    compares take ~0.3 ms."""
    text = np.frombuffer(json_text, dtype=np.uint8)
    if np.count_nonzero(text == _OPEN) != 2:
        return None
    at = np.flatnonzero(text[:-3] == _N)
    if at.size:
        at = at[(text[at + 1] == _U) & (text[at + 2] == _L) & (text[at + 3] == _L)]
    if not at.size:
        return json_text, 0
    out = text.copy()
    for i in range(4):
        out[at + i] = _STANDIN_BYTES[i]
    return np.insert(out, at + 4, _STANDIN_BYTES[4]).tobytes(), int(at.size)


def _simd_read(text: bytes) -> tuple[dict[str, Any], np.ndarray, np.ndarray] | None:
    """Scalar fields (int or str only) and the two arrays as float64, or None.

    No simdjson proxy outlives this call: the parser refuses to parse again while one
    exists, so everything returned is a plain value or a copied buffer.
    """
    parser = getattr(_parsers, 'parser', None)
    if parser is None:
        parser = _parsers.parser = simdjson.Parser()
    try:
        doc = parser.parse(text)
    except RuntimeError:   # a proxy kept somewhere (or BIGINT_ERROR): a new parser next time
        _parsers.parser = None
        return None
    except Exception:      # noqa: BLE001 - whatever simdjson refuses, the general path words
        return None
    try:
        if type(doc) is not simdjson.Object:
            return None
        keys = list(doc.keys())
        if len(set(keys)) != len(keys) or not _MEASUREMENT_KEYS.issuperset(keys):
            return None
        fields: dict[str, Any] = {}
        for key in keys:
            if key in _MEASUREMENT_ARRAYS:
                continue
            value = doc[key]
            if type(value) is str:
                if _NULL_STANDIN_TEXT in value:   # it may have been "null" on the wire
                    return None
            elif type(value) is not int:  # bool, float, null, list, object: general path
                return None
            fields[key] = value
        data, quality = doc['data'], doc['quality factor']
        if type(data) is not simdjson.Array or type(quality) is not simdjson.Array:
            return None
        # raises TypeError on true/false, strings and objects
        data_values = np.frombuffer(data.as_buffer(of_type='d'), dtype=np.float64)
        quality_values = np.frombuffer(quality.as_buffer(of_type='d'), dtype=np.float64)
        if data_values.size != len(data) or quality_values.size != len(quality):
            return None
        return fields, data_values, quality_values
    except Exception:      # noqa: BLE001 - KeyError, TypeError, UnicodeDecodeError, ...
        return None        # (the mock-stream test fails if this ever hides the fast path)


def _tare(doc: dict, received_ns: int) -> Tare:
    count, data = _gauge_data(doc)
    return Tare(
        message_version=_get_int(doc, 'message version', 0, 1_000_000, default=MEASUREMENT_VERSION),
        product=_get(doc, 'product', str, default=''),
        serial_number=str(_get(doc, 'system serial number', (str, int), default='')),
        channel=_channel(doc), gauge_count=count, strain_ue=data, received_ns=received_ns)


def _rate_hz(value: Any) -> float:
    if isinstance(value, bool):
        raise DecodeError(DropReason.WRONG_TYPE, "'measurement rate' is a bool")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        text = value.strip().lower().removesuffix('hz').strip()
        try:
            return float(text) if text else math.nan
        except ValueError:
            pass
    raise DecodeError(DropReason.BAD_VALUE, f"'measurement rate' = {_short(value)}; expected "
                      "a number of Hz")


def _sensor(doc: Any) -> SensorConfig:
    if not isinstance(doc, dict):
        raise DecodeError(DropReason.WRONG_TYPE, f"a 'sensors' entry is {type(doc).__name__}; "
                          'expected an object')
    pitch_mm = _get_number(doc, 'gage pitch (mm)', default=math.nan)
    gages: list[Gage] = []
    for entry in _get(doc, 'gages', list, default=[]):
        if not isinstance(entry, dict):
            raise DecodeError(DropReason.WRONG_TYPE, "a 'gages' entry is not an object")
        gages.append(Gage(name=str(_get(entry, 'gage name', (str, int), default='')),
                          location_m=_get_number(entry, 'location (mm)') * 1e-3,
                          index=_get_int(entry, 'index', 0, 10_000_000, default=len(gages))))
    segments: list[Segment] = []
    for entry in _get(doc, 'segments', list, default=[]):
        if not isinstance(entry, dict):
            raise DecodeError(DropReason.WRONG_TYPE, "a 'segments' entry is not an object")
        segments.append(Segment(name=str(_get(entry, 'segment name', (str, int), default='')),
                                location_m=_get_number(entry, 'location (mm)') * 1e-3,
                                size=_get_int(entry, 'size', 0, 10_000_000),
                                index=_get_int(entry, 'index', 0, 10_000_000,
                                               default=len(segments))))
    if segments and not (math.isfinite(pitch_mm) and pitch_mm > 0.0):
        raise DecodeError(DropReason.BAD_VALUE, f"'gage pitch (mm)' = {pitch_mm}; segments "
                          'need a pitch > 0')
    sensor = SensorConfig(
        channel=_channel(doc), sensor_name=str(_get(doc, 'sensor name', (str, int), default='')),
        sensor_type=str(_get(doc, 'sensor type', (str, int), default='')),
        length_m=_get_number(doc, 'length (m)', default=math.nan),
        gage_pitch_m=pitch_mm * 1e-3, units=str(_get(doc, 'units', str, default='')),
        gages=tuple(gages), segments=tuple(segments))
    if sensor.gauge_count > MAX_GAUGES_PER_SENSOR:
        raise DecodeError(DropReason.BAD_VALUE, f'sensor on channel {sensor.channel} '
                          f'describes {sensor.gauge_count} gauges; expected at most '
                          f'{MAX_GAUGES_PER_SENSOR}')
    if not gages and not segments and sensor.gauge_count == 0:
        # Read as one full-fiber segment, it would describe nothing any measurement matches.
        raise DecodeError(DropReason.BAD_VALUE, f'sensor on channel {sensor.channel} lists no '
                          f"gages or segments and its 'length (m)' = {sensor.length_m} / "
                          f"'gage pitch (mm)' = {pitch_mm} gives no gauge; expected both > 0")
    check_positions(sensor)
    return sensor


def check_positions(sensor: SensorConfig) -> None:
    """Refuse a layout whose positions, as published (float32), have no order along the fiber.

    Strain is checked against float32 for the same reason: a location of 1e300 mm is a
    finite float64 but an infinite `s` on the wire, and positions 10 nm apart 1 km out
    are distinct in float64 but equal in float32.
    """
    with np.errstate(over='ignore', invalid='ignore'):
        positions = np.sort(sensor.positions_m()).astype(np.float32)
    if positions.size == 0:
        return
    if not np.isfinite(positions).all():
        raise DecodeError(DropReason.BAD_VALUE, f'sensor on channel {sensor.channel}: a gauge '
                          'position is beyond the float32 range of the strain message')
    steps = np.diff(positions)
    if steps.size and not (steps > 0.0).all():
        at = float(positions[int(np.argmin(steps > 0.0))])
        raise DecodeError(DropReason.BAD_VALUE, f'sensor on channel {sensor.channel}: two '
                          f'gauges share the float32 position {at:.9g} m; expected strictly '
                          'increasing positions')


def _metadata(doc: dict, json_text: bytes, received_ns: int) -> Metadata:
    system_status = _get(doc, 'system status', str)
    try:
        status = SystemStatus(system_status.strip().lower())
    except ValueError:
        status = SystemStatus.OTHER
    entries = _get(doc, 'sensors', list, default=[])
    # Bounded before any layout is built: each costs up to ~13 ms (1,000,000 gauges).
    if len(entries) > 8:
        raise DecodeError(DropReason.BAD_VALUE, f"'sensors' lists {len(entries)} entries; "
                          'expected at most one per channel 1..8')
    sensors = tuple(_sensor(entry) for entry in entries)
    channels = [sensor.channel for sensor in sensors]
    if len(set(channels)) != len(channels):
        raise DecodeError(DropReason.BAD_VALUE, f"'sensors' describes channels {channels}; "
                          'expected each channel once')

    def text(key: str) -> str:
        value = doc.get(key, '')
        return value if isinstance(value, str) else str(value)

    return Metadata(
        status=status, system_status=system_status,
        measurement_rate_hz=_rate_hz(doc.get('measurement rate', math.nan)),
        sensors=sensors, test_name=text('test name'), notes=text('notes'),
        product=text('product'), file_type=text('file type'),
        software_version=text('software version'), hardware_version=text('hardware version'),
        json_text=bytes(json_text), received_ns=received_ns)
