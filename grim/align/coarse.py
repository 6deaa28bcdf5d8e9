"""Stages 1-2 of :func:`grim.align.align`: normalise, joint PCA, coarse search.

Both clouds are centred and divided by one common length (in metres the ``10 * d^2`` term would
be ~1e-3 against a feature term of ~20-120 and could never reorder two rotations). Each distinct
grid rotation is scored with the joint cost ``w_geo * mean K-NN d^2 + w_feat * mean feature
dissimilarity``, all rotations' points in ONE batched KD-tree query; the optional translation
search also scores offsets of the memory centroid for the cheapest rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim.align.config import AlignConfig
from grim.align.grid import distinct_grid_rotations
from grim.errors import InputError
from grim.features.pca import joint_pca
from grim.geometry import invert_homogeneous, to_homogeneous
from grim.types import FeatureCloud

# KD-tree queries of fewer points run on one thread: starting the workers costs more than they
# save there (docs/benchmarks/alignment.md, "Design measurements behind grim.align").
_PARALLEL_QUERY_MIN = 8192


def kdtree_workers(n_queries: int) -> int:
    """Threads for a KD-tree query of ``n_queries`` points: all cores for big batches, else one."""
    return -1 if n_queries >= _PARALLEL_QUERY_MIN else 1


def subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of a seeded random subset of ``m`` of ``n`` items (all when ``n <= m``)."""
    if n <= m:
        return np.arange(n)
    return np.sort(rng.choice(n, size=m, replace=False))


def joint_cost(geo: np.ndarray, feat: np.ndarray, config: AlignConfig) -> np.ndarray:
    """``w_geo * geo + w_feat * feat``; the feature term is dropped in the geometry-only ablation."""
    w_feat = config.w_feat if config.use_features else 0.0
    return config.w_geo * geo + w_feat * feat


# ---- the normalised problem ------------------------------------------------------------------


@dataclass(frozen=True)
class NormalisedClouds:
    """Both clouds as ``(x - own centroid) / scale``; poses between them are "normalised".

    Attributes:
        memory_points: ``(Nm, 3)`` the memory cloud, centred and normalised.
        scene_points: ``(Ns, 3)`` the scene cloud, centred and normalised.
        centroid_memory: ``(3,)`` metres, memory frame.
        centroid_scene: ``(3,)`` metres, scene frame.
        scale: the common length, metres (``AlignConfig.normalization``; 1.0 for ``"none"``).
        scene_rms: RMS distance of the scene points to their centroid, metres (the unit of the
            ICP cut-off and of the translation search's steps).
    """

    memory_points: np.ndarray
    scene_points: np.ndarray
    centroid_memory: np.ndarray
    centroid_scene: np.ndarray
    scale: float
    scene_rms: float

    def to_metres(self, T_norm_scene_from_memory: np.ndarray) -> np.ndarray:
        """Normalised memory->scene pose(s) ``(..., 4, 4)`` -> ``T_scene_from_memory`` in metres."""
        R = T_norm_scene_from_memory[..., :3, :3]
        t = T_norm_scene_from_memory[..., :3, 3]
        return to_homogeneous(
            R,
            self.centroid_scene
            + self.scale * t
            - np.einsum("...ij,j->...i", R, self.centroid_memory),
        )


def normalise_clouds(
    memory_cloud: FeatureCloud, scene_cloud: FeatureCloud, config: AlignConfig
) -> NormalisedClouds:
    """Centre both clouds and divide them by the length ``config.normalization`` names."""
    memory_points = memory_cloud.points.astype(np.float64)
    scene_points = scene_cloud.points.astype(np.float64)
    centroid_memory, centroid_scene = memory_points.mean(axis=0), scene_points.mean(axis=0)
    scene_rms = float(np.sqrt(((scene_points - centroid_scene) ** 2).sum(axis=1).mean()))
    if scene_rms <= 1e-9:
        raise InputError("scene_cloud: all points coincide; nothing to align to")
    if config.normalization == "scene_rms":
        scale = scene_rms
    elif config.normalization == "scene_diameter":
        scale = float(np.linalg.norm(scene_points.max(axis=0) - scene_points.min(axis=0)))
    else:
        scale = 1.0
    return NormalisedClouds(
        memory_points=(memory_points - centroid_memory) / scale,
        scene_points=(scene_points - centroid_scene) / scale,
        centroid_memory=centroid_memory,
        centroid_scene=centroid_scene,
        scale=scale,
        scene_rms=scene_rms,
    )


