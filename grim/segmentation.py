"""Finding the objects in a scene cloud: remove the dominant plane (the table), then cluster
what is left into objects.

1. **Plane.** A seeded RANSAC plane fit on a voxel-thinned copy (planes through
   ``ransac_iterations`` random point triples, the one with most points within
   ``plane_distance`` kept and refitted to them by least squares); every point within
   ``plane_distance`` of the plane is a plane point. Points *below* the plane are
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

Deterministic: the RANSAC draws come from ``numpy.random.default_rng(seed)`` (open3d's
``segment_plane`` runs its iterations on threads and gave a slightly different plane from run to
run on the real RealSense frames), and thinning keeps the first point of each voxel.

:func:`select_target` is the one rule every caller (the CLI, the studio, ``Grim.predict_frame``)
uses to find the target object of one RGB-D frame: the frame's mask when it has one, else these
clusters (the camera as the viewpoint); the object nearest a ``pick`` point, else the named
target (mask) or the largest object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial import cKDTree

from grim._validate import as_array, readonly
from grim.errors import InputError
from grim.types import FeatureCloud

if TYPE_CHECKING:  # pragma: no cover
    from grim.io.scenes import SceneFrame

__all__ = ["Segmentation", "TargetChoice", "segment_objects", "select_target"]

MIN_TARGET_POINTS = 30
"""A target object with fewer points is refused (too few to align or grasp)."""
MAX_PICK_DISTANCE = 0.05
"""Default: a pick farther than this (metres) from every object's points picks nothing."""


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


_RANSAC_BATCH = 64


