"""The sampler: rounds of seeds through the hypotheses until enough distinct grasps survive.

Seeds are processed in rounds until ``oversample · n_candidates`` grasps survive (then NMS;
more rounds if NMS leaves too few), so easy objects stop early. Contact pairs go first, with
that rule of their own (``passes`` sweeps, re-drawing partners; one sweep when the one-face
kinds follow): their two seen contacts make them the better-founded grasps, and sharing the
rule with the one-face kinds would cut the pairs explored. The one-face kinds then add at
least one round, over the first sweep only, until enough survive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from grim.candidates.config import SAMPLER_FIELDS, SCORE_FIELDS, SamplerConfig
from grim.candidates.contacts import concat_inspections, inspect_chunked
from grim.candidates.hypotheses import HypothesisBatch, grasps_of_round
from grim.candidates.prepare import (
    CollisionScene,
    SamplerClouds,
    check_inputs,
    check_viewpoint,
    prepare_clouds,
    seed_order,
)
from grim.candidates.scoring import best_first, nms, s_geo, score_terms
from grim.candidates.viewpoint import ViewpointEstimate, estimate_viewpoint
from grim.errors import InputError
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.types import FeatureCloud, GraspSet


def sample_candidates(
    cloud: FeatureCloud,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    n_candidates: int = 500,
    seed: int = 0,
    config: SamplerConfig | None = None,
    viewpoint: np.ndarray | None = None,
) -> GraspSet:
    """The grasps of :func:`sample_candidates_with_view` (without the camera estimate)."""
    grasps, _ = sample_candidates_with_view(
        cloud,
        gripper=gripper,
        n_candidates=n_candidates,
        seed=seed,
        config=config,
        viewpoint=viewpoint,
    )
    return grasps


def sample_candidates_with_view(
    cloud: FeatureCloud,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    n_candidates: int = 500,
    seed: int = 0,
    config: SamplerConfig | None = None,
    viewpoint: np.ndarray | None = None,
) -> tuple[GraspSet, ViewpointEstimate | None]:
    """Sample up to ``n_candidates`` collision-free grasps on ``cloud``.

    See :mod:`grim.candidates` for the method. The result is in the cloud's frame, sorted by
    ``s_geo`` (best first), and has these fields (``(N,)`` float64):

    * ``s_geo`` -- geometric quality in [0, 1] (the weighted sum of the four terms below),
      the same as :func:`evaluate_grasps` gives these grasps;
    * ``antipodal`` -- the contact term in [0, 1];
    * ``support`` -- points between the pads relative to a full pad at the collision cloud's
      density, in [0, 1]; ``points_between`` -- the raw count (of the collision cloud);
    * ``clearance`` -- metres from the nearest cloud point outside the closing region to the
      gripper's boxes, capped at ``config.clearance_cap``;
    * ``outside`` -- ``(1 + cos)/2`` of the angle between the approach and the direction from
      the grasp centre towards the centroid (1: approach from outside);
    * ``contact_distance`` -- metres the points between the pads span along the closing axis
      (the opening, ``widths``, is at least this plus ``width_margin``);
    * ``one_sided`` -- 1 where one pad's contact is not seen (inferred), else 0;
    * ``kind`` -- the hypothesis that made the grasp, ``GRASP_KINDS[int(kind)]``.

    ``viewpoint`` ``(3,)``: the camera centre, in the cloud's frame, when ``cloud`` is one
    RGB-D view (for a cloud from :func:`grim.io.rgbd_to_cloud` in the world frame,
    ``view.T_world_from_camera[:3, 3]``). It turns on the one-face hypotheses (with the default
    ``config.hypotheses``) and the seen-space test. Do not pass one for a cloud fused from
    several views: space behind the first view's surfaces was seen by the others.

    Without ``viewpoint`` and with ``config.estimate_viewpoint`` (the default), the camera is
    estimated from the cloud (:func:`grim.candidates.estimate_viewpoint`, seeded by ``seed``):
    a cloud that looks like one depth view is sampled as if its estimated centre had been
    given; a complete or fused cloud gets ``None`` and is sampled as without a viewpoint.
    Returns the grasps and that estimate (``None`` when a viewpoint was given, estimation is
    off, or the cloud is not taken for a single view).

    Fewer than ``n_candidates`` (possibly zero) come back when the cloud does not offer more;
    an empty result keeps the fields (with length 0). The same cloud, arguments and seed give
    the same grasps.
    """
    cfg = check_inputs(cloud, gripper, config)
    view = check_viewpoint(viewpoint)
    _check_count_and_seed(n_candidates, seed)
    if n_candidates == 0 or len(cloud) < 3:
        return _empty_candidates(), None
    estimate = None
    if view is None and cfg.estimate_viewpoint:
        estimate = estimate_viewpoint(cloud.points, seed=seed)
        view = None if estimate is None else estimate.centre
    return _sampled(cloud, gripper, n_candidates, seed, cfg, view), estimate


def _sampled(
    cloud: FeatureCloud,
    gripper: GripperModel,
    n_candidates: int,
    seed: int,
    cfg: SamplerConfig,
    view: np.ndarray | None,
) -> GraspSet:
    # The products here are thin ((K, 3) @ (3, N)): a threaded BLAS spends more time waking
    # threads than computing, so one thread (docs/benchmarks/sampler.md).
    with threadpool_limits(limits=1, user_api="blas"):
        rng = np.random.default_rng(seed)
        clouds = prepare_clouds(cloud, cfg, gripper, view, rng)
        seeds = seed_order(clouds.sample, cfg, rng)
        ranked = _search(clouds, seeds, n_candidates, gripper, cfg, rng)
        if ranked is None or len(ranked.kept) == 0:
            return _empty_candidates()
        return _rescored(clouds.scene, ranked, gripper, cfg)


def _check_count_and_seed(n_candidates: object, seed: object) -> None:
    if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 0:
        raise InputError(f"n_candidates: must be an integer >= 0, got {n_candidates!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputError(f"seed: must be an integer, got {seed!r}")


def _empty_candidates() -> GraspSet:
    return GraspSet(
        np.zeros((0, 3, 3)),
        np.zeros((0, 3)),
        np.zeros(0),
        {name: np.zeros(0) for name in SAMPLER_FIELDS},
    )


@dataclass(frozen=True)
class _Ranked:
    """Every grasp found so far, and the ones NMS kept (best first)."""

    rotations: np.ndarray  # (F, 3, 3)
    translations: np.ndarray  # (F, 3)
    widths: np.ndarray  # (F,)
    kinds: np.ndarray  # (F,) float64 kind codes
    kept: np.ndarray  # (M,) indices, best first, M <= n_candidates


def _phases(
    kinds: tuple[str, ...], seeds: np.ndarray, n_sample: int
) -> list[tuple[tuple[str, ...], np.ndarray]]:
    """``(kinds, seed order)`` of each phase: contact pairs over every sweep (over the first
    only when the one-face kinds follow), then the one-face kinds over the first sweep.

    On a single view (where the one-face kinds run) antipodal pairs are rare: on the real
    018_mug view 0 the second sweep found 2 pairs in 8 rounds, a fifth of the call's time.
    """
    one_face = tuple(k for k in kinds if k != "contact_pair")
    phases: list[tuple[tuple[str, ...], np.ndarray]] = []
    if "contact_pair" in kinds:
        phases.append((("contact_pair",), seeds[:n_sample] if one_face else seeds))
    if one_face:
        phases.append((one_face, seeds[:n_sample]))
    return phases


def _search(
    clouds: SamplerClouds,
    seeds: np.ndarray,
    n_candidates: int,
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> _Ranked | None:
    """Rounds of seeds per phase, ranked (score, NMS) each time enough grasps have been found,
    until NMS keeps ``n_candidates`` or the phase's seeds run out; ``None`` if nothing was."""
    kinds = cfg.active_hypotheses(clouds.scene.seen is not None)
    step = cfg.seeds_per_round
    found: list[HypothesisBatch] = []
    n_found = 0
    ranked: _Ranked | None = None
    for phase_kinds, order in _phases(kinds, seeds, len(clouds.sample)):
        n_kept = 0 if ranked is None else len(ranked.kept)
        target = n_found + int(math.ceil(cfg.oversample * max(n_candidates - n_kept, 1)))
        for start in range(0, len(order), step):
            got = grasps_of_round(
                clouds, order[start : start + step], phase_kinds, gripper, cfg, rng
            )
            found.extend(got)
            n_found += sum(len(b.rotations) for b in got)
            last_round = start + step >= len(order)
            if n_found == 0 or (n_found < target and not last_round):
                continue
            ranked = _rank(found, clouds.scene, n_candidates, cfg)
            if len(ranked.kept) >= n_candidates:
                break
            target = max(2 * target, n_found + 1)
    return ranked


