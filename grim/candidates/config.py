"""The sampler's settings (:class:`SamplerConfig`) and the names of its kinds and fields.

One frozen record, checked once when it is built, so every stage can trust its values. The
fields are grouped by the stage that reads them; lengths are metres, angles degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from grim.errors import InputError

HypothesisKind = Literal["contact_pair", "normal_approach", "single_contact"]
"""Grasp hypotheses :func:`grim.candidates.sample_candidates` can make."""
HYPOTHESIS_KINDS: tuple[str, ...] = get_args(HypothesisKind)

GRASP_KINDS: tuple[str, ...] = (*HYPOTHESIS_KINDS, "transferred", "local")
"""Names of the ``kind`` field's codes: ``GRASP_KINDS[int(kind)]``. ``"transferred"`` marks the
transferred grasp ``G_S`` that :class:`grim.pipeline.Grim` may add to sampled candidates;
``"local"`` a perturbation of ``G_S`` fitted to the scene
(:func:`grim.candidates.local_candidates`)."""

SCORE_FIELDS: tuple[str, ...] = (
    "s_geo",
    "antipodal",
    "support",
    "points_between",
    "clearance",
    "outside",
    "contact_distance",
    "one_sided",
)
"""Per-grasp fields computed by the shared scorer (:func:`evaluate_grasps` and the sampler)."""

SAMPLER_FIELDS: tuple[str, ...] = (*SCORE_FIELDS, "kind")
"""Per-grasp fields of a :func:`sample_candidates` result (see :func:`sample_candidates`)."""

EVALUATION_FIELDS: tuple[str, ...] = (*SCORE_FIELDS, "collision_free")
"""Per-grasp fields :func:`evaluate_grasps` adds (see :func:`evaluate_grasps`)."""


@dataclass(frozen=True, kw_only=True)
class SamplerConfig:
    """Settings of :func:`sample_candidates`, :func:`evaluate_grasps` and :func:`fit_grasps`
    (the method: :mod:`grim.candidates`). Lengths in metres, angles in degrees; keyword-only.

    Attributes:
        hypotheses: which kinds of grasp hypotheses to make, a non-empty subset of
            :data:`HYPOTHESIS_KINDS`; ``None`` (default): contact pairs, and with a known
            viewpoint also the one-face kinds (on complete clouds the one-face kinds displace
            better contact pairs, and without a viewpoint their fingers often reach into the
            unseen back of a single view: ``docs/benchmarks/sampler.md``).
        estimate_viewpoint: without a given viewpoint, estimate the camera of a cloud that
            looks like one depth view (:func:`grim.candidates.estimate_viewpoint`) and sample
            it as if that camera had been given; complete and fused clouds are left as they
            are (no camera is found for them).

        max_sample_points: seeds and contact partners come from at most this many points (a
            seeded random subset).
        voxel_size: voxel of the collision cloud (one point kept per voxel).
        max_collision_points: the collision voxel grows (x1.25 steps) until at most this many
            points remain.
        coarse_voxel: voxel of the subset used for the first, collision-only pass of contact
            pairs (its hits are real hits; the survivors are checked on the collision cloud).
        normal_radius: neighbourhood radius for normal estimation (when the cloud has none)
            and for the density estimate of the support term.
        normal_max_nn: at most this many neighbours for normal estimation.

        max_normal_angle_deg: friction-cone half-angle: contact pairs need both normals within
            it of the contact line (sign-agnostic); the ``antipodal`` score reaches 0 there.
        min_contact_distance: contacts closer than this are not a pair.
        partners_per_seed: contact partners kept per seed point.
        n_rolls: approach directions about the closing axis per contact pair, evenly spaced
            over 360°.
        roll_jitter: turn each hypothesis' roll set by a seeded random part of a step.
        depths: grasp-centre offsets along the approach (deeper grasps for positive values)
            of contact pairs and single contacts; every roll is tried at every depth.

        approach_rolls: closing directions per ``normal_approach`` seed, evenly spaced over
            180° in the tangent plane.
        approach_depths: how far past the seed point (along the approach, into the object)
            the centre of a ``normal_approach`` grasp lies; each is tried.
        view_tilts_deg: with a known viewpoint, ``normal_approach`` grasps approach along the
            camera ray through the seed turned by each of these angles towards ``-n`` (at most
            to ``-n``); without one, along ``-n``.
        single_contact_rolls: approach directions per ``single_contact`` seed, evenly
            spaced about the closing axis over 360°.

        width_margin: the jaws open this much beyond what they hold (``width_margin / 2`` of
            clearance each side): contact pairs start at the contact distance + this and widen
            (by at most half of it) until every point between the pads clears them by half of
            it; fitted jaws get exactly that clearance. Frames needing more than the gripper's
            maximum opening are dropped.
        fit_bin: bin of the closing-axis histogram that fits the jaws.
        contact_gap: a pad whose nearest point between the pads is farther than this has an
            unseen contact.
        contact_radius: contacts are points between the pads within this of the closing
            line through the grasp centre.
        contact_band: the contacts of a side are those within this of the outermost one.
        unseen_contact_weight: ``antipodal`` of a grasp with one unseen contact is the seen
            contact's term times this (in [0, 1]).

        view_cell: with a known viewpoint, the camera's depth map of the cloud has cells this
            wide at the cloud's centroid.
        occlusion_tolerance: a gripper point more than this behind the nearest seen surface
            along its camera ray lies in unseen space.
        view_inset: the free-space test samples the fingers from this far inside their inner
            faces (a pad grazing a seen edge is not in the edge's shadow).

        seed_spacing: each sweep takes its seeds spread out: one per voxel of this size
            first (in seeded random order), then a second per voxel, and so on.
        seeds_per_round: seed points per round.
        passes: at most this many sweeps over all sample points as seeds for contact pairs (a
            later sweep draws fresh partners and rolls); the one-face kinds use the first.
        oversample: run NMS once ``oversample · n_candidates`` grasps are collision-free.

        min_points_between: fewest collision-cloud points inside the closing region.
        collision_margin: no collision-cloud point may come this close to a finger or the
            palm (points between the pads excepted): it absorbs the voxel thinning and scan
            noise, so the full-resolution cloud stays out of the boxes too.

        clearance_cap: clearance at or beyond this counts as full (score 1).
        w_antipodal, w_support, w_clearance, w_outside: weights of the four score terms
            (non-negative, summing to 1): antipodal (the contact term); support
            ``min(1, points between the pads / a full pad's worth at the collision cloud's
            density)``; clearance ``min(1, clearance / clearance_cap)``; outside ``(1 + cos)/2``
            of the angle between the approach and the direction from the grasp centre towards
            the centroid.
        nms_distance: NMS suppresses a grasp within this distance ...
        nms_angle_deg: ... and this rotation angle of a better kept grasp (0 = no NMS).

        chunk_entries: frames x points evaluated at once (memory / speed trade-off).
    """

    hypotheses: tuple[str, ...] | None = None
    estimate_viewpoint: bool = True
    # cloud preparation
    max_sample_points: int = 2048
    voxel_size: float = 0.0025
    max_collision_points: int = 8192
    coarse_voxel: float = 0.008
    normal_radius: float = 0.012
    normal_max_nn: int = 80
    # contact pairs
    max_normal_angle_deg: float = 25.0
    min_contact_distance: float = 0.002
    partners_per_seed: int = 2
    n_rolls: int = 12
    roll_jitter: bool = True
    depths: tuple[float, ...] = (0.0,)
    # one-face hypotheses
    approach_rolls: int = 6
    approach_depths: tuple[float, ...] = (0.01, 0.02)
    view_tilts_deg: tuple[float, ...] = (0.0, 20.0)
    single_contact_rolls: int = 6
    # jaw fitting and contacts
    width_margin: float = 0.004
    fit_bin: float = 0.001
    contact_gap: float = 0.005
    contact_band: float = 0.003
    contact_radius: float = 0.003
    unseen_contact_weight: float = 0.5
    # seen space (with a viewpoint)
    view_cell: float = 0.002
    occlusion_tolerance: float = 0.01
    view_inset: float = 0.001
    # rounds of seeds
    seed_spacing: float = 0.01
    seeds_per_round: int = 256
    passes: int = 2
    oversample: float = 2.0
    # collision
    min_points_between: int = 5
    collision_margin: float = 0.0
    # score and NMS
    clearance_cap: float = 0.01
    w_antipodal: float = 0.4
    w_support: float = 0.3
    w_clearance: float = 0.2
    w_outside: float = 0.1
    nms_distance: float = 0.005
    nms_angle_deg: float = 15.0
    # memory
    chunk_entries: int = 1 << 18

    def __post_init__(self) -> None:
        if not isinstance(self.estimate_viewpoint, bool):
            raise InputError(
                "SamplerConfig.estimate_viewpoint: must be True or False, "
                f"got {self.estimate_viewpoint!r}"
            )
        if self.hypotheses is not None:
            object.__setattr__(self, "hypotheses", _checked_hypotheses(self.hypotheses))
        for name, positive in _NUMBERS:
            _check_number(self, name, positive=positive)
        if self.unseen_contact_weight > 1:
            raise InputError(
                "SamplerConfig.unseen_contact_weight: must lie in [0, 1], "
                f"got {self.unseen_contact_weight!r}"
            )
        for name in _COUNTS:
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise InputError(f"SamplerConfig.{name}: must be an integer >= 1, got {val!r}")
        if self.max_normal_angle_deg >= 90:
            raise InputError("SamplerConfig.max_normal_angle_deg: must be below 90")
        for name in _NUMBER_TUPLES:
            object.__setattr__(self, name, _checked_numbers(name, getattr(self, name)))
        total = self.w_antipodal + self.w_support + self.w_clearance + self.w_outside
        if abs(total - 1.0) > 1e-6:
            raise InputError(
                "SamplerConfig: w_antipodal + w_support + w_clearance + w_outside must sum "
                f"to 1 (so s_geo stays in [0, 1]), got {total:.6g}"
            )

    def active_hypotheses(self, has_viewpoint: bool) -> tuple[str, ...]:
        """The kinds used: ``hypotheses``, or by default contact pairs -- and, when the
        viewpoint is known, also ``normal_approach`` and ``single_contact``."""
        if self.hypotheses is not None:
            return self.hypotheses
        return HYPOTHESIS_KINDS if has_viewpoint else ("contact_pair",)


_NUMBERS: tuple[tuple[str, bool], ...] = (
    ("voxel_size", True),
    ("coarse_voxel", True),
    ("normal_radius", True),
    ("max_normal_angle_deg", True),
    ("clearance_cap", True),
    ("oversample", True),
    ("fit_bin", True),
    ("contact_gap", True),
    ("contact_band", True),
    ("contact_radius", True),
    ("view_cell", True),
    ("occlusion_tolerance", False),
    ("view_inset", False),
    ("seed_spacing", True),
    ("min_contact_distance", False),
    ("width_margin", False),
    ("nms_distance", False),
    ("nms_angle_deg", False),
    ("collision_margin", False),
    ("unseen_contact_weight", False),
    ("w_antipodal", False),
    ("w_support", False),
    ("w_clearance", False),
    ("w_outside", False),
)
"""Real-valued fields, in checking order, and whether each must be > 0 (else >= 0)."""

_COUNTS: tuple[str, ...] = (
    "max_sample_points",
    "max_collision_points",
    "normal_max_nn",
    "n_rolls",
    "approach_rolls",
    "single_contact_rolls",
    "partners_per_seed",
    "seeds_per_round",
    "passes",
    "min_points_between",
    "chunk_entries",
)
"""Integer fields that must be >= 1."""

_NUMBER_TUPLES: tuple[str, ...] = ("depths", "approach_depths", "view_tilts_deg")
"""Fields holding a non-empty tuple of finite numbers."""


def _is_number(val: object) -> bool:
    return isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val)


def _check_number(cfg: SamplerConfig, name: str, *, positive: bool) -> None:
    val = getattr(cfg, name)
    if not (_is_number(val) and (val > 0 if positive else val >= 0)):
        what = "a positive number" if positive else "a number >= 0"
        raise InputError(f"SamplerConfig.{name}: must be {what}, got {val!r}")


def _checked_hypotheses(kinds: object) -> tuple[str, ...]:
    if isinstance(kinds, str) or not isinstance(kinds, tuple | list) or not kinds:
        raise InputError(
            "SamplerConfig.hypotheses: need a non-empty tuple of "
            f"{', '.join(HYPOTHESIS_KINDS)}; got {kinds!r}"
        )
    bad = [k for k in kinds if k not in HYPOTHESIS_KINDS]
    if bad:
        raise InputError(f"SamplerConfig.hypotheses: {bad} not among {', '.join(HYPOTHESIS_KINDS)}")
    return tuple(dict.fromkeys(kinds))


def _checked_numbers(name: str, vals: object) -> tuple[float, ...]:
    if (
        isinstance(vals, str)
        or not isinstance(vals, tuple | list)
        or not vals
        or not all(_is_number(d) for d in vals)
    ):
        raise InputError(f"SamplerConfig.{name}: need finite numbers, got {vals!r}")
    return tuple(float(d) for d in vals)


DEFAULT_SAMPLER_CONFIG = SamplerConfig()
"""The defaults, shared by every call that passes no config."""
