"""Framer: any split of the stream, garbage, and a bounded buffer."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.framer import Framer, split_frame
from interrogator_helpers import measurement_frame, session_stream

STREAM = session_stream(n_measurements=3, count=8)
EXPECTED = STREAM.split(b'\x00')[:-1]


def feed_all(framer: Framer, chunks) -> list[bytes]:
    out: list[bytes] = []
    for chunk in chunks:
        out.extend(framer.feed(chunk))
    return out


def test_every_two_way_split_point_yields_the_same_frames():
    for cut in range(len(STREAM) + 1):
        framer = Framer()
        assert feed_all(framer, [STREAM[:cut], STREAM[cut:]]) == EXPECTED, cut
        assert framer.buffered_bytes == 0


def test_one_byte_at_a_time_and_all_at_once():
    framer = Framer()
    assert feed_all(framer, (STREAM[i:i + 1] for i in range(len(STREAM)))) == EXPECTED
    assert Framer().feed(STREAM) == EXPECTED
    assert framer.stats.frames == len(EXPECTED)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=len(STREAM)), max_size=30))
def test_any_set_of_split_points(cuts):
    points = [0, *sorted(cuts), len(STREAM)]
    chunks = [STREAM[a:b] for a, b in zip(points, points[1:])]
    assert feed_all(Framer(), chunks) == EXPECTED


@settings(max_examples=200, deadline=None)
@given(garbage=st.binary(max_size=3000), cut=st.integers(min_value=1, max_value=64))
def test_garbage_then_terminator_then_stream_resynchronises(garbage, cut):
    framer = Framer(max_buffer_bytes=1024)
    data = garbage + b'\x00' + STREAM
    frames = feed_all(framer, (data[i:i + cut] for i in range(0, len(data), cut)))
    assert frames[-len(EXPECTED):] == EXPECTED
    assert framer.buffered_bytes <= 1024


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=5000))
def test_arbitrary_bytes_never_raise_and_stay_bounded(data):
    framer = Framer(max_buffer_bytes=256)
    for i in range(0, len(data), 97):
        for frame in framer.feed(data[i:i + 97]):
            assert b'\x00' not in frame
            try:
                split_frame(frame)
            except InterrogatorError:
                pass
        assert framer.buffered_bytes <= 256


def test_256_mb_without_terminator_stays_within_the_bound_then_resyncs():
    bound = 1 << 20
    framer = Framer(max_buffer_bytes=bound)
    chunk = b'x' * (1 << 20)
    peak = 0
    for _ in range(256):                      # 256 MB, never a NUL
        assert framer.feed(chunk) == []
        peak = max(peak, framer.buffered_bytes)
    assert peak <= bound
    assert framer.stats.overflows == 1
    frame = measurement_frame(7)
    # the junk run ends at the next NUL, the frame after it comes through whole
    assert framer.feed(b'tail\x00' + frame) == [frame[:-1]]
    assert framer.stats.overflow_bytes == 256 * (1 << 20) + 4


def test_oversized_terminated_frame_is_discarded_and_counted():
    framer = Framer(max_buffer_bytes=64)
    big = b'{' + b'a' * 100 + b'}\r\n0000\x00'
    small = b'{"x":1}\r\n0000\x00'
    assert framer.feed(big + small) == [small[:-1]]
    assert framer.feed(big[:50]) == [] and framer.feed(big[50:] + small) == [small[:-1]]
    assert framer.stats.overflows == 2


def test_reset_drops_the_unterminated_tail():
    framer = Framer()
    framer.feed(STREAM[:-10])
    assert framer.reset() > 0
    assert framer.buffered_bytes == 0
    assert framer.feed(STREAM) == EXPECTED


def test_split_frame_parts_and_errors():
    frame = measurement_frame(3)[:-1]
    parts = split_frame(frame)
    assert parts.json_text.startswith(b'{') and parts.json_text.endswith(b'}')
    assert len(parts.checksum_hex) == 4 and parts.leading_bytes == 0
    assert split_frame(b'junk' + frame).leading_bytes == 4
    with pytest.raises(InterrogatorError, match='no CRLF'):
        split_frame(b'{"a": 1}')
    with pytest.raises(InterrogatorError, match='4 hex digits'):
        split_frame(b'{"a": 1}\r\nXYZW')
    with pytest.raises(InterrogatorError, match='no JSON object'):
        split_frame(b'abc\r\n0000')
    with pytest.raises(InterrogatorError, match='>= 16'):
        Framer(max_buffer_bytes=1)
