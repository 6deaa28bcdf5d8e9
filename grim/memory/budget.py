"""The point budget of a new memory entry, shared by every writer of one.

A shipped entry holds :data:`DEFAULT_ENTRY_POINTS` points: its fused cloud thinned to one point
per :data:`ENTRY_VOXEL` voxel, then a seeded random subsample. An entry taught from a scene
(the studio's Teach tab) is thinned the same way, so that it is as large, as dense and as fast
to align as the rest of the memory.
"""

from __future__ import annotations

import numpy as np

from grim._validate import as_array
from grim.candidates.prepare import voxel_thin
from grim.errors import InputError
from grim.types import FeatureCloud

__all__ = ["DEFAULT_ENTRY_POINTS", "ENTRY_VOXEL", "budget_indices", "thin_to_entry_budget"]

DEFAULT_ENTRY_POINTS = 1200
"""Points per new entry (keeps the shipped store near 20 MB with 112-d float32 features; about
3-4 mm apart on a complete mug, still finer than the alignment's voxels)."""
ENTRY_VOXEL = 0.002
"""Voxel size (metres) of the thinning before the random subsample."""


def budget_indices(
    points: np.ndarray,
    max_points: int = DEFAULT_ENTRY_POINTS,
    *,
    voxel: float = ENTRY_VOXEL,
    rng: np.random.Generator | int = 0,
) -> np.ndarray:
    """Sorted indices of at most ``max_points`` of ``points``: the first point of each occupied
    ``voxel`` voxel, then, when more remain, ``max_points`` of them drawn by ``rng`` (a
    generator, or a seed) without replacement.

    Raises:
        InputError: ``points`` not a finite ``(N, 3)`` array with ``N >= 1``, ``max_points``
            not a positive integer, ``voxel`` not a finite length > 0.
    """
    # the caller's dtype is kept: the voxel keys are those of the points as given
    pts = as_array(points, "points", shape=(None, 3), dtype=None)
    if not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"points: expected numbers, got dtype={pts.dtype}")
    if len(pts) == 0:
        raise InputError("points: the cloud is empty, there is nothing to keep")
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)):
        raise InputError(f"max_points: must be a positive integer, got {max_points!r}")
    if max_points < 1:
        raise InputError(f"max_points: must be at least 1, got {max_points}")
    if not (np.isfinite(voxel) and voxel > 0):
        raise InputError(f"voxel: must be a finite length > 0 metres, got {voxel!r}")
    keep = voxel_thin(pts, float(voxel))
    if len(keep) > max_points:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        keep = np.sort(gen.choice(keep, size=int(max_points), replace=False))
    return keep


def thin_to_entry_budget(
    cloud: FeatureCloud,
    max_points: int = DEFAULT_ENTRY_POINTS,
    *,
    voxel: float = ENTRY_VOXEL,
    seed: int = 0,
) -> FeatureCloud:
    """``cloud`` (points with their colours, normals, features) thinned by
    :func:`budget_indices`, as a shipped entry's cloud is; deterministic for a ``seed``."""
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    return cloud.subset(budget_indices(cloud.points, max_points, voxel=voxel, rng=seed))
