"""Frame maths of the KUKA chain (ctsdr_tools.frames): round trips, composition, history."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ctsdr_tools.frames import (FramesError, PoseHistory, Poses, RigidTransform,
                                checked_quaternion, transform_poses)

finite = st.floats(-10.0, 10.0, allow_nan=False)
component = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(component, component, component, component).filter(
    lambda q: math.sqrt(sum(c * c for c in q)) > 1e-3)
transforms = st.builds(lambda t, q: RigidTransform.from_xyz_quat(t, q),
                       st.tuples(finite, finite, finite), quaternions)
points = st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=20).map(np.array)


def same(a: RigidTransform, b: RigidTransform, tol: float = 1e-9) -> bool:
    return (np.allclose(a.translation_m, b.translation_m, atol=tol)
            and (a.rotation.inv() * b.rotation).magnitude() < 1e-7)


@given(transforms)
def test_inverse_round_trip(T) -> None:
    assert same(T.compose(T.inverse()), RigidTransform.identity())
    assert same(T.inverse().inverse(), T)


@given(transforms, transforms, transforms)
def test_composition_is_associative(a, b, c) -> None:
    assert same(a.compose(b).compose(c), a.compose(b.compose(c)), 1e-8)


@given(transforms, transforms, points)
def test_composition_applies_right_to_left(a, b, p) -> None:
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-9)


@given(transforms)
def test_quaternion_out_is_unit_canonical_and_round_trips(T) -> None:
    q = T.quat_xyzw()
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0.0
    assert same(RigidTransform.from_xyz_quat(T.translation_m, q), T)


@given(quaternions, st.floats(0.01, 100.0))
def test_any_scale_of_a_quaternion_is_the_same_rotation(q, scale) -> None:
    np.testing.assert_allclose(checked_quaternion(np.array(q) * scale),
                               np.array(q) / np.linalg.norm(q), atol=1e-12)


@pytest.mark.parametrize('bad', [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, math.nan, 1.0), (1.0, 0.0, 0.0)])
def test_zero_non_finite_or_short_quaternion_is_refused(bad) -> None:
    with pytest.raises(FramesError, match='quaternion'):
        RigidTransform.from_xyz_quat((0.0, 0.0, 0.0), bad)


def test_translation_must_be_three_finite_numbers() -> None:
    with pytest.raises(FramesError, match=r'translation \[1.0, inf, 0.0\]'):
        RigidTransform.from_xyz_quat((1.0, math.inf, 0.0), (0, 0, 0, 1))


@given(transforms, points, st.lists(quaternions, min_size=1, max_size=20))
def test_transform_poses_matches_composing_each_pose(T, p, qs) -> None:
    n = min(len(p), len(qs))
    poses = Poses(p[:n], np.array(qs[:n]))
    out = transform_poses(T, poses)
    for i in range(n):
        each = T.compose(RigidTransform.from_xyz_quat(p[i], qs[i]))
        np.testing.assert_allclose(out.positions_m[i], each.translation_m, atol=1e-9)
        np.testing.assert_allclose(out.quats_xyzw[i], each.quat_xyzw(), atol=1e-9)
        assert out.quats_xyzw[i][3] >= 0.0


def test_planar_shape_into_the_world_along_the_tool_axis() -> None:
    # base +x along the mount's +z (the flange's tool axis), mount 0.5 m up in the world
    T_mount_base = RigidTransform.from_xyz_quat((0, 0, 0.1), Rotation.from_euler(
        'y', -90, degrees=True).as_quat())
    T_world_mount = RigidTransform.from_xyz_quat((0.2, 0.0, 0.5), (0, 0, 0, 1))
    tip_in_base = Poses(np.array([[0.045, 0.0, 0.0]]), np.array([[0, 0, 0, 1.0]]))
    tip = transform_poses(T_world_mount.compose(T_mount_base), tip_in_base)
    np.testing.assert_allclose(tip.positions_m[0], [0.2, 0.0, 0.645], atol=1e-12)


def test_mismatched_or_bad_poses_are_refused() -> None:
    T = RigidTransform.identity()
    with pytest.raises(FramesError, match='2 positions but 1 orientations'):
        transform_poses(T, Poses(np.zeros((2, 3)), np.array([[0, 0, 0, 1.0]])))
    with pytest.raises(FramesError, match='zero quaternion'):
        transform_poses(T, Poses(np.zeros((1, 3)), np.zeros((1, 4))))
    assert transform_poses(T, Poses(np.zeros((0, 3)), np.zeros((0, 4)))).positions_m.shape == \
        (0, 3)


# -- pose history ------------------------------------------------------------------------------

def moving(x: float, yaw_deg: float = 0.0) -> RigidTransform:
    return RigidTransform.from_xyz_quat((x, 0.0, 0.0), Rotation.from_euler(
        'z', yaw_deg, degrees=True).as_quat())


def test_history_interpolates_between_poses() -> None:
    h = PoseHistory()
    h.add(1_000_000_000, moving(0.0, 0.0))
    h.add(1_020_000_000, moving(0.002, 10.0))
    found = h.at(1_005_000_000, max_age_s=0.1)
    assert found.refusal == '' and found.age_s == pytest.approx(0.005)
    np.testing.assert_allclose(found.transform.translation_m, [0.0005, 0, 0], atol=1e-12)
    assert found.transform.rotation.as_euler('xyz', degrees=True)[2] == pytest.approx(2.5)


@settings(max_examples=50)
@given(st.lists(st.integers(1, 10**8), min_size=2, max_size=30, unique=True),
       st.integers(0, 2 * 10**9))
def test_history_never_uses_a_pose_further_than_max_age(offsets, query) -> None:
    h = PoseHistory(keep_s=10.0)
    stamps = sorted(10**9 + o * 10 for o in offsets)
    for s in stamps:
        h.add(s, moving(s * 1e-12))
    found = h.at(query, max_age_s=0.01)
    nearest = min(abs(query - s) for s in stamps) / 1e9
    assert found.age_s == pytest.approx(nearest, abs=1e-9)
    assert (found.transform is None) == (nearest > 0.01)
    if found.transform is None:
        assert found.refusal in ('pose_too_old', 'pose_ahead')


def test_history_refusals_by_reason_and_order() -> None:
    h = PoseHistory(keep_s=1.0)
    assert h.at(0, 0.1).refusal == 'no_pose'
    h.add(10_000_000_000, moving(0.0))
    assert h.at(10_200_000_000, 0.1).refusal == 'pose_too_old'
    assert h.at(9_800_000_000, 0.1).refusal == 'pose_ahead'
    assert not h.add(10_000_000_000, moving(1.0)) and h.out_of_order == 1
    for k in range(1, 300):
        h.add(10_000_000_000 + k * 20_000_000, moving(0.0))
    assert 50 <= len(h.stamps_ns) <= 52                   # about keep_s of poses at 50 Hz
    with pytest.raises(FramesError, match='keep_s'):
        PoseHistory(keep_s=0.0)
