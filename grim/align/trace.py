"""The records of one alignment: every ICP run, every intermediate, the result.

They hold what each stage computed so that the studio can show the 208 coarse candidates, their
costs and every ICP iteration without re-running anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grim.align.config import AlignConfig


@dataclass(frozen=True, eq=False)
class IcpRun:
    """One ICP run, every iteration recorded (row 0 is the starting pose).

    Attributes:
        start: index into ``AlignmentTrace.top_indices`` of the coarse pose it started from.
        transforms: ``(n + 1, 4, 4)`` ``T_scene_from_memory`` after each iteration, metres.
        fitness: ``(n + 1,)`` inlier fraction of the query points at each pose.
        rmse: ``(n + 1,)`` RMS distance of the inliers, metres.
        converged: whether the run stopped on ``icp_tolerance`` before the iteration cap.
        cost: joint coarse cost (``w_geo * geo + w_feat * feat``) at the final pose.
        truncated_error: geometric error at the final pose: mean of ``min(d, c)^2 / c^2`` over
            the query points (``c`` the ICP cut-off), i.e. ``fitness * (rmse / c)^2 +
            (1 - fitness)``, in ``[0, 1]``.
        in_gate: whether ``truncated_error`` is within ``icp_gate`` of the best run's.
        polish_from: for the chosen run, the row where the polish on ``icp_polish_points``
            points began (rows from it on are measured on those points); else ``None``.
            ``cost``, ``truncated_error`` and ``in_gate`` are what the selection saw, before the
            polish.
    """

    start: int
    transforms: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    converged: bool
    cost: float
    truncated_error: float
    in_gate: bool
    polish_from: int | None = None

    def __post_init__(self) -> None:
        for name in ("transforms", "fitness", "rmse"):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @property
    def n_iterations(self) -> int:
        return int(len(self.transforms) - 1)

    @property
    def T_scene_from_memory(self) -> np.ndarray:
        """The final pose of the run."""
        return self.transforms[-1]


@dataclass(frozen=True, eq=False)
class AlignmentTrace:
    """Every intermediate of one alignment, for inspection and the studio's stepper.

    Attributes:
        euler_grid: ``(G^3, 3)`` radians ``(roll, pitch, yaw)`` of every grid triple; rotation
            ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; triple ``i`` is
            ``(i // G^2, (i // G) % G, i % G)`` steps.
        grid_to_distinct: ``(G^3,)`` the distinct rotation each grid triple equals.
        rotations: ``(R, 3, 3)`` the distinct rotations (208 for ``G = 8``), ordered by first
            grid index; rotation of the memory object about its centroid.
        first_grid_index: ``(R,)`` the first grid triple of each distinct rotation.
        costs: ``(R,)`` ``w_geo * geo_costs + w_feat * feature_costs``.
        geo_costs: ``(R,)`` mean squared K-NN distance, in normalised units (``scale``).
        feature_costs: ``(R,)`` mean feature dissimilarity (zeros when features are off).
        top_indices: ``(top_k,)`` distinct rotation ids of the lowest costs, cheapest first
            (with the translation search: of the lowest costs at each rotation's best offset).
        centroid_memory: ``(3,)`` memory cloud centroid, metres (memory frame).
        centroid_scene: ``(3,)`` scene cloud centroid, metres (scene frame).
        scale: the normalisation length, metres (1.0 for ``"none"``).
        icp_runs: one :class:`IcpRun` per top pose (empty when ICP is off).
        chosen: index into ``icp_runs`` (or into ``top_indices`` when ICP is off) of the result.
        n_query_coarse: query points used in the coarse search.
        n_target_coarse: KD-tree points used in the coarse search.
        pca_explained: ``(pca_dim,)`` variance share of each PCA axis (empty without features).
        config: the :class:`AlignConfig` used.
        timings_ms: wall time per stage (``"pca"``, ``"coarse"``, ``"icp"``).
        offsets: ``(O, 3)`` the translation search's offsets of the memory centroid from the
            scene centroid, metres, scene frame (``O = (2n + 1)^3``; one zero row when the
            search is off). Row ``zero_offset`` is the zero offset.
        searched_indices: ``(M,)`` distinct rotation ids that were tried at every offset (the
            ``translation_rotations`` cheapest by ``costs``, cheapest first; empty when off).
        offset_costs: ``(M, O)`` joint cost of rotation ``searched_indices[m]`` at offset ``o``
            (column ``zero_offset`` equals ``costs[searched_indices]``).
        top_offsets: ``(top_k, 3)`` the offset each top rotation starts ICP from, metres, scene
            frame (zeros when the search is off).
        top_costs: ``(top_k,)`` joint cost of each top rotation at its offset (= ``costs``
            of ``top_indices`` when the search is off).
    """

    euler_grid: np.ndarray
    grid_to_distinct: np.ndarray
    rotations: np.ndarray
    first_grid_index: np.ndarray
    costs: np.ndarray
    geo_costs: np.ndarray
    feature_costs: np.ndarray
    top_indices: np.ndarray
    centroid_memory: np.ndarray
    centroid_scene: np.ndarray
    scale: float
    icp_runs: tuple[IcpRun, ...]
    chosen: int
    n_query_coarse: int
    n_target_coarse: int
    pca_explained: np.ndarray
    config: AlignConfig
    timings_ms: dict[str, float] = field(default_factory=dict)
    offsets: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    searched_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    offset_costs: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    top_offsets: np.ndarray | None = None
    top_costs: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.top_offsets is None:
            object.__setattr__(self, "top_offsets", np.zeros((len(self.top_indices), 3)))
        if self.top_costs is None:
            object.__setattr__(self, "top_costs", np.asarray(self.costs)[self.top_indices])
        for name in (
            "offsets",
            "searched_indices",
            "offset_costs",
            "top_offsets",
            "top_costs",
            "euler_grid",
            "grid_to_distinct",
            "rotations",
            "first_grid_index",
            "costs",
            "geo_costs",
            "feature_costs",
            "top_indices",
            "centroid_memory",
            "centroid_scene",
            "pca_explained",
        ):
            arr = np.array(getattr(self, name), copy=True)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @property
    def n_distinct(self) -> int:
        return int(len(self.rotations))

    def grid_indices(self, distinct_id: int) -> np.ndarray:
        """All grid triples (indices into ``euler_grid``) equal to distinct rotation ``distinct_id``."""
        return np.flatnonzero(self.grid_to_distinct == distinct_id)

    def coarse_transforms(self, ids: np.ndarray | None = None) -> np.ndarray:
        """``(n, 4, 4)`` ``T_scene_from_memory`` of distinct rotations ``ids`` (default: all):
        rotate about the memory centroid, then move it onto the scene centroid."""
        sel = np.arange(self.n_distinct) if ids is None else np.asarray(ids, dtype=int)
        R = self.rotations[sel]
        T = np.zeros((len(sel), 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = self.centroid_scene - R @ self.centroid_memory
        T[:, 3, 3] = 1.0
        return T

    @property
    def zero_offset(self) -> int:
        """The row of ``offsets`` (column of ``offset_costs``) that is the zero offset."""
        return int(len(self.offsets) // 2)

    def start_transforms(self) -> np.ndarray:
        """``(top_k, 4, 4)`` ``T_scene_from_memory`` of the ICP starts: top rotation ``i`` about
        the memory centroid, the centroid moved onto the scene centroid plus ``top_offsets[i]``
        (= ``coarse_transforms(top_indices)`` when the translation search is off)."""
        T = self.coarse_transforms(self.top_indices)
        assert self.top_offsets is not None
        T[:, :3, 3] += self.top_offsets
        return T

    @property
    def T_coarse_best(self) -> np.ndarray:
        """``T_scene_from_memory`` of the cheapest coarse pose (rotation and offset)."""
        return self.start_transforms()[0]


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """The result of :func:`align`.

    Attributes:
        T_scene_from_memory: ``(4, 4)`` rigid transform mapping memory-frame points, scaled by
            ``memory_scale`` about the memory frame's origin, onto the scene object.
        fitness: inlier fraction at the result (coarse pose: measured with the ICP cut-off).
        rmse: inlier RMS distance at the result, metres.
        trace: every intermediate (in the scaled memory frame).
        memory_scale: the factor the memory cloud was scaled by before the alignment
            (``AlignConfig.memory_scale``); 1.0 when it was not.
    """

    T_scene_from_memory: np.ndarray
    fitness: float
    rmse: float
    trace: AlignmentTrace
    memory_scale: float = 1.0

    def __post_init__(self) -> None:
        T = np.array(self.T_scene_from_memory, dtype=np.float64, copy=True)
        T.flags.writeable = False
        object.__setattr__(self, "T_scene_from_memory", T)

    def memory_points_in_scene(self, points: np.ndarray) -> np.ndarray:
        """Memory-frame points ``(N, 3)`` mapped onto the scene (scaled, then moved)."""
        pts = np.asarray(points, dtype=np.float64) * self.memory_scale
        return pts @ self.T_scene_from_memory[:3, :3].T + self.T_scene_from_memory[:3, 3]

    def scene_pose_in_memory(self, pose: np.ndarray) -> np.ndarray:
        """A scene-frame grasp pose ``(4, 4)`` in the entry's own (unscaled) frame: the inverse
        of ``T_scene_from_memory @ memory_grasp_pose(.)`` (a correction saved to the entry)."""
        out = np.linalg.inv(self.T_scene_from_memory) @ np.asarray(pose, dtype=np.float64)
        out[:3, 3] /= self.memory_scale
        return out

    def memory_grasp_pose(self, pose: np.ndarray) -> np.ndarray:
        """A memory-frame grasp pose ``(4, 4)`` in the scaled memory frame: its position
        scaled, its orientation kept (``T_scene_from_memory`` then carries it to the scene)."""
        out = np.array(pose, dtype=np.float64, copy=True)
        out[:3, 3] *= self.memory_scale
        return out