def _rank(
    found: list[HypothesisBatch], scene: CollisionScene, n_candidates: int, cfg: SamplerConfig
) -> _Ranked:
    """Score every grasp found and keep at most ``n_candidates`` distinct ones by NMS in
    ``s_geo`` order (ties by birth)."""
    R = np.concatenate([b.rotations for b in found])
    t = np.concatenate([b.translations for b in found])
    ins = concat_inspections([b.inspection for b in found])
    scores = s_geo(score_terms(R, t, ins, scene), cfg)
    kept = nms(
        R,
        t,
        best_first(scores),
        distance=cfg.nms_distance,
        angle=math.radians(cfg.nms_angle_deg),
        limit=n_candidates,
    )
    kinds = np.concatenate([np.full(len(b.rotations), float(b.kind)) for b in found])
    return _Ranked(R, t, ins.widths, kinds, kept)


def _rescored(
    scene: CollisionScene, ranked: _Ranked, gripper: GripperModel, cfg: SamplerConfig
) -> GraspSet:
    """The kept grasps with the scorer's (:func:`evaluate_grasps`) fields on their final
    poses, best first: fitted frames were tested on entries shifted in float32, and a point on
    a box face may flip, so a grasp that no longer passes is dropped."""
    kept = ranked.kept
    R, t, w = ranked.rotations[kept], ranked.translations[kept], ranked.widths[kept]
    ins = inspect_chunked(scene, R, t, w, gripper, cfg, widen=False)
    terms = score_terms(R, t, ins, scene)
    scores = s_geo(terms, cfg)
    ok = np.flatnonzero(ins.is_grasp(cfg))
    order = ok[best_first(scores[ok])]
    fields = {"s_geo": scores[order]}
    fields.update({k: terms[k][order] for k in SCORE_FIELDS if k != "s_geo"})
    fields["kind"] = ranked.kinds[kept][order]
    return GraspSet(R[order], t[order], w[order], fields)
