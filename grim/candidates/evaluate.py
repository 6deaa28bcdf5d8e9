"""The sampler's collision check, score and jaw fit for any grasp (a transferred one, an
external candidate), so it is comparable with :func:`sample_candidates`' own."""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from grim.candidates.config import EVALUATION_FIELDS, SamplerConfig
from grim.candidates.contacts import fit_jaws, inspect_chunked
from grim.candidates.near import NearPoints, chunks, reach, z_reach
from grim.candidates.prepare import check_inputs, check_viewpoint, prepare_scene
from grim.candidates.scoring import s_geo, score_terms
from grim.candidates.seen_space import hidden_frames
from grim.errors import InputError
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.types import FeatureCloud, GraspSet


def _check_grasps(grasps: GraspSet) -> None:
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")


def evaluate_grasps(
    cloud: FeatureCloud,
    grasps: GraspSet,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    config: SamplerConfig | None = None,
    viewpoint: np.ndarray | None = None,
) -> GraspSet:
    """Score arbitrary grasps on ``cloud`` with the sampler's own collision check and
    ``s_geo``, so a grasp from anywhere (a transferred one, an external candidate) is
    comparable with :func:`sample_candidates`' grasps.

    Each grasp is tested as it is -- its pose and opening (``widths``); nothing is widened or
    moved (:func:`fit_grasps` does that). Returns the grasps in their input order with their
    own fields plus :data:`EVALUATION_FIELDS` (``(N,)`` float64): those of
    :func:`sample_candidates` (``s_geo``, ``antipodal``, ``support``, ``points_between``,
    ``clearance``, ``outside``, ``contact_distance``, ``one_sided``) and ``collision_free``
    (1: no cloud point in -- or within ``config.collision_margin`` of -- a finger or the palm,
    and the opening within the gripper's maximum). ``s_geo`` is 0 where ``collision_free`` is
    0. On the sampler's own grasps (same cloud, gripper, config and viewpoint) it gives back
    their ``s_geo``.

    With a ``viewpoint`` (the camera centre of a single-view ``cloud``, as for
    :func:`sample_candidates`) a field ``occluded`` is added: 1 where a finger or the palm
    reaches into space the camera did not see; it does not change ``collision_free`` or
    ``s_geo``.
    """
    cfg = check_inputs(cloud, gripper, config)
    view = check_viewpoint(viewpoint)
    _check_grasps(grasps)
    if len(grasps) == 0:
        return grasps.with_fields(**{k: np.zeros(0) for k in EVALUATION_FIELDS})
    R = np.asarray(grasps.rotations, dtype=np.float64)
    t = np.asarray(grasps.translations, dtype=np.float64)
    w = np.asarray(grasps.widths, dtype=np.float64)
    with threadpool_limits(limits=1, user_api="blas"):  # thin products: see sample_candidates
        scene = prepare_scene(cloud, cfg, gripper, view)
        ins = inspect_chunked(scene, R, t, w, gripper, cfg, widen=False, score_all=True)
    free = ins.free & ~(w > gripper.max_width + 1e-9)
    terms = score_terms(R, t, ins, scene)
    scores = np.where(free, s_geo(terms, cfg), 0.0)
    out = grasps.with_fields(s_geo=scores, collision_free=free.astype(np.float64), **terms)
    if scene.seen is not None:
        hidden = hidden_frames(scene.seen, R, t, np.minimum(w, gripper.max_width), gripper, cfg)
        out = out.with_fields(occluded=hidden.astype(np.float64))
    return out


def fit_grasps(
    cloud: FeatureCloud,
    grasps: GraspSet,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    config: SamplerConfig | None = None,
) -> GraspSet:
    """Fit each grasp's jaws to ``cloud`` the way the sampler fits its own: the centre moves
    along the closing axis to the middle of the run of points between the pads around it, and
    the opening becomes that run's extent + ``width_margin``. Orientation and the position
    along the approach stay.

    Returns the grasps in input order with a field ``fitted`` (1 where fitted; 0 where the run
    is empty or wider than the gripper opens -- those keep their pose and width). Score the
    result with :func:`evaluate_grasps`.
    """
    cfg = check_inputs(cloud, gripper, config)
    _check_grasps(grasps)
    if len(grasps) == 0:
        return grasps.with_fields(fitted=np.zeros(0))
    R = np.asarray(grasps.rotations, dtype=np.float64)
    t = np.asarray(grasps.translations, dtype=np.float64)
    centres = t.copy()
    widths = np.asarray(grasps.widths, dtype=np.float64).copy()
    fitted = np.zeros(len(R), dtype=bool)
    with threadpool_limits(limits=1, user_api="blas"):
        scene = prepare_scene(cloud, cfg, gripper, None)
        for sl in chunks(len(R), len(scene.collide), cfg.chunk_entries):
            near = NearPoints.build(
                scene.collide, R[sl], t[sl], z_reach(gripper, cfg), reach(gripper, cfg)
            )
            shift, width, ok = fit_jaws(near, gripper, cfg)
            centres[sl] = np.where(ok[:, None], t[sl] + shift[:, None] * R[sl, :, 1], t[sl])
            widths[sl] = np.where(ok, width, widths[sl])
            fitted[sl] = ok
    out = GraspSet(R, centres, widths, dict(grasps.fields))
    return out.with_fields(fitted=fitted.astype(np.float64))
