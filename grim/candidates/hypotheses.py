"""Grasp hypotheses: gripper frames near seed points, tested against the collision scene.

Each hypothesis is a gripper frame near a seed point ``p`` with normal ``n``:

* ``"contact_pair"`` -- antipodal pairs: a partner within the gripper's opening whose normal,
  like the seed's, lies within the friction cone of the line joining them. The closing axis is
  the contact line, the centre their midpoint; ``n_rolls`` approaches about the closing axis
  at each of ``depths``. Needs both faces seen.
* ``"normal_approach"`` -- approach along ``-n`` (with a viewpoint: along the camera ray,
  tilted towards ``-n``), the centre ``approach_depths`` past ``p``, ``approach_rolls`` closing
  directions; the jaws are then fitted across whatever is seen between them. Needs one face.
* ``"single_contact"`` -- the closing line along ``n`` through ``p``; the unseen far side is
  inferred as the structure's local thickness at ``p`` (the narrowest seen width of its
  ``normal_approach`` fits); seeds where the structure is not bounded within the opening make
  none. Weakest evidence: scored with ``unseen_contact_weight``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from grim.candidates.config import HYPOTHESIS_KINDS, SamplerConfig
from grim.candidates.contacts import (
    Inspection,
    concat_inspections,
    fit_jaws,
    inspect,
    inspect_chunked,
    sure_collisions,
)
from grim.candidates.near import NearPoints, chunks, reach, z_reach
from grim.candidates.prepare import CollisionScene, SamplerClouds
from grim.candidates.seen_space import SeenSpace, hidden_frames
from grim.gripper import GripperModel


@dataclass(frozen=True)
class HypothesisBatch:
    """The grasps one kind of hypothesis found in one round of seeds."""

    rotations: np.ndarray  # (M, 3, 3)
    translations: np.ndarray  # (M, 3)
    inspection: Inspection  # (M,)
    kind: int  # the code of the kind, HYPOTHESIS_KINDS.index(name)


def grasps_of_round(
    clouds: SamplerClouds,
    seeds: np.ndarray,
    kinds: tuple[str, ...],
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> list[HypothesisBatch]:
    """The grasps (collision-free, holding enough points) that the hypothesis ``kinds`` make
    from one round of seed indices: one batch per kind that found any."""
    seeds = _neighbours_together(clouds.sample, seeds, gripper, cfg)
    found: list[HypothesisBatch] = []
    if "contact_pair" in kinds:
        found += _batch(*contact_pair_grasps(clouds, seeds, gripper, cfg, rng), "contact_pair")
    if ("normal_approach" not in kinds and "single_contact" not in kinds) or len(seeds) == 0:
        return found
    fit, owner = normal_approach_fits(clouds, seeds, gripper, cfg, rng)
    if "normal_approach" in kinds:
        found += _fitted_batch(fit, "normal_approach")
    if "single_contact" in kinds:
        single = single_contact_grasps(clouds, seeds, fit, owner, gripper, cfg, rng)
        if single is not None:
            found += _fitted_batch(single, "single_contact")
    return found


def _batch(R: np.ndarray, t: np.ndarray, ins: Inspection, kind: str) -> list[HypothesisBatch]:
    """``[the batch]``, or ``[]`` when it holds no grasp."""
    return [HypothesisBatch(R, t, ins, HYPOTHESIS_KINDS.index(kind))] if len(R) else []


def _fitted_batch(fit: FittedFrames, kind: str) -> list[HypothesisBatch]:
    return _batch(fit.R[fit.kept], fit.centres[fit.kept], fit.ins, kind)


def _neighbours_together(
    pts: np.ndarray, seeds: np.ndarray, gripper: GripperModel, cfg: SamplerConfig
) -> np.ndarray:
    """``seeds`` ordered by grid cell of twice the gripper's reach, so each chunk of frames
    looks at a small part of the cloud."""
    cell = np.floor(pts[seeds] / (2 * reach(gripper, cfg))).astype(np.int64)
    return seeds[np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0]))]


def _jitter(n: int, cfg: SamplerConfig, rng: np.random.Generator) -> np.ndarray:
    """A seeded turn of each hypothesis' roll set, in steps (0 without ``roll_jitter``)."""
    return rng.uniform(-0.5, 0.5, size=n) if cfg.roll_jitter else np.zeros(n)


# ---- contact pairs ---------------------------------------------------------------------------


