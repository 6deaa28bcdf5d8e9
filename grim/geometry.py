"""Pure rigid-body and pinhole-camera maths on arrays (no files, no records).

Frames are named ``T_<to>_from_<from>``: a ``(4, 4)`` that maps points given in ``<from>``
coordinates to ``<to>`` coordinates, ``p_to = R @ p_from + t``.

Camera convention (OpenCV): x right, y down, z forward; a pixel ``(row, col)`` has its centre
at image coordinates ``(u, v) = (col, row)`` (integers at pixel centres), and
``u = fx·x/z + s·y/z + cx``, ``v = fy·y/z + cy`` with ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
"""

from __future__ import annotations

import numpy as np

from grim._validate import as_array
from grim.errors import InputError


def check_rotations(rotations: np.ndarray, name: str = "rotations", tol: float = 1e-4) -> None:
    """Raise :class:`InputError` unless every ``(3,3)`` matrix is a proper rotation."""
    if len(rotations) == 0:
        return
    eye = np.eye(3)
    err = np.abs(np.einsum("nji,njk->nik", rotations, rotations) - eye).max(axis=(1, 2))
    det = np.linalg.det(rotations)
    bad = np.flatnonzero((err > tol) | (det < 0))
    if bad.size:
        raise InputError(
            f"{name}: {bad.size} matrices are not proper rotations (first bad index {bad[0]}, "
            f"orthogonality error {err[bad[0]]:.2e}, det {det[bad[0]]:.3f})"
        )


def check_last_rows(poses: np.ndarray, name: str = "pose") -> None:
    """Raise :class:`InputError` naming the first of ``(N, 4, 4)`` ``poses`` whose last row is
    not ``[0, 0, 0, 1]`` (rotations are checked by :func:`check_rotations`)."""
    ok = np.all(np.isclose(poses[:, 3, :], [0.0, 0.0, 0.0, 1.0]), axis=1)
    if not np.all(ok):
        bad = int(np.flatnonzero(~ok)[0])
        raise InputError(
            f"{name} {bad} is not a rigid transform (last row {poses[bad, 3].tolist()}, "
            "expected [0, 0, 0, 1])"
        )


def _transform(T: np.ndarray, name: str) -> np.ndarray:
    arr = as_array(T, name, shape=(4, 4))
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    return arr


def check_rigid_transform(T: np.ndarray, name: str = "T") -> np.ndarray:
    """``T`` as a ``(4, 4)`` float64 after checking it is rigid (proper rotation, last row
    ``[0, 0, 0, 1]``); raises :class:`InputError` naming ``name`` otherwise."""
    arr = _transform(T, name)
    check_rotations(arr[None, :3, :3], name)
    return arr


