"""nav_msgs/Path serialized straight from numpy, in the CDR that rclpy publishes.

Building a Path from one Python PoseStamped per pose costs about 10 ms for 460 poses
and 33 ms for 1500 with rclpy 7.1.6, more than a 31.25 Hz frame allows. The wire form
is regular: after the first pose every PoseStamped starts 8-byte aligned and has the
same layout (stamp, frame_id, padding, 7 float64), so the poses are one numpy record
array. `rclpy` publishers accept these bytes as a serialized message; subscribers in
other processes receive an ordinary Path. A test checks the bytes against
`rclpy.serialization.serialize_message` of the same Path.

Layout (plain little-endian CDR, XCDR1): 4-byte encapsulation header 00 01 00 00, then
the payload, aligned relative to its own start.
"""
from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from ctsdr_shape.strain import split_stamp_ns

_ENCAPSULATION_CDR_LE = b'\x00\x01\x00\x00'


def _pad(length: int, alignment: int) -> int:
    return (-length) % alignment


def _header_bytes(stamp_sec: int, stamp_nanosec: int, frame_id: bytes) -> bytes:
    """std_msgs/Header; it must start 4-aligned (stamp) and ends unpadded."""
    return _HEADER_HEAD.pack(stamp_sec, stamp_nanosec, len(frame_id) + 1) + frame_id + b'\x00'


_HEADER_HEAD = struct.Struct('<iII')      # stamp.sec, stamp.nanosec, frame_id length (+NUL)


