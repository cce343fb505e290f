"""The strain message contract and the numpy-serialized Path."""
from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from hypothesis import given, settings, strategies as st
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from ctsdr_shape.errors import ShapeError
from ctsdr_shape.path_cdr import serialize_planar_path
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import (MAX_STRAIN_GAUGES, MAX_STRAIN_MSG_BYTES, OversizeMessage,
                                   SerializedLayout, check_serialized, frame_to_msg,
                                   msg_to_frame, serialize_frame)


def _frame(n: int = 50) -> StrainFrame:
    rng = np.random.default_rng(1)
    strain = rng.normal(0.0, 500.0, n)
    strain[3] = np.nan
    return StrainFrame.create(stamp_ns=1_765_000_000_123_456_789, frame_id='ctsdr_fiber',
                              s_m=np.arange(n) * 0.00065, strain_ue=strain,
                              quality=rng.uniform(0.0, 1.0, n))


def test_strain_message_layout() -> None:
    msg = frame_to_msg(_frame())
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 50, 12, 600)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('s', 0, PointField.FLOAT32, 1), ('strain', 4, PointField.FLOAT32, 1),
        ('quality', 8, PointField.FLOAT32, 1)]
    assert msg.is_dense is False
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_000, 123_456_789)


def test_strain_message_round_trips_through_the_wire() -> None:
    frame = _frame()
    back = msg_to_frame(deserialize_message(serialize_message(frame_to_msg(frame)), PointCloud2))
    assert back.stamp_ns == frame.stamp_ns and back.frame_id == 'ctsdr_fiber'
    np.testing.assert_allclose(back.s_m, frame.s_m, rtol=1e-6)
    np.testing.assert_allclose(back.strain_ue, frame.strain_ue, rtol=1e-6)
    np.testing.assert_allclose(back.quality, frame.quality, rtol=1e-6)


_F32 = st.floats(width=32, allow_nan=True, allow_infinity=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(_F32, _F32), min_size=0, max_size=60),
       st.integers(0, (2 ** 31 - 1) * 1_000_000_000))
def test_any_frame_round_trips(values: list[tuple[float, float]], stamp_ns: int) -> None:
    n = len(values)
    strain = np.array([v[0] for v in values], dtype=np.float64)
    quality = np.array([v[1] for v in values], dtype=np.float64)
    frame = StrainFrame.create(stamp_ns=stamp_ns, frame_id='fiber', s_m=np.arange(n) * 0.00065,
                               strain_ue=strain, quality=quality)
    msg = deserialize_message(serialize_message(frame_to_msg(frame)), PointCloud2)
    back = msg_to_frame(msg)
    assert back.stamp_ns == stamp_ns and back.size == n
    np.testing.assert_array_equal(back.strain_ue, strain)  # f32 values survive exactly
    np.testing.assert_array_equal(back.quality, quality)
    assert msg.is_dense == bool(np.isfinite(strain).all())


