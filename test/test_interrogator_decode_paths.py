"""The fast measurement path (simdjson) and the general path (orjson) give one answer.

`decode_message` tries `fast_measurement` first and falls back to the orjson path
whenever the fast path cannot vouch for a message. What must hold: for any bytes, the
default decoder's result (the Measurement, or the DropReason and its detail) equals the
orjson path's, and the mock's real stream, null gauges included, takes the fast path.
"""
from __future__ import annotations

import json
import threading

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctsdr_interrogator import protocol
from ctsdr_interrogator.bench import make_stream
from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.encoding import Instrument, measurement_document
from ctsdr_interrogator.protocol import DecodeError, Measurement, decode_message, fast_measurement
from ctsdr_interrogator.session import OdisiSession, SessionConfig, StrainEvent

pytest.importorskip('simdjson')   # requirements.txt pins it; the code runs without it

STAMP_NS = 1_760_000_000_125_000_000
F32_MAX = float(np.finfo(np.float32).max)


def outcome(text: bytes, **kw) -> tuple:
    """A comparable summary: the record's every field (arrays as dtype + bytes) or the drop."""
    try:
        message = decode_message(text, received_ns=7, **kw)
    except DecodeError as exc:
        return ('drop', exc.reason, exc.detail)
    fields = []
    for key, value in vars(message).items():
        if isinstance(value, np.ndarray):
            value = (value.dtype.str, value.shape, value.tobytes())
        fields.append((key, value))
    return (type(message).__name__, tuple(fields))


def agree(text: bytes) -> tuple:
    fast, general = outcome(text), outcome(text, loads=orjson.loads)
    assert fast == general, text[:300]
    return fast


def measurement_text(data, quality=None, **changes) -> bytes:
    quality = [0.9] * len(data) if quality is None else quality
    doc = measurement_document(sequence=3, stamp_ns=STAMP_NS, channel=1, data=list(data),
                               quality=list(quality), instrument=Instrument())
    doc.update(changes)
    return json.dumps(doc, separators=(',', ':'), allow_nan=False).encode()   # any int size


def texts_of(frames: list[bytes]) -> list[bytes]:
    return [f[:f.rindex(b'\r\n')] for f in frames]


# -- the real stream takes the fast path and gives the general path's record -----------

@pytest.mark.parametrize('gauges, count', [(70, 5), (460, 5), (25_800, 2)])
def test_the_mock_stream_takes_the_fast_path_with_the_same_record(gauges, count):
    _, frames = make_stream(gauges, count)
    nulls = 0
    for text in texts_of(frames):
        assert fast_measurement(text, received_ns=7) is not None
        kind, fields = agree(text)
        assert kind == 'Measurement'
        nulls += int(np.isnan(decode_message(text, received_ns=7).strain_ue).sum())
    if gauges == 25_800:
        assert nulls > 0          # the model's null gauges are in this stream


