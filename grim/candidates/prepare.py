"""Cloud preparation: the copies of the scene cloud that the later stages read.

Seeds and contact partners come from a seeded random subset (random, not voxel, thinning
keeps both faces of a thin wall such as a mug's rim); collisions and scores use a voxel-thinned
copy of the whole cloud with its own normals, and contact pairs first a coarser one. Both are
deterministic functions of the cloud, the config and the seed, so :func:`evaluate_grasps` sees
exactly what the sampler saw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim._validate import as_array
from grim.candidates.config import DEFAULT_SAMPLER_CONFIG, SamplerConfig
from grim.candidates.seen_space import SeenSpace, facing_camera
from grim.errors import InputError
from grim.geometry import estimate_normals
from grim.gripper import GripperModel
from grim.types import FeatureCloud


@dataclass(frozen=True)
class CollisionScene:
    """What the collision check and the score see of a cloud."""

    collide: np.ndarray  # (C, 3) float32, voxel-thinned whole cloud
    normals: np.ndarray  # (C, 3) float32 unit normals of ``collide``
    coarse: np.ndarray  # (K, 3) float32, a voxel-thinned subset of ``collide``
    centroid: np.ndarray  # (3,) float64, of ``collide``
    full_pad: float  # collision-cloud points a full pad holds (support = between / this)
    seen: SeenSpace | None  # the camera's depth map of the cloud, when the viewpoint is known


@dataclass(frozen=True)
class SamplerClouds:
    """Everything the sampler reads of the cloud: its seed points and the collision scene."""

    sample: np.ndarray  # (S, 3) float64, seeds and contact partners
    normals: np.ndarray  # (S, 3) unit normals of ``sample``
    scene: CollisionScene


def check_inputs(
    cloud: FeatureCloud, gripper: GripperModel, config: SamplerConfig | None
) -> SamplerConfig:
    """The config to use (the default for ``None``), after checking the argument types."""
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    if not isinstance(gripper, GripperModel):
        raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
    cfg = DEFAULT_SAMPLER_CONFIG if config is None else config
    if not isinstance(cfg, SamplerConfig):
        raise InputError(f"config: expected a SamplerConfig, got {type(cfg).__name__}")
    return cfg


def check_viewpoint(viewpoint: np.ndarray | None) -> np.ndarray | None:
    """The camera centre as a ``(3,)`` float64 (or ``None``)."""
    if viewpoint is None:
        return None
    return as_array(viewpoint, "viewpoint", shape=(3,)).astype(np.float64)


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point in each occupied voxel, in input order."""
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def _unit_normals(normals: np.ndarray) -> np.ndarray:
    nrm = normals.astype(np.float64)
    norm = np.linalg.norm(nrm, axis=1, keepdims=True)
    if np.any(norm < 1e-6):
        raise InputError("cloud.normals: contains zero-length normals")
    return nrm / norm


def _normals_of(
    cloud: FeatureCloud, index: np.ndarray, points: np.ndarray, cfg: SamplerConfig
) -> np.ndarray:
    """Unit normals of ``cloud.points[index]`` (= ``points``): the cloud's own, else
    estimated."""
    if cloud.normals is not None:
        return _unit_normals(cloud.normals[index])
    return estimate_normals(points, radius=cfg.normal_radius, max_nn=cfg.normal_max_nn)


def _collision_subset(points: np.ndarray, cfg: SamplerConfig) -> tuple[np.ndarray, float]:
    """Indices of the collision cloud and its voxel: ``voxel_size``, grown in x1.25 steps
    until at most ``max_collision_points`` remain."""
    voxel = cfg.voxel_size
    keep = voxel_thin(points, voxel)
    while len(keep) > cfg.max_collision_points:
        voxel *= 1.25
        keep = voxel_thin(points, voxel)
    return keep, voxel


def _full_pad(
    collide: np.ndarray, voxel: float, gripper: GripperModel, cfg: SamplerConfig
) -> float:
    """Collision-cloud points a full finger pad holds at the cloud's mean surface density."""
    r = max(cfg.normal_radius, 2.5 * voxel)
    counts = cKDTree(collide).query_ball_point(collide, r, return_length=True)
    density = float(np.mean(counts)) / (math.pi * r * r)
    return max(density * gripper.finger_length * gripper.finger_breadth, 1.0)


def prepare_scene(
    cloud: FeatureCloud,
    cfg: SamplerConfig,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
) -> CollisionScene:
    """The collision cloud (with normals facing the camera when the viewpoint is known), its
    coarse subset, centroid, pad density and seen space."""
    pts = cloud.points.astype(np.float64)
    keep, voxel = _collision_subset(pts, cfg)
    collide = pts[keep]
    nrm = _normals_of(cloud, keep, collide, cfg)
    coarse = collide[voxel_thin(collide, max(cfg.coarse_voxel, voxel))]
    full_pad = _full_pad(collide, voxel, gripper, cfg)
    centroid = collide.mean(axis=0)
    seen = None
    if viewpoint is not None:
        seen = SeenSpace.build(pts, viewpoint, centroid, cfg)
        nrm = facing_camera(nrm, collide, viewpoint)
    return CollisionScene(
        collide.astype(np.float32),
        nrm.astype(np.float32),
        coarse.astype(np.float32),
        centroid,
        full_pad,
        seen,
    )


def prepare_clouds(
    cloud: FeatureCloud,
    cfg: SamplerConfig,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
    rng: np.random.Generator,
) -> SamplerClouds:
    """The seed points (a seeded random subset of at most ``max_sample_points``) with their
    normals, and the collision scene."""
    pts = cloud.points.astype(np.float64)
    pick = np.arange(len(pts))
    if len(pts) > cfg.max_sample_points:
        pick = np.sort(rng.choice(len(pts), size=cfg.max_sample_points, replace=False))
    sample = pts[pick]
    nrm = _normals_of(cloud, pick, sample, cfg)
    if viewpoint is not None:
        nrm = facing_camera(nrm, sample, viewpoint)
    return SamplerClouds(sample, nrm, prepare_scene(cloud, cfg, gripper, viewpoint))


def seed_order(sample: np.ndarray, cfg: SamplerConfig, rng: np.random.Generator) -> np.ndarray:
    """``passes`` sweeps over the sample points as seeds, concatenated: each visits every
    point once, spread out -- one per ``seed_spacing`` voxel first (in seeded random order),
    then the second of each voxel, and so on."""
    n_sample = len(sample)
    cell = np.floor(sample / cfg.seed_spacing).astype(np.int64)
    _, voxel = np.unique(cell, axis=0, return_inverse=True)
    voxel = voxel.ravel()
    return np.concatenate([_spread_sweep(voxel, n_sample, rng) for _ in range(cfg.passes)])


def _spread_sweep(voxel: np.ndarray, n_sample: int, rng: np.random.Generator) -> np.ndarray:
    """One sweep: a seeded permutation reordered by each point's rank within its voxel."""
    perm = rng.permutation(n_sample)
    by_voxel = perm[np.argsort(voxel[perm], kind="stable")]
    first = np.r_[True, voxel[by_voxel][1:] != voxel[by_voxel][:-1]]
    rank = np.arange(n_sample) - np.maximum.accumulate(np.where(first, np.arange(n_sample), 0))
    pos = np.empty(n_sample, dtype=np.int64)
    pos[perm] = np.arange(n_sample)
    rank_of = np.empty(n_sample, dtype=np.int64)
    rank_of[by_voxel] = rank
    return np.lexsort((pos, rank_of))
