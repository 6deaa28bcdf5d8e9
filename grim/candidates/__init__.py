"""Candidate grasps: an "AnyGrasp-style" geometric sampler, a scorer for any grasp, and
external candidates.

GRIM re-ranks a set of task-agnostic, geometrically stable grasps on the scene object (the
paper uses AnyGrasp, a licensed binary with no CPU build). :func:`sample_candidates` is a
geometric stand-in that runs anywhere, made for the clouds GRIM meets: single-view partial
scans, where the back of the object (the far side of a handle, the inside of a wall) is not
seen. Its stages, one module each:

1. **Clouds** (:mod:`~grim.candidates.prepare`): seed points, a collision cloud, normals.
2. **Hypotheses** (:mod:`~grim.candidates.hypotheses`): gripper frames from antipodal
   contact pairs and, for a single view (``viewpoint`` given, or estimated from the cloud by
   :mod:`~grim.candidates.viewpoint`), from one seen face.
3. **Jaw fitting, collision, contacts** (:mod:`~grim.candidates.contacts`, with the points
   near each frame from :mod:`~grim.candidates.near`, and :mod:`~grim.candidates.seen_space`
   keeping one-face grasps out of space the camera did not see).
4. **Score and diversity** (:mod:`~grim.candidates.scoring`): ``s_geo`` in [0, 1], then
   greedy non-maximum suppression.
5. **Rounds** (:mod:`~grim.candidates.sampler`): seeds in rounds until enough survive.

:func:`evaluate_grasps` and :func:`fit_grasps` apply steps 3-4 to any grasp. External
candidates (graspnet rows, 4x4 arrays in any supported convention) become a
:class:`~grim.types.GraspSet` through :func:`candidates_from_poses` /
:func:`candidates_from_graspnet_rows` (or :func:`candidates_from_set` for a set loaded by
:func:`grim.io.load_grasps`). Measurements: ``docs/benchmarks/sampler.md``.
"""

from grim.candidates.config import (
    DEFAULT_SAMPLER_CONFIG,
    EVALUATION_FIELDS,
    GRASP_KINDS,
    HYPOTHESIS_KINDS,
    SAMPLER_FIELDS,
    SCORE_FIELDS,
    HypothesisKind,
    SamplerConfig,
)
from grim.candidates.evaluate import evaluate_grasps, fit_grasps
from grim.candidates.formats import (
    POSE_FORMATS,
    PoseFormat,
    candidates_from_graspnet_rows,
    candidates_from_poses,
    candidates_from_set,
)
from grim.candidates.local import LocalCandidates, LocalConfig, local_candidates
from grim.candidates.sampler import sample_candidates, sample_candidates_with_view
from grim.candidates.scoring import symmetric_rotation_angle
from grim.candidates.viewpoint import ViewpointEstimate, estimate_viewpoint
from grim.geometry import estimate_normals

__all__ = [
    "DEFAULT_SAMPLER_CONFIG",
    "EVALUATION_FIELDS",
    "GRASP_KINDS",
    "HYPOTHESIS_KINDS",
    "POSE_FORMATS",
    "SAMPLER_FIELDS",
    "SCORE_FIELDS",
    "HypothesisKind",
    "LocalCandidates",
    "LocalConfig",
    "PoseFormat",
    "SamplerConfig",
    "ViewpointEstimate",
    "candidates_from_graspnet_rows",
    "candidates_from_poses",
    "candidates_from_set",
    "estimate_normals",
    "estimate_viewpoint",
    "evaluate_grasps",
    "fit_grasps",
    "local_candidates",
    "sample_candidates",
    "sample_candidates_with_view",
    "symmetric_rotation_angle",
]