@pytest.mark.parametrize('bigendian', [False, True])
def test_reader_accepts_float64_fields_in_any_order_and_byte_order(bigendian: bool) -> None:
    order = '>' if bigendian else '<'
    points = np.zeros(4, dtype=[('pad', 'u1', (3,)), ('strain', order + 'f8'),
                                ('s', order + 'f8')])
    points['strain'] = [1.0, -2.0, np.nan, 4.0]
    points['s'] = [0.1, 0.2, 0.3, 0.4]
    msg = PointCloud2(height=1, width=4, is_bigendian=bigendian,
                      point_step=points.dtype.itemsize, data=points.tobytes())
    msg.fields = [PointField(name='strain', offset=points.dtype.fields['strain'][1],
                             datatype=PointField.FLOAT64, count=1),
                  PointField(name='s', offset=points.dtype.fields['s'][1],
                             datatype=PointField.FLOAT64, count=1)]
    frame = msg_to_frame(msg)
    np.testing.assert_array_equal(frame.s_m, [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(frame.strain_ue[[0, 1, 3]], [1.0, -2.0, 4.0])
    assert np.isnan(frame.quality).all()


def test_reader_rejects_contract_breaches() -> None:
    msg = frame_to_msg(_frame())
    msg.fields = msg.fields[:1]
    with pytest.raises(ShapeError, match="no field 'strain'"):
        msg_to_frame(msg)
    short = frame_to_msg(_frame())
    short.width = 51
    with pytest.raises(ShapeError, match='holds 600 bytes; 51 points of 12 bytes need 612'):
        msg_to_frame(short)
    wrong = frame_to_msg(_frame())
    wrong.fields[1].datatype = PointField.INT16
    with pytest.raises(ShapeError, match="field 'strain' has datatype 3"):
        msg_to_frame(wrong)


@pytest.mark.parametrize('bigendian', [False, True])
def test_serialized_layout_is_read_without_deserializing(bigendian: bool) -> None:
    frame = _frame(50)
    msg = frame_to_msg(frame)
    msg.header.frame_id = 'a frame id of some length'
    msg.is_bigendian = bigendian            # the point order; the CDR stays little-endian
    for raw in (serialize_message(msg), serialize_frame(frame)):
        assert check_serialized(raw) == SerializedLayout(1, 50, 12, 600)
    # the instrument's largest sensor passes
    big = StrainFrame.create(stamp_ns=1, frame_id='f', s_m=np.arange(MAX_STRAIN_GAUGES) * 1e-3,
                             strain_ue=np.zeros(MAX_STRAIN_GAUGES))
    assert check_serialized(serialize_frame(big)).width == MAX_STRAIN_GAUGES


def test_serialized_limits_refuse_before_deserializing() -> None:
    raw = serialize_frame(_frame(50))
    with pytest.raises(OversizeMessage, match=f'of {MAX_STRAIN_MSG_BYTES + 1} bytes is over'):
        check_serialized(raw + bytes(MAX_STRAIN_MSG_BYTES + 1 - len(raw)))
    # a small message that declares a huge layout
    msg = frame_to_msg(_frame(50))
    msg.width = MAX_STRAIN_GAUGES + 1
    with pytest.raises(OversizeMessage, match='declares 1 x 38501 = 38501 gauges'):
        check_serialized(serialize_message(msg))
    with pytest.raises(OversizeMessage, match='declares 38501 gauges'):
        msg_to_frame(msg)                   # the offline path keeps the same limit
    msg = frame_to_msg(_frame(50))
    msg.point_step = 65
    with pytest.raises(OversizeMessage, match='point_step 65 bytes'):
        check_serialized(serialize_message(msg))
    msg = frame_to_msg(_frame(50))
    msg.fields = msg.fields * 6
    with pytest.raises(OversizeMessage, match='18 fields'):
        check_serialized(serialize_message(msg))
    # cut anywhere: a clear ShapeError, never an exception of another type
    for cut in (0, 3, 10, 40, 100, len(raw) - 2):
        with pytest.raises(ShapeError):
            check_serialized(raw[:cut])


def _reference_path(stamp_ns: int, frame_id: str, x, y, heading) -> Path:
    path = Path()
    path.header.stamp.sec, path.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    path.header.frame_id = frame_id
    for xi, yi, hi in zip(x, y, heading):
        pose = PoseStamped()
        pose.header = path.header
        pose.pose.position.x, pose.pose.position.y = float(xi), float(yi)
        pose.pose.orientation.z, pose.pose.orientation.w = float(np.sin(hi / 2)), float(np.cos(hi / 2))
        path.poses.append(pose)
    return path


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 12),
       frame_id=st.text(st.characters(exclude_characters='\x00', exclude_categories=('Cs',)),
                        max_size=12),
       stamp_ns=st.integers(0, (2 ** 31 - 1) * 1_000_000_000))
def test_numpy_path_equals_rclpy_serialization(n: int, frame_id: str, stamp_ns: int) -> None:
    rng = np.random.default_rng(n)
    x, y, heading = rng.normal(size=(3, n))
    ours = serialize_planar_path(stamp_ns=stamp_ns, frame_id=frame_id, x_m=x, y_m=y,
                                 heading_rad=heading)
    reference = _reference_path(stamp_ns, frame_id, x, y, heading)
    # Same length as rclpy's own bytes (padding content differs: Fast CDR leaves it unset)
    assert len(ours) == len(serialize_message(reference))
    assert deserialize_message(ours, Path) == reference


