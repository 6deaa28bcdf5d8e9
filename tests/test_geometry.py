"""grim.geometry: rigid transforms invert exactly, the rotation angle is the geodesic one, and
projection is the exact inverse of back-projection (with and without a camera pose)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grim.errors import InputError
from grim.geometry import (
    backproject_pixels,
    check_rigid_transform,
    invert_transform,
    project_points,
    rotation_angle_deg,
    transform_points,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot(rng.normal(size=3), rng.uniform(0, 180))
    T[:3, 3] = rng.normal(size=3)
    return T


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_inverse_transform_undoes_the_transform(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = _pose(rng)
    pts = rng.normal(size=(20, 3))
    np.testing.assert_allclose(
        transform_points(invert_transform(T), transform_points(T, pts)), pts, atol=1e-12
    )
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)


def test_transform_points_applies_rotation_then_translation() -> None:
    T = np.eye(4)
    T[:3, :3] = _rot([0, 0, 1], 90)
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(
        transform_points(T, np.array([[1.0, 0, 0]])), [[1, 3, 3]], atol=1e-12
    )


@pytest.mark.parametrize("deg", [0.0, 1.0, 45.0, 90.0, 179.0, 180.0])
def test_rotation_angle_is_the_angle_of_the_relative_rotation(deg: float) -> None:
    R_a = _rot([1, 2, 3], 33)
    R_b = R_a @ _rot([0, 1, -1], deg)
    assert rotation_angle_deg(R_a, R_b) == pytest.approx(deg, abs=1e-5)


def test_rotation_angle_broadcasts_over_batches() -> None:
    batch = np.stack([_rot([0, 0, 1], d) for d in (10, 20, 30)])
    np.testing.assert_allclose(rotation_angle_deg(np.eye(3), batch), [10, 20, 30], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_projection_inverts_back_projection_under_any_camera_pose(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, 480, 100).astype(float)
    cols = rng.integers(0, 640, 100).astype(float)
    depth = rng.uniform(0.1, 4.0, 100)
    T = _pose(rng)
    world = transform_points(T, backproject_pixels(rows, cols, depth, K))
    uv, z, inside = project_points(world, K, T, (480, 640))
    np.testing.assert_allclose(uv, np.stack([cols, rows], 1), atol=1e-7)
    np.testing.assert_allclose(z, depth, rtol=1e-10)
    assert inside.all()


def test_points_behind_the_camera_or_outside_the_image_are_not_in_it() -> None:
    pts = np.array(
        [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [10.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-0.6411, 0, 1]]
    )
    uv, z, inside = project_points(pts, K, None, (480, 640))
    assert inside.tolist() == [True, False, False, False, False]
    assert np.isnan(uv[1]).all() and z[1] == -1.0
    # the last pixel centre is inside, half a pixel past it is not
    edge = backproject_pixels(np.array([479.0, 479.0]), np.array([639.0, 639.6]), np.ones(2), K)
    assert project_points(edge, K, None, (480, 640))[2].tolist() == [True, False]


def test_skewed_intrinsics_round_trip_too() -> None:
    Ks = K.copy()
    Ks[0, 1] = 2.5
    pts = backproject_pixels(np.array([10.0, 300.0]), np.array([20.0, 600.0]), np.ones(2), Ks)
    uv, _, _ = project_points(pts, Ks, None, (480, 640))
    np.testing.assert_allclose(uv, [[20, 10], [600, 300]], atol=1e-9)


def test_non_rigid_transforms_are_refused() -> None:
    with pytest.raises(InputError, match=r"T: last row must be \[0, 0, 0, 1\]"):
        invert_transform(np.ones((4, 4)))
    with pytest.raises(InputError, match="not proper rotations"):
        check_rigid_transform(np.diag([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match=r"expected shape \(4, 4\)"):
        transform_points(np.eye(3), np.zeros((1, 3)))
    with pytest.raises(InputError, match=r"shape: expected \(H, W\)"):
        project_points(np.zeros((1, 3)), K, None, (0, 5))