def to_homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` rigid transforms ``[R, t; 0, 1]`` from rotations ``(..., 3, 3)`` and
    translations ``(..., 3)``. Unchecked: for the fast paths whose ``R`` is a rotation by
    construction (use :func:`check_rigid_transform` on user input)."""
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(T_to_from_from: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``(N, 3)`` points by a 4x4 rigid transform; returns ``(N, 3)`` float64."""
    T = _transform(T_to_from_from, "T")
    pts = as_array(points, "points", shape=(None, 3))
    return pts @ T[:3, :3].T + T[:3, 3]


def invert_transform(T_to_from_from: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform (``T_from_from_to``), computed as ``[Rᵀ, -Rᵀt]``."""
    T = _transform(T_to_from_from, "T")
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray | float:
    """Geodesic angle in degrees between rotations, ``arccos((tr(R_aᵀ R_b) - 1) / 2)``.

    Accepts ``(3, 3)`` or batched ``(..., 3, 3)`` arrays that broadcast against each other;
    returns a float for a single pair, else an array of the broadcast batch shape.
    """
    a = as_array(R_a, "R_a")
    b = as_array(R_b, "R_b")
    if a.shape[-2:] != (3, 3) or b.shape[-2:] != (3, 3):
        raise InputError(f"rotations must be (..., 3, 3); got {a.shape} and {b.shape}")
    trace = np.einsum("...ji,...ji->...", a, b)
    ang = np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
    return float(ang) if np.ndim(ang) == 0 else ang


def project_points(
    points_world: np.ndarray,
    K: np.ndarray,
    T_world_from_camera: np.ndarray | None,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project world points into a pinhole camera.

    Args:
        points_world: ``(N, 3)`` points in the world frame.
        K: ``(3, 3)`` intrinsics.
        T_world_from_camera: the camera pose, or ``None`` when the points are already in the
            camera frame.
        shape: image ``(H, W)``.

    Returns:
        ``uv`` ``(N, 2)`` float64 image coordinates ``(u, v) = (col, row)`` (pixel centres at
        integers; rows with depth <= 0 hold NaN); ``depth`` ``(N,)`` float64 z in the camera
        frame; ``in_image`` ``(N,)`` bool, True where the point is in front of the camera and
        its nearest pixel ``(round(v), round(u))`` lies inside the image.
    """
    pts = as_array(points_world, "points_world", shape=(None, 3))
    Km = as_array(K, "K", shape=(3, 3))
    if len(shape) != 2 or min(shape) <= 0:
        raise InputError(f"shape: expected (H, W) with H, W > 0, got {shape}")
    h, w = int(shape[0]), int(shape[1])
    if T_world_from_camera is None:
        p = pts
    else:
        p = transform_points(invert_transform(T_world_from_camera), pts)
    z = p[:, 2]
    front = z > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = np.where(front, p[:, 0] / z, np.nan)
        yn = np.where(front, p[:, 1] / z, np.nan)
    u = Km[0, 0] * xn + Km[0, 1] * yn + Km[0, 2]
    v = Km[1, 1] * yn + Km[1, 2]
    uv = np.stack([u, v], axis=1)
    with np.errstate(invalid="ignore"):
        in_image = front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    return uv, z.copy(), in_image


def backproject_pixels(
    rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Camera-frame ``(N, 3)`` points of pixels ``(rows, cols)`` with depths ``depth`` (metres);
    the exact inverse of :func:`project_points` (with ``T_world_from_camera=None``)."""
    Km = as_array(K, "K", shape=(3, 3))
    z = as_array(depth, "depth", shape=(None,))
    r = as_array(rows, "rows", shape=(len(z),))
    c = as_array(cols, "cols", shape=(len(z),))
    y = (r - Km[1, 2]) * z / Km[1, 1]
    x = ((c - Km[0, 2]) * z - Km[0, 1] * y) / Km[0, 0]
    return np.stack([x, y, z], axis=1)


# ---- batched inverse (unchecked; the counterpart of to_homogeneous) -------------------------


def invert_homogeneous(T: np.ndarray) -> np.ndarray:
    """The inverses ``[Rᵀ, -Rᵀt]`` of a batch ``(..., 4, 4)`` of rigid transforms; unchecked,
    the batched counterpart of :func:`invert_transform`."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return to_homogeneous(Rt, -np.einsum("...ij,...j->...i", Rt, t))


# ---- surface normals -------------------------------------------------------------------------


def estimate_normals(points: np.ndarray, *, radius: float = 0.012, max_nn: int = 30) -> np.ndarray:
    """``(N, 3)`` unit normals estimated with open3d (hybrid radius / k-NN plane fit), oriented
    away from the centroid (a convention for convex-ish objects; the sampler does not rely on
    the sign). A point without a fitted plane gets ``+z``."""
    import open3d as o3d  # slow to import: only when normals are estimated

    pts = as_array(points, "points", shape=(None, 3), min_rows=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.asarray(pcd.normals, dtype=np.float64).copy()
    if normals.shape != pts.shape:  # open3d gives none for a degenerate cloud
        normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    norm = np.linalg.norm(normals, axis=1)
    normals[norm < 1e-9] = [0.0, 0.0, 1.0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", normals, pts - pts.mean(axis=0)) < 0
    normals[flip] *= -1.0
    return normals
