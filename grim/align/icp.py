"""Stage 3 of :func:`grim.align.align`: ICP from the coarse starts, run selection, polish.

Point-to-point ICP runs from every start at once (one KD-tree query per iteration for all
starts, one batched Kabsch) on a small subsample of the query cloud; every iteration is kept.
The winning run is chosen by geometry first (by default its truncated error measured again on
many query points) and the joint cost among the geometric equals (``AlignConfig.icp_select``),
then polished on more points. All poses here are in the
normalised query frame (:class:`~grim.align.coarse.QueryAndTarget`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from grim.align.coarse import (
    CoarseProblem,
    NormalisedClouds,
    QueryAndTarget,
    joint_cost,
    kdtree_workers,
    subsample,
)
from grim.align.config import AlignConfig
from grim.align.trace import IcpRun
from grim.geometry import to_homogeneous


class IcpHistory(NamedTuple):
    """One run in the query frame: ``transforms`` ``(n + 1, 4, 4)``; ``fitness`` and ``rmse``
    ``(n + 1,)``, row ``j`` measured at transform ``j``; ``converged`` on the tolerance."""

    transforms: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    converged: bool


def kabsch_batch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def step_size(T_old: np.ndarray, T_new: np.ndarray) -> np.ndarray:
    """How far an ICP step moved each pose: rotation angle (rad) + translation length."""
    dR = np.matmul(np.swapaxes(T_old[:, :3, :3], 1, 2), T_new[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos) + np.linalg.norm(T_new[:, :3, 3] - T_old[:, :3, 3], axis=1)


@dataclass(frozen=True)
class IcpTarget:
    """What ICP aligns onto, and how.

    Attributes:
        points: ``(Nt, 3)`` every target point, normalised.
        tree: KD-tree of ``points``.
        max_distance: correspondence cut-off, normalised units.
        tolerance: stop when a step moves the pose by less (:func:`step_size`).
        backend: ``"numpy"`` or ``"open3d"``.
    """

    points: np.ndarray
    tree: cKDTree
    max_distance: float
    tolerance: float
    backend: str

    def match(
        self, source: np.ndarray, R: np.ndarray, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The nearest target point of each source point ``(n, 3)`` under each pose ``(S, 3, 3),
        (S, 3)``, in ONE KD-tree query: indices ``(S, n)``, inlier mask ``(S, n)`` (within the
        cut-off) and the inliers' RMS distance ``(S,)``."""
        n_poses, n = len(R), len(source)
        points = np.matmul(source, np.swapaxes(R, 1, 2)) + t[:, None, :]
        dist, idx = self.tree.query(
            points.reshape(-1, 3),
            k=1,
            workers=kdtree_workers(points.size // 3),
            distance_upper_bound=self.max_distance,
        )
        dist = dist.reshape(n_poses, n)
        inliers = np.isfinite(dist)
        count = inliers.sum(axis=1)
        rmse = np.sqrt(np.where(inliers, dist * dist, 0.0).sum(axis=1) / np.maximum(count, 1))
        return idx.reshape(n_poses, n), inliers, rmse

    def run(self, source: np.ndarray, starts: np.ndarray, max_iterations: int) -> list[IcpHistory]:
        """ICP of ``source`` ``(n, 3)`` from every start ``(S, 4, 4)``; one history per start."""
        if self.backend == "numpy":
            return icp_numpy(source, self, starts, max_iterations)
        return icp_open3d(source, self, starts, max_iterations)


def icp_numpy(
    source: np.ndarray, target: IcpTarget, starts: np.ndarray, max_iterations: int
) -> list[IcpHistory]:
    """Point-to-point ICP from every start at once.

    Each iteration: ONE KD-tree query for the points of all still-running starts, inliers within
    the cut-off, one batched weighted Kabsch; a run stops on the tolerance or the iteration cap,
    or when fewer than three points match (a rigid fit needs three).
    """
    n_starts, n = len(starts), len(source)
    current = np.array(starts, dtype=np.float64)
    hist_T: list[list[np.ndarray]] = [[current[i].copy()] for i in range(n_starts)]
    hist_f: list[list[float]] = [[] for _ in range(n_starts)]
    hist_r: list[list[float]] = [[] for _ in range(n_starts)]
    converged = np.zeros(n_starts, dtype=bool)
    steps = np.zeros(n_starts, dtype=int)
    active = np.arange(n_starts)  # runs whose latest pose is not measured yet
    while active.size:
        R, t = current[active, :3, :3], current[active, :3, 3]
        idx, inliers, rmse = target.match(source, R, t)
        count = inliers.sum(axis=1)
        for j, s in enumerate(active):
            hist_f[s].append(float(count[j] / n))
            hist_r[s].append(float(rmse[j]))
        go = ~converged[active] & (count >= 3) & (steps[active] < max_iterations)
        if not go.any():
            break
        moved = active[go]
        matched = np.where(inliers[go], idx[go], 0)
        R_new, t_new = kabsch_batch(
            np.broadcast_to(source, (len(moved), n, 3)),
            target.points[matched],
            inliers[go].astype(np.float64),
        )
        T_new = to_homogeneous(R_new, t_new)
        converged[moved] = step_size(current[moved], T_new) < target.tolerance
        current[moved] = T_new
        steps[moved] += 1
        for s, T in zip(moved, T_new, strict=True):
            hist_T[s].append(T)
        active = moved
    return [
        IcpHistory(
            np.stack(hist_T[s]), np.asarray(hist_f[s]), np.asarray(hist_r[s]), bool(converged[s])
        )
        for s in range(n_starts)
    ]


def icp_open3d(
    source: np.ndarray, target: IcpTarget, starts: np.ndarray, max_iterations: int
) -> list[IcpHistory]:
    """open3d point-to-point ICP from each start, one iteration per call from the previous
    transform (open3d does not expose its iterations), with the same stopping rule as
    :func:`icp_numpy`. Each call's result is measured at its new transform."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    source_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    target_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.points))
    estimation = reg.TransformationEstimationPointToPoint()
    one_iteration = reg.ICPConvergenceCriteria(max_iteration=1)
    out: list[IcpHistory] = []
    for start in starts:
        current = np.array(start, dtype=np.float64)
        ev = reg.evaluate_registration(source_pcd, target_pcd, target.max_distance, current)
        Ts, fs, rs = [current.copy()], [ev.fitness], [ev.inlier_rmse]
        converged = False
        for _ in range(max_iterations):
            if len(ev.correspondence_set) < 3:
                break
            ev = reg.registration_icp(
                source_pcd, target_pcd, target.max_distance, current, estimation, one_iteration
            )
            new = np.array(ev.transformation)
            converged = bool(step_size(current[None], new[None])[0] < target.tolerance)
            current = new
            Ts.append(current.copy())
            fs.append(ev.fitness)
            rs.append(ev.inlier_rmse)
            if converged:
                break
        out.append(IcpHistory(np.stack(Ts), np.asarray(fs), np.asarray(rs), converged))
    return out


# ---- which run wins --------------------------------------------------------------------------


@dataclass(frozen=True)
class RunScores:
    """What the selection saw at the end of each run (before the polish).

    Attributes:
        costs: ``(S,)`` joint coarse cost at each final pose.
        truncated_errors: ``(S,)`` mean of ``min(d, c)^2 / c^2`` (``c`` the cut-off), in ``[0, 1]``.
        in_gate: ``(S,)`` within ``icp_gate`` of the best truncated error.
        chosen: the winning run.
    """

    costs: np.ndarray
    truncated_errors: np.ndarray
    in_gate: np.ndarray
    chosen: int


def score_runs(
    runs: list[IcpHistory],
    problem: CoarseProblem,
    roles: QueryAndTarget,
    target: IcpTarget,
    config: AlignConfig,
) -> RunScores:
    """Joint cost and truncated geometric error of each run's final pose, and the winner
    (for ``"truncated"`` the error is measured on ``icp_select_points`` query points)."""
    max_distance = target.max_distance
    finals_query = np.stack([run.transforms[-1] for run in runs])
    finals = roles.from_query_frame(finals_query)
    costs = joint_cost(
        *problem.costs(*roles.query_pose(finals[:, :3, :3], finals[:, :3, 3])), config
    )
    if config.icp_select == "truncated":
        # its own seeded subsample, so that the other draws stay those of the other modes
        rng = np.random.default_rng([config.seed, 2])
        measure = roles.query_points[
            subsample(len(roles.query_points), config.icp_select_points, rng)
        ]
        _, inliers, rmse = target.match(measure, finals_query[:, :3, :3], finals_query[:, :3, 3])
        fitness = inliers.mean(axis=1)
    else:
        fitness = np.array([run.fitness[-1] for run in runs])
        rmse = np.array([run.rmse[-1] for run in runs])
    truncated = fitness * (rmse / max_distance) ** 2 + (1.0 - fitness)
    in_gate = truncated <= truncated.min() * (1.0 + config.icp_gate) + 1e-12
    chosen = _select_run(costs, truncated, in_gate, fitness, rmse, config)
    return RunScores(costs=costs, truncated_errors=truncated, in_gate=in_gate, chosen=chosen)


def _select_run(
    costs: np.ndarray,
    truncated: np.ndarray,
    in_gate: np.ndarray,
    fitness: np.ndarray,
    rmse: np.ndarray,
    config: AlignConfig,
) -> int:
    """The winner by ``AlignConfig.icp_select``; runs that tie up to rounding (converged to the
    same pose) go to the earliest start."""
    if config.icp_select == "fitness":
        return int(np.lexsort((rmse, -fitness))[0])
    if config.icp_select == "truncated":
        equal = truncated <= truncated.min() * (1.0 + config.icp_tie) + 1e-12
        pick = costs if config.use_features else truncated
        best = pick[equal].min()
        tie = equal & (pick <= best + 1e-9 * max(1.0, abs(best)))
        return int(np.flatnonzero(tie)[0])
    pick = costs if (config.use_features or config.icp_select == "cost") else truncated
    pool = in_gate if config.icp_select == "gated" else np.ones(len(costs), dtype=bool)
    best = pick[pool].min()
    tie = pool & (pick <= best + 1e-9 * max(1.0, abs(best)))
    return int(np.flatnonzero(tie)[0])


def polish_run(
    run: IcpHistory, source: np.ndarray, target: IcpTarget, max_iterations: int
) -> tuple[IcpHistory, int | None]:
    """Continue ``run`` on ``source`` (more points); its record goes on. Returns the run and
    the row the polish began at (``None`` when it made no step)."""
    polish = target.run(source, run.transforms[-1:], max_iterations)[0]
    if len(polish.transforms) <= 1:
        return run, None
    continued = IcpHistory(
        np.concatenate([run.transforms, polish.transforms[1:]]),
        np.concatenate([run.fitness, polish.fitness[1:]]),
        np.concatenate([run.rmse, polish.rmse[1:]]),
        polish.converged,
    )
    return continued, len(run.transforms)


# ---- the stage -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Refinement:
    """The outcome of stage 3: the runs in metres, the winner and its fit.

    Attributes:
        icp_runs: one :class:`IcpRun` per start (empty when ICP is off).
        chosen: index of the winning run (or of the start when ICP is off).
        T_scene_from_memory: ``(4, 4)`` the result, metres.
        fitness: inlier fraction at the result.
        rmse: inlier RMS distance at the result, metres.
    """

    icp_runs: tuple[IcpRun, ...]
    chosen: int
    T_scene_from_memory: np.ndarray
    fitness: float
    rmse: float


def icp_cutoff(clouds: NormalisedClouds, config: AlignConfig) -> float:
    """The ICP correspondence cut-off in normalised units (``icp_max_distance`` scene radii)."""
    return config.icp_max_distance * clouds.scene_rms / clouds.scale


def refine(
    starts_scene_from_memory: np.ndarray,
    problem: CoarseProblem,
    roles: QueryAndTarget,
    clouds: NormalisedClouds,
    rng: np.random.Generator,
    config: AlignConfig,
) -> Refinement:
    """ICP from every start on ``icp_points`` query points, pick the winner, polish it."""
    coarse_tree = problem.target_tree
    full_tree = (
        cKDTree(roles.target_points) if len(roles.target_points) > coarse_tree.n else coarse_tree
    )
    target = IcpTarget(
        roles.target_points,
        full_tree,
        icp_cutoff(clouds, config),
        config.icp_tolerance,
        config.icp_backend,
    )
    query_points = roles.query_points
    source = query_points[subsample(len(query_points), config.icp_points, rng)]
    runs = target.run(
        source, roles.to_query_frame(starts_scene_from_memory), config.icp_max_iterations
    )
    scores = score_runs(runs, problem, roles, target, config)
    polish_from = None
    n_polish = min(config.icp_polish_points, len(query_points))
    if config.icp_polish_iterations > 0 and n_polish > len(source):
        fine = query_points[subsample(len(query_points), n_polish, rng)]
        runs[scores.chosen], polish_from = polish_run(
            runs[scores.chosen], fine, target, config.icp_polish_iterations
        )
    icp_runs = _run_records(runs, scores, polish_from, roles, clouds)
    best = icp_runs[scores.chosen]
    return Refinement(
        icp_runs=icp_runs,
        chosen=scores.chosen,
        T_scene_from_memory=best.T_scene_from_memory,
        fitness=float(best.fitness[-1]),
        rmse=float(best.rmse[-1]),
    )


def _run_records(
    runs: list[IcpHistory],
    scores: RunScores,
    polish_from: int | None,
    roles: QueryAndTarget,
    clouds: NormalisedClouds,
) -> tuple[IcpRun, ...]:
    """The runs as :class:`IcpRun` records, poses as ``T_scene_from_memory`` in metres."""
    return tuple(
        IcpRun(
            start=j,
            transforms=clouds.to_metres(roles.from_query_frame(run.transforms)),
            fitness=run.fitness,
            rmse=run.rmse * clouds.scale,
            converged=run.converged,
            cost=float(scores.costs[j]),
            truncated_error=float(scores.truncated_errors[j]),
            in_gate=bool(scores.in_gate[j]),
            polish_from=polish_from if j == scores.chosen else None,
        )
        for j, run in enumerate(runs)
    )


def measure_coarse_pose(
    start_scene_from_memory: np.ndarray,
    roles: QueryAndTarget,
    clouds: NormalisedClouds,
    config: AlignConfig,
) -> Refinement:
    """Without ICP: the best coarse pose ``(4, 4)`` (normalised), its fit measured on every
    query point with the ICP cut-off."""
    max_distance = icp_cutoff(clouds, config)
    R, t = roles.query_pose(
        start_scene_from_memory[None, :3, :3], start_scene_from_memory[None, :3, 3]
    )
    points = roles.query_points @ R[0].T + t[0]
    dist, _ = cKDTree(roles.target_points).query(
        points, k=1, workers=kdtree_workers(len(points)), distance_upper_bound=max_distance
    )
    inliers = np.isfinite(dist)
    rmse = float(np.sqrt((dist[inliers] ** 2).mean()) * clouds.scale) if inliers.any() else 0.0
    return Refinement(
        icp_runs=(),
        chosen=0,
        T_scene_from_memory=clouds.to_metres(start_scene_from_memory),
        fitness=float(inliers.mean()),
        rmse=rmse,
    )
