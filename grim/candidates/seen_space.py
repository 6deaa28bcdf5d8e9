"""Seen space: what the camera of a single RGB-D view saw, and which gripper poses reach
behind it.

A gripper finger in space the camera did not see may sit inside the object's unseen back, so
with a known viewpoint the one-face hypotheses must stay in front of the seen surfaces.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim.candidates.config import SamplerConfig
from grim.errors import InputError
from grim.gripper import GripperModel


@dataclass(frozen=True)
class SeenSpace:
    """What the camera saw: the nearest depth of the cloud per image cell (a z-buffer of the
    collision cloud from the viewpoint, cells of ``view_cell`` metres at the cloud's centroid).

    Space behind a seen surface (farther along a camera ray than the nearest point of its cell
    by more than ``occlusion_tolerance``) is unknown: the object may be there. One-cell holes
    (a cell empty between two occupied ones) are filled; beyond the silhouette is free.
    """

    camera: np.ndarray  # (3,) float64 camera centre, cloud frame
    axes: np.ndarray  # (3, 3) rows: image u, image v, optical axis
    pitch: float  # image-plane units (tangent) per cell
    lo: np.ndarray  # (2,) int64, cell index of front[0, 0]
    front: np.ndarray  # (H, W) float32 nearest depth per cell, inf where nothing was seen

    @classmethod
    def build(
        cls, points: np.ndarray, camera: np.ndarray, centroid: np.ndarray, cfg: SamplerConfig
    ) -> SeenSpace:
        """The z-buffer of ``points`` seen from ``camera``, its optical axis through
        ``centroid``."""
        axes, dist = _camera_axes(camera, centroid)
        pitch = cfg.view_cell / dist
        cells, depth = _project(points, camera, axes, pitch)
        if np.any(depth <= 1e-6):
            raise InputError("viewpoint: part of the cloud lies behind the camera")
        lo = cells.min(axis=0) - 1
        shape = tuple(cells.max(axis=0) - lo + 2)
        front = np.full(shape, np.inf, dtype=np.float32)
        np.minimum.at(front, (cells[:, 0] - lo[0], cells[:, 1] - lo[1]), depth.astype(np.float32))
        return cls(np.asarray(camera, dtype=np.float64), axes, pitch, lo, _fill_holes(front))

    def hidden(self, points: np.ndarray, tolerance: float) -> np.ndarray:
        """``(M,)`` True where a point lies in space the camera could not see."""
        cells, depth = _project(points, self.camera, self.axes, self.pitch)
        idx = cells - self.lo
        inside = np.all((idx >= 0) & (idx < np.asarray(self.front.shape)), axis=1)
        out = np.zeros(len(points), dtype=bool)
        k = np.flatnonzero(inside)
        out[k] = depth[k] > self.front[idx[k, 0], idx[k, 1]] + tolerance
        return out


def _camera_axes(camera: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, float]:
    """Rows image u, image v, optical axis (towards ``centroid``), and the distance to it."""
    axis = centroid - camera
    dist = float(np.linalg.norm(axis))
    if dist < 1e-6:
        raise InputError("viewpoint: the camera sits at the cloud's centroid")
    axis = axis / dist
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(axis, u), axis]), dist


def _project(
    points: np.ndarray, camera: np.ndarray, axes: np.ndarray, pitch: float
) -> tuple[np.ndarray, np.ndarray]:
    """Image cells ``(M, 2)`` and depths ``(M,)`` of points seen from ``camera``."""
    local = (points - camera) @ axes.T
    depth = local[:, 2]
    safe = np.where(depth > 1e-6, depth, 1e-6)
    cells = np.floor(local[:, :2] / safe[:, None] / pitch).astype(np.int64)
    return cells, depth


def _fill_holes(front: np.ndarray) -> np.ndarray:
    """``front`` with each empty cell between two seen ones (along a row or a column) given
    the nearer of their depths."""
    seen = np.isfinite(front)
    filled = front.copy()
    for ax in (0, 1):
        a, b = np.roll(front, 1, axis=ax), np.roll(front, -1, axis=ax)
        hole = ~seen & np.isfinite(a) & np.isfinite(b)
        filled[hole] = np.minimum(filled[hole], np.minimum(a, b)[hole])
    return filled


def facing_camera(normals: np.ndarray, points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Normals turned towards the camera (a seen surface faces it)."""
    away = np.einsum("ij,ij->i", normals, camera - points) < 0
    return np.where(away[:, None], -normals, normals)


@functools.lru_cache(maxsize=16)
def _gripper_samples(gripper: GripperModel, cfg: SamplerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Points filling the fingers and the palm, in the gripper frame at opening 0, and the
    sign of each one's closing-axis offset by half the opening (fingers +-1, palm 2 -- its
    ``y`` is stored as a fraction of ``±(w/2 + thickness)``). The fingers' inner layer is
    inset by ``view_inset`` (a finger grazing a seen edge stays clear of the edge's shadow).
    Cached per gripper and config (both frozen): every chunk asks for the same samples; the
    arrays are read-only."""
    th, inset = gripper.finger_thickness, min(cfg.view_inset, gripper.finger_thickness)
    fx = np.linspace(gripper.finger_base_x, gripper.finger_tip_beyond_centre, 6)
    fy = np.linspace(inset, th, 3)
    fz = np.linspace(-gripper.finger_breadth / 2, gripper.finger_breadth / 2, 3)
    finger = np.stack(np.meshgrid(fx, fy, fz, indexing="ij"), axis=-1).reshape(-1, 3)
    px = np.linspace(gripper.finger_base_x - gripper.palm_depth, gripper.finger_base_x, 3)
    py = np.linspace(-1.0, 1.0, 5)
    pz = np.linspace(-gripper.palm_breadth / 2, gripper.palm_breadth / 2, 3)
    palm = np.stack(np.meshgrid(px, py, pz, indexing="ij"), axis=-1).reshape(-1, 3)
    base = np.concatenate([finger * [1, 1, 1], finger * [1, -1, 1], palm])
    sign = np.concatenate([np.ones(len(finger)), -np.ones(len(finger)), np.full(len(palm), 2.0)])
    base.flags.writeable = False
    sign.flags.writeable = False
    return base, sign


def hidden_frames(
    seen: SeenSpace,
    R: np.ndarray,
    t: np.ndarray,
    widths: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    completion: Completion | None = None,
) -> np.ndarray:
    """``(K,)`` True where a finger or the palm of a grasp ``(R, t, widths)`` reaches into
    space the camera did not see -- with a ``completion`` (the object's unseen shape, e.g.
    the aligned memory object), only into unseen space the completed object fills.

    Most frames tested are hidden, and one hidden sample suffices: every seventh sample is
    tested first, and only the frames it leaves are tested on all samples (the same answer
    as testing all at once, at a fraction of the cost)."""
    if len(R) == 0:
        return np.zeros(0, dtype=bool)
    base, sign = _gripper_samples(gripper, cfg)
    hidden = _any_hidden(seen, R, t, widths, base[::7], sign[::7], gripper, cfg, completion)
    rest = np.flatnonzero(~hidden)
    if len(rest):
        hidden[rest] = _any_hidden(
            seen, R[rest], t[rest], widths[rest], base, sign, gripper, cfg, completion
        )
    return hidden


def _any_hidden(
    seen: SeenSpace,
    R: np.ndarray,
    t: np.ndarray,
    widths: np.ndarray,
    base: np.ndarray,
    sign: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    completion: Completion | None = None,
) -> np.ndarray:
    """``(K,)`` True where one of the gripper samples ``base`` / ``sign`` (see
    :func:`_gripper_samples`) of a frame lies in unseen space (that ``completion`` fills)."""
    half = (widths / 2)[:, None]  # (K, 1)
    y = np.where(sign[None] == 2.0, base[None, :, 1] * (half + gripper.finger_thickness), 0.0)
    y = np.where(np.abs(sign[None]) == 1.0, base[None, :, 1] + sign[None] * half, y)
    local = np.broadcast_to(base[None], (len(R), len(base), 3)).copy()
    local[:, :, 1] = y
    world = np.matmul(local, R.transpose(0, 2, 1)) + t[:, None, :]  # R @ local, per frame
    flat = world.reshape(-1, 3)
    hidden = seen.hidden(flat, cfg.occlusion_tolerance)
    if completion is not None:
        hidden[hidden] = completion.fills(flat[hidden])
    return np.asarray(hidden.reshape(len(R), len(base)).any(axis=1))


@dataclass(frozen=True)
class Completion:
    """A guess at the object's shape where the camera did not look: points of a complete
    object cloud registered to the view (GRIM's aligned memory object). Unseen space within
    ``clearance`` of one of them (at least the cloud's median point spacing, so a finger
    cannot pass between two points of a sparse cloud) is taken as filled, the rest of the
    unseen space as free.

    Only the local candidates around ``G_S`` use it: the alignment that put ``G_S`` there is
    the same that places these points, so a grasp the memory's complete object leaves room
    for (a finger behind a thin handle, in the handle's shadow) is not refused for lying in
    space this one view could not see.
    """

    tree: cKDTree
    clearance: float

    @classmethod
    def of(cls, points: np.ndarray, clearance: float) -> Completion:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise InputError(f"completion: need (N, 3) finite points, N > 0, got {pts.shape}")
        if not (math.isfinite(clearance) and clearance > 0):
            raise InputError(f"completion: clearance must be positive, got {clearance!r}")
        tree = cKDTree(pts)
        spacing = 0.0
        if len(pts) > 1:
            d, _ = tree.query(pts, k=2)
            spacing = float(np.median(d[:, 1]))
        return cls(tree, max(float(clearance), spacing))

    def fills(self, points: np.ndarray) -> np.ndarray:
        """``(M,)`` True where a point lies within ``clearance`` of the completed object."""
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        d, _ = self.tree.query(points, distance_upper_bound=self.clearance)
        return np.asarray(np.isfinite(d))
