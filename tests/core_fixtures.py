"""Real 018_mug clouds with real lifted features, for the core (retrieve/align/pipeline) tests.

Built once per test process (camera-pose recovery and feature lifting take tens of seconds on
the shared CPU) and shared with the feature tests through :mod:`features_fixtures`.

Frames: the memory cloud is ``fused_pc_clean`` in the OBJECT-CENTRED frame of the annotated
grasps (fused frame minus the cloud's mean, :class:`grim.io.TaskGraspScan`); each view cloud
``{i}_pc`` is mapped into that same frame with ``{i}_to_fused.npy``. Features are EfficientNet-
Lite0 features lifted from the real RGB-D images: the memory cloud's from all three views, each
view cloud's from its own view only (as a robot would see a new scene).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np
from features_fixtures import efficientnet, mug_views_own_frame
from scipy.spatial.transform import Rotation

from grim.align import distinct_grid_rotations
from grim.features import lift_features
from grim.io import load_taskgrasp_scan
from grim.types import FeatureCloud, GraspSet

N_MEMORY_POINTS = 2500
N_VIEW_POINTS = 2000


def synthetic_object(n: int = 1500, seed: int = 0, model: str = "synthetic") -> FeatureCloud:
    """An ellipsoid body (10 x 6 x 4 cm) with a knob on one side and a flat cut on another:
    no rotational symmetry. Features: 16 smooth functions of the position (a fixed random
    projection followed by a sine), so the same surface point has the same feature whatever
    the sampling (``seed``)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    body = d * np.array([0.05, 0.03, 0.02])
    k = n // 5
    knob = rng.normal(size=(k, 3))
    knob = knob / np.linalg.norm(knob, axis=1, keepdims=True) * 0.012 + [0.03, 0.025, 0.0]
    pts = np.concatenate([body, knob])
    pts = pts[pts[:, 0] > -0.04]  # the flat cut
    W = np.random.default_rng(99).normal(size=(3, 16)) * 40.0
    return FeatureCloud(pts, features=np.sin(pts @ W), feature_model=model)


def pose(R: np.ndarray, t: np.ndarray | list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def subsample(cloud: FeatureCloud, n: int, seed: int = 0) -> FeatureCloud:
    """A seeded random subset of ``n`` points (all of them when the cloud is smaller)."""
    if len(cloud) <= n:
        return cloud
    idx = np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False))
    return cloud.subset(idx)


@dataclasses.dataclass(frozen=True, eq=False)
class MugData:
    """memory: fused cloud (object frame, lifted features); views[i]: view i's cloud (object
    frame, lifted from view i); grasps: the 25 annotated grasps (object frame)."""

    memory: FeatureCloud
    views: dict[int, FeatureCloud]
    grasps: GraspSet
    grasp_ids: tuple[int, ...]


@functools.cache
def mug_data(scan: Path) -> MugData:
    scan = Path(scan)
    tg = load_taskgrasp_scan(scan)
    T_object_from_fused = np.eye(4)
    T_object_from_fused[:3, 3] = -tg.object_centre
    views = mug_views_own_frame(scan)  # posed in their own frames, poses recovered
    bb = efficientnet()

    fused = subsample(tg.cloud, N_MEMORY_POINTS)
    fused_views = [
        dataclasses.replace(
            sv.view, T_world_from_camera=sv.T_fused_from_view @ sv.view.T_world_from_camera
        )
        for sv in views
    ]
    lifted = lift_features(fused.points, fused_views, bb)
    memory = fused.with_features(lifted.features, lifted.feature_model, lifted.filled)
    memory = memory.transformed(T_object_from_fused)

    per_view: dict[int, FeatureCloud] = {}
    for sv in views:
        assert sv.cloud is not None and sv.T_fused_from_view is not None
        cloud = subsample(sv.cloud, N_VIEW_POINTS)
        res = lift_features(cloud.points, [sv.view], bb)
        cloud = cloud.with_features(res.features, res.feature_model, res.filled)
        per_view[sv.index] = cloud.transformed(T_object_from_fused @ sv.T_fused_from_view)
    return MugData(memory=memory, views=per_view, grasps=tg.grasps, grasp_ids=tg.grasp_ids)


def off_grid_pose(seed: int, min_deg: float = 5.0, max_shift: float = 0.3) -> np.ndarray:
    """A seeded random rigid transform whose rotation is at least ``min_deg`` away from every
    rotation of the 8x8x8 Euler grid (so the coarse search cannot land on it exactly), with a
    translation uniform in ``[-max_shift, max_shift]^3`` metres."""
    _, grid, _, _ = distinct_grid_rotations(8)
    rng = np.random.default_rng(seed)
    while True:
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        cos = (np.einsum("kij,ij->k", grid, R) - 1.0) / 2.0
        if np.degrees(np.arccos(np.clip(cos, -1, 1))).min() >= min_deg:
            break
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-max_shift, max_shift, 3)
    return T


def grasp_error(pose_a: np.ndarray, pose_b: np.ndarray) -> tuple[float, float]:
    """``(centre distance in metres, rotation angle in degrees)`` between two grasp poses."""
    dt = float(np.linalg.norm(pose_a[:3, 3] - pose_b[:3, 3]))
    R = pose_a[:3, :3].T @ pose_b[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return dt, ang
