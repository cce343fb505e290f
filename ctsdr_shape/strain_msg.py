"""The strain message contract as sensor_msgs/PointCloud2, built and read with numpy.

Layout (docs/shape.md "Strain message"): height 1, width = number of gauges, FLOAT32
fields `s` (m along the fiber), `strain` (microstrain), `quality` (quality
factor, NaN = unknown). NaN strain marks an invalid gauge, so `is_dense` is
false whenever one is present. Readers look fields up by name and accept
FLOAT32 or FLOAT64 in either byte order, so other producers can feed us.

No rclpy import here: only message types, so offline tools can use it too.
"""
from __future__ import annotations

import array
import struct
from typing import NamedTuple

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from ctsdr_shape.errors import ShapeError
from ctsdr_shape.strain import NS_PER_S, StrainFrame, split_stamp_ns

FIELD_NAMES = ('s', 'strain', 'quality')
#: Limits a strain message is checked against on its serialized bytes, before it is
#: deserialized (`check_serialized`). The ODiSI reads up to ~38,500 gauges per sensor (50 m
#: at 1.3 mm); our points are 12 bytes (3 x FLOAT32), 24 as FLOAT64, and the step leaves
#: room for a producer's extra fields.
MAX_STRAIN_GAUGES = 38_500
MAX_POINT_STEP = 64
MAX_FIELDS = 16
MAX_FRAME_ID_BYTES = 1024
#: header, frame_id and fields at their limits fit well inside 8 KiB
MAX_STRAIN_MSG_BYTES = MAX_STRAIN_GAUGES * MAX_POINT_STEP + 8192
_POINT_DTYPE = np.dtype([('s', '<f4'), ('strain', '<f4'), ('quality', '<f4')])
_NUMPY_OF_DATATYPE = {PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}


class OversizeMessage(ShapeError):
    """A strain message over the limits (bytes, gauges, point step, fields)."""


def _fields() -> list[PointField]:
    # Fresh objects per message: messages are mutable, a shared field list would leak edits.
    return [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
            for i, name in enumerate(FIELD_NAMES)]


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def set_stamp_ns(stamp, stamp_ns: int) -> None:
    """Write integer nanoseconds into a builtin_interfaces/Time in place.

    Raises ShapeError for a stamp int32 seconds cannot hold (before 1970, after 2038).
    """
    stamp.sec, stamp.nanosec = split_stamp_ns(stamp_ns)


def frame_to_msg(frame: StrainFrame) -> PointCloud2:
    """StrainFrame -> PointCloud2 following the strain message contract."""
    points = np.empty(frame.size, dtype=_POINT_DTYPE)
    points['s'] = frame.s_m
    points['strain'] = frame.strain_ue
    points['quality'] = frame.quality
    msg = PointCloud2()
    set_stamp_ns(msg.header.stamp, frame.stamp_ns)
    msg.header.frame_id = frame.frame_id
    msg.height = 1
    msg.width = frame.size
    msg.fields = _fields()
    msg.is_bigendian = False
    msg.point_step = _POINT_DTYPE.itemsize
    msg.row_step = _POINT_DTYPE.itemsize * frame.size
    # array('B') skips the per-byte range check the generated setter runs on bytes.
    msg.data = array.array('B', points.tobytes())
    msg.is_dense = bool(np.isfinite(frame.strain_ue).all())
    return msg


def msg_to_frame(msg: PointCloud2) -> StrainFrame:
    """PointCloud2 -> StrainFrame. Raises ShapeError when the message breaks the contract."""
    offsets: dict[str, tuple[int, str]] = {}
    for field in msg.fields:
        if field.name in FIELD_NAMES:
            kind = _NUMPY_OF_DATATYPE.get(field.datatype)
            if kind is None or field.count != 1:
                raise ShapeError(
                    f"strain message field '{field.name}' has datatype {field.datatype} "
                    f'count {field.count}; expected FLOAT32 (7) or FLOAT64 (8), count 1')
            offsets[field.name] = (int(field.offset), kind)
    for required in ('s', 'strain'):
        if required not in offsets:
            raise ShapeError(f"strain message has no field '{required}'; fields are "
                             f'{[f.name for f in msg.fields]}')
    n = int(msg.width) * int(msg.height)
    if n > MAX_STRAIN_GAUGES:
        raise OversizeMessage(f'strain message declares {n} gauges; the limit is '
                              f'{MAX_STRAIN_GAUGES}')
    step = int(msg.point_step)
    data = memoryview(msg.data).cast('B') if not isinstance(msg.data, bytes) else msg.data
    if len(data) < n * step:
        raise ShapeError(f'strain message data holds {len(data)} bytes; {n} points of '
                         f'{step} bytes need {n * step}')
    order = '>' if msg.is_bigendian else '<'
    dtype = np.dtype({'names': list(offsets),
                      'formats': [order + kind for _, kind in offsets.values()],
                      'offsets': [off for off, _ in offsets.values()],
                      'itemsize': step})
    points = np.frombuffer(data, dtype=dtype, count=n)
    quality = points['quality'] if 'quality' in offsets else None
    return StrainFrame.create(stamp_ns=stamp_to_ns(msg.header.stamp),
                              frame_id=msg.header.frame_id, s_m=points['s'],
                              strain_ue=points['strain'], quality=quality)


