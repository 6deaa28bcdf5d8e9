""":func:`align`: the paper's steps in order, each a call into its stage module."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from collections.abc import Iterator

import numpy as np
from threadpoolctl import ThreadpoolController

from grim.align.coarse import (
    CoarseStarts,
    NormalisedClouds,
    RotationScores,
    assign_roles,
    build_coarse_problem,
    centroid_starts,
    normalise_clouds,
    project_features,
    score_rotations,
    subsample,
    translation_starts,
)
from grim.align.config import AlignConfig
from grim.align.icp import Refinement, measure_coarse_pose, refine
from grim.align.trace import AlignmentResult, AlignmentTrace
from grim.errors import FeatureMismatchError, InputError
from grim.types import FeatureCloud


def align(
    memory_cloud: FeatureCloud,
    scene_cloud: FeatureCloud,
    config: AlignConfig | None = None,
) -> AlignmentResult:
    """Align the retrieved memory object to the scene object (:mod:`grim.align`).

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
    # spends more time waking its threads than computing, so BLAS runs on one thread (the
    # KD-tree queries keep their own workers).
    with _blas_controller().limit(limits=1, user_api="blas"):
        cfg = check_inputs(memory_cloud, scene_cloud, config)
        rigid = _align_steps(memory_cloud, scene_cloud, cfg, 1.0)
        memory_scale = size_ratio(memory_cloud, scene_cloud, cfg)
        if memory_scale == 1.0:
            return rigid
        # the scale is a hypothesis like the poses: kept only when it fits the scene better
        # (a strongly cropped view of the same object has a small spread too)
        scaled = _align_steps(memory_cloud, scene_cloud, cfg, memory_scale)
        return scaled if _fit_error(scaled) < _fit_error(rigid) else rigid


def _fit_error(result: AlignmentResult) -> float:
    """The chosen run's truncated geometric error (the coarse pose's when ICP is off)."""
    runs = result.trace.icp_runs
    if not runs:
        return float(1.0 - result.fitness)
    return float(runs[result.trace.chosen].truncated_error)


def _align_steps(
    memory_cloud: FeatureCloud, scene_cloud: FeatureCloud, cfg: AlignConfig, memory_scale: float
) -> AlignmentResult:
    """(Scale the memory) -> normalise -> joint PCA -> coarse search -> ICP from the top k
    (select, polish) -> the trace."""
    if memory_scale != 1.0:
        memory_cloud = dataclasses.replace(memory_cloud, points=memory_cloud.points * memory_scale)
    timings: dict[str, float] = {}
    rng = np.random.default_rng(cfg.seed)
    clouds = normalise_clouds(memory_cloud, scene_cloud, cfg)
    roles = assign_roles(memory_cloud, scene_cloud, clouds, cfg)
    query_idx = subsample(len(roles.query_points), cfg.coarse_points, rng)
    target_idx = subsample(len(roles.target_points), cfg.target_points, rng)
    with _timed(timings, "pca"):
        features = project_features(roles, query_idx, target_idx, cfg)
    with _timed(timings, "coarse"):
        problem = build_coarse_problem(roles, query_idx, target_idx, features, cfg)
        scores = score_rotations(problem, roles, cfg)
        if cfg.translation_search > 0:
            starts = translation_starts(problem, roles, clouds, scores, cfg)
        else:
            starts = centroid_starts(scores, cfg)
    with _timed(timings, "icp"):
        start_transforms = starts.transforms(scores.rotations)
        if cfg.icp:
            refined = refine(start_transforms, problem, roles, clouds, rng, cfg)
        else:
            refined = measure_coarse_pose(start_transforms[0], roles, clouds, cfg)
    trace = _trace(
        clouds,
        scores,
        starts,
        refined,
        pca_explained=features.explained,
        n_query_coarse=len(query_idx),
        n_target_coarse=len(target_idx),
        config=cfg,
        timings_ms=timings,
    )
    return AlignmentResult(
        T_scene_from_memory=refined.T_scene_from_memory,
        fitness=refined.fitness,
        rmse=refined.rmse,
        trace=trace,
        memory_scale=memory_scale,
    )


def size_ratio(memory_cloud: FeatureCloud, scene_cloud: FeatureCloud, cfg: AlignConfig) -> float:
    """The factor ``AlignConfig.memory_scale`` scales the memory cloud by: the ratio of the
    clouds' largest principal standard deviations (scene / memory) when it lies beyond
    ``memory_scale_ratio`` either way, else 1.0."""
    if cfg.memory_scale == "none":
        return 1.0
    spreads = [
        float(np.sqrt(max(np.linalg.eigvalsh(np.cov(c.points.astype(np.float64).T))[-1], 0.0)))
        for c in (memory_cloud, scene_cloud)
    ]
    if spreads[0] <= 1e-9 or spreads[1] <= 1e-9:
        return 1.0
    ratio = spreads[1] / spreads[0]
    return ratio if max(ratio, 1.0 / ratio) > cfg.memory_scale_ratio else 1.0


def check_inputs(
    memory_cloud: FeatureCloud, scene_cloud: FeatureCloud, config: AlignConfig | None
) -> AlignConfig:
    """The config to use, after checking it and both clouds (raises :class:`InputError` or
    :class:`FeatureMismatchError` saying what is wrong)."""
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
    return cfg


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


def _trace(
    clouds: NormalisedClouds,
    scores: RotationScores,
    starts: CoarseStarts,
    refined: Refinement,
    *,
    pca_explained: np.ndarray,
    n_query_coarse: int,
    n_target_coarse: int,
    config: AlignConfig,
    timings_ms: dict[str, float],
) -> AlignmentTrace:
    """Every stage's record in one trace; offsets back in metres."""
    return AlignmentTrace(
        euler_grid=scores.euler,
        grid_to_distinct=scores.grid_to_distinct,
        rotations=scores.rotations,
        first_grid_index=scores.first_grid_index,
        costs=scores.costs,
        geo_costs=scores.geo_costs,
        feature_costs=scores.feature_costs,
        top_indices=starts.top_indices,
        centroid_memory=clouds.centroid_memory,
        centroid_scene=clouds.centroid_scene,
        scale=clouds.scale,
        icp_runs=refined.icp_runs,
        chosen=refined.chosen,
        n_query_coarse=n_query_coarse,
        n_target_coarse=n_target_coarse,
        pca_explained=pca_explained,
        config=config,
        timings_ms=timings_ms,
        offsets=starts.offsets * clouds.scale,
        searched_indices=starts.searched_indices,
        offset_costs=starts.offset_costs,
        top_offsets=starts.top_offsets * clouds.scale,
        top_costs=starts.top_costs,
    )


@contextlib.contextmanager
def _timed(timings_ms: dict[str, float], stage: str) -> Iterator[None]:
    """Record the wall time of the block, in milliseconds, as ``timings_ms[stage]``."""
    t0 = time.perf_counter()
    yield
    timings_ms[stage] = (time.perf_counter() - t0) * 1e3


@functools.cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()