@settings(max_examples=60, deadline=None)
@given(frame_id=st.text(st.characters(exclude_characters='\x00', exclude_categories=('Cs',)),
                        max_size=12),
       stamp_ns=st.integers(0, (2 ** 31 - 1) * 1_000_000_000),
       xyh=st.tuples(*[st.floats(-1.0, 1.0)] * 3))
def test_numpy_tip_and_error_equal_rclpy_serialization(frame_id: str, stamp_ns: int,
                                                       xyh: tuple[float, float, float]) -> None:
    from std_msgs.msg import Float64

    from ctsdr_shape.path_cdr import serialize_float64, serialize_planar_pose_stamped
    x, y, heading = xyh
    ours = serialize_planar_pose_stamped(stamp_ns=stamp_ns, frame_id=frame_id, x_m=x, y_m=y,
                                         heading_rad=heading)
    reference = _reference_path(stamp_ns, frame_id, [x], [y], [heading]).poses[0]
    assert len(ours) == len(serialize_message(reference))
    assert deserialize_message(ours, PoseStamped) == reference
    assert serialize_float64(x) == serialize_message(Float64(data=x))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 300), frame_id=st.text(
    st.characters(min_codepoint=33, max_codepoint=126), min_size=0, max_size=17),
    stamp_ns=st.integers(0, 2**31 * 10**9 - 1), with_nan=st.booleans())
def test_strain_bytes_equal_the_rclpy_message(n: int, frame_id: str, stamp_ns: int,
                                              with_nan: bool) -> None:
    """odisi_node publishes serialize_frame's bytes: they must be frame_to_msg's message."""
    from ctsdr_shape.strain_msg import serialize_frame
    strain = np.random.default_rng(n).normal(0.0, 300.0, n)
    if with_nan:
        strain[n // 2] = np.nan
    frame = StrainFrame.create(stamp_ns=stamp_ns, frame_id=frame_id,
                               s_m=np.arange(n) * 0.00065, strain_ue=strain)
    data = serialize_frame(frame)
    expected = frame_to_msg(frame)
    assert len(data) == len(serialize_message(expected))
    got = deserialize_message(data, PointCloud2)
    assert got.header == expected.header and got.fields == expected.fields
    assert (got.height, got.width, got.is_bigendian, got.point_step, got.row_step,
            got.is_dense) == (expected.height, expected.width, expected.is_bigendian,
                              expected.point_step, expected.row_step, expected.is_dense)
    assert bytes(got.data) == bytes(expected.data)


def _same_frame(a: StrainFrame, b: StrainFrame) -> None:
    assert (a.stamp_ns, a.frame_id) == (b.stamp_ns, b.frame_id)
    for name in ('s_m', 'strain_ue', 'quality'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(_F32, _F32), min_size=0, max_size=60),
       st.integers(0, (2 ** 31 - 1) * 1_000_000_000),
       st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=0x2FF), min_size=1,
               max_size=9))
def test_cdr_fast_path_reads_what_rclpy_reads(values, stamp_ns: int, frame_id: str) -> None:
    """shape_node's numpy read of serialize_frame's bytes == rclpy + msg_to_frame."""
    from ctsdr_shape.strain_msg import cdr_to_frame, serialize_frame
    n = len(values)
    frame = StrainFrame.create(stamp_ns=stamp_ns, frame_id=frame_id,
                               s_m=np.arange(n) * 0.00065,
                               strain_ue=np.array([v[0] for v in values], dtype=np.float64),
                               quality=np.array([v[1] for v in values], dtype=np.float64))
    raw = serialize_frame(frame)
    fast = cdr_to_frame(raw)
    assert fast is not None
    _same_frame(fast, msg_to_frame(deserialize_message(raw, PointCloud2)))