@dataclass(frozen=True)
class QueryAndTarget:
    """The two normalised clouds in the roles ``AlignConfig.direction`` gives them: each query
    point looks up its nearest target points. Poses in the "query frame" map query-cloud
    normalised coordinates to target-cloud normalised coordinates.

    Attributes:
        query_points: ``(Nq, 3)`` every point of the query cloud, normalised.
        target_points: ``(Nt, 3)`` every point of the target cloud, normalised.
        query_cloud: the query cloud as given (for its features).
        target_cloud: the target cloud as given.
        query_is_scene: ``True`` for ``"scene_to_memory"``.
    """

    query_points: np.ndarray
    target_points: np.ndarray
    query_cloud: FeatureCloud
    target_cloud: FeatureCloud
    query_is_scene: bool

    def query_pose(
        self, R_scene_from_memory: np.ndarray, t_scene_from_memory: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised memory->scene pose(s) as rotations and translations -> query->target."""
        if not self.query_is_scene:
            return R_scene_from_memory, t_scene_from_memory
        R_memory_from_scene = np.swapaxes(R_scene_from_memory, -1, -2)
        return R_memory_from_scene, -np.einsum(
            "...ij,...j->...i", R_memory_from_scene, t_scene_from_memory
        )

    def to_query_frame(self, T_scene_from_memory: np.ndarray) -> np.ndarray:
        """Normalised memory->scene transform(s) ``(..., 4, 4)`` -> query->target."""
        return (
            invert_homogeneous(T_scene_from_memory) if self.query_is_scene else T_scene_from_memory
        )

    def from_query_frame(self, T_target_from_query: np.ndarray) -> np.ndarray:
        """Query->target transform(s) ``(..., 4, 4)`` -> normalised memory->scene."""
        return (
            invert_homogeneous(T_target_from_query) if self.query_is_scene else T_target_from_query
        )


def assign_roles(
    memory_cloud: FeatureCloud,
    scene_cloud: FeatureCloud,
    clouds: NormalisedClouds,
    config: AlignConfig,
) -> QueryAndTarget:
    """Which cloud queries which (``AlignConfig.direction``)."""
    if config.direction == "scene_to_memory":
        return QueryAndTarget(
            clouds.scene_points, clouds.memory_points, scene_cloud, memory_cloud, True
        )
    return QueryAndTarget(
        clouds.memory_points, clouds.scene_points, memory_cloud, scene_cloud, False
    )


@dataclass(frozen=True)
class CoarseFeatures:
    """The joint PCA of the features of the subsampled points the coarse cost reads.

    Attributes:
        query: ``(nq, d)`` PCA features of the coarse query points (unit rows for ``"cosine"``),
            or ``None`` without features.
        target: ``(nt, d)`` the same for the KD-tree points, or ``None``.
        explained: ``(d,)`` variance share of each PCA axis (empty without features).
        norm: ``2 * total PCA variance`` (the ``"sqeuclidean"`` dissimilarity's divisor).
    """

    query: np.ndarray | None
    target: np.ndarray | None
    explained: np.ndarray
    norm: float


def project_features(
    roles: QueryAndTarget, query_idx: np.ndarray, target_idx: np.ndarray, config: AlignConfig
) -> CoarseFeatures:
    """Joint PCA (:func:`grim.features.pca.joint_pca`: both sets weighted equally, deterministic
    signs) of the features of the points actually used, so its cost does not grow with the
    cloud sizes."""
    if not config.use_features:
        return CoarseFeatures(None, None, np.zeros(0), 1.0)
    query_all, target_all = roles.query_cloud.features, roles.target_cloud.features
    assert query_all is not None and target_all is not None
    dim = min(config.pca_dim, roles.query_cloud.feature_dim)
    query_pca, target_pca, basis = joint_pca(query_all[query_idx], target_all[target_idx], dim)
    assert target_pca is not None
    query_feat, target_feat = query_pca.astype(np.float64), target_pca.astype(np.float64)
    norm = 2.0 * float(np.concatenate([query_feat, target_feat]).var(axis=0).sum()) or 1.0
    if config.dissimilarity == "cosine":
        query_feat = query_feat / np.maximum(
            np.linalg.norm(query_feat, axis=1, keepdims=True), 1e-12
        )
        target_feat = target_feat / np.maximum(
            np.linalg.norm(target_feat, axis=1, keepdims=True), 1e-12
        )
    return CoarseFeatures(query_feat, target_feat, np.asarray(basis.explained_ratio), norm)


@dataclass(frozen=True)
class CoarseProblem:
    """The joint cost of query->target poses on the coarse subsamples (normalised coordinates).

    Attributes:
        query_points: ``(nq, 3)`` the coarse query points.
        query_features: ``(nq, d)`` their PCA features, or ``None`` (geometry only).
        target_tree: KD-tree of the ``nt`` coarse target points.
        target_features: ``(nt, d)`` their PCA features, or ``None``.
        k: neighbours per query point.
        dissimilarity: ``"cosine"`` or ``"sqeuclidean"``.
        feature_norm: ``2 * total PCA variance`` (``"sqeuclidean"``).
    """

    query_points: np.ndarray
    query_features: np.ndarray | None
    target_tree: cKDTree
    target_features: np.ndarray | None
    k: int
    dissimilarity: str
    feature_norm: float

    def costs(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean squared K-NN distance and mean feature dissimilarity of query->target poses
        ``(S, 3, 3), (S, 3)``, all poses' points in ONE KD-tree query."""
        n_poses, n_query = len(R), len(self.query_points)
        points = np.einsum("sij,nj->sni", R, self.query_points) + t[:, None, :]
        dist, idx = self.target_tree.query(
            points.reshape(-1, 3), k=self.k, workers=kdtree_workers(n_poses * n_query)
        )
        dist = dist.reshape(n_poses, n_query, self.k)
        geo = (dist * dist).mean(axis=(1, 2))
        if self.query_features is None or self.target_features is None:
            return geo, np.zeros(n_poses)
        neighbours = self.target_features[idx.reshape(n_poses, n_query, self.k)]  # (s, nq, k, d)
        if self.dissimilarity == "cosine":
            dis = 1.0 - np.einsum("nd,snkd->snk", self.query_features, neighbours)
        else:
            diff = neighbours - self.query_features[None, :, None, :]
            dis = np.einsum("snkd,snkd->snk", diff, diff) / self.feature_norm
        return geo, dis.mean(axis=(1, 2))

    def subset(self, idx: np.ndarray) -> CoarseProblem:
        """The same cost on the query points ``idx`` only."""
        return CoarseProblem(
            query_points=self.query_points[idx],
            query_features=None if self.query_features is None else self.query_features[idx],
            target_tree=self.target_tree,
            target_features=self.target_features,
            k=self.k,
            dissimilarity=self.dissimilarity,
            feature_norm=self.feature_norm,
        )


def build_coarse_problem(
    roles: QueryAndTarget,
    query_idx: np.ndarray,
    target_idx: np.ndarray,
    features: CoarseFeatures,
    config: AlignConfig,
) -> CoarseProblem:
    """The KD-tree of the target subsample, with the query subsample and the PCA features."""
    if len(target_idx) < config.k_neighbors:
        raise InputError(
            f"the target cloud has {len(target_idx)} points, fewer than K={config.k_neighbors}"
        )
    return CoarseProblem(
        query_points=roles.query_points[query_idx],
        query_features=features.query,
        target_tree=cKDTree(roles.target_points[target_idx]),
        target_features=features.target,
        k=min(config.k_neighbors, len(target_idx)),
        dissimilarity=config.dissimilarity,
        feature_norm=features.norm,
    )


# ---- the search ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RotationScores:
    """The joint cost of every distinct grid rotation about the two centroids.

    Attributes:
        euler: ``(G^3, 3)`` the Euler grid, radians.
        rotations: ``(R, 3, 3)`` its distinct rotations (memory -> scene).
        grid_to_distinct: ``(G^3,)`` the distinct rotation of each grid triple.
        first_grid_index: ``(R,)`` the first grid triple of each distinct rotation.
        geo_costs: ``(R,)`` mean squared K-NN distance, normalised units.
        feature_costs: ``(R,)`` mean feature dissimilarity (zeros without features).
        costs: ``(R,)`` the joint cost.
        order: ``(R,)`` rotation ids by cost, cheapest first (stable).
    """

    euler: np.ndarray
    rotations: np.ndarray
    grid_to_distinct: np.ndarray
    first_grid_index: np.ndarray
    geo_costs: np.ndarray
    feature_costs: np.ndarray
    costs: np.ndarray
    order: np.ndarray


@dataclass(frozen=True)
class CoarseStarts:
    """The poses ICP starts from, and the translation search that chose them.

    Attributes:
        top_indices: ``(top_k,)`` distinct rotation ids, cheapest first.
        top_offsets: ``(top_k, 3)`` each one's offset of the memory centroid from the scene
            centroid, normalised, scene frame (zeros without the translation search).
        top_costs: ``(top_k,)`` joint cost of each at its offset.
        offsets: ``(O, 3)`` every offset tried, normalised (one zero row when off).
        searched_indices: ``(M,)`` rotation ids tried at every offset (empty when off).
        offset_costs: ``(M, O)`` joint cost of each searched rotation at each offset.
    """

    top_indices: np.ndarray
    top_offsets: np.ndarray
    top_costs: np.ndarray
    offsets: np.ndarray
    searched_indices: np.ndarray
    offset_costs: np.ndarray

    def transforms(self, rotations: np.ndarray) -> np.ndarray:
        """``(top_k, 4, 4)`` the starts as normalised memory->scene transforms."""
        return to_homogeneous(rotations[self.top_indices], self.top_offsets)


def score_rotations(
    problem: CoarseProblem, roles: QueryAndTarget, config: AlignConfig
) -> RotationScores:
    """The joint cost of each distinct grid rotation, the memory centroid on the scene's."""
    euler, rotations, grid_to_distinct, first_grid_index = distinct_grid_rotations(
        config.grid_steps
    )
    geo, feat = problem.costs(*roles.query_pose(rotations, np.zeros((len(rotations), 3))))
    costs = joint_cost(geo, feat, config)
    return RotationScores(
        euler=euler,
        rotations=rotations,
        grid_to_distinct=grid_to_distinct,
        first_grid_index=first_grid_index,
        geo_costs=geo,
        feature_costs=feat,
        costs=costs,
        order=np.argsort(costs, kind="stable"),
    )


def centroid_starts(scores: RotationScores, config: AlignConfig) -> CoarseStarts:
    """The paper's starts: the ``top_k`` cheapest rotations about the two centroids."""
    top = scores.order[: min(config.top_k, len(scores.rotations))]
    return CoarseStarts(
        top_indices=top,
        top_offsets=np.zeros((len(top), 3)),
        top_costs=scores.costs[top],
        offsets=np.zeros((1, 3)),
        searched_indices=np.zeros(0, dtype=int),
        offset_costs=np.zeros((0, 1)),
    )


def translation_offsets(scene_points: np.ndarray, steps: int, step: float) -> np.ndarray:
    """``((2n + 1)^3, 3)`` offsets ``(i, j, k) * step`` (``i, j, k`` in ``-n..n``, the first
    slowest) along the principal axes of the centred cloud ``scene_points`` (its covariance
    eigenvectors, largest spread first, signs fixed so that each axis's largest component is
    positive); row ``len // 2`` is the zero offset."""
    _, vecs = np.linalg.eigh(np.cov(scene_points.T))
    axes = vecs[:, ::-1].T  # rows: principal axes, largest variance first
    axes *= np.where(axes[np.arange(3), np.abs(axes).argmax(axis=1)] < 0, -1.0, 1.0)[:, None]
    ticks = np.arange(-steps, steps + 1, dtype=np.float64) * step
    ijk = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 3)
    return ijk @ axes


def translation_starts(
    problem: CoarseProblem,
    roles: QueryAndTarget,
    clouds: NormalisedClouds,
    scores: RotationScores,
    config: AlignConfig,
) -> CoarseStarts:
    """The ``top_k`` rotations whose cheapest offset is cheapest, with that offset: the
    ``translation_rotations`` cheapest rotations at every offset, in ONE batched KD-tree query."""
    n_top = min(config.top_k, len(scores.rotations))
    step = config.translation_step * clouds.scene_rms / clouds.scale
    offsets = translation_offsets(clouds.scene_points, config.translation_search, step)
    searched = scores.order[: min(len(scores.rotations), max(config.translation_rotations, n_top))]
    n_searched, n_offsets = len(searched), len(offsets)
    R_poses = np.repeat(scores.rotations[searched], n_offsets, axis=0)
    t_poses = np.tile(offsets, (n_searched, 1))
    scorer = problem
    if config.translation_points < len(problem.query_points):
        # its own seeded subsample, so that the other draws stay those of the paper's mode
        rng = np.random.default_rng([config.seed, 1])
        scorer = problem.subset(
            subsample(len(problem.query_points), config.translation_points, rng)
        )
    geo, feat = scorer.costs(*roles.query_pose(R_poses, t_poses))
    offset_costs = joint_cost(geo, feat, config).reshape(n_searched, n_offsets)
    if scorer is problem:
        # the zero offset is the centroid pose already scored: the same number exactly
        offset_costs[:, n_offsets // 2] = scores.costs[searched]
    best_offset = np.argmin(offset_costs, axis=1)
    best_cost = offset_costs[np.arange(n_searched), best_offset]
    keep = np.argsort(best_cost, kind="stable")[:n_top]
    return CoarseStarts(
        top_indices=searched[keep],
        top_offsets=offsets[best_offset[keep]],
        top_costs=best_cost[keep],
        offsets=offsets,
        searched_indices=searched,
        offset_costs=offset_costs,
    )
