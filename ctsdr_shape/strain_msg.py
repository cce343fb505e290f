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

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from ctsdr_shape.errors import ShapeError
from ctsdr_shape.strain import NS_PER_S, StrainFrame, split_stamp_ns

FIELD_NAMES = ('s', 'strain', 'quality')
_POINT_DTYPE = np.dtype([('s', '<f4'), ('strain', '<f4'), ('quality', '<f4')])
_NUMPY_OF_DATATYPE = {PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}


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