def test_cdr_fast_path_leaves_other_layouts_to_rclpy() -> None:
    """Another field order, FLOAT64 fields or big-endian data: None, and the fallback reads
    them; bytes cut short of their points are a ShapeError, not a crash."""
    from ctsdr_shape.strain_msg import cdr_to_frame, serialize_frame
    frame = _frame(20)
    msg = frame_to_msg(frame)
    msg.fields = list(reversed(msg.fields))
    assert cdr_to_frame(serialize_message(msg)) is None
    doubles = frame_to_msg(frame)
    doubles.fields = [PointField(name=f.name, offset=8 * i, datatype=PointField.FLOAT64,
                                 count=1) for i, f in enumerate(doubles.fields)]
    doubles.point_step, doubles.row_step = 24, 24 * 20
    points = np.empty(20, dtype=[('s', '<f8'), ('strain', '<f8'), ('quality', '<f8')])
    points['s'], points['strain'], points['quality'] = frame.s_m, frame.strain_ue, frame.quality
    doubles.data = points.tobytes()
    raw = serialize_message(doubles)
    assert cdr_to_frame(raw) is None
    np.testing.assert_array_equal(msg_to_frame(deserialize_message(raw, PointCloud2)).s_m,
                                  frame.s_m)
    assert cdr_to_frame(b'\x00\x00\x00\x00' + serialize_frame(frame)[4:]) is None  # CDR_BE
    assert cdr_to_frame(b'') is None
    with pytest.raises(ShapeError):
        cdr_to_frame(serialize_frame(frame)[:-40])


_FINITE = st.floats(-10.0, 10.0, allow_nan=False)
_TEXT = st.text(st.characters(exclude_characters='\x00', exclude_categories=('Cs',)), max_size=12)


@settings(max_examples=60, deadline=None)
@given(frame_id=_TEXT, n=st.integers(0, 40), same_stamps=st.booleans(),
       stamp_ns=st.integers(0, (2 ** 31 - 1) * 1_000_000_000), seed=st.integers(0, 2 ** 16))
def test_3d_path_and_pose_cdr_agree_with_rclpy_both_ways(frame_id: str, n: int,
                                                          same_stamps: bool, stamp_ns: int,
                                                          seed: int) -> None:
    """shape_world and sim_arm write and read poses as CDR bytes: what they write is rclpy's
    message, and what they read from rclpy's bytes is the message's content."""
    from ctsdr_shape.path_cdr import (parse_path_cdr, parse_pose_stamped_cdr, serialize_path,
                                      serialize_pose_stamped)
    rng = np.random.default_rng(seed)
    positions, quats = rng.normal(size=(n, 3)), rng.normal(size=(n, 4))
    stamps = (None if same_stamps else
              np.minimum(stamp_ns + rng.integers(0, 10 ** 9, n), (2 ** 31 - 1) * 10 ** 9))
    ours = serialize_path(stamp_ns=stamp_ns, frame_id=frame_id, positions_m=positions,
                          quats_xyzw=quats, pose_stamps_ns=stamps)
    msg = deserialize_message(ours, Path)
    assert msg.header.frame_id == frame_id and len(msg.poses) == n
    assert [p.header.frame_id for p in msg.poses] == [frame_id] * n
    back = parse_path_cdr(serialize_message(msg))       # rclpy's bytes, padding and all
    assert back.stamp_ns == stamp_ns and back.frame_id == frame_id
    np.testing.assert_array_equal(back.positions_m, positions.reshape(n, 3))
    np.testing.assert_array_equal(back.quats_xyzw, quats.reshape(n, 4))
    np.testing.assert_array_equal(back.pose_stamps_ns,
                                  np.full(n, stamp_ns) if stamps is None else stamps)
    if n:
        pose = serialize_pose_stamped(stamp_ns=stamp_ns, frame_id=frame_id,
                                      position_m=positions[0], quat_xyzw=quats[0])
        reference = deserialize_message(pose, PoseStamped)
        assert reference == msg.poses[0] or not same_stamps
        one = parse_pose_stamped_cdr(serialize_message(reference))
        assert one.stamp_ns == stamp_ns and one.frame_id == frame_id
        np.testing.assert_array_equal(one.positions_m[0], positions[0])
        np.testing.assert_array_equal(one.quats_xyzw[0], quats[0])


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_cdr_pose_readers_refuse_garbage_with_value_error(data: bytes) -> None:
    """Bytes that are no readable message are a ValueError (shape_world falls back to rclpy,
    then refuses and counts them), never another exception or a huge allocation."""
    from ctsdr_shape.path_cdr import parse_path_cdr, parse_pose_stamped_cdr
    for parse in (parse_path_cdr, parse_pose_stamped_cdr):
        for raw in (data, b'\x00\x01\x00\x00' + data):
            try:
                parse(raw)
            except ValueError:
                pass