class SerializedLayout(NamedTuple):
    height: int
    width: int
    point_step: int
    data_bytes: int


def check_serialized(raw: bytes | memoryview) -> SerializedLayout:
    """The declared layout of a serialized PointCloud2, checked against the limits above.

    Costs O(fields), whatever the size: a 100 MB message is refused here without being
    copied into a Python object (deserializing it took ~0.9 s, the whole callback ~5 s).
    Raises OversizeMessage over a limit, ShapeError when the bytes end before the layout
    does (deserialization would fail on them too).
    """
    size = len(raw)
    if size > MAX_STRAIN_MSG_BYTES:
        raise OversizeMessage(
            f'strain message of {size} bytes is over the limit of {MAX_STRAIN_MSG_BYTES} '
            f'({MAX_STRAIN_GAUGES} gauges of at most {MAX_POINT_STEP} bytes)')
    view = memoryview(raw).cast('B') if not isinstance(raw, bytes) else raw
    if size < 4 or view[0] != 0 or view[1] not in (0, 1):
        raise ShapeError(f'strain message of {size} bytes has no CDR header')
    order = '<' if view[1] == 1 else '>'
    pos = 4

    def u32(what: str) -> int:
        nonlocal pos
        pos = 4 + (-(-(pos - 4) // 4)) * 4          # 4-aligned from the CDR body start
        if pos + 4 > size:
            raise ShapeError(f'strain message of {size} bytes ends inside its {what}')
        (value,) = struct.unpack_from(order + 'I', view, pos)
        pos += 4
        return int(value)

    def skip(count: int, what: str) -> None:
        nonlocal pos
        if pos + count > size:
            raise ShapeError(f'strain message of {size} bytes ends inside its {what}')
        pos += count

    u32('stamp'), u32('stamp')
    frame_id = u32('frame_id length')
    if frame_id > MAX_FRAME_ID_BYTES:
        raise OversizeMessage(f'strain message frame_id of {frame_id} bytes is over the limit '
                              f'of {MAX_FRAME_ID_BYTES}')
    skip(frame_id, 'frame_id')
    height, width = u32('height'), u32('width')
    fields = u32('field count')
    if fields > MAX_FIELDS:
        raise OversizeMessage(f'strain message with {fields} fields is over the limit of '
                              f'{MAX_FIELDS}')
    for _ in range(fields):
        name = u32('field name length')
        if name > MAX_FRAME_ID_BYTES:
            raise OversizeMessage(f'strain message field name of {name} bytes is over the '
                                  f'limit of {MAX_FRAME_ID_BYTES}')
        skip(name, 'field name')
        u32('field offset')
        skip(1, 'field datatype')
        u32('field count')
    skip(1, 'is_bigendian')
    point_step, _row_step, data_bytes = u32('point_step'), u32('row_step'), u32('data length')
    if height * width > MAX_STRAIN_GAUGES:
        raise OversizeMessage(f'strain message declares {height} x {width} = {height * width} '
                              f'gauges; the limit is {MAX_STRAIN_GAUGES}')
    if point_step > MAX_POINT_STEP:
        raise OversizeMessage(f'strain message point_step {point_step} bytes is over the '
                              f'limit of {MAX_POINT_STEP}')
    skip(data_bytes, 'data')
    return SerializedLayout(height, width, point_step, data_bytes)


def _fields_cdr() -> bytes:
    """The fields sequence (after a 4-aligned start): the same for every strain message."""
    out = bytearray(struct.pack('<I', len(FIELD_NAMES)))
    for i, name in enumerate(FIELD_NAMES):
        raw = name.encode() + b'\x00'
        out += struct.pack('<I', len(raw)) + raw
        out += b'\x00' * ((-len(out)) % 4)
        out += struct.pack('<IB', 4 * i, PointField.FLOAT32)
        out += b'\x00' * ((-len(out)) % 4)
        out += struct.pack('<I', 1)
    return bytes(out)


_FIELDS_CDR = _fields_cdr()


def serialize_frame(frame: StrainFrame) -> bytes:
    """StrainFrame -> the CDR bytes of `frame_to_msg(frame)`, without rclpy objects.

    odisi_node publishes these (rclpy publishes bytes as they are): building the
    PointCloud2 object and letting rclpy convert its `data` cost a copy and Python work per
    frame on the hot path (25,800 gauges: 310 KB). Deserializes to the same message as
    `frame_to_msg(frame)`; the bytes differ only in CDR padding, which rclpy leaves
    uninitialised and this writes as zeros (test_shape_messages.py).
    """
    points = np.empty(frame.size, dtype=_POINT_DTYPE)
    points['s'] = frame.s_m
    points['strain'] = frame.strain_ue
    points['quality'] = frame.quality
    sec, nanosec = split_stamp_ns(frame.stamp_ns)
    frame_id = frame.frame_id.encode() + b'\x00'
    body = bytearray(struct.pack('<iII', sec, nanosec, len(frame_id)) + frame_id)
    body += b'\x00' * ((-len(body)) % 4)
    body += struct.pack('<II', 1, frame.size) + _FIELDS_CDR
    body += struct.pack('<B', 0)                       # is_bigendian
    body += b'\x00' * ((-len(body)) % 4)
    step = _POINT_DTYPE.itemsize
    body += struct.pack('<III', step, step * frame.size, step * frame.size)
    return b''.join((b'\x00\x01\x00\x00', body, points.tobytes(),
                     b'\x01' if np.isfinite(frame.strain_ue).all() else b'\x00'))


_CDR_LE = b'\x00\x01\x00\x00'
_U32 = struct.Struct('<I')
_STAMP_LEN = struct.Struct('<iII')


def cdr_to_frame(raw: bytes) -> StrainFrame | None:
    """CDR bytes of a strain message in the layout `serialize_frame` writes -> StrainFrame.

    The hot path of shape_node: reading the bytes with numpy skips rclpy's deserialization
    into a PointCloud2 object (a fifth of the callback at 460 gauges). Returns None for any
    other layout (big-endian CDR, other fields, field order or point step, e.g. from another
    producer); the caller then deserializes and reads it with `msg_to_frame`, which accepts
    everything the contract allows. Gives the same frame as `msg_to_frame` on the
    deserialized message (test_shape_messages.py). Raises ShapeError for bytes that end
    before the points they announce.
    """
    view = memoryview(raw)
    if len(view) < 16 or view[:4] != _CDR_LE:
        return None
    sec, nanosec, id_len = _STAMP_LEN.unpack_from(view, 4)
    pos = 16 + id_len                      # body offsets are 4 bytes after the buffer's
    if id_len == 0 or pos > len(view) or view[pos - 1] != 0:
        return None
    try:
        frame_id = bytes(view[16:pos - 1]).decode('utf-8')
    except UnicodeDecodeError:
        return None
    pos += (-(pos - 4)) % 4
    end_fields = pos + 8 + len(_FIELDS_CDR)
    if end_fields + 17 > len(view) or view[pos + 8:end_fields] != _FIELDS_CDR:
        return None
    height, width = struct.unpack_from('<II', view, pos)
    if view[end_fields] != 0:              # is_bigendian
        return None
    pos = end_fields + 1
    pos += (-(pos - 4)) % 4
    step, _row_step, size = struct.unpack_from('<III', view, pos)
    pos += 12
    n = height * width
    if step != _POINT_DTYPE.itemsize:
        return None
    if size < n * step or pos + size > len(view):
        raise ShapeError(f'strain message data holds {min(size, len(view) - pos)} bytes; '
                         f'{n} points of {step} bytes need {n * step}')
    points = np.frombuffer(view, dtype=_POINT_DTYPE, count=n, offset=pos)
    return StrainFrame.create(stamp_ns=sec * NS_PER_S + nanosec, frame_id=frame_id,
                              s_m=points['s'], strain_ue=points['strain'],
                              quality=points['quality'])
