"""Scores and diversity: ``s_geo`` from an inspection, and greedy non-maximum suppression.

The same score serves every hypothesis kind and :func:`evaluate_grasps`, so a grasp from
anywhere gets a comparable ``s_geo``: ``w_antipodal·antipodal + w_support·support +
w_clearance·clearance + w_outside·outside``, each term in [0, 1], so ``s_geo`` lies in [0, 1].
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from grim.candidates.config import SamplerConfig
from grim.candidates.contacts import Inspection
from grim.candidates.prepare import CollisionScene


def _outside(R: np.ndarray, t: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """``(1 + cos)/2`` of the angle between each approach and the direction from the grasp
    centre towards ``centroid`` (1: approach from outside)."""
    to_c = centroid - t
    to_c_n = np.linalg.norm(to_c, axis=1)
    cos_out = np.einsum("ij,ij->i", R[:, :, 0], to_c) / np.maximum(to_c_n, 1e-12)
    cos_out[to_c_n <= 1e-12] = 1.0
    return np.asarray((1.0 + np.clip(cos_out, -1.0, 1.0)) / 2.0)


def score_terms(
    R: np.ndarray, t: np.ndarray, ins: Inspection, scene: CollisionScene
) -> dict[str, np.ndarray]:
    """The score fields (:data:`SCORE_FIELDS` but ``s_geo``) of inspected frames."""
    between = ins.between.astype(np.float64)
    return {
        "antipodal": ins.antipodal.astype(np.float64),
        "support": np.minimum(between / scene.full_pad, 1.0),
        "points_between": between,
        "clearance": np.sqrt(ins.clear2),
        "outside": _outside(R, t, scene.centroid),
        "contact_distance": ins.extent.astype(np.float64),
        "one_sided": ins.one_sided.astype(np.float64),
    }


def s_geo(terms: dict[str, np.ndarray], cfg: SamplerConfig) -> np.ndarray:
    """The weighted sum of the four score terms, in [0, 1]."""
    return np.clip(
        cfg.w_antipodal * terms["antipodal"]
        + cfg.w_support * terms["support"]
        + cfg.w_clearance * terms["clearance"] / cfg.clearance_cap
        + cfg.w_outside * terms["outside"],
        0.0,
        1.0,
    )


def symmetric_rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) between grasp rotations, counting a parallel jaw turned 180°
    about its approach axis as the same grasp. Broadcasts over leading dimensions."""
    M = np.einsum("...ji,...jk->...ik", R_a, R_b)
    trace = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
    trace_flipped = M[..., 0, 0] - M[..., 1, 1] - M[..., 2, 2]
    best = np.maximum(trace, trace_flipped)
    return np.arccos(np.clip((best - 1.0) / 2.0, -1.0, 1.0))


def best_first(scores: np.ndarray) -> np.ndarray:
    """Indices by descending score, ties in index order."""
    return np.lexsort((np.arange(len(scores)), -scores))


def nms(
    rotations: np.ndarray,
    translations: np.ndarray,
    order: np.ndarray,
    *,
    distance: float,
    angle: float,
    limit: int,
) -> np.ndarray:
    """Greedy NMS over candidates in ``order`` (best first); returns at most ``limit`` kept
    indices in order. A candidate is dropped when a better kept one lies within ``distance``
    *and* ``angle`` (radians, :func:`symmetric_rotation_angle`); ``distance`` or ``angle`` 0:
    no suppression.

    The "too similar" pairs come from one KD-tree query; the greedy sweep walks candidates,
    not points."""
    if distance <= 0 or angle <= 0 or len(order) < 2:
        return order[:limit]
    close = cKDTree(translations).query_pairs(distance, output_type="ndarray")
    if len(close):
        close = close[
            symmetric_rotation_angle(rotations[close[:, 0]], rotations[close[:, 1]]) < angle
        ]
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    first_better = rank[close[:, 0]] < rank[close[:, 1]]
    better = np.where(first_better, close[:, 0], close[:, 1])
    worse = np.where(first_better, close[:, 1], close[:, 0])
    srt = np.argsort(better, kind="stable")
    better, worse = better[srt], worse[srt]
    lo = np.searchsorted(better, np.arange(len(order)), side="left")
    hi = np.searchsorted(better, np.arange(len(order)), side="right")
    suppressed = np.zeros(len(order), dtype=bool)
    kept: list[int] = []
    for cand in order.tolist():
        if suppressed[cand]:
            continue
        kept.append(cand)
        if len(kept) >= limit:
            break
        suppressed[worse[lo[cand] : hi[cand]]] = True
    return np.asarray(kept, dtype=np.int64)
