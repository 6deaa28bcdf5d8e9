"""Finding the objects in a scene cloud: remove the dominant plane (the table), then cluster
what is left into objects.

1. **Plane.** open3d's RANSAC plane fit (``segment_plane``) on a voxel-thinned copy; every
   point within ``plane_distance`` of the plane is a plane point. Points *below* the plane are
   dropped too (under the table, the floor), so only what stands on the table remains. "Up" is
   the side of the ``viewpoint`` (the camera, which sees the table from above) when given, else
   the side holding more points within ``max_object_height`` of the plane (a floor far below
   the table does not count).
2. **Clusters.** DBSCAN (open3d ``cluster_dbscan``) on the voxel-thinned remaining points with
   neighbourhood ``cluster_eps``; clusters with fewer than ``min_cluster_points`` thinned
   points are noise. Every original point takes the label of its nearest thinned point (one
   KD-tree query), so the labels cover the full-resolution cloud.
3. **Order.** Clusters are numbered by size, largest first; ``-1`` marks plane, below-plane
   and noise points.

Deterministic: the RANSAC seed is fixed (``seed``), and thinning keeps the first point of each
voxel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim._validate import as_array, readonly
from grim.errors import InputError
from grim.types import FeatureCloud

__all__ = ["Segmentation", "segment_objects"]


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Object clusters of a scene cloud.

    Attributes:
        labels: ``(N,)`` int64 cluster of each point, ``0`` the largest; ``-1`` for the plane,
            points below it, and noise.
        plane: ``(4,)`` float64 plane ``a x + b y + c z + d = 0`` with unit normal ``(a, b, c)``
            pointing to the side the objects stand on, or ``None`` when no plane was removed.
        plane_mask: ``(N,)`` bool, True for points on (or below) the plane.
        sizes: ``(K,)`` int64 number of points in each cluster.
    """

    labels: np.ndarray
    plane: np.ndarray | None
    plane_mask: np.ndarray
    sizes: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "labels", readonly(np.asarray(self.labels, dtype=np.int64)))
        object.__setattr__(self, "plane_mask", readonly(np.asarray(self.plane_mask, dtype=bool)))
        object.__setattr__(self, "sizes", readonly(np.asarray(self.sizes, dtype=np.int64)))
        if self.plane is not None:
            object.__setattr__(self, "plane", readonly(np.asarray(self.plane, dtype=np.float64)))

    @property
    def n_clusters(self) -> int:
        return int(len(self.sizes))

    def cluster(self, k: int) -> np.ndarray:
        """Indices of the points of cluster ``k``."""
        if not 0 <= k < self.n_clusters:
            raise InputError(
                f"cluster {k}: there are {self.n_clusters} clusters (0..{self.n_clusters - 1})"
            )
        return np.flatnonzero(self.labels == k)


def _thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point in each occupied voxel (sorted)."""
    if voxel <= 0:
        return np.arange(len(points))
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def segment_objects(
    cloud: FeatureCloud | np.ndarray,
    *,
    remove_plane: bool = True,
    plane_distance: float = 0.008,
    voxel_size: float = 0.004,
    cluster_eps: float = 0.015,
    min_cluster_points: int = 30,
    ransac_iterations: int = 500,
    viewpoint: np.ndarray | None = None,
    max_object_height: float = 0.3,
    seed: int = 0,
) -> Segmentation:
    """Split a scene cloud into object clusters (module docstring).

    Args:
        cloud: a :class:`FeatureCloud` or ``(N, 3)`` points, metres.
        remove_plane: fit and remove the dominant plane first.
        plane_distance: points within this distance of the plane belong to it.
        voxel_size: thinning voxel for the plane fit and the clustering (0: none).
        cluster_eps: DBSCAN neighbourhood radius.
        min_cluster_points: smallest cluster, counted in thinned points.
        ransac_iterations: RANSAC iterations of the plane fit.
        viewpoint: ``(3,)`` a point on the objects' side of the plane (the camera position).
        max_object_height: without a viewpoint, only points this close to the plane vote for
            which side is up.
        seed: RANSAC seed.

    Raises:
        InputError: bad arguments or fewer than 10 points.
    """
    import open3d as o3d

    pts = cloud.points if isinstance(cloud, FeatureCloud) else cloud
    pts = as_array(pts, "points", shape=(None, 3))
    if len(pts) < 10:
        raise InputError(f"points: need at least 10 points to segment, got {len(pts)}")
    for name, val in (("plane_distance", plane_distance), ("cluster_eps", cluster_eps)):
        if not (np.isfinite(val) and val > 0):
            raise InputError(f"{name}: must be a positive number of metres, got {val!r}")
    if not (np.isfinite(voxel_size) and voxel_size >= 0):
        raise InputError(f"voxel_size: must be >= 0 metres, got {voxel_size!r}")
    if int(min_cluster_points) < 1 or int(ransac_iterations) < 1:
        raise InputError("min_cluster_points and ransac_iterations: must be >= 1")

    n = len(pts)
    thin = _thin(pts, float(voxel_size))
    tp = pts[thin]
    plane_mask = np.zeros(n, dtype=bool)
    plane = None
    if remove_plane and len(tp) >= 3:
        o3d.utility.random.seed(int(seed))
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tp))
        model, _ = pcd.segment_plane(float(plane_distance), 3, int(ransac_iterations))
        abc = np.asarray(model[:3], dtype=np.float64)
        norm = float(np.linalg.norm(abc))
        if norm > 0:
            plane = np.asarray(model, dtype=np.float64) / norm
            dist = pts @ plane[:3] + plane[3]
            if viewpoint is not None:
                vp = as_array(viewpoint, "viewpoint", shape=(3,))
                flip = float(vp @ plane[:3] + plane[3]) < 0
            else:
                near = dist[(np.abs(dist) > plane_distance) & (np.abs(dist) <= max_object_height)]
                flip = bool(np.count_nonzero(near > 0) < np.count_nonzero(near < 0))
            if flip:
                plane = -plane
                dist = -dist
            plane_mask = dist <= plane_distance
    keep_thin = thin[~plane_mask[thin]]
    labels = np.full(n, -1, dtype=np.int64)
    sizes = np.zeros(0, dtype=np.int64)
    if len(keep_thin) >= min_cluster_points:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[keep_thin]))
        raw = np.asarray(
            pcd.cluster_dbscan(float(cluster_eps), 3, print_progress=False), dtype=np.int64
        )
        ids, counts = np.unique(raw[raw >= 0], return_counts=True)
        good = ids[counts >= min_cluster_points]
        good_counts = counts[counts >= min_cluster_points]
        order = good[np.argsort(-good_counts, kind="stable")]
        remap = np.full(int(raw.max(initial=-1)) + 2, -1, dtype=np.int64)
        remap[order] = np.arange(len(order))
        thin_labels = np.where(raw >= 0, remap[np.maximum(raw, 0)], -1)
        # Every non-plane point takes the label of its nearest kept thinned point.
        rest = np.flatnonzero(~plane_mask)
        if rest.size:
            _, nn = cKDTree(pts[keep_thin]).query(pts[rest], k=1)
            near = np.linalg.norm(pts[rest] - pts[keep_thin][nn], axis=1) <= max(
                cluster_eps, voxel_size
            )
            labels[rest] = np.where(near, thin_labels[nn], -1)
        sizes = np.bincount(labels[labels >= 0], minlength=len(order)).astype(np.int64)
    return Segmentation(labels=labels, plane=plane, plane_mask=plane_mask, sizes=sizes)