def test_the_session_decodes_through_the_fast_path_by_default(monkeypatch):
    calls = []
    real = protocol.fast_measurement

    def counting(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(protocol, 'fast_measurement', counting)
    meta, frames = make_stream(460, 3)
    # the default tries it on the metadata too (and declines); a given `loads` never does
    for config, expected_calls in ((SessionConfig(), 4), (SessionConfig(loads=json.loads), 0)):
        calls.clear()
        session = OdisiSession(config)
        session.on_connect()
        events = session.feed(meta + b''.join(frames), 1)
        assert len([e for e in events if isinstance(e, StrainEvent)]) == 3
        assert session.stats.dropped == 0
        assert len(calls) == expected_calls


# -- generated measurements: null positions, integers, any finite float32 value --------

_value = st.one_of(
    st.none(),
    st.floats(min_value=-F32_MAX, max_value=F32_MAX, allow_nan=False),
    st.integers(min_value=-2**63, max_value=2**64 - 1),
    st.decimals(min_value=-10**6, max_value=10**6, places=2, allow_nan=False,
                allow_infinity=False).map(float))


@settings(max_examples=200, deadline=None)
@given(data=st.lists(_value, min_size=1, max_size=80),
       quality_null=st.booleans(), pretty=st.booleans())
def test_generated_measurements_decode_alike(data, quality_null, pretty):
    quality = [None if (quality_null and i % 3 == 0) else 0.5 for i in range(len(data))]
    text = measurement_text(data, quality)
    if pretty:   # whitespace and key order as another writer might put them
        text = json.dumps(orjson.loads(text), indent=1, sort_keys=True).encode()
    kind, _ = agree(text)
    finite = [v for v in data if v is not None]
    if kind == 'Measurement':
        record = decode_message(text, received_ns=7)
        np.testing.assert_array_equal(np.isnan(record.strain_ue), [v is None for v in data])
    else:   # only an integer beyond float32 may be refused here
        assert any(abs(v) > F32_MAX for v in finite)


# -- hostile input: every corner where the two parsers differ ------------------------

GOOD = measurement_text([1.5, None, -2.25, 3])
HOSTILE = {
    'booleans in data': measurement_text([1.5, True, 3, 4]),
    'a string in data': measurement_text([1.5, '2', 3, 4]),
    'the string "null" in data': measurement_text([1.5, 'null', 3, 4]),
    'nested arrays of one value': measurement_text([[1.5], [2], [3], [4]]),
    'a nested array': measurement_text([[1.5, 2], 3, 4]),
    'an object in data': measurement_text([{'a': 1}, 2, 3, 4]),
    'beyond float32': measurement_text([1.5, 1e39, 3, 4]),
    'the null stand-in as a real value': measurement_text([1.5, -7e77, 3, 4]),
    'the stand-in and a null': measurement_text([None, -7e77, 3, 4]),
    'the stand-in in quality, a null in data': measurement_text([None, 2, 3, 4],
                                                                [0.5, -7e77, 0.5, 0.5]),
    'NaN token': GOOD.replace(b'-2.25', b'NaN'),
    'Infinity token': GOOD.replace(b'-2.25', b'-Infinity'),
    'overflowing number': GOOD.replace(b'-2.25', b'1e400'),
    'integer of 400 digits in data': GOOD.replace(b'-2.25', b'9' * 400),
    'integer beyond 64 bits in data': GOOD.replace(b'-2.25', b'18446744073709551616'),
    'integer beyond 64 bits as sequence': measurement_text(
        [1.0], **{'sequence number': 2**64}),
    'integer below int64 as channel': GOOD.replace(b'"channel":1', b'"channel":-9223372036854775809'),
    'a null fused to a number': GOOD.replace(b'null', b'1null'),
    'a null after a decimal point': GOOD.replace(b'null', b'0.' + b'0' * 50 + b'null'),
    'a fused null balanced by a real stand-in': measurement_text([1.5, None, -7e77, 4]).replace(
        b'null', b'0.' + b'0' * 50 + b'null'),
    'null after an exponent': GOOD.replace(b'null', b'1e-null'),
    'null followed by digits': GOOD.replace(b'null', b'null5'),
    'two nulls fused': GOOD.replace(b'null', b'nullnull'),
    'null in the product': measurement_text([1.0, None], product='nullsoft'),
    'the stand-in in the product': measurement_text([1.0, None], product='-7e77'),
    'null in the product balanced by a real stand-in': measurement_text([1.0, -7e77],
                                                                        product='nullsoft'),
    'the stand-in in the product, no null': measurement_text([1.0, 2.0], product='x-7e77'),
    'an escaped backslash before null': GOOD.replace(b'"product":"', b'"product":"\\\\null'),
    'a newline escape touching "ull"': GOOD.replace(b'"product":"', b'"product":"\\null'),
    'null as the time zone': measurement_text([1.0], **{'time zone': None}),
    'null as microseconds': measurement_text([1.0], microseconds=None),
    'null as the product': measurement_text([1.0], product=None),
    'float channel': measurement_text([1.0], channel=1.0),
    'bool channel': measurement_text([1.0], channel=True),
    'string sequence': measurement_text([1.0], **{'sequence number': '3'}),
    'integer serial number': measurement_text([1.0], **{'system serial number': 1234}),
    'list as product': measurement_text([1.0], product=['a']),
    'object as time zone': measurement_text([1.0], **{'time zone': {'a': 1}}),
    'unknown field': measurement_text([1.0], extra=1),
    'unknown field holding 1e400': measurement_text([1.0], extra=0).replace(
        b'"extra":0', b'"extra":1e400'),
    'upper-case message type': measurement_text([1.0], **{'message type': ' Measurement '}),
    'metadata type on measurement fields': measurement_text([1.0],
                                                            **{'message type': 'metadata'}),
    'tare type on measurement fields': measurement_text([1.0], **{'message type': 'tare'}),
    'unknown message type': measurement_text([1.0], **{'message type': 'status'}),
    'no data': measurement_text([1.0]).replace(b'"data":[1.0],', b''),
    'no quality': measurement_text([1.0]).replace(b',"quality factor":[0.9]', b''),
    'empty data': measurement_text([], **{'number of gages': 0}),
    'count mismatch': measurement_text([1.0, 2.0], **{'number of gages': 3}),
    'quality mismatch': measurement_text([1.0, 2.0], [0.5]),
    'month 13': measurement_text([1.0], month=13),
    '30 February': measurement_text([1.0], month=2, day=30),
    'dated 2100': measurement_text([1.0], year=2100),
    'duplicate data, the bad one last': GOOD[:-1] + b',"data":[true,1,2,3]}',
    'duplicate data, the bad one first': GOOD.replace(b'{', b'{"data":[true],', 1),
    'duplicate channel': GOOD[:-1] + b',"channel":2}',
    'duplicate message type': GOOD[:-1] + b',"message type":"tare"}',
    'escaped key': GOOD.replace(b'"channel"', b'"\\u0063hannel"'),
    'escaped key giving a duplicate': GOOD[:-1] + b',"\\u0063hannel":9}',
    'byte order mark': b'\xef\xbb\xbf' + GOOD,
    'trailing NUL': GOOD + b'\x00',
    'trailing garbage': GOOD + b' x',
    'trailing whitespace': GOOD + b' \r\n',
    'two documents': GOOD + GOOD,
    'invalid UTF-8 in the product': GOOD.replace(b'"product":"', b'"product":"\xff'),
    'invalid UTF-8 in a key': GOOD.replace(b'"product"', b'"pro\xffduct"'),
    'UTF-8 surrogate bytes': GOOD.replace(b'"product":"', b'"product":"\xed\xa0\x80'),
    'lone surrogate escape': GOOD.replace(b'"product":"', b'"product":"\\ud800'),
    'control character in a string': GOOD.replace(b'"product":"', b'"product":"\x01'),
    'trailing comma': GOOD.replace(b'-2.25', b'-2.25,'),
    'leading zero': GOOD.replace(b'-2.25', b'-02.25'),
    'plus sign': GOOD.replace(b'-2.25', b'+2.25'),
    'deep nesting': GOOD[:-1] + b',"x":' + b'[' * 5000 + b']' * 5000 + b'}',
    'deep nesting in data': GOOD.replace(b'[1.5', b'[' + b'[' * 2000 + b']' * 2000 + b',1.5'),
    'negative zero': GOOD.replace(b'-2.25', b'-0'),
    'negative zero float': GOOD.replace(b'-2.25', b'-0.0'),
    'subnormal': GOOD.replace(b'-2.25', b'5e-324'),
    'underflow': GOOD.replace(b'-2.25', b'1e-400'),
    'long mantissa': GOOD.replace(b'-2.25', b'2.' + b'3' * 3000),
    'array at the top': b'[' + GOOD + b']',
    'a number at the top': b'3',
    'empty': b'',
    'metadata': orjson.dumps({'message type': 'metadata', 'system status': 'measuring',
                              'sensors': [{'channel': 1, 'length (m)': 0.013,
                                           'gage pitch (mm)': 0.65}]}),
    'tare': orjson.dumps({'message type': 'tare', 'channel': 1, 'number of gages': 2,
                          'data': [1, None]}),
    'acknowledgement': orjson.dumps({'message type': 'metadata', 'system status': ''}),
}


@pytest.mark.parametrize('name', sorted(HOSTILE))
def test_hostile_input_gives_the_general_paths_answer(name):
    agree(HOSTILE[name])


@pytest.mark.parametrize('name', [
    'nested arrays of one value', 'the null stand-in as a real value', 'the stand-in and a null',
    'a fused null balanced by a real stand-in', 'null in the product',
    'null in the product balanced by a real stand-in',
    'duplicate data, the bad one last', 'duplicate channel', 'escaped key giving a duplicate',
    'byte order mark', 'integer beyond 64 bits as sequence', 'unknown field holding 1e400'])
def test_the_fast_path_declines_where_simdjson_would_answer_differently(name):
    """Each of these parses under simdjson into something orjson would not say."""
    assert fast_measurement(HOSTILE[name], received_ns=7) is None


def test_the_fast_path_keeps_what_it_can_vouch_for():
    for name in ('negative zero', 'subnormal', 'long mantissa', 'escaped key',
                 'integer serial number', 'trailing whitespace'):
        assert isinstance(fast_measurement(HOSTILE[name], received_ns=7), Measurement), name
    record = fast_measurement(GOOD, received_ns=7)
    np.testing.assert_array_equal(record.strain_ue, [1.5, np.nan, -2.25, 3.0])


# -- random damage to a real message -------------------------------------------------

_PIECES = [b'null', b'-7e77', b'[', b']', b',', b'"', b'1', b'.', b'e', b'-', b'true', b'{',
           b'}', b':', b'\\', b' ', b'0', b'9' * 25, b'\xff', b'"data":[1]', b'u']


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(min_value=0), st.integers(min_value=0, max_value=4),
                          st.sampled_from(_PIECES)), min_size=1, max_size=4))
