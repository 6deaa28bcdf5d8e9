"""Semantic 3D alignment (paper, "Semantic 3D Alignment"): memory object -> scene object.

Stages, each recorded in an :class:`AlignmentTrace`:

1. **Joint PCA** of the memory's and the scene's per-point features to ``pca_dim`` (4) dims.
2. **Coarse search** over an ``8 x 8 x 8`` roll/pitch/yaw grid of rotations about the centroids.
   For each rotation the memory points are rotated about their centroid and put on the scene's
   centroid; each one's ``K = 3`` nearest scene points give
   ``cost = w_geo * mean squared distance + w_feat * mean feature dissimilarity``
   (``w_geo = 10``, ``w_feat = 100``), and the ``top_k = 10`` cheapest rotations are kept.
3. **ICP** (point-to-point) from each of the 10; the best run gives ``T_scene_from_memory``.

Two measured facts shape the implementation:

(a) **The grid repeats itself.** With angles ``k * 45 deg`` the 512 Euler triples hold only 208
    distinct rotations: at pitch ``+-90 deg`` (gimbal lock) only ``yaw -+ roll`` matters, which
    folds 128 triples into 16, and ``(r, p, y)`` equals ``(r + 180, 180 - p, y + 180)``, which
    pairs up the remaining 384 into 192. Scoring the 512 triples would score most rotations twice
    and fill the top 10 with duplicates, so each **distinct** rotation is scored once
    (``AlignmentTrace.rotations``, 208 of them, in the order of their first grid index), the top
    10 are ten distinct poses, and ``AlignmentTrace.grid_to_distinct`` (512,) maps every grid
    triple back (``AlignmentTrace.grid_indices(i)`` lists all triples of rotation ``i``).
(b) **Metres make the geometry term vanish.** For a ~10 cm object the K-NN squared distances are
    ~1e-4 m^2, so ``10 * d^2`` is ~1e-3 against a feature term of ~20-120 (``100 *`` a
    dissimilarity of ~0.2-1.2): geometry could never reorder two rotations. Both clouds are
    therefore divided by one common length before the coarse cost
    (``AlignConfig.normalization``). The default is the scene object's **RMS radius**
    (root-mean-square distance of its points to their centroid): it uses every point, so one
    stray point cannot change it (a diameter/bounding box can), it exists for partial views, and
    it makes both raw terms numbers of order one -- a wrong pose has mean K-NN ``d^2`` of
    ~0.05-0.2 radii^2, a dissimilarity of ~0.2-1.2 -- so the paper's weights ``10 : 100`` then
    mean what they say: features count ten times as much as geometry, and geometry breaks the
    ties between rotations the features cannot tell apart. Measured on the real 018_mug (fused
    cloud vs view 0, EfficientNet-Lite0 features): over the 208 rotations ``10 * d^2`` spans
    8e-4..5e-3 in metres and 0.25..1.7 after normalisation, ``100 * dissimilarity`` 21..119.
    ``"scene_diameter"`` (bounding-box diagonal, 17x smaller squared distances than the RMS
    radius on the mug) and ``"none"`` (metres, the paper taken literally) are the alternatives.

**Translation search** (``AlignConfig.translation_search``, off by default = the paper). About
the two centroids a partial scene is misplaced: its centroid lies toward the seen side, up to
1.5 scene RMS radii from where the memory's centroid belongs on the real crops of
``benchmarks/bench_alignment.py``, and ICP (cut-off 0.25 radii) does not slide that far. With
``translation_search = n`` the ``translation_rotations`` (20) cheapest rotations are also scored
at the ``(2n + 1)^3`` offsets ``(i, j, k) * translation_step`` (0.5 radii) of the memory centroid
along the scene's principal axes -- all ``20 * 27`` poses in ONE batched KD-tree query, the same
joint cost -- and the top 10 are the 10 rotations whose cheapest offset is cheapest; ICP starts
from rotation and offset (``AlignmentTrace.offsets``, ``offset_costs``, ``top_offsets``,
``start_transforms``). ``costs`` still holds all 208 rotations about the centroids. Measured
(same day, loaded 2-core machine, load average ~5):

===============================================  ===============  ===============
``bench_alignment.py --seeds 4``, success         off (paper)      ``n = 1``
===============================================  ===============  ===============
mug view -> fused                                 11/12            11/12
mug view -> view                                  12/24            12/24
crops, own features                               15/24            21/24
crops, shared features                            16/24            22/24
overall (as the benchmark counts it)              38/60            44/60
===============================================  ===============  ===============

(FPFH+RANSAC in the same "off" run: 7/12, 8/24, 24/24, 24/24, 39/60.) On the crops it changed
14 outcomes, 13 to success, one own-features mug crop to a 179 deg flip. The mug transfer cases
of ``bench_pipeline.py --accuracy`` do not move: fused -> view 0 20/20 (2.4 deg), fused -> view 2
20/20, partial-partial 0/20 (2.5 cm / 26 deg vs 2.7 cm / 29 deg; geometry-only 7/20 vs 4/20).
But it is NOT free: 2.6x the coarse poses; on ``bench_pipeline.py`` (2048 points) the geometric
stages went from 100 / 90 ms (off, before and after) to 328 ms wall, 91 -> 207 ms CPU (coarse
40-45 -> 260 ms), far over the 150 ms target, so it stays off by default. Tried and worse
(same benchmark, crops own / shared): 10 rotations 18/18; steps of 0.35 radii 16/19, 0.7 18/22;
40 rotations 21/22 at 3x the time; ``n = 2`` at 0.35 radii, 10 rotations 19/21; steps scaled by
the scene's spread per axis (0.75-1.25 sd) 17-19 / 21-22 with mug view -> fused 10/12; dropping
the offsets along thin axes 16/19; scoring the offsets on 64 points 14/19.

Feature dissimilarity (``AlignConfig.dissimilarity``) between a memory point's PCA feature ``u``
and a neighbour's ``v`` (both centred on the joint mean by the PCA): ``"cosine"`` is
``1 - cos(u, v)`` in ``[0, 2]``; ``"sqeuclidean"`` is ``|u - v|^2 / (2 * total PCA variance)``,
which is ~1 on average for unrelated points. See :class:`AlignConfig` for the measured choice.

Measured on real data (``benchmarks/bench_pipeline.py --accuracy``: TaskGrasp 018_mug, memory =
fused scan with annotated grasp 0, scene = one real partial view lifted from its own image, 20
seeded rotations off the grid; success = transferred grasp within 2 cm and 20 deg):

=====================================  =========  =======================
case                                   success    median error
=====================================  =========  =======================
fused -> view 0                        20/20      0.3 cm / 2.4 deg
fused -> view 0, geometry only         11/20      1.1 cm / 10.8 deg
fused -> view 2                        20/20      0.08 cm / 0.6 deg
fused -> view 2, geometry only         20/20      0.08 cm / 0.6 deg
view 0 -> view 2 (partial-partial)     0/20       2.7 cm / 28.7 deg
view 0 -> view 2, geometry only        4/20       2.5 cm / 26.9 deg
=====================================  =========  =======================

Partial-to-partial fails in a consistent way: the two views see different sides of the mug, and
point-to-point ICP started AT the true pose drifts 17-21 deg about the mug's axis (to a pose
where 92 % of view 2 lies within 1 cm of view 0, against 87 % at the truth), so no start and no
selection rule recovers it; a cut-off of 5 mm still drifts 6 deg.

Speed: the coarse search queries at most ``coarse_points`` (128, seeded subsample) points of the
query cloud against ONE KD-tree of at most ``target_points`` (2048) points of the other, all 208
rotations in ONE batched call; ICP runs the 10 starts at once in NumPy on ``icp_points`` (128)
points (one KD-tree query per iteration for all starts, batched Kabsch), then the chosen run is
polished on ``icp_polish_points`` (1024). Measured on the real mug (fused cloud vs a partial
view, 20 off-grid seeds): 128 coarse / 128 ICP points keep 20/20 successes with 1.1 deg median
error after the polish, at a third of the CPU time of 256 / 256 without it.
``icp_backend="open3d"`` runs open3d's point-to-point ICP instead, one iteration per call from
the previous transform so that every iteration is recorded (same result; slower, see
``benchmarks/bench_pipeline.py``). BLAS is limited to one thread inside :func:`align`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from threadpoolctl import ThreadpoolController

from grim.errors import FeatureMismatchError, InputError
from grim.features.pca import joint_pca
from grim.types import FeatureCloud

__all__ = [
    "AlignConfig",
    "AlignmentResult",
    "AlignmentTrace",
    "IcpRun",
    "align",
    "euler_grid",
    "distinct_grid_rotations",
]

Normalization = Literal["scene_rms", "scene_diameter", "none"]
NORMALIZATIONS: tuple[str, ...] = ("scene_rms", "scene_diameter", "none")
Dissimilarity = Literal["cosine", "sqeuclidean"]
DISSIMILARITIES: tuple[str, ...] = ("cosine", "sqeuclidean")
IcpSelect = Literal["gated", "cost", "fitness"]
ICP_SELECTS: tuple[str, ...] = ("gated", "cost", "fitness")
IcpBackend = Literal["numpy", "open3d"]
ICP_BACKENDS: tuple[str, ...] = ("numpy", "open3d")
Direction = Literal["scene_to_memory", "memory_to_scene"]
DIRECTIONS: tuple[str, ...] = ("scene_to_memory", "memory_to_scene")


@dataclass(frozen=True)
class AlignConfig:
    """Options of :func:`align` (defaults = the paper's values where it gives them).

    Attributes:
        pca_dim: dimensions of the joint feature PCA (paper: 4).
        grid_steps: Euler angle steps per axis; angles are ``k * 360 / grid_steps`` deg (paper: 8).
        k_neighbors: nearest scene points per memory point in the coarse cost (paper: 3).
        w_geo: weight of the mean squared K-NN distance (paper: 10).
        w_feat: weight of the mean feature dissimilarity (paper: 100).
        top_k: distinct coarse rotations refined by ICP (paper: 10).
        use_features: ``False`` is the geometry-only ablation (cost = ``w_geo * d^2`` only; the
            clouds then need no features).
        dissimilarity: ``"cosine"`` or ``"sqeuclidean"`` (module docstring).
        normalization: the common length both clouds are divided by before the coarse cost:
            ``"scene_rms"`` (scene RMS radius), ``"scene_diameter"`` (scene bounding-box diagonal)
            or ``"none"`` (metres). Module docstring, point (b).
        direction: which cloud is queried against which. ``"scene_to_memory"`` (default): each
            scene point looks for its K nearest memory points (mapped by the candidate pose) --
            every point of a partial scene view has a true partner on the memory object, while
            many memory points (the unseen back) have none in a partial scene, so this direction
            is the unbiased one for the cost and for ICP. ``"memory_to_scene"`` is the paper's
            wording taken literally (memory points looking in the scene). The candidate
            rotations and ``T_scene_from_memory`` are the same either way.
        coarse_points: at most this many query points (seeded subsample) in the coarse search.
        target_points: at most this many points in the KD-tree cloud (seeded subsample).
        icp: ``False`` skips ICP (the result is the best coarse pose).
        icp_backend: ``"numpy"`` (all starts batched) or ``"open3d"``.
        icp_points: at most this many query points in ICP (seeded subsample).
        icp_max_iterations: iteration cap per ICP run.
        icp_polish_points: the chosen run then continues on this many query points (seeded
            subsample) -- the 10 starts are refined on few points, the winner on many.
        icp_polish_iterations: iteration cap of that polish (0: no polish).
        icp_max_distance: correspondence cut-off, as a fraction of the scene's RMS radius.
        icp_tolerance: a run stops when one iteration moves its pose by less than this: the
            rotation angle in radians plus the translation in normalised units.
        icp_select: which ICP run wins. ``"gated"`` (default): geometry first, features among
            the geometric equals -- the runs whose truncated geometric error
            (:attr:`IcpRun.truncated_error`) is within ``icp_gate`` (relative) of the best run's
            fit the scene equally well (symmetry, a partial view), and of those the one with the
            lowest joint cost at its refined pose wins (geometry only: the lowest error).
            ``"cost"``: lowest joint cost alone; ``"fitness"``: highest inlier fraction, then
            lowest RMSE (open3d's convention).
        icp_gate: relative tolerance of the ``"gated"`` selection.
        translation_search: steps per side of the coarse translation search (module docstring,
            "Translation search", with the measured numbers: ``1`` lifts the real crops of
            ``bench_alignment.py`` from 15/24 to 21/24 at 2-3x the coarse time, so the default
            stays ``0``): ``0`` is the paper (every rotation about the two centroids
            only); ``n >= 1`` also tries, for the ``translation_rotations`` cheapest rotations,
            the ``(2n + 1)^3`` offsets ``(i, j, k) * translation_step`` (``i, j, k`` in
            ``-n..n``) of the memory centroid from the scene centroid along the scene's
            principal axes, and each rotation keeps its cheapest offset.
        translation_step: spacing of those offsets, in scene RMS radii.
        translation_rotations: how many of the cheapest (centroid-aligned) rotations get the
            offsets (at least ``top_k`` are searched).
        translation_points: at most this many of the coarse query points (seeded subsample)
            score the offsets.
        seed: seed of the subsampling.
    """

    pca_dim: int = 4
    grid_steps: int = 8
    k_neighbors: int = 3
    w_geo: float = 10.0
    w_feat: float = 100.0
    top_k: int = 10
    use_features: bool = True
    dissimilarity: Dissimilarity = "cosine"
    normalization: Normalization = "scene_rms"
    direction: Direction = "scene_to_memory"
    coarse_points: int = 128
    target_points: int = 2048
    icp: bool = True
    icp_backend: IcpBackend = "numpy"
    icp_points: int = 128
    icp_max_iterations: int = 30
    icp_polish_points: int = 1024
    icp_polish_iterations: int = 10
    icp_max_distance: float = 0.25
    icp_tolerance: float = 1e-3
    icp_select: IcpSelect = "gated"
    icp_gate: float = 0.1
    translation_search: int = 0
    translation_step: float = 0.5
    translation_rotations: int = 20
    translation_points: int = 128
    seed: int = 0

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise InputError(f"AlignConfig: {msg}")

        for name in (
            "pca_dim",
            "grid_steps",
            "k_neighbors",
            "top_k",
            "coarse_points",
            "target_points",
            "icp_points",
            "translation_rotations",
            "translation_points",
        ):
            val = getattr(self, name)
            need(isinstance(val, int) and val >= 1, f"{name} must be an integer >= 1, got {val!r}")
        for name in (
            "icp_max_iterations",
            "icp_polish_iterations",
            "icp_polish_points",
            "translation_search",
        ):
            val = getattr(self, name)
            need(isinstance(val, int) and val >= 0, f"{name} must be an integer >= 0, got {val!r}")
        for name in ("w_geo", "w_feat", "icp_tolerance", "icp_gate"):
            val = getattr(self, name)
            need(np.isfinite(val) and val >= 0, f"{name} must be finite and >= 0, got {val!r}")
        for name in ("icp_max_distance", "translation_step"):
            val = getattr(self, name)
            need(np.isfinite(val) and val > 0, f"{name} must be finite and > 0, got {val!r}")
        for name, choices in (
            ("dissimilarity", DISSIMILARITIES),
            ("normalization", NORMALIZATIONS),
            ("direction", DIRECTIONS),
            ("icp_backend", ICP_BACKENDS),
            ("icp_select", ICP_SELECTS),
        ):
            val = getattr(self, name)
            need(val in choices, f"{name}={val!r} is not one of {', '.join(choices)}")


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
        T_scene_from_memory: ``(4, 4)`` rigid transform mapping memory-frame points onto the
            scene object.
        fitness: inlier fraction at the result (coarse pose: measured with the ICP cut-off).
        rmse: inlier RMS distance at the result, metres.
        trace: every intermediate.
    """

    T_scene_from_memory: np.ndarray
    fitness: float
    rmse: float
    trace: AlignmentTrace

    def __post_init__(self) -> None:
        T = np.array(self.T_scene_from_memory, dtype=np.float64, copy=True)
        T.flags.writeable = False
        object.__setattr__(self, "T_scene_from_memory", T)


# ---- the rotation grid -----------------------------------------------------------------------


def euler_grid(steps: int = 8) -> np.ndarray:
    """``(steps^3, 3)`` radians ``(roll, pitch, yaw)``, each ``k * 2 pi / steps``, roll slowest."""
    ang = np.arange(steps) * (2.0 * np.pi / steps)
    return np.stack(np.meshgrid(ang, ang, ang, indexing="ij"), axis=-1).reshape(-1, 3)


def distinct_grid_rotations(
    steps: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The distinct rotations of the Euler grid.

    Returns:
        ``(euler (G^3, 3), rotations (R, 3, 3), grid_to_distinct (G^3,), first_grid_index (R,))``;
        ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (scipy's extrinsic ``"xyz"``); distinct rotations are
        numbered in the order of their first grid triple.
    """
    euler = euler_grid(steps)
    mats = Rotation.from_euler("xyz", euler).as_matrix()
    keys = np.round(mats.reshape(len(mats), 9), 6) + 0.0  # + 0.0 folds -0.0 into 0.0
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # renumber the unique rows by first occurrence in the grid
    order = np.argsort(first, kind="stable")
    renum = np.empty_like(order)
    renum[order] = np.arange(len(order))
    first_sorted = first[order]
    return euler, mats[first_sorted], renum[inverse], first_sorted


# ---- helpers ---------------------------------------------------------------------------------


def _joint_pca(a: np.ndarray, b: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint PCA of two feature sets (:func:`grim.features.pca.joint_pca`: both sets weighted
    equally, deterministic signs) -> ``(a_k, b_k, explained share per axis)``, float64."""
    a_k, b_k, basis = joint_pca(a, b, k)
    assert b_k is not None
    return a_k.astype(np.float64), b_k.astype(np.float64), np.asarray(basis.explained_ratio)


def _subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    if n <= m:
        return np.arange(n)
    return np.sort(rng.choice(n, size=m, replace=False))


def _kabsch_batch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted rigid fits ``dst ~ R src + t`` for a batch: src/dst ``(S, n, 3)``, w ``(S, n)``."""
    wsum = np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    cs = (w[..., None] * src).sum(axis=1) / wsum
    cd = (w[..., None] * dst).sum(axis=1) / wsum
    H = np.matmul(np.swapaxes((src - cs[:, None]) * w[..., None], 1, 2), dst - cd[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    Ut = np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(np.matmul(V, Ut)))
    V[:, :, 2] *= np.where(d == 0, 1.0, d)[:, None]
    R = np.matmul(V, Ut)
    t = cd - np.einsum("sij,sj->si", R, cs)
    return R, t


def _step_size(T_old: np.ndarray, T_new: np.ndarray) -> np.ndarray:
    """How far an ICP step moved each pose: rotation angle (rad) + translation length."""
    dR = np.matmul(np.swapaxes(T_old[:, :3, :3], 1, 2), T_new[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos) + np.linalg.norm(T_new[:, :3, 3] - T_old[:, :3, 3], axis=1)


_PARALLEL_QUERY_MIN = 8192


def _workers(n_queries: int) -> int:
    """KD-tree query threads: all cores for big batches; one for small ones, where starting
    the threads costs more than it saves (measured on the 2-core machine: a 2,560-point ICP
    query takes 2.3 ms on one thread, 2.7 ms on two)."""
    return -1 if n_queries >= _PARALLEL_QUERY_MIN else 1


def _to_h(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _inv_h(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return _to_h(Rt, -np.einsum("...ij,...j->...i", Rt, t))


@dataclass(frozen=True)
class _Problem:
    """The alignment in normalised, centred coordinates ``x_norm = (x - centroid) / scale``.

    A pose is ``T_qn`` mapping query-cloud normalised coords to tree-cloud normalised coords.
    """

    query: np.ndarray  # (nq, 3) coarse query points
    query_feat: np.ndarray | None  # (nq, d) unit (cosine) or raw PCA features
    tree: cKDTree
    tree_feat: np.ndarray | None  # (nt, d)
    k: int
    dissimilarity: str
    feat_norm: float  # 2 * total PCA variance (sqeuclidean)

    def costs(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean squared K-NN distance and mean feature dissimilarity for poses ``(S,3,3),(S,3)``,
        all poses' points in ONE KD-tree query."""
        s, nq = len(R), len(self.query)
        pts = np.einsum("sij,nj->sni", R, self.query) + t[:, None, :]
        d, idx = self.tree.query(pts.reshape(-1, 3), k=self.k, workers=_workers(s * nq))
        d = d.reshape(s, nq, self.k)
        geo = (d * d).mean(axis=(1, 2))
        if self.query_feat is None or self.tree_feat is None:
            return geo, np.zeros(s)
        nb = self.tree_feat[idx.reshape(s, nq, self.k)]  # (s, nq, k, d)
        if self.dissimilarity == "cosine":
            dis = 1.0 - np.einsum("nd,snkd->snk", self.query_feat, nb)
        else:
            diff = nb - self.query_feat[None, :, None, :]
            dis = np.einsum("snkd,snkd->snk", diff, diff) / self.feat_norm
        return geo, dis.mean(axis=(1, 2))


def _translation_offsets(b: np.ndarray, n: int, step: float) -> np.ndarray:
    """``((2n + 1)^3, 3)`` offsets of the translation search (normalised units): ``(i, j, k) *
    step`` (``i, j, k`` in ``-n..n``, the first slowest) along the principal axes of the centred
    cloud ``b`` (its covariance eigenvectors, largest spread first, signs fixed so that each
    axis's largest component is positive); row ``len // 2`` is the zero offset."""
    _, vecs = np.linalg.eigh(np.cov(b.T))
    axes = vecs[:, ::-1].T  # rows: principal axes, largest variance first
    axes *= np.where(axes[np.arange(3), np.abs(axes).argmax(axis=1)] < 0, -1.0, 1.0)[:, None]
    k = np.arange(-n, n + 1, dtype=np.float64) * step
    ijk = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    return ijk @ axes


IcpHistory = tuple[np.ndarray, np.ndarray, np.ndarray, bool]


def _icp_numpy(
    src: np.ndarray,
    tree: cKDTree,
    tgt: np.ndarray,
    T0: np.ndarray,
    max_dist: float,
    max_iter: int,
    tol: float,
) -> list[IcpHistory]:
    """Point-to-point ICP from every start in ``T0`` (S,4,4) at once (normalised coords).

    Each iteration: ONE KD-tree query for the points of all still-running starts, inliers within
    ``max_dist``, one batched weighted Kabsch. A run stops when a step moves its pose by less
    than ``tol`` (:func:`_step_size`) or after ``max_iter`` steps. Returns per start
    ``(transforms (n+1,4,4), fitness (n+1,), rmse (n+1,), converged)``; row ``j`` of fitness /
    rmse is measured at transform ``j``.
    """
    S, n = len(T0), len(src)
    cur = np.array(T0, dtype=np.float64)
    hist_T: list[list[np.ndarray]] = [[cur[i].copy()] for i in range(S)]
    hist_f: list[list[float]] = [[] for _ in range(S)]
    hist_r: list[list[float]] = [[] for _ in range(S)]
    converged = np.zeros(S, dtype=bool)
    steps = np.zeros(S, dtype=int)
    active = np.arange(S)  # runs whose latest pose is not measured yet
    while active.size:
        R, t = cur[active, :3, :3], cur[active, :3, 3]
        pts = np.matmul(src, np.swapaxes(R, 1, 2)) + t[:, None, :]
        d, idx = tree.query(
            pts.reshape(-1, 3), k=1, workers=_workers(pts.size // 3), distance_upper_bound=max_dist
        )
        d = d.reshape(len(active), n)
        inl = np.isfinite(d)
        cnt = inl.sum(axis=1)
        rmse = np.sqrt(np.where(inl, d * d, 0.0).sum(axis=1) / np.maximum(cnt, 1))
        for j, s in enumerate(active):
            hist_f[s].append(float(cnt[j] / n))
            hist_r[s].append(float(rmse[j]))
        # a rigid fit needs three matches
        go = ~converged[active] & (cnt >= 3) & (steps[active] < max_iter)
        if not go.any():
            break
        moved = active[go]
        safe = np.where(inl[go], idx.reshape(len(active), n)[go], 0)
        R_new, t_new = _kabsch_batch(
            np.broadcast_to(src, (len(moved), n, 3)), tgt[safe], inl[go].astype(np.float64)
        )
        T_new = _to_h(R_new, t_new)
        converged[moved] = _step_size(cur[moved], T_new) < tol
        cur[moved] = T_new
        steps[moved] += 1
        for s, T in zip(moved, T_new, strict=True):
            hist_T[s].append(T)
        active = moved
    return [
        (np.stack(hist_T[s]), np.asarray(hist_f[s]), np.asarray(hist_r[s]), bool(converged[s]))
        for s in range(S)
    ]


def _icp_open3d(
    src: np.ndarray,
    tgt: np.ndarray,
    T0: np.ndarray,
    max_dist: float,
    max_iter: int,
    tol: float,
) -> list[IcpHistory]:
    """open3d point-to-point ICP from each start, one iteration per call from the previous
    transform (open3d does not expose its iterations), with the same stopping rule as
    :func:`_icp_numpy`. Each call's result is measured at its new transform."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    est = reg.TransformationEstimationPointToPoint()
    one = reg.ICPConvergenceCriteria(max_iteration=1)
    out: list[IcpHistory] = []
    for s in range(len(T0)):
        cur = np.array(T0[s], dtype=np.float64)
        ev = reg.evaluate_registration(ps, pt, max_dist, cur)
        Ts, fs, rs = [cur.copy()], [ev.fitness], [ev.inlier_rmse]
        conv = False
        for _ in range(max_iter):
            if len(ev.correspondence_set) < 3:
                break
            ev = reg.registration_icp(ps, pt, max_dist, cur, est, one)
            new = np.array(ev.transformation)
            conv = bool(_step_size(cur[None], new[None])[0] < tol)
            cur = new
            Ts.append(cur.copy())
            fs.append(ev.fitness)
            rs.append(ev.inlier_rmse)
            if conv:
                break
        out.append((np.stack(Ts), np.asarray(fs), np.asarray(rs), conv))
    return out


def _check_cloud(cloud: FeatureCloud, name: str, k: int, need_features: bool) -> None:
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"{name}: expected a FeatureCloud, got {type(cloud).__name__}")
    if len(cloud) < max(k, 3):
        raise InputError(
            f"{name}: has {len(cloud)} points; alignment needs at least {max(k, 3)} "
            f"(K={k} nearest neighbours and a rigid fit)"
        )
    if not np.all(np.isfinite(cloud.points)):
        raise InputError(f"{name}: points contain NaN or inf")
    if need_features:
        if cloud.features is None:
            raise InputError(
                f"{name}: has no per-point features; featurize it, or align geometry only "
                "with AlignConfig(use_features=False)"
            )
        if not np.all(np.isfinite(cloud.features)):
            raise InputError(f"{name}: features contain NaN or inf")


# ---- the stage -------------------------------------------------------------------------------


@functools.cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


def align(
    memory_cloud: FeatureCloud,
    scene_cloud: FeatureCloud,
    config: AlignConfig | None = None,
) -> AlignmentResult:
    """Align the retrieved memory object to the scene object (module docstring).

    Args:
        memory_cloud: the memory entry's cloud, in its object (memory) frame.
        scene_cloud: the scene object's cloud, in the scene frame.
        config: options; ``AlignConfig()`` by default.

    Returns:
        :class:`AlignmentResult` with ``T_scene_from_memory`` and the full trace.

    Raises:
        InputError: too few points (< max(K, 3)), NaN/inf, a cloud without features while
            ``use_features`` is on, a degenerate (single-point) scene.
        FeatureMismatchError: the two clouds' features come from different models or differ in
            dimension.
    """
    # The products here are small ((256 x 4) features, (S, n, 3) batches): a threaded BLAS
    # spends more time waking its threads than computing -- measured 376 ms vs 9 ms for the
    # joint PCA once torch is loaded on the shared 2-core machine -- so BLAS runs on one thread
    # (the KD-tree queries keep their own workers).
    with _blas_controller().limit(limits=1, user_api="blas"):
        return _align(memory_cloud, scene_cloud, config)


def _align(
    memory_cloud: FeatureCloud,
    scene_cloud: FeatureCloud,
    config: AlignConfig | None,
) -> AlignmentResult:
    cfg = AlignConfig() if config is None else config
    if not isinstance(cfg, AlignConfig):
        raise InputError(f"config: expected an AlignConfig, got {type(cfg).__name__}")
    _check_cloud(memory_cloud, "memory_cloud", cfg.k_neighbors, cfg.use_features)
    _check_cloud(scene_cloud, "scene_cloud", cfg.k_neighbors, cfg.use_features)
    if cfg.use_features:
        if memory_cloud.feature_model != scene_cloud.feature_model:
            raise FeatureMismatchError(
                f"memory features come from {memory_cloud.feature_model!r}, scene features from "
                f"{scene_cloud.feature_model!r}; featurize both with the same backbone"
            )
        if memory_cloud.feature_dim != scene_cloud.feature_dim:
            raise FeatureMismatchError(
                f"memory features have dimension {memory_cloud.feature_dim}, scene features "
                f"{scene_cloud.feature_dim}"
            )
    timings: dict[str, float] = {}
    rng = np.random.default_rng(cfg.seed)

    pm = memory_cloud.points.astype(np.float64)
    ps = scene_cloud.points.astype(np.float64)
    c_m, c_s = pm.mean(axis=0), ps.mean(axis=0)
    rms = float(np.sqrt(((ps - c_s) ** 2).sum(axis=1).mean()))
    if rms <= 1e-9:
        raise InputError("scene_cloud: all points coincide; nothing to align to")
    if cfg.normalization == "scene_rms":
        scale = rms
    elif cfg.normalization == "scene_diameter":
        scale = float(np.linalg.norm(ps.max(axis=0) - ps.min(axis=0)))
    else:
        scale = 1.0
    a = (pm - c_m) / scale  # memory, normalised and centred
    b = (ps - c_s) / scale  # scene, normalised and centred

    # 1. subsample (seeded), then the joint PCA of the features of the points actually used:
    # the coarse cost only ever reads the features of these points, so fitting the PCA on them
    # keeps its cost independent of the cloud sizes.
    if cfg.direction == "scene_to_memory":
        q_all, t_all, q_cloud, t_cloud = b, a, scene_cloud, memory_cloud
    else:
        q_all, t_all, q_cloud, t_cloud = a, b, memory_cloud, scene_cloud
    qi = _subsample(len(q_all), cfg.coarse_points, rng)
    ti = _subsample(len(t_all), cfg.target_points, rng)
    t0 = time.perf_counter()
    q_feat = t_feat = None
    explained = np.zeros(0)
    feat_norm = 1.0
    if cfg.use_features:
        assert q_cloud.features is not None and t_cloud.features is not None
        k = min(cfg.pca_dim, q_cloud.feature_dim)
        q_feat, t_feat, explained = _joint_pca(q_cloud.features[qi], t_cloud.features[ti], k)
        feat_norm = 2.0 * float(np.concatenate([q_feat, t_feat]).var(axis=0).sum()) or 1.0
        if cfg.dissimilarity == "cosine":
            q_feat = q_feat / np.maximum(np.linalg.norm(q_feat, axis=1, keepdims=True), 1e-12)
            t_feat = t_feat / np.maximum(np.linalg.norm(t_feat, axis=1, keepdims=True), 1e-12)
    timings["pca"] = (time.perf_counter() - t0) * 1e3

    # 2. coarse search over the distinct grid rotations
    t0 = time.perf_counter()
    euler, rots, grid_to_distinct, first_idx = distinct_grid_rotations(cfg.grid_steps)
    if len(ti) < cfg.k_neighbors:
        raise InputError(f"the target cloud has {len(ti)} points, fewer than K={cfg.k_neighbors}")
    t_pts = t_all[ti]
    tree = cKDTree(t_pts)
    prob = _Problem(
        query=q_all[qi],
        query_feat=q_feat,
        tree=tree,
        tree_feat=t_feat,
        k=min(cfg.k_neighbors, len(ti)),
        dissimilarity=cfg.dissimilarity,
        feat_norm=feat_norm,
    )

    # poses of the query cloud in the tree cloud's (normalised, centred) coordinates
    def q_pose(R_sm: np.ndarray, t_sm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised memory->scene pose(s) -> query->tree pose(s)."""
        if cfg.direction == "memory_to_scene":
            return R_sm, t_sm
        Rt = np.swapaxes(R_sm, -1, -2)
        return Rt, -np.einsum("...ij,...j->...i", Rt, t_sm)

    zeros = np.zeros((len(rots), 3))
    geo, feat = prob.costs(*q_pose(rots, zeros))
    w_feat = cfg.w_feat if cfg.use_features else 0.0
    costs = cfg.w_geo * geo + w_feat * feat
    n_top = min(cfg.top_k, len(rots))
    order = np.argsort(costs, kind="stable")
    top = order[:n_top]
    offsets = np.zeros((1, 3))  # normalised, scene frame
    top_off = np.zeros((n_top, 3))
    top_costs = costs[top]
    searched = np.zeros(0, dtype=int)
    offset_costs = np.zeros((0, 1))
    if cfg.translation_search > 0:
        # every searched rotation at every offset, all poses in ONE batched KD-tree query
        offsets = _translation_offsets(
            b, cfg.translation_search, cfg.translation_step * rms / scale
        )
        searched = order[: min(len(rots), max(cfg.translation_rotations, n_top))]
        M, n_off = len(searched), len(offsets)
        R_all = np.repeat(rots[searched], n_off, axis=0)
        t_all_off = np.tile(offsets, (M, 1))
        sub_prob = prob
        if cfg.translation_points < len(prob.query):
            # its own seeded subsample, so that the other draws stay those of the paper's mode
            sub = _subsample(
                len(prob.query), cfg.translation_points, np.random.default_rng([cfg.seed, 1])
            )
            sub_prob = dataclasses.replace(
                prob,
                query=prob.query[sub],
                query_feat=None if prob.query_feat is None else prob.query_feat[sub],
            )
        g_o, f_o = sub_prob.costs(*q_pose(R_all, t_all_off))
        offset_costs = (cfg.w_geo * g_o + w_feat * f_o).reshape(M, n_off)
        if sub_prob is prob:
            # the zero offset is the centroid pose already scored: the same number exactly
            offset_costs[:, len(offsets) // 2] = costs[searched]
        best_o = np.argmin(offset_costs, axis=1)
        best_c = offset_costs[np.arange(M), best_o]
        keep = np.argsort(best_c, kind="stable")[:n_top]
        top = searched[keep]
        top_off = offsets[best_o[keep]]
        top_costs = best_c[keep]
    timings["coarse"] = (time.perf_counter() - t0) * 1e3

    def to_metres(T_norm_sm: np.ndarray) -> np.ndarray:
        """Normalised memory->scene pose(s) -> ``T_scene_from_memory`` in metres."""
        R = T_norm_sm[..., :3, :3]
        t = T_norm_sm[..., :3, 3]
        return _to_h(R, c_s + scale * t - np.einsum("...ij,j->...i", R, c_m))

    # 3. ICP from each of the top poses
    t0 = time.perf_counter()
    max_dist = cfg.icp_max_distance * rms / scale
    icp_runs: list[IcpRun] = []
    T_start_norm = _to_h(rots[top], top_off)  # memory -> scene, normalised
    if cfg.icp:
        ii = _subsample(len(q_all), cfg.icp_points, rng)
        src_icp = q_all[ii]
        full_tree = cKDTree(t_all) if len(t_all) > len(t_pts) else tree
        T0_q = T_start_norm if cfg.direction == "memory_to_scene" else _inv_h(T_start_norm)

        def run_icp(src: np.ndarray, T0: np.ndarray, iters: int) -> list[IcpHistory]:
            if cfg.icp_backend == "numpy":
                return _icp_numpy(src, full_tree, t_all, T0, max_dist, iters, cfg.icp_tolerance)
            return _icp_open3d(src, t_all, T0, max_dist, iters, cfg.icp_tolerance)

        runs = run_icp(src_icp, T0_q, cfg.icp_max_iterations)
        finals_q = np.stack([r[0][-1] for r in runs])
        finals_sm = finals_q if cfg.direction == "memory_to_scene" else _inv_h(finals_q)
        g2, f2 = prob.costs(*q_pose(finals_sm[:, :3, :3], finals_sm[:, :3, 3]))
        run_costs = cfg.w_geo * g2 + w_feat * f2
        fit_end = np.array([r[1][-1] for r in runs])
        rmse_end = np.array([r[2][-1] for r in runs])
        # truncated mean squared distance at the cut-off, as a share of cut-off^2, in [0, 1]
        trunc = fit_end * (rmse_end / max_dist) ** 2 + (1.0 - fit_end)
        gate = trunc <= trunc.min() * (1.0 + cfg.icp_gate) + 1e-12
        if cfg.icp_select in ("gated", "cost"):
            pick = run_costs if (cfg.use_features or cfg.icp_select == "cost") else trunc
            pool = gate if cfg.icp_select == "gated" else np.ones(n_top, dtype=bool)
            best = pick[pool].min()
            # runs that converged to the same pose tie up to rounding: take the earliest start
            tie = pool & (pick <= best + 1e-9 * max(1.0, abs(best)))
            chosen = int(np.flatnonzero(tie)[0])
        else:
            chosen = int(np.lexsort((rmse_end, -fit_end))[0])
        # polish the chosen run on more points (its record goes on: rows >= polish_from)
        polish_from = None
        n_polish = min(cfg.icp_polish_points, len(q_all))
        if cfg.icp_polish_iterations > 0 and n_polish > len(src_icp):
            src_fine = q_all[_subsample(len(q_all), n_polish, rng)]
            Ts, fit, rmse, conv = runs[chosen]
            P_T, P_f, P_r, P_conv = run_icp(src_fine, Ts[-1:], cfg.icp_polish_iterations)[0]
            if len(P_T) > 1:
                polish_from = len(Ts)
                runs[chosen] = (
                    np.concatenate([Ts, P_T[1:]]),
                    np.concatenate([fit, P_f[1:]]),
                    np.concatenate([rmse, P_r[1:]]),
                    P_conv,
                )
        for j, (Ts, fit, rmse, conv) in enumerate(runs):
            Ts_sm = Ts if cfg.direction == "memory_to_scene" else _inv_h(Ts)
            icp_runs.append(
                IcpRun(
                    start=j,
                    transforms=to_metres(Ts_sm),
                    fitness=fit,
                    rmse=rmse * scale,
                    converged=conv,
                    cost=float(run_costs[j]),
                    truncated_error=float(trunc[j]),
                    in_gate=bool(gate[j]),
                    polish_from=polish_from if j == chosen else None,
                )
            )
        T_final = icp_runs[chosen].T_scene_from_memory
        fitness = float(icp_runs[chosen].fitness[-1])
        rmse_m = float(icp_runs[chosen].rmse[-1])
    else:
        chosen = 0
        R_q, t_q = q_pose(rots[top[:1]], top_off[:1])
        pts = q_all @ R_q[0].T + t_q[0]
        d, _ = cKDTree(t_all).query(
            pts, k=1, workers=_workers(len(pts)), distance_upper_bound=max_dist
        )
        inl = np.isfinite(d)
        fitness = float(inl.mean())
        rmse_m = float(np.sqrt((d[inl] ** 2).mean()) * scale) if inl.any() else 0.0
        T_final = to_metres(T_start_norm[0])
    timings["icp"] = (time.perf_counter() - t0) * 1e3

    trace = AlignmentTrace(
        euler_grid=euler,
        grid_to_distinct=grid_to_distinct,
        rotations=rots,
        first_grid_index=first_idx,
        costs=costs,
        geo_costs=geo,
        feature_costs=feat,
        top_indices=top,
        centroid_memory=c_m,
        centroid_scene=c_s,
        scale=scale,
        icp_runs=tuple(icp_runs),
        chosen=chosen,
        n_query_coarse=len(qi),
        n_target_coarse=len(ti),
        pca_explained=explained,
        config=cfg,
        timings_ms=timings,
        offsets=offsets * scale,
        searched_indices=searched,
        offset_costs=offset_costs,
        top_offsets=top_off * scale,
        top_costs=top_costs,
    )
    return AlignmentResult(T_scene_from_memory=T_final, fitness=fitness, rmse=rmse_m, trace=trace)
