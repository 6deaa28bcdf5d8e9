"""Candidate grasps: an "AnyGrasp-style" geometric sampler, and external candidates.

GRIM re-ranks a set of task-agnostic, geometrically stable grasps on the scene object
(the paper uses AnyGrasp, a licensed binary with no CPU build). :func:`sample_candidates` is a
geometric stand-in that runs anywhere:

1. **Clouds.** Contact pairs are drawn from a seeded random subset of at most
   ``max_sample_points`` points (random, not voxel, thinning keeps both faces of a thin wall
   such as a mug's rim). Collisions are checked against a voxel-thinned copy of the whole cloud
   (``voxel_size``, grown until at most ``max_collision_points`` remain), and first against a
   coarser one (``coarse_voxel``). Normals come from the cloud, or are estimated with open3d
   (hybrid radius / k search) and oriented away from the centroid.
2. **Antipodal contact pairs.** For seeded seed points, every other point within the gripper's
   opening is a possible partner; a pair is antipodal when both normals lie within
   ``max_normal_angle_deg`` (the friction cone) of the line joining the contacts. The test is
   sign-agnostic (``|n·u|``): estimated normals on thin walls have no reliable inside/outside,
   and the collision check rejects the infeasible side (a finger inside the wall) anyway. Each
   seed keeps ``partners_per_seed`` partners drawn with probability ∝ antipodality / distance²
   (Gumbel top-k; the 1/d² undoes the friction cone meeting far surfaces in a larger area).
3. **Approaches.** The grasp centre is the midpoint of the contacts, the closing axis the line
   joining them. Approach directions are ``n_rolls`` angles about the closing axis, starting
   from the direction towards the cloud's centroid (an approach from outside the object) with a
   seeded jitter per pair, at each of ``depths`` (centre offsets past the contacts along the
   approach).
4. **Opening, collision and support.** For every (pair, roll, depth) frame the cloud is
   expressed in the gripper frame (one ``(3K, 3) @ (3, N)`` product for all frames). The
   opening is the contact distance plus ``width_margin``, widened so the farthest point between
   the pads still clears them by ``width_margin / 2`` (a curved surface reaches past the two
   contacts); a frame that would need more than the gripper's maximum opening is dropped. A
   grasp is kept when no point lies in a finger or palm box of :meth:`GripperModel.boxes` and
   at least ``min_points_between`` lie in :meth:`GripperModel.closing_region`. A coarse subset
   is tested first, for hits that hold whatever the widening; only its survivors are checked
   on the full collision cloud, which also gives the clearance (distance from the nearest
   point outside the closing region to the boxes) and the number of points between the pads.
5. **Score.** ``s_geo = w_antipodal·antipodal + w_support·support + w_clearance·clearance +
   w_outside·outside``, each term in [0, 1] (see :class:`SamplerConfig`), so ``s_geo`` lies in
   [0, 1].
6. **Diversity.** Greedy non-maximum suppression in ``s_geo`` order: a grasp is dropped when a
   better kept one is within ``nms_distance`` *and* ``nms_angle_deg`` (rotation angle, with the
   jaw's 180° symmetry about the approach axis).

Seeds are processed in rounds until ``oversample · n_candidates`` grasps survive (then NMS;
more rounds if NMS leaves too few), so easy objects stop early. Everything is seeded and
deterministic: the same cloud, arguments and seed give the same grasps.

External candidates (graspnet rows, 4x4 arrays in any supported convention) become a
:class:`GraspSet` through :func:`candidates_from_poses` / :func:`candidates_from_graspnet_rows`
(or :func:`candidates_from_set` for a set already loaded by :func:`grim.io.load_grasps`); they
carry ``s_geo`` only when the source gave a quality.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from grim._validate import as_array
from grim.errors import InputError
from grim.gripper import (
    DEFAULT_GRIPPER,
    GripperModel,
    acronym_to_internal,
    graspnet_rows_split,
    taskgrasp_to_internal,
)
from grim.types import FeatureCloud, GraspSet

PoseFormat = Literal["internal", "taskgrasp", "graspnet", "acronym"]
"""Conventions of 4x4 grasp poses accepted by :func:`candidates_from_poses`."""
POSE_FORMATS: tuple[str, ...] = get_args(PoseFormat)

SAMPLER_FIELDS: tuple[str, ...] = (
    "s_geo",
    "antipodal",
    "support",
    "points_between",
    "clearance",
    "outside",
    "contact_distance",
)
"""Per-grasp fields of a :func:`sample_candidates` result (see :func:`sample_candidates`)."""


@dataclass(frozen=True)
class SamplerConfig:
    """Settings of :func:`sample_candidates`. Lengths in metres, angles in degrees.

    Attributes:
        max_sample_points: contact pairs are drawn from at most this many points (a seeded
            random subset).
        voxel_size: voxel of the collision cloud (one point kept per voxel).
        max_collision_points: the collision voxel grows (x1.25 steps) until at most this many
            points remain.
        coarse_voxel: voxel of the subset used for the first, collision-only pass (its hits
            are real hits; the survivors are checked again on the collision cloud).
        normal_radius: neighbourhood radius for normal estimation (when the cloud has none)
            and for the density estimate of the support term.
        normal_max_nn: at most this many neighbours for normal estimation.
        max_normal_angle_deg: friction-cone half-angle: both contact normals must lie within it
            of the contact line (sign-agnostic).
        min_contact_distance: contacts closer than this are not a pair.
        width_margin: the opening starts at the contact distance + this and widens (by at
            most half of it) until every point between the pads clears them by half of it;
            frames needing more than the gripper's maximum opening are dropped.
        n_rolls: approach directions per pair, evenly spaced about the closing axis.
        roll_jitter: turn each pair's roll set by a seeded random part of a step.
        depths: grasp-centre offsets along the approach past the contact midpoint (deeper
            grasps for positive values); every roll is tried at every depth.
        partners_per_seed: contact partners kept per seed point.
        seeds_per_round: seed points per round.
        passes: at most this many sweeps over all sample points as seeds (a later sweep
            draws fresh partners and rolls; objects with few feasible grasps use them).
        oversample: run NMS once ``oversample · n_candidates`` grasps are collision-free.
        min_points_between: fewest collision-cloud points inside the closing region.
        collision_margin: no collision-cloud point may come this close to a finger or the
            palm (points between the pads included): it absorbs the voxel thinning and scan
            noise, so the full-resolution cloud stays out of the boxes too.
        clearance_cap: clearance at or beyond this counts as full (score 1).
        nms_distance: NMS suppresses a grasp within this distance ...
        nms_angle_deg: ... and this rotation angle of a better kept grasp (0 = no NMS).
        w_antipodal, w_support, w_clearance, w_outside: weights of the four score terms
            (non-negative, summing to 1): antipodality ``1 - worst normal angle / cone angle``;
            support ``min(1, points between the pads / a full pad's worth at the collision
            cloud's density)``; clearance ``min(1, clearance / clearance_cap)``; outside
            ``(1 + cos)/2`` of the angle between the approach and the direction from the grasp
            centre towards the centroid.
        chunk_entries: frames x points evaluated at once (memory / speed trade-off).
    """

    max_sample_points: int = 2048
    voxel_size: float = 0.0025
    max_collision_points: int = 8192
    coarse_voxel: float = 0.008
    normal_radius: float = 0.012
    normal_max_nn: int = 30
    max_normal_angle_deg: float = 25.0
    min_contact_distance: float = 0.002
    width_margin: float = 0.004
    n_rolls: int = 12
    roll_jitter: bool = True
    depths: tuple[float, ...] = (0.0,)
    partners_per_seed: int = 2
    seeds_per_round: int = 256
    passes: int = 2
    oversample: float = 2.0
    min_points_between: int = 5
    collision_margin: float = 0.0
    clearance_cap: float = 0.01
    nms_distance: float = 0.005
    nms_angle_deg: float = 15.0
    w_antipodal: float = 0.4
    w_support: float = 0.3
    w_clearance: float = 0.2
    w_outside: float = 0.1
    chunk_entries: int = 1 << 18

    def __post_init__(self) -> None:
        def number(name: str, *, positive: bool) -> None:
            val = getattr(self, name)
            ok = isinstance(val, int | float) and not isinstance(val, bool)
            ok = ok and math.isfinite(val) and (val > 0 if positive else val >= 0)
            if not ok:
                what = "a positive number" if positive else "a number >= 0"
                raise InputError(f"SamplerConfig.{name}: must be {what}, got {val!r}")

        for name in ("voxel_size", "coarse_voxel", "normal_radius", "max_normal_angle_deg"):
            number(name, positive=True)
        for name in ("clearance_cap", "oversample"):
            number(name, positive=True)
        for name in ("min_contact_distance", "width_margin", "nms_distance", "nms_angle_deg"):
            number(name, positive=False)
        for name in ("collision_margin",):
            number(name, positive=False)
        for name in ("w_antipodal", "w_support", "w_clearance", "w_outside"):
            number(name, positive=False)
        for name in (
            "max_sample_points",
            "max_collision_points",
            "normal_max_nn",
            "n_rolls",
            "partners_per_seed",
            "seeds_per_round",
            "passes",
            "min_points_between",
            "chunk_entries",
        ):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise InputError(f"SamplerConfig.{name}: must be an integer >= 1, got {val!r}")
        if self.max_normal_angle_deg >= 90:
            raise InputError("SamplerConfig.max_normal_angle_deg: must be below 90")
        depths = tuple(self.depths)
        if not depths or not all(
            isinstance(d, int | float) and not isinstance(d, bool) and math.isfinite(d)
            for d in depths
        ):
            raise InputError(f"SamplerConfig.depths: need finite numbers, got {self.depths!r}")
        object.__setattr__(self, "depths", tuple(float(d) for d in depths))
        total = self.w_antipodal + self.w_support + self.w_clearance + self.w_outside
        if abs(total - 1.0) > 1e-6:
            raise InputError(
                "SamplerConfig: w_antipodal + w_support + w_clearance + w_outside must sum "
                f"to 1 (so s_geo stays in [0, 1]), got {total:.6g}"
            )


DEFAULT_SAMPLER_CONFIG = SamplerConfig()


# ---- the clouds ------------------------------------------------------------------------------


def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point in each occupied voxel, in input order."""
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def estimate_normals(points: np.ndarray, *, radius: float = 0.012, max_nn: int = 30) -> np.ndarray:
    """``(N, 3)`` unit normals estimated with open3d (hybrid radius / k-NN plane fit), oriented
    away from the centroid (a convention for convex-ish objects; the sampler does not rely on
    the sign)."""
    pts = as_array(points, "points", shape=(None, 3), min_rows=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.asarray(pcd.normals, dtype=np.float64).copy()
    if normals.shape != pts.shape:  # open3d gives none for a degenerate cloud
        normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    norm = np.linalg.norm(normals, axis=1)
    normals[norm < 1e-9] = [0.0, 0.0, 1.0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", normals, pts - pts.mean(axis=0)) < 0
    normals[flip] *= -1.0
    return normals


@dataclass(frozen=True)
class _Clouds:
    sample: np.ndarray  # (S, 3) float64, contact candidates
    normals: np.ndarray  # (S, 3) unit
    collide: np.ndarray  # (C, 3) float32, voxel-thinned whole cloud
    coarse: np.ndarray  # (K, 3) float32, a voxel-thinned subset of ``collide``
    density: float  # collision-cloud points per m² of surface


def _prepare_clouds(cloud: FeatureCloud, cfg: SamplerConfig, rng: np.random.Generator) -> _Clouds:
    pts = cloud.points.astype(np.float64)
    pick = np.arange(len(pts))
    if len(pts) > cfg.max_sample_points:
        pick = np.sort(rng.choice(len(pts), size=cfg.max_sample_points, replace=False))
    sample = pts[pick]
    if cloud.normals is not None:
        nrm = cloud.normals[pick].astype(np.float64)
        norm = np.linalg.norm(nrm, axis=1, keepdims=True)
        if np.any(norm < 1e-6):
            raise InputError("cloud.normals: contains zero-length normals")
        nrm = nrm / norm
    else:
        nrm = estimate_normals(sample, radius=cfg.normal_radius, max_nn=cfg.normal_max_nn)
    voxel = cfg.voxel_size
    keep = _voxel_thin(pts, voxel)
    while len(keep) > cfg.max_collision_points:
        voxel *= 1.25
        keep = _voxel_thin(pts, voxel)
    collide = pts[keep]
    coarse = collide[_voxel_thin(collide, max(cfg.coarse_voxel, voxel))]
    r = max(cfg.normal_radius, 2.5 * voxel)
    counts = cKDTree(collide).query_ball_point(collide, r, return_length=True)
    density = float(np.mean(counts)) / (math.pi * r * r)
    return _Clouds(sample, nrm, collide.astype(np.float32), coarse.astype(np.float32), density)


# ---- antipodal pairs -------------------------------------------------------------------------


def _antipodal_pairs(
    pts: np.ndarray,
    nrm: np.ndarray,
    seeds: np.ndarray,
    *,
    max_distance: float,
    config: SamplerConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``(i, j, antipodal score)`` for the seed indices ``seeds``.

    Vectorised over a ``(len(seeds), N)`` block: with ``d = p_j - p_i``,
    ``d·n_i = p_j·n_i - p_i·n_i`` and ``d·n_j = p_j·n_j - p_i·n_j``. Partners are drawn with the
    Gumbel top-k trick on the antipodal entries only (seeded, no loop over seeds).
    """
    cos_max = math.cos(math.radians(config.max_normal_angle_deg))
    ps, ns = pts[seeds], nrm[seeds]
    sq = np.einsum("ij,ij->i", pts, pts)
    dist2 = sq[None, :] + sq[seeds][:, None] - 2.0 * (ps @ pts.T)
    dn_i = np.abs(ns @ pts.T - np.einsum("ij,ij->i", ps, ns)[:, None])
    dn_j = np.abs(np.einsum("ij,ij->i", pts, nrm)[None, :] - ps @ nrm.T)
    # |cos| >= cos_max for both normals, written without a division: min(|d·n|)² >= cos²·|d|²
    lim = np.minimum(dn_i, dn_j)
    ok = (dist2 >= config.min_contact_distance**2) & (dist2 <= max_distance**2)
    ok &= lim * lim >= (cos_max * cos_max) * dist2
    flat = np.flatnonzero(ok)
    rows, cols = np.divmod(flat, ok.shape[1])
    if len(rows) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    dist = np.sqrt(dist2.ravel()[flat])
    cos_worst = np.clip(lim.ravel()[flat] / dist, -1.0, 1.0)
    score = 1.0 - np.arccos(cos_worst) / math.radians(config.max_normal_angle_deg)
    # Gumbel top-k: a seeded draw of k partners per seed with probability ∝ antipodality / d².
    # The friction cone meets a surface at distance d in an area ∝ d², so without the 1/d²
    # the far side of an object would out-vote a thin wall (a mug's rim) by ~(d_far/d_wall)².
    gumbel = -np.log(-np.log(rng.uniform(1e-12, 1.0, size=len(rows))))
    floor = max(config.min_contact_distance, 1e-3)
    key = np.log(np.maximum(score, 1e-9)) - 2.0 * np.log(np.maximum(dist, floor)) + gumbel
    order = np.lexsort((-key, rows))  # by seed, best key first
    rows, cols, score = rows[order], cols[order], score[order]
    rank = np.arange(len(rows)) - np.searchsorted(rows, rows)
    pick = rank < config.partners_per_seed
    return seeds[rows[pick]], cols[pick], np.clip(score[pick], 0.0, 1.0)


def _orthonormal_perp(axis: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """Unit vectors perpendicular to ``axis`` (N,3): ``hint`` projected off the axis, or a
    fixed fallback where the projection vanishes."""
    proj = hint - np.einsum("ij,ij->i", hint, axis)[:, None] * axis
    norm = np.linalg.norm(proj, axis=1)
    weak = norm < 1e-6
    if np.any(weak):
        ax = axis[weak]
        helper = np.where(
            (np.abs(ax[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]
        )
        alt = helper - np.einsum("ij,ij->i", helper, ax)[:, None] * ax
        proj[weak] = alt
        norm[weak] = np.linalg.norm(alt, axis=1)
    return proj / norm[:, None]


# ---- collision, support and clearance --------------------------------------------------------


@dataclass(frozen=True)
class _Near:
    """Points near a batch of gripper frames, as flat entries (frame ``k``, coordinates).

    One ``(3K, 3) @ (3, N)`` product gives every point in every frame; only points within
    ``z_reach`` of a frame's finger plane (``|Z|``, the gripper's thin direction; typically a
    fifth of them) go on to the box tests. Entries are sorted by frame, so per-frame
    reductions are ``reduceat`` over segments.
    """

    k: np.ndarray  # (E,) frame index, sorted
    X: np.ndarray  # (E,) float32 approach coordinate
    Y: np.ndarray  # (E,) float32 |closing coordinate|
    Z: np.ndarray  # (E,) float32 |z coordinate|
    n_frames: int

    @classmethod
    def build(cls, pts: np.ndarray, R: np.ndarray, t: np.ndarray, z_reach: float) -> _Near:
        f32 = np.float32
        n_frames = len(R)
        axes = np.ascontiguousarray(R.transpose(0, 2, 1)).reshape(3 * n_frames, 3)
        off = np.einsum("kij,ki->kj", R, t).astype(f32)  # (K, 3): axis_j · t
        n_pts = len(pts)
        proj = (axes.astype(f32) @ pts.T).reshape(n_frames, 3, n_pts)
        Z = np.abs(proj[:, 2] - off[:, 2, None]).ravel()
        # flat indices: np.flatnonzero + a gather is ~6x faster than a 2-D np.nonzero
        flat = np.flatnonzero(Z <= f32(z_reach))
        k = flat // n_pts
        X = proj[:, 0].ravel()[flat] - off[k, 0]
        Y = np.abs(proj[:, 1].ravel()[flat] - off[k, 1])
        return cls(k, X, Y, Z[flat], n_frames)

    def reduce(self, ufunc: np.ufunc, values: np.ndarray, empty: float) -> np.ndarray:
        """Per-frame ``ufunc.reduce`` of ``values`` (``empty`` for frames without entries)."""
        out = np.full(self.n_frames, empty, dtype=values.dtype)
        if len(self.k):
            starts = np.flatnonzero(np.r_[True, self.k[1:] != self.k[:-1]])
            out[self.k[starts]] = ufunc.reduceat(values, starts)
        return out


def _collides(
    pts: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    widen: float,
) -> np.ndarray:
    """``(K,)`` True where a point of ``pts`` is sure to collide, whatever the final opening
    (between ``w0`` and ``w0 + 2·widen``, see :func:`_inspect`): inside the smallest palm, or
    inside the band every finger position covers, ``|Y|`` in ``[w0/2 + widen, w0/2 + th]``."""
    f32 = np.float32
    n_frames = len(R)
    axes = np.ascontiguousarray(R.transpose(0, 2, 1)).reshape(3 * n_frames, 3)
    off = np.einsum("kij,ki->kj", R, t).astype(f32)[:, :, None]
    proj = (axes.astype(f32) @ pts.T).reshape(n_frames, 3, -1) - off
    X, Y, Z = proj[:, 0], np.abs(proj[:, 1]), np.abs(proj[:, 2])
    half_w = (w0 / 2).astype(f32)[:, None]
    th = f32(gripper.finger_thickness)
    base = f32(gripper.finger_base_x)
    finger = (X >= base) & (X <= f32(gripper.finger_tip_beyond_centre))
    finger &= (Y >= half_w + f32(widen)) & (Y <= half_w + th)
    finger &= Z <= f32(gripper.finger_breadth / 2)
    palm = (X >= base - f32(gripper.palm_depth)) & (X < base) & (Y <= half_w + th)
    palm &= Z <= f32(gripper.palm_breadth / 2)
    return np.asarray((finger | palm).any(axis=1))


@dataclass(frozen=True)
class _Inspection:
    free: np.ndarray  # (K,) bool: fits and collision-free
    clear2: np.ndarray  # (K,) squared clearance, capped
    between: np.ndarray  # (K,) points in the closing region
    widths: np.ndarray  # (K,) the final opening


def _inspect(
    pts: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> _Inspection:
    """The exact test of frames against ``pts``.

    The opening starts at ``w0`` (contact distance + ``width_margin``) and widens so that the
    farthest point already between the pads (in the pad column: finger ``x`` range and
    breadth) keeps ``width_margin / 2`` from them -- a curved or noisy surface reaches past the
    two contacts. It widens by at most ``width_margin / 2`` (the most the coarse pass allows
    for) and never beyond the gripper's maximum; a frame that needs more is rejected. Then no
    point outside the closing region may lie within ``collision_margin`` of (or in) a finger
    or the palm. Also returns the clearance (nearest point outside the closing region, capped
    at ``clearance_cap``) and the number of points in the closing region.
    """
    f32 = np.float32
    cap = max(cfg.clearance_cap, cfg.collision_margin)
    half_b = max(gripper.finger_breadth, gripper.palm_breadth) / 2
    near = _Near.build(pts, R, t, half_b + cap)
    X, Y, Z, k = near.X, near.Y, near.Z, near.k
    th = f32(gripper.finger_thickness)
    f_cx = f32(gripper.finger_tip_beyond_centre - gripper.finger_length / 2)
    f_hx = f32(gripper.finger_length / 2)
    p_cx = f32(gripper.finger_base_x - gripper.palm_depth / 2)
    p_hx = f32(gripper.palm_depth / 2)
    dx_f = np.maximum(np.abs(X - f_cx) - f_hx, 0)
    dz_f = np.maximum(Z - f32(gripper.finger_breadth / 2), 0)
    column = (dx_f == 0) & (dz_f == 0)
    half0 = (w0 / 2).astype(f32)
    reach = near.reduce(np.maximum, np.where(column & (Y < half0[k]), Y, f32(0)), 0.0)
    half_k = np.maximum(half0, reach + f32(cfg.width_margin / 2))
    fits = half_k <= f32(gripper.max_width / 2 + 1e-7)
    half_k = np.minimum(half_k, f32(gripper.max_width / 2))
    half = half_k[k]
    closing = column & (Y < half)
    dy_f = np.maximum(np.abs(Y - (half + th / 2)) - th / 2, 0)
    d2 = dx_f * dx_f + dy_f * dy_f + dz_f * dz_f
    dx_p = np.maximum(np.abs(X - p_cx) - p_hx, 0)
    dy_p = np.maximum(Y - (half + th), 0)
    dz_p = np.maximum(Z - f32(gripper.palm_breadth / 2), 0)
    np.minimum(d2, dx_p * dx_p + dy_p * dy_p + dz_p * dz_p, out=d2)
    d2[closing] = np.inf
    nearest = near.reduce(np.minimum, d2, np.inf)
    margin2 = f32(cfg.collision_margin**2)
    free = fits & ((nearest > margin2) if cfg.collision_margin > 0 else (nearest > 0))
    return _Inspection(
        free=np.asarray(free),
        clear2=np.minimum(nearest, f32(cfg.clearance_cap**2)).astype(np.float64),
        between=np.bincount(k[closing], minlength=len(R)),
        widths=2.0 * half_k.astype(np.float64),
    )


def _chunks(n_rows: int, n_cols: int, budget: int) -> list[slice]:
    step = max(1, budget // max(n_cols, 1))
    return [slice(s, s + step) for s in range(0, n_rows, step)]


# ---- non-maximum suppression -----------------------------------------------------------------


def symmetric_rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) between grasp rotations, counting a parallel jaw turned 180°
    about its approach axis as the same grasp. Broadcasts over leading dimensions."""
    M = np.einsum("...ji,...jk->...ik", R_a, R_b)
    trace = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
    trace_flipped = M[..., 0, 0] - M[..., 1, 1] - M[..., 2, 2]
    best = np.maximum(trace, trace_flipped)
    return np.arccos(np.clip((best - 1.0) / 2.0, -1.0, 1.0))


def _nms(
    rotations: np.ndarray,
    translations: np.ndarray,
    order: np.ndarray,
    *,
    distance: float,
    angle: float,
    limit: int,
) -> np.ndarray:
    """Greedy NMS over candidates in ``order`` (best first); returns kept indices in order.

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


# ---- the sampler -----------------------------------------------------------------------------


def _empty_candidates() -> GraspSet:
    return GraspSet(
        np.zeros((0, 3, 3)),
        np.zeros((0, 3)),
        np.zeros(0),
        {name: np.zeros(0) for name in SAMPLER_FIELDS},
    )


def _round_grasps(
    clouds: _Clouds,
    i: np.ndarray,
    j: np.ndarray,
    anti: np.ndarray,
    jitter: np.ndarray,
    centroid: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> dict[str, np.ndarray]:
    """The collision-free grasps of one round of contact pairs, with their raw score terms."""
    pts = clouds.sample
    centres = (pts[i] + pts[j]) / 2
    span = pts[j] - pts[i]
    cdist = np.linalg.norm(span, axis=1)
    y = span / cdist[:, None]
    x0 = _orthonormal_perp(y, centroid - centres)
    z0 = np.cross(x0, y)
    n_p, n_r = len(i), cfg.n_rolls
    depths = np.asarray(cfg.depths)
    n_d = len(depths)
    phis = 2 * math.pi * (np.arange(n_r)[None, :] + jitter[:, None]) / n_r  # (P, R)
    c, s = np.cos(phis)[..., None], np.sin(phis)[..., None]
    xa = c * x0[:, None, :] + s * z0[:, None, :]  # (P, R, 3)
    za = c * z0[:, None, :] - s * x0[:, None, :]
    ya = np.broadcast_to(y[:, None, :], xa.shape)
    R = np.stack([xa, ya, za], axis=3)  # (P, R, 3, 3)
    R = np.broadcast_to(R[:, :, None], (n_p, n_r, n_d, 3, 3)).reshape(-1, 3, 3)
    xa_f = np.broadcast_to(xa[:, :, None], (n_p, n_r, n_d, 3)).reshape(-1, 3)
    owner = np.repeat(np.arange(n_p), n_r * n_d)
    dep = np.tile(depths, n_p * n_r)
    t = centres[owner] + dep[:, None] * xa_f
    widths = np.minimum(cdist + cfg.width_margin, gripper.max_width)
    w = widths[owner]
    # pass 1: collisions with the coarse subset (hits there are real hits)
    widen = cfg.width_margin / 2
    hit = np.zeros(len(R), dtype=bool)
    for sl in _chunks(len(R), len(clouds.coarse), cfg.chunk_entries):
        hit[sl] = _collides(clouds.coarse, R[sl], t[sl], w[sl], gripper, widen)
    alive = np.flatnonzero(~hit)
    # pass 2: the survivors against the full collision cloud
    free = np.zeros(len(alive), dtype=bool)
    clear2 = np.zeros(len(alive))
    between = np.zeros(len(alive), dtype=np.int64)
    final_w = np.zeros(len(alive))
    for sl in _chunks(len(alive), len(clouds.collide), cfg.chunk_entries):
        k = alive[sl]
        got = _inspect(clouds.collide, R[k], t[k], w[k], gripper, cfg)
        free[sl], clear2[sl], between[sl], final_w[sl] = (
            got.free,
            got.clear2,
            got.between,
            got.widths,
        )
    ok = free & (between >= cfg.min_points_between)
    k = alive[ok]
    p = owner[k]
    to_c = centroid - t[k]
    to_c_n = np.linalg.norm(to_c, axis=1)
    cos_out = np.einsum("ij,ij->i", xa_f[k], to_c) / np.maximum(to_c_n, 1e-12)
    cos_out[to_c_n <= 1e-12] = 1.0
    return {
        "R": R[k],
        "t": t[k],
        "w": final_w[ok],
        "antipodal": anti[p],
        "points_between": between[ok].astype(np.float64),
        "clearance": np.sqrt(clear2[ok]),
        "outside": (1.0 + np.clip(cos_out, -1.0, 1.0)) / 2.0,
        "contact_distance": cdist[p],
    }


def sample_candidates(
    cloud: FeatureCloud,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    n_candidates: int = 500,
    seed: int = 0,
    config: SamplerConfig | None = None,
) -> GraspSet:
    """Sample up to ``n_candidates`` collision-free antipodal grasps on ``cloud``.

    See the module docstring for the method. The result is in the cloud's frame, sorted by
    ``s_geo`` (best first), and has these fields (``(N,)`` float64):

    * ``s_geo`` -- geometric quality in [0, 1] (the weighted sum of the four terms below);
    * ``antipodal`` -- ``1 - worst contact-normal angle / friction-cone angle``, in [0, 1];
    * ``support`` -- points between the pads relative to a full pad at the collision cloud's
      density, in [0, 1]; ``points_between`` -- the raw count (of the collision cloud);
    * ``clearance`` -- metres from the nearest cloud point outside the closing region to the
      gripper's boxes, capped at ``config.clearance_cap``;
    * ``outside`` -- ``(1 + cos)/2`` of the angle between the approach and the direction from
      the grasp centre towards the centroid (1: approach from outside);
    * ``contact_distance`` -- metres between the two contacts (the opening, ``widths``, is this
      plus ``width_margin``, widened to clear every point between the pads).

    Fewer than ``n_candidates`` (possibly zero) come back when the cloud does not offer more;
    an empty result keeps the fields (with length 0).
    """
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    if not isinstance(gripper, GripperModel):
        raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
    if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 0:
        raise InputError(f"n_candidates: must be an integer >= 0, got {n_candidates!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputError(f"seed: must be an integer, got {seed!r}")
    cfg = DEFAULT_SAMPLER_CONFIG if config is None else config
    if not isinstance(cfg, SamplerConfig):
        raise InputError(f"config: expected a SamplerConfig, got {type(cfg).__name__}")
    if n_candidates == 0 or len(cloud) < 3:
        return _empty_candidates()

    # The products here are thin ((K, 3) @ (3, N)): a threaded BLAS spends more time waking
    # threads than computing (measured 2-30x slower on a loaded 2-core machine), so one thread.
    with threadpool_limits(limits=1, user_api="blas"):
        return _sample(cloud, gripper, n_candidates, seed, cfg)


def _sample(
    cloud: FeatureCloud, gripper: GripperModel, n_candidates: int, seed: int, cfg: SamplerConfig
) -> GraspSet:
    rng = np.random.default_rng(seed)
    clouds = _prepare_clouds(cloud, cfg, rng)
    centroid = clouds.collide.astype(np.float64).mean(axis=0)
    full_pad = max(clouds.density * gripper.finger_length * gripper.finger_breadth, 1.0)
    max_distance = gripper.max_width - cfg.width_margin
    n_sample = len(clouds.sample)

    # each pass visits every sample point once as a seed (fresh partners and rolls each time)
    seed_order = np.concatenate([rng.permutation(n_sample) for _ in range(cfg.passes)])
    target = int(math.ceil(cfg.oversample * n_candidates))
    found: list[dict[str, np.ndarray]] = []
    n_found = 0
    kept = np.zeros(0, dtype=np.int64)
    cat: dict[str, np.ndarray] = {}
    s_geo = np.zeros(0)
    for start in range(0, len(seed_order), cfg.seeds_per_round):
        seeds = seed_order[start : start + cfg.seeds_per_round]
        i, j, anti = _antipodal_pairs(
            clouds.sample, clouds.normals, seeds, max_distance=max_distance, config=cfg, rng=rng
        )
        jitter = rng.uniform(-0.5, 0.5, size=len(i)) if cfg.roll_jitter else np.zeros(len(i))
        if len(i):
            got = _round_grasps(clouds, i, j, anti, jitter, centroid, gripper, cfg)
            if len(got["t"]):
                found.append(got)
                n_found += len(got["t"])
        last_round = start + cfg.seeds_per_round >= len(seed_order)
        if n_found == 0 or (n_found < target and not last_round):
            continue
        cat = {k: np.concatenate([f[k] for f in found]) for k in found[0]}
        cat["support"] = np.minimum(cat["points_between"] / full_pad, 1.0)
        s_geo = np.clip(
            cfg.w_antipodal * cat["antipodal"]
            + cfg.w_support * cat["support"]
            + cfg.w_clearance * cat["clearance"] / cfg.clearance_cap
            + cfg.w_outside * cat["outside"],
            0.0,
            1.0,
        )
        order = np.lexsort((np.arange(len(s_geo)), -s_geo))  # best first, ties by birth
        kept = _nms(
            cat["R"],
            cat["t"],
            order,
            distance=cfg.nms_distance,
            angle=math.radians(cfg.nms_angle_deg),
            limit=n_candidates,
        )
        if len(kept) >= n_candidates:
            break
        target = max(2 * target, n_found + 1)
    if len(kept) == 0:
        return _empty_candidates()
    fields = {"s_geo": s_geo[kept]}
    fields.update({k: cat[k][kept] for k in SAMPLER_FIELDS if k != "s_geo"})
    return GraspSet(cat["R"][kept], cat["t"][kept], cat["w"][kept], fields)


# ---- external candidates ---------------------------------------------------------------------


def _quality_fields(scores: np.ndarray | None, n: int) -> dict[str, np.ndarray]:
    if scores is None:
        return {}
    raw = as_array(scores, "scores", shape=(n,))
    return {"s_geo": np.clip(raw, 0.0, 1.0), "score": raw}


def candidates_from_poses(
    poses_4x4: np.ndarray,
    fmt: PoseFormat = "internal",
    widths: np.ndarray | float | None = None,
    *,
    scores: np.ndarray | None = None,
    gripper: GripperModel = DEFAULT_GRIPPER,
) -> GraspSet:
    """Candidates from ``(N, 4, 4)`` (or one ``(4, 4)``) poses in the convention ``fmt``.

    ``fmt`` is one of ``internal``, ``taskgrasp`` (the same frame), ``graspnet`` (a graspnet
    pose is the internal frame too: identity) or ``acronym`` (approach +z, origin at the hand
    base; converted with :func:`grim.gripper.acronym_to_internal`). ``widths`` (one or ``(N,)``)
    default to ``gripper.max_width``. ``scores`` (a quality per grasp) become the fields
    ``score`` (raw) and ``s_geo`` (clipped to [0, 1]); without them the set has no ``s_geo`` and
    :func:`grim.transfer.rerank` uses ``w_geo = 0``.
    """
    if fmt not in POSE_FORMATS:
        raise InputError(f"fmt: {fmt!r} is not one of {', '.join(POSE_FORMATS)}")
    arr = as_array(poses_4x4, "poses")
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"poses: expected shape (N, 4, 4) or (4, 4), got {arr.shape}")
    if len(arr) and not np.allclose(arr[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError("poses: the last row of every 4x4 must be [0, 0, 0, 1]")
    n = len(arr)
    if n == 0:
        internal = np.zeros((0, 4, 4))
    elif fmt == "acronym":
        internal = acronym_to_internal(arr)
    else:
        internal = taskgrasp_to_internal(arr)  # identity map, rotations validated
    if widths is None:
        w = np.full(n, gripper.max_width)
    else:
        w_in = as_array(widths, "widths")
        if w_in.ndim > 1 or (w_in.ndim == 1 and len(w_in) != n):
            raise InputError(f"widths: expected one number or shape ({n},), got {w_in.shape}")
        w = np.broadcast_to(w_in, (n,)).copy()
    return GraspSet(internal[:, :3, :3], internal[:, :3, 3], w, _quality_fields(scores, n))


def candidates_from_graspnet_rows(rows: np.ndarray) -> GraspSet:
    """Candidates from graspnet ``GraspGroup`` rows ``(N, 17)``: ``[score, width, height,
    depth, R (9, row-major), t (3), object_id]``.

    The pose is the internal frame (identity). Fields: ``s_geo`` (the score clipped to [0, 1]),
    ``score`` (raw), ``height``, ``depth``, ``object_id``.
    """
    arr = as_array(rows, "graspnet rows")
    names = ("s_geo", "score", "height", "depth", "object_id")
    if arr.ndim == 2 and arr.shape[0] == 0:
        return GraspSet(
            np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), {k: np.zeros(0) for k in names}
        )
    parts = graspnet_rows_split(arr)
    if np.any(parts["width"] < 0):
        raise InputError("graspnet rows: width (column 1) must be non-negative")
    return GraspSet(
        parts["rotations"],
        parts["translations"],
        parts["width"],
        {
            "s_geo": np.clip(parts["score"], 0.0, 1.0),
            "score": parts["score"],
            "height": parts["height"],
            "depth": parts["depth"],
            "object_id": parts["object_id"],
        },
    )


def candidates_from_set(grasps: GraspSet) -> GraspSet:
    """External candidates already in a :class:`GraspSet` (e.g. from
    :func:`grim.io.load_grasps`), made ready for :func:`grim.transfer.rerank`.

    Keeps an ``s_geo`` field if there is one; otherwise a ``score`` field (graspnet's quality)
    becomes ``s_geo`` clipped to [0, 1]; a set with neither stays without quality (then
    ``w_geo = 0`` in the re-ranking).
    """
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if "s_geo" in grasps.fields or "score" not in grasps.fields:
        return grasps
    return grasps.with_fields(s_geo=np.clip(grasps.fields["score"], 0.0, 1.0))