def test_damaged_messages_decode_alike(edits):
    text = bytearray(measurement_text([1.5, None, -2.25, None, 0.5], [0.9, None, 1, 2, 3]))
    for at, cut, piece in edits:
        at %= len(text) + 1
        text[at:at + cut] = piece
    agree(bytes(text))


# -- parser life: threads and a proxy kept alive -------------------------------------

def test_threads_decode_side_by_side():
    texts = texts_of(make_stream(460, 10)[1])
    expected = [outcome(t, loads=orjson.loads) for t in texts]
    failures: list[str] = []

    def work() -> None:
        for _ in range(20):
            for text, want in zip(texts, expected):
                if outcome(text) != want:
                    failures.append('differs')

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60.0)
    assert failures == []


def test_a_kept_simdjson_proxy_costs_one_message_the_fast_path_not_its_record():
    fast_measurement(GOOD, received_ns=7)
    kept = protocol._parsers.parser.parse(b'[1, 2]')   # what a careless caller might hold
    assert fast_measurement(GOOD, received_ns=7) is None       # the parser is busy
    assert agree(GOOD)[0] == 'Measurement'                     # the general path answers
    assert fast_measurement(GOOD, received_ns=7) is not None   # and a new parser is in use
    del kept


# -- the null stand-ins ---------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from([b'null', b'nul', b'ull', b'n', b'[', b'1', b',', b'"', b'l',
                                 b'nnull', b'nulll', b'\xff']), max_size=30))