def heading_to_quaternion_z_w(heading_rad: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """A rotation about +z by heading: (z, w) of the unit quaternion (x = y = 0)."""
    half = 0.5 * np.asarray(heading_rad, dtype=np.float64)
    return np.sin(half), np.cos(half)


# Every pose after the first of an n-pose Path with a given frame_id, as one record array (a
# PoseStamped there starts 8-aligned, so all of them share a layout): kept per (frame_id,
# n) with the frame_id, its length and the padding filled in, stamps and poses zero.
_TEMPLATES: dict[tuple[bytes, int], np.ndarray] = {}
_TEMPLATES_KEPT = 16            # a node shapes a few (frame_id, size) pairs, not many


def _pose_template(frame: bytes, count: int) -> np.ndarray:
    key = (frame, count)
    template = _TEMPLATES.get(key)
    if template is None:
        header = _header_bytes(0, 0, frame)
        prefix = len(header) + _pad(len(header), 8)
        dtype = np.dtype({'names': ['sec', 'nanosec', 'head', 'pose'],
                          'formats': ['<i4', '<u4', f'V{prefix - 8}', ('<f8', 7)],
                          'offsets': [0, 4, 8, prefix], 'itemsize': prefix + 56})
        template = np.zeros(count, dtype=dtype)
        template['head'] = np.void(header[8:] + b'\x00' * (prefix - len(header)))
        if len(_TEMPLATES) >= _TEMPLATES_KEPT:
            _TEMPLATES.clear()
        _TEMPLATES[key] = template
    return template


def serialize_planar_path(*, stamp_ns: int, frame_id: str, x_m: np.ndarray, y_m: np.ndarray,
                          heading_rad: np.ndarray, z_m: float = 0.0) -> bytes:
    """Serialized nav_msgs/Path: one pose per point, orientation = heading about +z.

    Every pose carries the path's stamp and frame_id.
    """
    x = np.asarray(x_m, dtype=np.float64).reshape(-1)
    n = x.size
    sec, nanosec = split_stamp_ns(stamp_ns)
    frame = frame_id.encode('utf-8')
    pose_header = _header_bytes(sec, nanosec, frame)
    out = bytearray(_ENCAPSULATION_CDR_LE)
    out += pose_header                      # the Path's header: the same bytes
    out += b'\x00' * _pad(len(out) - 4, 4)
    out += struct.pack('<I', n)
    if n == 0:
        return bytes(out)
    # a scalar (or length-1) y or heading applies to every pose
    y = np.broadcast_to(np.asarray(y_m, dtype=np.float64).reshape(-1), (n,))
    qz, qw = heading_to_quaternion_z_w(
        np.broadcast_to(np.asarray(heading_rad, dtype=np.float64).reshape(-1), (n,)))
    # First pose: starts wherever the sequence length left us (4-aligned).
    out += pose_header
    out += b'\x00' * _pad(len(out) - 4, 8)
    out += struct.pack('<7d', float(x[0]), float(y[0]), z_m, 0.0, 0.0, float(qz[0]),
                       float(qw[0]))
    if n > 1:
        rest = _pose_template(frame, n - 1).copy()
        rest['sec'] = sec
        rest['nanosec'] = nanosec
        pose = rest['pose']
        pose[:, 0] = x[1:]
        pose[:, 1] = y[1:]
        pose[:, 2] = z_m
        pose[:, 5] = qz[1:]
        pose[:, 6] = qw[1:]
        out += rest.tobytes()
    return bytes(out)


def serialize_planar_pose_stamped(*, stamp_ns: int, frame_id: str, x_m: float, y_m: float,
                                  heading_rad: float, z_m: float = 0.0) -> bytes:
    """Serialized geometry_msgs/PoseStamped of a planar pose (heading about +z).

    Same layout as one pose of `serialize_planar_path`: header, zero padding to 8, then
    position and orientation. rclpy's serializer leaves padding bytes undefined; here every
    byte is defined, so two computations of one pose give equal bytes.
    """
    sec, nanosec = split_stamp_ns(stamp_ns)
    out = bytearray(_header_bytes(sec, nanosec, frame_id.encode('utf-8')))
    out += b'\x00' * _pad(len(out), 8)
    qz, qw = heading_to_quaternion_z_w(np.float64(heading_rad))
    out += np.array([x_m, y_m, z_m, 0.0, 0.0, qz, qw], dtype='<f8').tobytes()
    return _ENCAPSULATION_CDR_LE + bytes(out)


def serialize_float64(value: float) -> bytes:
    """Serialized std_msgs/Float64."""
    return _ENCAPSULATION_CDR_LE + np.array([value], dtype='<f8').tobytes()


# --- 3-D poses, both ways (shape_world, sim_arm) --------------------------------------------------

class PosesCdr(NamedTuple):
    """A PoseStamped (one pose) or a Path read from CDR: the (path's) stamp and frame_id, and
    per pose its stamp, position (m) and quaternion (x, y, z, w), as arrays."""

    stamp_ns: int
    frame_id: str
    pose_stamps_ns: np.ndarray      # (N,) int64
    positions_m: np.ndarray         # (N, 3)
    quats_xyzw: np.ndarray          # (N, 4)


def _read_header(data: memoryview, offset: int) -> tuple[int, str, int]:
    """std_msgs/Header at payload `offset` (4-aligned): (stamp ns, frame_id, end offset)."""
    if offset + 12 > len(data):
        raise ValueError('truncated header')
    sec, nanosec, length = struct.unpack_from('<iII', data, offset)
    end = offset + 12 + length
    if length < 1 or end > len(data) or data[end - 1] != 0:
        raise ValueError(f'bad frame_id string of length {length}')
    if sec < 0 or nanosec >= 1_000_000_000:
        raise ValueError(f'stamp ({sec}, {nanosec}) is not a valid ROS time')
    frame = bytes(data[offset + 12:end - 1]).decode('utf-8')
    return sec * 1_000_000_000 + nanosec, frame, end


def parse_pose_stamped_cdr(raw: bytes) -> PosesCdr:
    """geometry_msgs/PoseStamped from its little-endian CDR (what rclpy publishes on x86 and
    arm64). ValueError for anything else (another encapsulation, truncated, bad string):
    the caller falls back to rclpy's deserializer or refuses the message."""
    data = memoryview(raw)
    if bytes(data[:2]) != _ENCAPSULATION_CDR_LE[:2]:
        raise ValueError('not little-endian plain CDR')
    body = data[4:]
    stamp_ns, frame, end = _read_header(body, 0)
    start = end + _pad(end, 8)
    if start + 56 > len(body):
        raise ValueError('truncated pose')
    values = np.frombuffer(body, dtype='<f8', count=7, offset=start)
    return PosesCdr(stamp_ns, frame, np.array([stamp_ns], dtype=np.int64),
                    values[:3].reshape(1, 3).copy(), values[3:].reshape(1, 4).copy())


def parse_path_cdr(raw: bytes) -> PosesCdr:
    """nav_msgs/Path from its little-endian CDR, poses as arrays (no Python object per pose).
    ValueError for anything this cannot read (the caller falls back to rclpy)."""
    data = memoryview(raw)
    if bytes(data[:2]) != _ENCAPSULATION_CDR_LE[:2]:
        raise ValueError('not little-endian plain CDR')
    body = data[4:]
    stamp_ns, frame, end = _read_header(body, 0)
    offset = end + _pad(end, 4)
    if offset + 4 > len(body):
        raise ValueError('truncated pose count')
    (n,) = struct.unpack_from('<I', body, offset)
    offset += 4
    if n > (len(body) - offset) // 72:      # a pose takes at least 12 + 1 + 3 + 56 bytes
        raise ValueError(f'{n} poses cannot fit in {len(body)} bytes')
    stamps = np.empty(n, dtype=np.int64)
    values = np.empty((n, 7))
    i = 0
    while i < n:
        pose_stamp, pose_frame, end = _read_header(body, offset)
        start = end + _pad(end, 8)
        if start + 56 > len(body):
            raise ValueError('truncated pose')
        stamps[i] = pose_stamp
        values[i] = np.frombuffer(body, dtype='<f8', count=7, offset=start)
        offset = start + 56
        i += 1
        if i == 1 and n > 1:
            # Every later pose starts 8-aligned: with the same frame_id length they share one
            # record layout, read in one go (as serialize_planar_path writes them).
            length = len(pose_frame.encode('utf-8')) + 1
            prefix = 12 + length + _pad(12 + length, 8)
            record = np.dtype({'names': ['sec', 'nanosec', 'length', 'pose'],
                               'formats': ['<i4', '<u4', '<u4', ('<f8', 7)],
                               'offsets': [0, 4, 8, prefix], 'itemsize': prefix + 56})
            if offset + (n - 1) * record.itemsize <= len(body):
                rest = np.frombuffer(body, dtype=record, count=n - 1, offset=offset)
                if np.all(rest['length'] == length) and np.all(rest['sec'] >= 0) \
                        and np.all(rest['nanosec'] < 1_000_000_000):
                    stamps[1:] = rest['sec'].astype(np.int64) * 1_000_000_000 + rest['nanosec']
                    values[1:] = rest['pose']
                    offset += (n - 1) * record.itemsize
                    i = n
    return PosesCdr(stamp_ns, frame, stamps, values[:, :3], values[:, 3:])


def serialize_pose_stamped(*, stamp_ns: int, frame_id: str, position_m: np.ndarray,
                           quat_xyzw: np.ndarray) -> bytes:
    """Serialized geometry_msgs/PoseStamped (every byte defined, padding zero)."""
    sec, nanosec = split_stamp_ns(stamp_ns)
    out = bytearray(_header_bytes(sec, nanosec, frame_id.encode('utf-8')))
    out += b'\x00' * _pad(len(out), 8)
    out += np.concatenate((np.asarray(position_m, dtype='<f8').reshape(3),
                           np.asarray(quat_xyzw, dtype='<f8').reshape(4))).astype('<f8').tobytes()
    return _ENCAPSULATION_CDR_LE + bytes(out)


def serialize_path(*, stamp_ns: int, frame_id: str, positions_m: np.ndarray,
                   quats_xyzw: np.ndarray, pose_stamps_ns: np.ndarray | None = None) -> bytes:
    """Serialized nav_msgs/Path of 3-D poses, each in `frame_id`, stamped with its own
    `pose_stamps_ns` (default: the path's stamp)."""
    positions = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    quats = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    n = positions.shape[0]
    if quats.shape[0] != n:
        raise ValueError(f'{n} positions but {quats.shape[0]} orientations')
    sec, nanosec = split_stamp_ns(stamp_ns)
    frame = frame_id.encode('utf-8')
    out = bytearray(_header_bytes(sec, nanosec, frame))
    out += b'\x00' * _pad(len(out), 4)
    out += struct.pack('<I', n)
    values = np.concatenate((positions, quats), axis=1).astype('<f8')
    if pose_stamps_ns is None or np.all(np.asarray(pose_stamps_ns) == int(stamp_ns)):
        if n == 0:
            return _ENCAPSULATION_CDR_LE + bytes(out)
        pose_header = _header_bytes(sec, nanosec, frame)
        out += pose_header
        out += b'\x00' * _pad(len(out), 8)
        out += values[0].tobytes()
        if n > 1:      # every later pose 8-aligned: one record layout
            prefix = len(pose_header) + _pad(len(pose_header), 8)
            record = np.dtype({'names': ['head', 'pose'], 'formats': [f'V{prefix}', ('<f8', 7)],
                               'offsets': [0, prefix], 'itemsize': prefix + 56})
            rest = np.zeros(n - 1, dtype=record)
            rest['head'] = np.void(pose_header + b'\x00' * (prefix - len(pose_header)))
            rest['pose'] = values[1:]
            out += rest.tobytes()
        return _ENCAPSULATION_CDR_LE + bytes(out)
    stamps = np.asarray(pose_stamps_ns, dtype=np.int64).reshape(n)
    for i in range(n):
        pose_sec, pose_nanosec = split_stamp_ns(int(stamps[i]))
        out += _header_bytes(pose_sec, pose_nanosec, frame)
        out += b'\x00' * _pad(len(out), 8)
        out += values[i].tobytes()
    return _ENCAPSULATION_CDR_LE + bytes(out)