def contact_pair_grasps(
    clouds: SamplerClouds,
    seeds: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, Inspection]:
    """Rotations, centres and inspection of the contact-pair grasps of ``seeds``."""
    pts, nrm, scene = clouds.sample, clouds.normals, clouds.scene
    max_distance = gripper.max_width - cfg.width_margin
    i, j = antipodal_pairs(pts, nrm, seeds, max_distance=max_distance, config=cfg, rng=rng)
    jit = _jitter(len(i), cfg, rng)
    if len(i) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), concat_inspections([])
    centres = (pts[i] + pts[j]) / 2
    span = pts[j] - pts[i]
    cdist = np.linalg.norm(span, axis=1)
    phis = roll_angles(cfg.n_rolls, 2 * math.pi, jit)
    R4 = rolled_frames(span / cdist[:, None], scene.centroid - centres, phis, axis_is="y")
    R, t, owner = frames_with_depths(R4, centres, cfg.depths)
    w0 = np.minimum(cdist + cfg.width_margin, gripper.max_width)[owner]
    alive, ins = check_pairs(scene, R, t, w0, gripper, cfg)
    good = ins.is_grasp(cfg)
    return R[alive[good]], t[alive[good]], ins.take(good)


def antipodal_pairs(
    pts: np.ndarray,
    nrm: np.ndarray,
    seeds: np.ndarray,
    *,
    max_distance: float,
    config: SamplerConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` for the seed indices ``seeds``: both normals within the friction cone
    of the contact line (sign-agnostic ``|n·u|``), ``partners_per_seed`` per seed drawn with
    probability ∝ antipodality / distance².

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
        return empty, empty
    dist = np.sqrt(dist2.ravel()[flat])
    cos_worst = np.clip(lim.ravel()[flat] / dist, -1.0, 1.0)
    score = 1.0 - np.arccos(cos_worst) / math.radians(config.max_normal_angle_deg)
    pick = _draw_partners(rows, score, dist, config, rng)
    return seeds[rows[pick]], cols[pick]


def _draw_partners(
    rows: np.ndarray,
    score: np.ndarray,
    dist: np.ndarray,
    config: SamplerConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Indices (into the antipodal entries, grouped by seed row) of the partners drawn: a
    seeded Gumbel top-k per seed with probability ∝ antipodality / d². The friction cone meets
    a surface at distance d in an area ∝ d², so without the 1/d² the far side of an object
    would out-vote a thin wall (a mug's rim) by ~(d_far/d_wall)²."""
    gumbel = -np.log(-np.log(rng.uniform(1e-12, 1.0, size=len(rows))))
    floor = max(config.min_contact_distance, 1e-3)
    key = np.log(np.maximum(score, 1e-9)) - 2.0 * np.log(np.maximum(dist, floor)) + gumbel
    order = np.lexsort((-key, rows))  # by seed, best key first
    ranked_rows = rows[order]
    rank = np.arange(len(rows)) - np.searchsorted(ranked_rows, ranked_rows)
    return np.asarray(order[rank < config.partners_per_seed])


def check_pairs(
    scene: CollisionScene,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> tuple[np.ndarray, Inspection]:
    """Contact-pair frames: the coarse pass (hits that hold whatever the widening), then the
    exact test (widening) of survivors. Returns the indices of the survivors of the coarse
    pass and their inspection."""
    widen = cfg.width_margin / 2
    hit = np.zeros(len(R), dtype=bool)
    for sl in chunks(len(R), len(scene.coarse), cfg.chunk_entries):
        hit[sl] = sure_collisions(scene.coarse, R[sl], t[sl], w0[sl], gripper, widen)
    alive = np.flatnonzero(~hit)
    return alive, inspect_chunked(scene, R[alive], t[alive], w0[alive], gripper, cfg, widen=True)


# ---- frames ----------------------------------------------------------------------------------


def orthonormal_perp(axis: np.ndarray, hint: np.ndarray) -> np.ndarray:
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


def rolled_frames(
    axis: np.ndarray, hint: np.ndarray, phis: np.ndarray, *, axis_is: Literal["x", "y"]
) -> np.ndarray:
    """``(P, R, 3, 3)`` gripper rotations with one column fixed to ``axis`` (P, 3) and the
    other two turned by ``phis`` (P, R) about it, starting from ``hint`` projected off it."""
    u0 = orthonormal_perp(axis, hint)
    v0 = np.cross(axis, u0) if axis_is == "x" else np.cross(u0, axis)
    c, s = np.cos(phis)[..., None], np.sin(phis)[..., None]
    u = c * u0[:, None, :] + s * v0[:, None, :]  # (P, R, 3)
    a = np.broadcast_to(axis[:, None, :], u.shape)
    if axis_is == "x":  # u is the closing axis y, z = x × y
        return np.stack([a, u, np.cross(a, u)], axis=3)
    # axis is the closing axis y, u the approach x, z = x × y
    return np.stack([u, a, np.cross(u, a)], axis=3)


def frames_with_depths(
    R: np.ndarray, origin: np.ndarray, depths: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flatten ``(P, R, 3, 3)`` rotations at every depth: ``(R (F, 3, 3), t (F, 3), owner
    (F,))`` with ``t = origin[owner] + depth · approach``."""
    n_p, n_r = R.shape[:2]
    dep = np.asarray(depths)
    n_d = len(dep)
    Rf = np.broadcast_to(R[:, :, None], (n_p, n_r, n_d, 3, 3)).reshape(-1, 3, 3)
    owner = np.repeat(np.arange(n_p), n_r * n_d)
    t = origin[owner] + np.tile(dep, n_p * n_r)[:, None] * Rf[:, :, 0]
    return Rf, t, owner


def roll_angles(n_rolls: int, turn: float, jitter: np.ndarray) -> np.ndarray:
    """``(P, n_rolls)`` angles evenly spaced over ``turn``, each row turned by its jitter."""
    return turn * (np.arange(n_rolls)[None, :] + jitter[:, None]) / n_rolls


# ---- one-face hypotheses ---------------------------------------------------------------------


@dataclass(frozen=True)
class FittedFrames:
    """Frames after fitting and testing (see :func:`check_fitted`)."""

    R: np.ndarray  # (F, 3, 3) every frame tried
    centres: np.ndarray  # (F, 3) fitted centres (the input centre where not fitted)
    widths: np.ndarray  # (F,) fitted openings (0 where not fitted)
    fitted: np.ndarray  # (F,) bool
    kept: np.ndarray  # (M,) indices of the frames that passed every test
    ins: Inspection  # (M,) their inspection


def normal_approach_fits(
    clouds: SamplerClouds,
    seeds: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> tuple[FittedFrames, np.ndarray]:
    """The ``normal_approach`` frames of ``seeds``, fitted and tested, and the seed (index
    into ``seeds``) of each frame."""
    scene = clouds.scene
    p, n = clouds.sample[seeds], clouds.normals[seeds]
    approach, valid = approaches(p, n, scene.seen, cfg)  # (S, A, 3), (S, A)
    a_flat = approach[valid]
    owner_a = np.nonzero(valid)[0]
    phis = roll_angles(cfg.approach_rolls, math.pi, _jitter(len(a_flat), cfg, rng))
    hint = np.broadcast_to(np.array([0.0, 0.0, 1.0]), a_flat.shape)
    R4 = rolled_frames(a_flat, hint, phis, axis_is="x")
    R, t, owner = frames_with_depths(R4, p[owner_a], (0.0,))
    fit = check_fitted(scene, R, t, cfg.approach_depths, gripper, cfg)
    return fit, np.repeat(owner_a[owner], len(cfg.approach_depths))


def single_contact_grasps(
    clouds: SamplerClouds,
    seeds: np.ndarray,
    approach_fit: FittedFrames,
    approach_owner: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> FittedFrames | None:
    """The ``single_contact`` frames of the seeds whose ``normal_approach`` fits bound the
    structure (its narrowest fitted width is the inferred thickness), fitted and tested;
    ``None`` when no seed has a thickness."""
    scene = clouds.scene
    p, n = clouds.sample[seeds], clouds.normals[seeds]
    thick = np.full(len(seeds), np.inf)
    done = approach_fit.fitted
    np.minimum.at(thick, approach_owner[done], approach_fit.widths[done] - cfg.width_margin)
    has = np.flatnonzero(np.isfinite(thick) & (thick > cfg.min_contact_distance))
    if len(has) == 0:
        return None
    phis = roll_angles(cfg.single_contact_rolls, 2 * math.pi, _jitter(len(has), cfg, rng))
    R4 = rolled_frames(n[has], scene.centroid - p[has], phis, axis_is="y")
    R, t, owner = frames_with_depths(R4, p[has], (0.0,))
    return check_fitted(scene, R, t, cfg.depths, gripper, cfg, far_extent=thick[has][owner])


def approaches(
    points: np.ndarray, normals: np.ndarray, seen: SeenSpace | None, cfg: SamplerConfig
) -> tuple[np.ndarray, np.ndarray]:
    """``(S, A, 3)`` approach directions of ``normal_approach`` seeds and ``(S, A)`` which
    are used (distinct): against the normal; with a known viewpoint, from the camera's ray
    through the seed turned towards the normal by each of ``view_tilts_deg`` (at most as far
    as the normal), since only space in front of what the camera saw is known to be free."""
    against = -normals
    if seen is None:
        return against[:, None, :], np.ones((len(points), 1), dtype=bool)
    ray = points - seen.camera
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos = np.clip(np.einsum("ij,ij->i", ray, against), -1.0, 1.0)
    theta = np.arccos(cos)
    side = orthonormal_perp(ray, against)  # towards the normal, in their plane
    out, valid = [], []
    prev_tilt, prev_eff = None, np.zeros_like(theta)
    for tilt in cfg.view_tilts_deg:
        eff = np.minimum(math.radians(tilt), theta)
        out.append(np.cos(eff)[:, None] * ray + np.sin(eff)[:, None] * side)
        # a tilt capped at the normal repeats the previous one: dropped
        step = 0.0 if prev_tilt is None else 0.5 * math.radians(abs(tilt - prev_tilt))
        valid.append(np.abs(eff - prev_eff) >= step if prev_tilt is not None else eff >= 0)
        prev_tilt, prev_eff = tilt, eff
    return np.stack(out, axis=1), np.stack(valid, axis=1)


def check_fitted(
    scene: CollisionScene,
    R: np.ndarray,
    t: np.ndarray,
    depths: tuple[float, ...],
    gripper: GripperModel,
    cfg: SamplerConfig,
    far_extent: np.ndarray | None = None,
) -> FittedFrames:
    """Fit the jaws of frames, then test the fitted ones: in unseen space (when the viewpoint
    is known), then exactly against the collision cloud.

    ``R`` and ``t`` (B frames) are tried at every depth: the result's frame ``b·D + j`` is
    frame ``b`` moved ``depths[j]`` along its approach (one projection for all depths).
    ``far_extent`` is per base frame."""
    n_d = len(depths)
    dep = np.asarray(depths)
    n_all = len(R) * n_d
    R_all = np.repeat(R, n_d, axis=0)
    t_all = np.repeat(t, n_d, axis=0) + np.tile(dep, len(R))[:, None] * R_all[:, :, 0]
    far_all = None if far_extent is None else np.repeat(far_extent, n_d)
    centres = t_all.copy()
    widths = np.zeros(n_all)
    fitted = np.zeros(n_all, dtype=bool)
    kept: list[np.ndarray] = []
    parts: list[Inspection] = []
    look = reach(gripper, cfg) + float(np.max(np.abs(dep)))
    for sl in chunks(len(R), n_d * len(scene.collide), cfg.chunk_entries):
        near = NearPoints.build(scene.collide, R[sl], t[sl], z_reach(gripper, cfg), look)
        near = near.at_depths(dep)
        rows = np.arange(n_all)[sl.start * n_d : min(sl.stop, len(R)) * n_d]
        Rc = R_all[rows]
        far = None if far_all is None else far_all[rows]
        shift, width, ok = fit_jaws(near, gripper, cfg, far_extent=far)
        centres[rows] += np.where(ok, shift, 0.0)[:, None] * Rc[:, :, 1]
        widths[rows], fitted[rows] = np.where(ok, width, 0.0), ok
        go = _visible(scene, np.flatnonzero(ok), Rc, centres[rows], width, gripper, cfg)
        if len(go) == 0:
            continue
        sub = near.select(go).shifted(shift[go])
        ins = inspect(sub, Rc[go], width[go], scene.normals, gripper, cfg, widen=False)
        good = ins.is_grasp(cfg)
        kept.append(rows[go[good]])
        parts.append(ins.take(good))
    idx = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    return FittedFrames(R_all, centres, widths, fitted, idx, concat_inspections(parts))


def _visible(
    scene: CollisionScene,
    go: np.ndarray,
    R: np.ndarray,
    centres: np.ndarray,
    widths: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> np.ndarray:
    """The frames ``go`` that stay in space the camera saw (all of them without a
    viewpoint)."""
    if scene.seen is None or len(go) == 0:
        return go
    return go[~hidden_frames(scene.seen, R[go], centres[go], widths[go], gripper, cfg)]
