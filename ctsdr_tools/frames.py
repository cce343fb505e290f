"""The KUKA frame chain as plain maths: rigid transforms, pose history, the shape in the world.

Chain (docs/safety.md): `lbr_link_ee` (the arm's flange) ->
`ctsdr_mount` (the CT-SDR's mounting transform) -> `ctsdr_base` (the frame of `shape`).
`T_a_b` below is the pose of frame b expressed in frame a (it maps b coordinates to a).
Quaternions are (x, y, z, w), as geometry_msgs orders them; scipy's Rotation does the
rotation maths. A quaternion given to us must be finite and not near zero (it is then
normalised); one we give out is unit length with w >= 0, never all zero.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

MIN_QUATERNION_NORM = 1e-6


class FramesError(ValueError):
    """A pose, transform or frame parameter is unusable (the message says which and why)."""


def checked_quaternion(quat_xyzw: Sequence[float], what: str = 'quaternion') -> np.ndarray:
    """Unit quaternion (x, y, z, w) from any finite non-zero one; FramesError otherwise."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1)
    if q.size != 4 or not np.all(np.isfinite(q)):
        raise FramesError(f'{what} {q.tolist()}: expected 4 finite numbers (x, y, z, w)')
    norm = float(np.linalg.norm(q))
    if norm < MIN_QUATERNION_NORM:
        raise FramesError(f'{what} {q.tolist()}: norm {norm:.3g} is not a rotation (all zero?)')
    return q / norm


def canonical_quaternion(q_xyzw: np.ndarray) -> np.ndarray:
    """Same rotation with w >= 0 (q and -q are one rotation), so outputs compare equal."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    sign = np.where(q[..., 3:4] < 0.0, -1.0, 1.0)
    return q * sign


class RigidTransform(NamedTuple):
    """T_a_b: translation (m) of b's origin in a, and the rotation of b's axes in a."""

    translation_m: np.ndarray
    rotation: Rotation

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.zeros(3), Rotation.identity())

    @classmethod
    def from_xyz_quat(cls, xyz_m: Sequence[float], quat_xyzw: Sequence[float], *,
                      what: str = 'transform') -> RigidTransform:
        t = np.asarray(xyz_m, dtype=np.float64).reshape(-1)
        if t.size != 3 or not np.all(np.isfinite(t)):
            raise FramesError(f'{what} translation {t.tolist()}: expected 3 finite numbers (m)')
        return cls(t, Rotation.from_quat(checked_quaternion(quat_xyzw, f'{what} quaternion')))

    def quat_xyzw(self) -> np.ndarray:
        return canonical_quaternion(self.rotation.as_quat())

    def compose(self, other: RigidTransform) -> RigidTransform:
        """T_a_b.compose(T_b_c) = T_a_c."""
        return RigidTransform(self.translation_m + self.rotation.apply(other.translation_m),
                              self.rotation * other.rotation)

    def inverse(self) -> RigidTransform:
        inv = self.rotation.inv()
        return RigidTransform(-inv.apply(self.translation_m), inv)

    def apply(self, points_m: np.ndarray) -> np.ndarray:
        """Points (N, 3) or (3,) in b -> the same points in a."""
        return self.rotation.apply(points_m) + self.translation_m


class Poses(NamedTuple):
    """N poses: positions (N, 3) in m, orientations (N, 4) unit quaternions (x, y, z, w)."""

    positions_m: np.ndarray
    quats_xyzw: np.ndarray


def transform_poses(T_a_b: RigidTransform, poses_in_b: Poses) -> Poses:
    """The same poses expressed in a (positions moved, orientations rotated)."""
    positions = np.asarray(poses_in_b.positions_m, dtype=np.float64).reshape(-1, 3)
    quats = np.asarray(poses_in_b.quats_xyzw, dtype=np.float64).reshape(-1, 4)
    if positions.shape[0] != quats.shape[0]:
        raise FramesError(f'{positions.shape[0]} positions but {quats.shape[0]} orientations')
    if positions.shape[0] == 0:
        return Poses(positions.copy(), quats.copy())
    norms = np.linalg.norm(quats, axis=1)
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(quats))
            and np.all(norms >= MIN_QUATERNION_NORM)):
        raise FramesError('poses with non-finite values or a zero quaternion')
    rotated = T_a_b.rotation * Rotation.from_quat(quats / norms[:, None])
    return Poses(T_a_b.apply(positions), canonical_quaternion(rotated.as_quat()))


class PoseLookup(NamedTuple):
    transform: RigidTransform | None
    refusal: str            # '' when found; else 'no_pose', 'pose_too_old', 'pose_ahead'
    age_s: float            # distance in time to the nearest pose used or refused


class PoseHistory:
    """Recent stamped poses of one frame, looked up at another message's stamp.

    Between two poses the pose is interpolated (position linearly, rotation by slerp),
    so a shape is placed where the mount was when its strain was measured. Poses must
    come in stamp order; an older or equal stamp than the newest is dropped (counted).
    """

    def __init__(self, *, keep_s: float = 2.0) -> None:
        if not (math.isfinite(keep_s) and keep_s > 0.0):
            raise FramesError(f'pose history keep_s = {keep_s!r}: expected > 0 s')
        self.keep_ns = int(keep_s * 1e9)
        self.stamps_ns: list[int] = []
        self.transforms: list[RigidTransform] = []
        self.out_of_order = 0

    def clear(self) -> None:
        self.stamps_ns.clear()
        self.transforms.clear()

    def add(self, stamp_ns: int, transform: RigidTransform) -> bool:
        if self.stamps_ns and stamp_ns <= self.stamps_ns[-1]:
            self.out_of_order += 1
            return False
        self.stamps_ns.append(int(stamp_ns))
        self.transforms.append(transform)
        cut = bisect.bisect_left(self.stamps_ns, stamp_ns - self.keep_ns)
        # keep one pose older than the window so a stamp just inside it can interpolate
        cut = max(0, cut - 1)
        if cut:
            del self.stamps_ns[:cut]
            del self.transforms[:cut]
        return True

    def at(self, stamp_ns: int, max_age_s: float) -> PoseLookup:
        """The pose at `stamp_ns`, refused when no pose lies within `max_age_s` of it."""
        stamps = self.stamps_ns
        if not stamps:
            return PoseLookup(None, 'no_pose', math.inf)
        max_ns = max_age_s * 1e9
        if stamp_ns >= stamps[-1]:
            age = (stamp_ns - stamps[-1]) / 1e9
            if stamp_ns - stamps[-1] > max_ns:
                return PoseLookup(None, 'pose_too_old', age)
            return PoseLookup(self.transforms[-1], '', age)
        if stamp_ns <= stamps[0]:
            age = (stamps[0] - stamp_ns) / 1e9
            if stamps[0] - stamp_ns > max_ns:
                return PoseLookup(None, 'pose_ahead', age)
            return PoseLookup(self.transforms[0], '', age)
        i = bisect.bisect_right(stamps, stamp_ns)
        t0, t1 = stamps[i - 1], stamps[i]
        nearest_ns = min(stamp_ns - t0, t1 - stamp_ns)
        if nearest_ns > max_ns:
            return PoseLookup(None, 'pose_too_old', nearest_ns / 1e9)
        a, b = self.transforms[i - 1], self.transforms[i]
        f = (stamp_ns - t0) / (t1 - t0)
        rotation = Slerp([0.0, 1.0], Rotation.concatenate([a.rotation, b.rotation]))([f])[0]
        translation = (1.0 - f) * a.translation_m + f * b.translation_m
        return PoseLookup(RigidTransform(translation, rotation), '', nearest_ns / 1e9)