def test_null_standins_equal_bytes_replace(pieces):
    text = b''.join(pieces)
    want = (None if text.count(b'[') != 2
            else (text.replace(b'null', b'-7e77'), text.count(b'null')))
    assert protocol._standins_by_bytes(text) == want
    assert protocol._standins_by_numpy(text) == want
    assert protocol.with_null_standins(text) == want


@pytest.mark.parametrize('change', [
    lambda t: t,
    lambda t: t.replace(b'null', b'1null', 1),
    lambda t: t.replace(b'null', b'0.' + b'0' * 50 + b'null', 1).replace(b',', b',-7e77,', 1),
    lambda t: t.replace(b'null', b'-7e77', 1),
    lambda t: t.replace(b'null', b'[null]', 1),
    lambda t: t.replace(b'"data":[', b'"data":[[', 1).replace(b'],"quality', b']],"quality', 1),
    lambda t: t.replace(b'null', b'true', 1),
    lambda t: t[:-1] + b',"channel":3}',
])
def test_large_messages_decode_alike(change):
    """Above 16 KiB the nulls are found with numpy instead of bytes.replace."""
    text = texts_of(make_stream(2000, 1)[1])[0]
    assert len(text) > protocol._NUMPY_SEARCH_BYTES and b'null' in text
    agree(change(text))


def test_the_session_counts_measurements_the_fast_path_declined():
    """The same record either way, but ~3x slower: /diagnostics says how many went slow."""
    meta, frames = make_stream(70, 3)
    declined = measurement_text([1.5] * 70)
    declined = declined[:-1] + b',"channel":1}'          # a duplicate key: orjson decides
    assert fast_measurement(declined, received_ns=7) is None
    assert isinstance(decode_message(declined, received_ns=7), Measurement)
    for config, fast_path, expected in ((SessionConfig(), True, 1),
                                        (SessionConfig(loads=orjson.loads), False, 0)):
        session = OdisiSession(config)
        assert session.fast_path is fast_path
        session.on_connect()
        events = session.feed(meta + b''.join(frames) + FrameFormat().encode(declined), 1)
        assert len([e for e in events if isinstance(e, StrainEvent)]) == 4
        assert session.stats.fast_path_declined == expected
