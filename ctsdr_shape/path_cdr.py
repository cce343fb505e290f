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

import numpy as np

from ctsdr_shape.strain import split_stamp_ns

_ENCAPSULATION_CDR_LE = b'\x00\x01\x00\x00'


def _pad(length: int, alignment: int) -> int:
    return (-length) % alignment


def _header_bytes(stamp_sec: int, stamp_nanosec: int, frame_id: bytes) -> bytes:
    """std_msgs/Header; it must start 4-aligned (stamp) and ends unpadded."""
    return (np.array([stamp_sec], '<i4').tobytes() + np.array([stamp_nanosec], '<u4').tobytes()
            + np.array([len(frame_id) + 1], '<u4').tobytes() + frame_id + b'\x00')


def heading_to_quaternion_z_w(heading_rad: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """A rotation about +z by heading: (z, w) of the unit quaternion (x = y = 0)."""
    half = 0.5 * np.asarray(heading_rad, dtype=np.float64)
    return np.sin(half), np.cos(half)


def serialize_planar_path(*, stamp_ns: int, frame_id: str, x_m: np.ndarray, y_m: np.ndarray,
                          heading_rad: np.ndarray, z_m: float = 0.0) -> bytes:
    """Serialized nav_msgs/Path: one pose per point, orientation = heading about +z.

    Every pose carries the path's stamp and frame_id.
    """
    x = np.asarray(x_m, dtype=np.float64)
    n = x.size
    sec, nanosec = split_stamp_ns(stamp_ns)
    frame = frame_id.encode('utf-8')
    out = bytearray(_header_bytes(sec, nanosec, frame))
    out += b'\x00' * _pad(len(out), 4)
    out += np.array([n], '<u4').tobytes()
    if n == 0:
        return _ENCAPSULATION_CDR_LE + bytes(out)
    qz, qw = heading_to_quaternion_z_w(heading_rad)
    poses = np.zeros((n, 7), dtype='<f8')
    poses[:, 0] = x
    poses[:, 1] = y_m
    poses[:, 2] = z_m
    poses[:, 5] = qz
    poses[:, 6] = qw
    pose_header = _header_bytes(sec, nanosec, frame)
    # First pose: starts wherever the sequence length left us (4-aligned).
    out += pose_header
    out += b'\x00' * _pad(len(out), 8)
    out += poses[0].tobytes()
    if n > 1:
        # Every later pose starts 8-aligned, so they share one record layout.
        prefix = len(pose_header) + _pad(len(pose_header), 8)
        record = np.dtype({'names': ['head', 'pose'], 'formats': [f'V{prefix}', ('<f8', 7)],
                           'offsets': [0, prefix], 'itemsize': prefix + 56})
        rest = np.zeros(n - 1, dtype=record)
        rest['head'] = np.void(pose_header + b'\x00' * (prefix - len(pose_header)))
        rest['pose'] = poses[1:]
        out += rest.tobytes()
    return _ENCAPSULATION_CDR_LE + bytes(out)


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