def _ransac_plane(
    points: np.ndarray, distance: float, iterations: int, seed: int
) -> np.ndarray | None:
    """``(4,)`` unit-normal plane with the most points within ``distance`` among planes through
    ``iterations`` seeded random triples, refitted (least squares) to those points; ``None``
    when every triple is degenerate."""
    rng = np.random.default_rng(seed)
    tri = points[rng.integers(0, len(points), size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not np.any(ok):
        return None
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, tri[ok, 0])
    best, best_count = 0, -1
    for start in range(0, len(normals), _RANSAC_BATCH):
        sl = slice(start, start + _RANSAC_BATCH)
        counts = np.count_nonzero(np.abs(points @ normals[sl].T + offsets[sl]) <= distance, axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = start + k, int(counts[k])
    inliers = points[np.abs(points @ normals[best] + offsets[best]) <= distance]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    return np.concatenate([normal, [-float(normal @ centre)]])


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
        found = _ransac_plane(tp, float(plane_distance), int(ransac_iterations), int(seed))
        if found is not None:
            plane = found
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


# ---- the target object of one frame ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TargetChoice:
    """Which points of a frame's cloud are the target object, and how they were found.

    Attributes:
        indices: ``(M,)`` int64 ascending indices into ``frame.cloud``.
        source: ``"mask"`` (the frame's instance mask) or ``"segmentation"`` (plane removal
            and clusters, :func:`segment_objects`).
        rule: ``"target"`` (the mask object ``scene.json`` names), ``"pick"`` (the object
            nearest the pick point) or ``"largest"`` (the object with the most points).
        n_objects: how many objects there were to choose from.
        object_id: the mask id, or the cluster number (0 = largest).
        pick: ``(3,)`` the pick point (world frame), or ``None``.
        pick_distance: metres from the pick to the nearest point of the chosen object, or
            ``None``.
    """

    indices: np.ndarray
    source: Literal["mask", "segmentation"]
    rule: Literal["target", "pick", "largest"]
    n_objects: int
    object_id: int
    pick: np.ndarray | None = None
    pick_distance: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", readonly(np.asarray(self.indices, dtype=np.int64)))
        if self.pick is not None:
            object.__setattr__(self, "pick", readonly(np.asarray(self.pick, dtype=np.float64)))

    @property
    def description(self) -> str:
        """How the target was found, in one line (for the CLI's JSON and the studio)."""
        what = f"mask id {self.object_id}" if self.source == "mask" else f"cluster {self.object_id}"
        how = {
            "target": "the target named by scene.json",
            "pick": f"the object nearest the pick ({1000 * (self.pick_distance or 0.0):.0f} mm)",
            "largest": "the largest object",
        }[self.rule]
        among = f"{self.n_objects} object{'s' if self.n_objects != 1 else ''}"
        via = "in the mask" if self.source == "mask" else "after plane removal + clustering"
        return f"{how}: {what}, {len(self.indices):,} points ({among} {via})"


def _objects_of_mask(frame: SceneFrame) -> tuple[np.ndarray, np.ndarray]:
    """``(labels per cloud point (0 = background), object ids present)`` of the frame's mask."""
    assert frame.mask is not None
    labels = np.asarray(frame.mask[frame.pixels[:, 0], frame.pixels[:, 1]], dtype=np.int64)
    ids = np.unique(labels[labels > 0])
    return labels, ids


def _nearest_object(
    points: np.ndarray, labels: np.ndarray, pick: np.ndarray, max_distance: float
) -> tuple[int, float]:
    """The label of the labelled point nearest ``pick`` (labels ``< 0`` / ``0`` excluded by the
    caller's mask) and its distance; an InputError when it is farther than ``max_distance``."""
    dist, nn = cKDTree(points).query(pick, k=1)
    label = int(labels[int(nn)])
    if not float(dist) <= max_distance:
        raise InputError(
            f"pick ({pick[0]:.3f}, {pick[1]:.3f}, {pick[2]:.3f}): the nearest object is "
            f"{100 * float(dist):.1f} cm away; pick a point within {100 * max_distance:.0f} cm "
            "of an object (world frame of the frame's cloud)"
        )
    return label, float(dist)


def _checked(choice: TargetChoice, frame: SceneFrame) -> TargetChoice:
    if len(choice.indices) < MIN_TARGET_POINTS:
        raise InputError(
            f"{frame.folder}: the target ({choice.source} object {choice.object_id}) has "
            f"{len(choice.indices)} points with depth; an object needs at least "
            f"{MIN_TARGET_POINTS}"
        )
    return choice


def _from_mask(frame: SceneFrame, pick: np.ndarray | None, max_distance: float) -> TargetChoice:
    labels, ids = _objects_of_mask(frame)
    if len(ids) == 0:
        raise InputError(f"{frame.folder}: the mask marks no object (every pixel is 0)")
    if pick is not None:
        on = np.flatnonzero(labels > 0)
        oid, dist = _nearest_object(frame.cloud.points[on], labels[on], pick, max_distance)
        return TargetChoice(
            np.flatnonzero(labels == oid), "mask", "pick", len(ids), oid, pick, dist
        )
    if frame.target_indices is not None and frame.target_object is not None:
        oid = int(frame.target_object["mask_id"])
        return TargetChoice(frame.target_indices, "mask", "target", len(ids), oid)
    sizes = np.array([np.count_nonzero(labels == i) for i in ids])
    oid = int(ids[int(np.argmax(sizes))])
    return TargetChoice(np.flatnonzero(labels == oid), "mask", "largest", len(ids), oid)


def _from_segmentation(
    frame: SceneFrame, pick: np.ndarray | None, max_distance: float
) -> TargetChoice:
    seg = segment_objects(frame.cloud, viewpoint=frame.viewpoint)
    if seg.n_clusters == 0:
        raise InputError(
            f"{frame.folder}: no object found (after removing the table plane, every point was "
            "plane or noise)"
        )
    if pick is None:
        return TargetChoice(seg.cluster(0), "segmentation", "largest", seg.n_clusters, 0)
    on = np.flatnonzero(seg.labels >= 0)
    k, dist = _nearest_object(frame.cloud.points[on], seg.labels[on], pick, max_distance)
    return TargetChoice(seg.cluster(k), "segmentation", "pick", seg.n_clusters, k, pick, dist)


def select_target(
    frame: SceneFrame,
    pick: np.ndarray | None = None,
    *,
    max_pick_distance: float = MAX_PICK_DISTANCE,
) -> TargetChoice:
    """The target object of one RGB-D frame (module docstring).

    With a mask (example scenes): the mask object nearest ``pick``, else the one ``scene.json``
    names, else the largest. Without: :func:`segment_objects` on ``frame.cloud`` with the camera
    as the viewpoint, then the cluster nearest ``pick``, else the largest.

    Args:
        frame: a :class:`grim.io.SceneFrame`.
        pick: ``(3,)`` a point (world frame of ``frame.cloud``) on or near the object wanted.
        max_pick_distance: metres; a pick farther from every object is refused.

    Raises:
        InputError: a bad pick, a pick far from every object, no object found, or a target of
            fewer than :data:`MIN_TARGET_POINTS` points.
    """
    p = None if pick is None else as_array(pick, "pick", shape=(3,))
    if not (np.isfinite(max_pick_distance) and max_pick_distance > 0):
        raise InputError(f"max_pick_distance: must be > 0 metres, got {max_pick_distance!r}")
    if frame.mask is not None:
        return _checked(_from_mask(frame, p, float(max_pick_distance)), frame)
    return _checked(_from_segmentation(frame, p, float(max_pick_distance)), frame)
