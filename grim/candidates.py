"""Candidate grasps: an "AnyGrasp-style" geometric sampler, a scorer for any grasp, and
external candidates.

GRIM re-ranks a set of task-agnostic, geometrically stable grasps on the scene object
(the paper uses AnyGrasp, a licensed binary with no CPU build). :func:`sample_candidates` is a
geometric stand-in that runs anywhere, made for the clouds GRIM meets: single-view partial
scans, where the back of the object (the far side of a handle, the inside of a wall) is not
seen.

1. **Clouds.** Seed points (and contact partners) are a seeded random subset of at most
   ``max_sample_points`` points (random, not voxel, thinning keeps both faces of a thin wall
   such as a mug's rim). Collisions and scores use a voxel-thinned copy of the whole cloud
   (``voxel_size``, grown until at most ``max_collision_points`` remain) with its own normals,
   and first, for contact pairs, a coarser one (``coarse_voxel``). Normals come from the
   cloud, or are estimated with open3d (hybrid radius / k search) and oriented away from the
   centroid.
2. **Hypotheses** (``hypotheses``), each a gripper frame near a seed point ``p`` with normal
   ``n``:

   * ``"contact_pair"`` -- antipodal pairs: every point within the gripper's opening is a
     possible partner; a pair is antipodal when both normals lie within
     ``max_normal_angle_deg`` (the friction cone) of the line joining the contacts
     (sign-agnostic ``|n·u|``). Each seed keeps ``partners_per_seed`` partners drawn with
     probability ∝ antipodality / distance² (Gumbel top-k). The closing axis is the contact
     line, the centre their midpoint; ``n_rolls`` approaches about the closing axis (starting
     towards the centroid, seeded jitter) at each of ``depths``. Needs both faces seen.
   * ``"normal_approach"`` -- approach along ``-n`` (towards the seen surface, from where it
     was seen), the centre ``approach_depths`` past ``p``, ``approach_rolls`` closing
     directions in the tangent plane (over 180°, the jaw is symmetric). The jaws are then
     *fitted* (below) across whatever is seen between them: a handle or rim seen from one side
     is grasped across its seen width. Needs one face seen.
   * ``"single_contact"`` -- the closing line along ``n`` through ``p`` (the seen contact),
     ``n_rolls`` approaches about it. The far side is not seen: it is inferred as the larger of
     the seen extent along the line and the *local thickness* of the structure at ``p`` (the
     narrowest seen width of its ``"normal_approach"`` fits, i.e. a round cross-section is
     assumed); seeds where the structure is not bounded within the opening (a wall, a face)
     make none. Weakest evidence: scored with ``unseen_contact_weight``.

3. **Fitting the jaws** (``normal_approach``, ``single_contact``, and :func:`fit_grasps`): the
   cloud between the finger planes (the pad column: finger ``x`` range and breadth) is binned
   along the closing axis (``fit_bin``); from the centre the run of points stops at the first
   gap wide enough for a finger (its thickness + clearance). The centre moves to the middle of
   that run and the opening to its extent + ``width_margin`` (``width_margin / 2`` of clearance
   each side); a run wider than the gripper opens is dropped.
4. **Collision and support** (all kinds, and :func:`evaluate_grasps`): for every frame the
   cloud is expressed in the gripper frame (one ``(3K, 3) @ (3, N)`` product for all frames).
   A grasp is kept when no point lies in (or within ``collision_margin`` of) a finger or palm
   box of :meth:`GripperModel.boxes` and at least ``min_points_between`` lie in
   :meth:`GripperModel.closing_region`. For contact pairs the opening starts at the contact
   distance + ``width_margin`` and widens (by at most ``width_margin / 2``) so the farthest
   point between the pads clears them by ``width_margin / 2``; a coarse subset is tested first
   for hits that hold whatever the widening.

   **Seen space** (one-face kinds, when the ``viewpoint`` -- the camera centre of a single
   RGB-D view -- is given): the cloud is z-buffered from the camera (cells of ``view_cell``);
   a frame is dropped when a point sampled in a finger or the palm lies more than
   ``occlusion_tolerance`` behind the nearest seen surface along its camera ray, i.e. in
   space the camera did not see (the object's unseen back may be there). Normals are turned
   to face the camera. Contact pairs are not tested so: both of their contacts are seen, and
   on rendered single views of the ACRONYM mug, testing them too removed mostly grasps that
   succeed in simulation (P@50 0.68 -> 0.14), while for the one-face kinds it is what keeps them clear of
   the unseen object (real 018_mug view 0: 40% -> 85% free of the fused scan).
5. **Score** (the same function for every kind and for :func:`evaluate_grasps`, so a grasp
   from anywhere gets a comparable ``s_geo``): the *contacts* are the points between the pads
   within ``contact_radius`` of the closing line through the grasp centre, within
   ``contact_band`` of the outermost such point on each side (for a contact pair: the two
   contacts); a side whose outermost one is farther than ``contact_gap`` from its pad (or that
   has none) is *unseen*. ``antipodal`` = ``1 - worst contact angle / cone`` (the angle between
   the contacts' mean ``|normal·closing|`` and the closing axis), times
   ``unseen_contact_weight`` when one side is unseen (0 when both are). (Contacts over the
   whole pad instead of the closing line ranked worse: ACRONYM P@200 0.63 against 0.76.)
   ``s_geo = w_antipodal·antipodal + w_support·support + w_clearance·clearance +
   w_outside·outside``, each term in [0, 1] (see :class:`SamplerConfig`), so ``s_geo`` lies in
   [0, 1].
6. **Diversity.** Greedy non-maximum suppression in ``s_geo`` order: a grasp is dropped when a
   better kept one is within ``nms_distance`` *and* ``nms_angle_deg`` (rotation angle, with the
   jaw's 180° symmetry about the approach axis).

Seeds (spread out: one per ``seed_spacing`` voxel first) are processed in rounds until
``oversample · n_candidates`` grasps survive (then NMS; more rounds if NMS leaves too few), so
easy objects stop early. Contact pairs go first, with that rule of their own (``passes``
sweeps, re-drawing partners); the one-face kinds then add at least one round, over the first
sweep only, until enough survive. Everything is seeded and deterministic: the same cloud,
arguments and seed give the same grasps.

Measured (``benchmarks/bench_sampler.py``): on the real 018_mug view 0 with its camera, 500
candidates (85% free of the fused scan at 2 mm) where contact pairs alone give 4-10; on the
example scenes' targets 500 each (contact pairs alone: 7-40 on the hammer, pitcher and drill),
84-100% collision-free against the full YCB mesh where the one-face kinds fill the set, and
as low as 42% (knife) / 60% (mug) where contact pairs fill it -- pairs keep the unseen-side
collisions they always had; on complete and rendered single-view ACRONYM mugs the same
precision as contact pairs alone.

External candidates (graspnet rows, 4x4 arrays in any supported convention) become a
:class:`GraspSet` through :func:`candidates_from_poses` / :func:`candidates_from_graspnet_rows`
(or :func:`candidates_from_set` for a set already loaded by :func:`grim.io.load_grasps`); they
carry ``s_geo`` only when the source gave a quality -- or score them on the scene with
:func:`evaluate_grasps`.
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

HypothesisKind = Literal["contact_pair", "normal_approach", "single_contact"]
"""Grasp hypotheses :func:`sample_candidates` can make (module docstring, step 2)."""
HYPOTHESIS_KINDS: tuple[str, ...] = get_args(HypothesisKind)

GRASP_KINDS: tuple[str, ...] = (*HYPOTHESIS_KINDS, "transferred")
"""Names of the ``kind`` field's codes: ``GRASP_KINDS[int(kind)]``. ``"transferred"`` marks the
transferred grasp ``G_S`` that :class:`grim.pipeline.Grim` may add to sampled candidates."""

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


def _is_number(val: object) -> bool:
    return isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val)


@dataclass(frozen=True)
class SamplerConfig:
    """Settings of :func:`sample_candidates` and :func:`evaluate_grasps`. Lengths in metres,
    angles in degrees.

    Attributes:
        hypotheses: which kinds of grasp hypotheses to make, a non-empty subset of
            :data:`HYPOTHESIS_KINDS` (module docstring, step 2); ``None`` (default): contact
            pairs, and with a known viewpoint also the one-face kinds (measured: on complete
            clouds the one-face kinds displace better contact pairs, and without a viewpoint
            their fingers often reach into the unseen back of a single view).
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
        width_margin: the jaws open this much beyond what they hold (``width_margin / 2`` of
            clearance each side): contact pairs start at the contact distance + this and widen
            (by at most half of it) until every point between the pads clears them by half of
            it; fitted jaws get exactly that clearance. Frames needing more than the gripper's
            maximum opening are dropped.
        n_rolls: approach directions about the closing axis per contact pair, evenly spaced
            over 360°.
        roll_jitter: turn each hypothesis' roll set by a seeded random part of a step.
        depths: grasp-centre offsets along the approach (deeper grasps for positive values)
            of contact pairs and single contacts; every roll is tried at every depth.
        approach_rolls: closing directions per ``normal_approach`` seed, evenly spaced over
            180° in the tangent plane.
        approach_depths: how far past the seed point (along the approach, into the object)
            the centre of a ``normal_approach`` grasp lies; each is tried.
        fit_bin: bin of the closing-axis histogram that fits the jaws.
        contact_gap: a pad whose nearest point between the pads is farther than this has an
            unseen contact.
        contact_radius: contacts are points between the pads within this of the closing
            line through the grasp centre.
        contact_band: the contacts of a side are those within this of the outermost one.
        unseen_contact_weight: ``antipodal`` of a grasp with one unseen contact is the seen
            contact's term times this (in [0, 1]).
        view_cell: with a known viewpoint, the camera's depth map of the cloud has cells this
            wide at the cloud's centroid (module docstring, step 4).
        occlusion_tolerance: a gripper point more than this behind the nearest seen surface
            along its camera ray lies in unseen space.
        view_tilts_deg: with a known viewpoint, ``normal_approach`` grasps approach along the
            camera ray through the seed turned by each of these angles towards ``-n`` (at most
            to ``-n``); without one, along ``-n``.
        single_contact_rolls: approach directions per ``single_contact`` seed, evenly
            spaced about the closing axis over 360°.
        view_inset: the free-space test samples the fingers from this far inside their inner
            faces (a pad grazing a seen edge is not in the edge's shadow).
        seed_spacing: each sweep takes its seeds spread out: one per voxel of this size
            first (in seeded random order), then a second per voxel, and so on.
        partners_per_seed: contact partners kept per seed point.
        seeds_per_round: seed points per round.
        passes: at most this many sweeps over all sample points as seeds for contact pairs (a
            later sweep draws fresh partners and rolls); the one-face kinds use the first.
        oversample: run NMS once ``oversample · n_candidates`` grasps are collision-free.
        min_points_between: fewest collision-cloud points inside the closing region.
        collision_margin: no collision-cloud point may come this close to a finger or the
            palm (points between the pads excepted): it absorbs the voxel thinning and scan
            noise, so the full-resolution cloud stays out of the boxes too.
        clearance_cap: clearance at or beyond this counts as full (score 1).
        nms_distance: NMS suppresses a grasp within this distance ...
        nms_angle_deg: ... and this rotation angle of a better kept grasp (0 = no NMS).
        w_antipodal, w_support, w_clearance, w_outside: weights of the four score terms
            (non-negative, summing to 1): antipodal (module docstring, step 5); support
            ``min(1, points between the pads / a full pad's worth at the collision cloud's
            density)``; clearance ``min(1, clearance / clearance_cap)``; outside ``(1 + cos)/2``
            of the angle between the approach and the direction from the grasp centre towards
            the centroid.
        chunk_entries: frames x points evaluated at once (memory / speed trade-off).
    """

    hypotheses: tuple[str, ...] | None = None
    max_sample_points: int = 2048
    voxel_size: float = 0.0025
    max_collision_points: int = 8192
    coarse_voxel: float = 0.008
    normal_radius: float = 0.012
    normal_max_nn: int = 80
    max_normal_angle_deg: float = 25.0
    min_contact_distance: float = 0.002
    width_margin: float = 0.004
    n_rolls: int = 12
    roll_jitter: bool = True
    depths: tuple[float, ...] = (0.0,)
    approach_rolls: int = 6
    approach_depths: tuple[float, ...] = (0.01, 0.02)
    fit_bin: float = 0.001
    contact_gap: float = 0.005
    contact_band: float = 0.003
    contact_radius: float = 0.003
    unseen_contact_weight: float = 0.5
    view_cell: float = 0.002
    occlusion_tolerance: float = 0.01
    view_inset: float = 0.001
    view_tilts_deg: tuple[float, ...] = (0.0, 20.0)
    single_contact_rolls: int = 6
    seed_spacing: float = 0.01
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
            ok = _is_number(val) and (val > 0 if positive else val >= 0)
            if not ok:
                what = "a positive number" if positive else "a number >= 0"
                raise InputError(f"SamplerConfig.{name}: must be {what}, got {val!r}")

        kinds = self.hypotheses
        if kinds is None:
            pass
        elif isinstance(kinds, str) or not isinstance(kinds, tuple | list) or not kinds:
            raise InputError(
                "SamplerConfig.hypotheses: need a non-empty tuple of "
                f"{', '.join(HYPOTHESIS_KINDS)}; got {kinds!r}"
            )
        else:
            bad = [k for k in kinds if k not in HYPOTHESIS_KINDS]
            if bad:
                raise InputError(
                    f"SamplerConfig.hypotheses: {bad} not among {', '.join(HYPOTHESIS_KINDS)}"
                )
            object.__setattr__(self, "hypotheses", tuple(dict.fromkeys(kinds)))
        for name in ("voxel_size", "coarse_voxel", "normal_radius", "max_normal_angle_deg"):
            number(name, positive=True)
        for name in (
            "clearance_cap",
            "oversample",
            "fit_bin",
            "contact_gap",
            "contact_band",
            "contact_radius",
        ):
            number(name, positive=True)
        for name in ("view_cell", "occlusion_tolerance", "view_inset", "seed_spacing"):
            number(name, positive=name in ("view_cell", "seed_spacing"))
        for name in ("min_contact_distance", "width_margin", "nms_distance", "nms_angle_deg"):
            number(name, positive=False)
        for name in ("collision_margin", "unseen_contact_weight"):
            number(name, positive=False)
        for name in ("w_antipodal", "w_support", "w_clearance", "w_outside"):
            number(name, positive=False)
        if self.unseen_contact_weight > 1:
            raise InputError(
                "SamplerConfig.unseen_contact_weight: must lie in [0, 1], "
                f"got {self.unseen_contact_weight!r}"
            )
        for name in (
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
        ):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise InputError(f"SamplerConfig.{name}: must be an integer >= 1, got {val!r}")
        if self.max_normal_angle_deg >= 90:
            raise InputError("SamplerConfig.max_normal_angle_deg: must be below 90")
        for name in ("depths", "approach_depths", "view_tilts_deg"):
            vals = getattr(self, name)
            if (
                isinstance(vals, str)
                or not isinstance(vals, tuple | list)
                or not vals
                or not all(_is_number(d) for d in vals)
            ):
                raise InputError(f"SamplerConfig.{name}: need finite numbers, got {vals!r}")
            object.__setattr__(self, name, tuple(float(d) for d in vals))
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


def _unit_normals(normals: np.ndarray) -> np.ndarray:
    nrm = normals.astype(np.float64)
    norm = np.linalg.norm(nrm, axis=1, keepdims=True)
    if np.any(norm < 1e-6):
        raise InputError("cloud.normals: contains zero-length normals")
    return nrm / norm


@dataclass(frozen=True)
class _View:
    """What the camera saw: the nearest depth of the cloud per image cell (a z-buffer of the
    collision cloud from the viewpoint, cells of ``view_cell`` metres at the cloud's centroid).

    Space behind a seen surface (farther along a camera ray than the nearest point of its cell
    by more than ``occlusion_tolerance``) is unknown: the object may be there. One-cell holes
    (a cell empty between two occupied ones) are filled; beyond the silhouette is free.
    """

    camera: np.ndarray  # (3,) float64 camera centre, cloud frame
    axes: np.ndarray  # (3, 3) rows: image u, image v, optical axis
    pitch: float  # image-plane units (tangent) per cell
    lo: np.ndarray  # (2,) int64, cell index of front[0, 0]
    front: np.ndarray  # (H, W) float32 nearest depth per cell, inf where nothing was seen

    @classmethod
    def build(
        cls, points: np.ndarray, camera: np.ndarray, centroid: np.ndarray, cfg: SamplerConfig
    ) -> _View:
        axis = centroid - camera
        dist = float(np.linalg.norm(axis))
        if dist < 1e-6:
            raise InputError("viewpoint: the camera sits at the cloud's centroid")
        axis = axis / dist
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(axis, helper)
        u /= np.linalg.norm(u)
        axes = np.stack([u, np.cross(axis, u), axis])
        pitch = cfg.view_cell / dist
        cells, depth = cls._project(points, camera, axes, pitch)
        if np.any(depth <= 1e-6):
            raise InputError("viewpoint: part of the cloud lies behind the camera")
        lo = cells.min(axis=0) - 1
        shape = tuple(cells.max(axis=0) - lo + 2)
        front = np.full(shape, np.inf, dtype=np.float32)
        np.minimum.at(front, (cells[:, 0] - lo[0], cells[:, 1] - lo[1]), depth.astype(np.float32))
        seen = np.isfinite(front)
        filled = front.copy()
        for ax in (0, 1):  # one-cell holes between two seen cells
            a, b = np.roll(front, 1, axis=ax), np.roll(front, -1, axis=ax)
            hole = ~seen & np.isfinite(a) & np.isfinite(b)
            filled[hole] = np.minimum(filled[hole], np.minimum(a, b)[hole])
        return cls(np.asarray(camera, dtype=np.float64), axes, pitch, lo, filled)

    @staticmethod
    def _project(
        points: np.ndarray, camera: np.ndarray, axes: np.ndarray, pitch: float
    ) -> tuple[np.ndarray, np.ndarray]:
        local = (points - camera) @ axes.T
        depth = local[:, 2]
        safe = np.where(depth > 1e-6, depth, 1e-6)
        cells = np.floor(local[:, :2] / safe[:, None] / pitch).astype(np.int64)
        return cells, depth

    def hidden(self, points: np.ndarray, tolerance: float) -> np.ndarray:
        """``(M,)`` True where a point lies in space the camera could not see."""
        cells, depth = self._project(points, self.camera, self.axes, self.pitch)
        idx = cells - self.lo
        inside = np.all((idx >= 0) & (idx < np.asarray(self.front.shape)), axis=1)
        out = np.zeros(len(points), dtype=bool)
        k = np.flatnonzero(inside)
        out[k] = depth[k] > self.front[idx[k, 0], idx[k, 1]] + tolerance
        return out


def _gripper_samples(gripper: GripperModel, cfg: SamplerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Points filling the fingers and the palm, in the gripper frame at opening 0, and the
    sign of each one's closing-axis offset by half the opening (fingers +-1, palm 0):
    ``point(w) = base + sign · (0, w/2, 0)``. The fingers' inner layer is inset by
    ``view_inset`` (a finger grazing a seen edge stays clear of the edge's shadow)."""
    th, inset = gripper.finger_thickness, min(cfg.view_inset, gripper.finger_thickness)
    fx = np.linspace(gripper.finger_base_x, gripper.finger_tip_beyond_centre, 6)
    fy = np.linspace(inset, th, 3)
    fz = np.linspace(-gripper.finger_breadth / 2, gripper.finger_breadth / 2, 3)
    finger = np.stack(np.meshgrid(fx, fy, fz, indexing="ij"), axis=-1).reshape(-1, 3)
    px = np.linspace(gripper.finger_base_x - gripper.palm_depth, gripper.finger_base_x, 3)
    py = np.linspace(-1.0, 1.0, 5)
    pz = np.linspace(-gripper.palm_breadth / 2, gripper.palm_breadth / 2, 3)
    palm = np.stack(np.meshgrid(px, py, pz, indexing="ij"), axis=-1).reshape(-1, 3)
    # palm y spans +-(w/2 + th): store its y as a fraction, resolved in _hidden_frames
    base = np.concatenate([finger * [1, 1, 1], finger * [1, -1, 1], palm])
    sign = np.concatenate([np.ones(len(finger)), -np.ones(len(finger)), np.full(len(palm), 2.0)])
    return base, sign


def _hidden_frames(
    view: _View,
    R: np.ndarray,
    t: np.ndarray,
    widths: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> np.ndarray:
    """``(K,)`` True where a finger or the palm reaches into space the camera did not see."""
    if len(R) == 0:
        return np.zeros(0, dtype=bool)
    base, sign = _gripper_samples(gripper, cfg)
    half = (widths / 2)[:, None]  # (K, 1)
    y = np.where(sign[None] == 2.0, base[None, :, 1] * (half + gripper.finger_thickness), 0.0)
    y = np.where(np.abs(sign[None]) == 1.0, base[None, :, 1] + sign[None] * half, y)
    local = np.broadcast_to(base[None], (len(R), len(base), 3)).copy()
    local[:, :, 1] = y
    world = np.einsum("kij,ksj->ksi", R, local) + t[:, None, :]
    hidden = view.hidden(world.reshape(-1, 3), cfg.occlusion_tolerance)
    return np.asarray(hidden.reshape(len(R), len(base)).any(axis=1))


@dataclass(frozen=True)
class _Scene:
    """What the collision check and the score see of a cloud: a deterministic function of the
    cloud and the config (so :func:`evaluate_grasps` sees what the sampler saw)."""

    collide: np.ndarray  # (C, 3) float32, voxel-thinned whole cloud
    normals: np.ndarray  # (C, 3) float32 unit normals of ``collide``
    coarse: np.ndarray  # (K, 3) float32, a voxel-thinned subset of ``collide``
    centroid: np.ndarray  # (3,) float64, of ``collide``
    full_pad: float  # collision-cloud points a full pad holds (support = between / this)
    view: _View | None  # the camera's depth map of ``collide``, when the viewpoint is known


@dataclass(frozen=True)
class _Clouds:
    sample: np.ndarray  # (S, 3) float64, seeds and contact candidates
    normals: np.ndarray  # (S, 3) unit
    scene: _Scene


def _prepare_scene(
    cloud: FeatureCloud,
    cfg: SamplerConfig,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
) -> _Scene:
    pts = cloud.points.astype(np.float64)
    voxel = cfg.voxel_size
    keep = _voxel_thin(pts, voxel)
    while len(keep) > cfg.max_collision_points:
        voxel *= 1.25
        keep = _voxel_thin(pts, voxel)
    collide = pts[keep]
    if cloud.normals is not None:
        nrm = _unit_normals(cloud.normals[keep])
    else:
        nrm = estimate_normals(collide, radius=cfg.normal_radius, max_nn=cfg.normal_max_nn)
    coarse = collide[_voxel_thin(collide, max(cfg.coarse_voxel, voxel))]
    r = max(cfg.normal_radius, 2.5 * voxel)
    counts = cKDTree(collide).query_ball_point(collide, r, return_length=True)
    density = float(np.mean(counts)) / (math.pi * r * r)
    full_pad = max(density * gripper.finger_length * gripper.finger_breadth, 1.0)
    centroid = collide.mean(axis=0)
    view = None
    if viewpoint is not None:
        view = _View.build(pts, viewpoint, centroid, cfg)
        nrm = _facing(nrm, collide, viewpoint)
    return _Scene(
        collide.astype(np.float32),
        nrm.astype(np.float32),
        coarse.astype(np.float32),
        centroid,
        full_pad,
        view,
    )


def _prepare_clouds(
    cloud: FeatureCloud,
    cfg: SamplerConfig,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
    rng: np.random.Generator,
) -> _Clouds:
    pts = cloud.points.astype(np.float64)
    pick = np.arange(len(pts))
    if len(pts) > cfg.max_sample_points:
        pick = np.sort(rng.choice(len(pts), size=cfg.max_sample_points, replace=False))
    sample = pts[pick]
    if cloud.normals is not None:
        nrm = _unit_normals(cloud.normals[pick])
    else:
        nrm = estimate_normals(sample, radius=cfg.normal_radius, max_nn=cfg.normal_max_nn)
    if viewpoint is not None:
        nrm = _facing(nrm, sample, viewpoint)
    return _Clouds(sample, nrm, _prepare_scene(cloud, cfg, gripper, viewpoint))


def _facing(normals: np.ndarray, points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Normals turned towards the camera (a seen surface faces it)."""
    away = np.einsum("ij,ij->i", normals, camera - points) < 0
    return np.where(away[:, None], -normals, normals)


# ---- antipodal pairs -------------------------------------------------------------------------


def _antipodal_pairs(
    pts: np.ndarray,
    nrm: np.ndarray,
    seeds: np.ndarray,
    *,
    max_distance: float,
    config: SamplerConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` for the seed indices ``seeds``.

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
    # Gumbel top-k: a seeded draw of k partners per seed with probability ∝ antipodality / d².
    # The friction cone meets a surface at distance d in an area ∝ d², so without the 1/d²
    # the far side of an object would out-vote a thin wall (a mug's rim) by ~(d_far/d_wall)².
    gumbel = -np.log(-np.log(rng.uniform(1e-12, 1.0, size=len(rows))))
    floor = max(config.min_contact_distance, 1e-3)
    key = np.log(np.maximum(score, 1e-9)) - 2.0 * np.log(np.maximum(dist, floor)) + gumbel
    order = np.lexsort((-key, rows))  # by seed, best key first
    rows, cols = rows[order], cols[order]
    rank = np.arange(len(rows)) - np.searchsorted(rows, rows)
    pick = rank < config.partners_per_seed
    return seeds[rows[pick]], cols[pick]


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


# ---- collision, support, contacts and fitting ------------------------------------------------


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
    Y: np.ndarray  # (E,) float32 closing coordinate (signed)
    Z: np.ndarray  # (E,) float32 |z coordinate|
    idx: np.ndarray  # (E,) index of the point
    n_frames: int

    @classmethod
    def build(
        cls,
        pts: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        z_reach: float,
        reach: float | None = None,
    ) -> _Near:
        """Entries of ``pts`` within ``z_reach`` of each frame's finger plane; with ``reach``,
        only points inside the box around the frames' centres grown by it are looked at (a
        culling that changes nothing when ``reach`` bounds the gripper's reach)."""
        f32 = np.float32
        n_frames = len(R)
        sub = None
        if reach is not None and len(t):
            lo, hi = t.min(axis=0) - reach, t.max(axis=0) + reach
            inside = np.all((pts >= lo) & (pts <= hi), axis=1)
            if not inside.all():
                sub = np.flatnonzero(inside)
                pts = pts[sub]
        axes = np.ascontiguousarray(R.transpose(0, 2, 1)).reshape(3 * n_frames, 3)
        off = np.einsum("kij,ki->kj", R, t).astype(f32)  # (K, 3): axis_j · t
        n_pts = len(pts)
        proj = axes.astype(f32) @ pts.T  # (3K, N), rows x, y, z of each frame
        Z = np.abs(proj[2::3] - off[:, 2, None])
        # flat indices: np.flatnonzero + a gather is ~6x faster than a 2-D np.nonzero
        flat = np.flatnonzero(Z <= f32(z_reach))
        k, idx = np.divmod(flat, n_pts)
        flat_x = 3 * n_pts * k + idx  # row 3k of proj
        whole = proj.ravel()
        X = whole[flat_x] - off[k, 0]
        Y = whole[flat_x + n_pts] - off[k, 1]
        if sub is not None:
            idx = sub[idx]
        return cls(k, X, Y, Z.ravel()[flat], idx, n_frames)

    def shifted(self, dy: np.ndarray) -> _Near:
        """The same entries seen from frames moved by ``dy`` (K,) along their closing axes."""
        return _Near(
            self.k, self.X, self.Y - dy.astype(np.float32)[self.k], self.Z, self.idx, self.n_frames
        )

    def at_depths(self, offsets: np.ndarray) -> _Near:
        """Each frame repeated at every offset along its approach axis (frame ``k`` becomes
        ``k·D + j`` for offset ``j``): only ``X`` changes, so one projection serves all."""
        n_d = len(offsets)
        if n_d == 1:
            return _Near(
                self.k, self.X - np.float32(offsets[0]), self.Y, self.Z, self.idx, self.n_frames
            )
        counts = np.bincount(self.k, minlength=self.n_frames)
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        rep_len = np.repeat(counts, n_d)  # per new frame
        rep_start = np.repeat(starts, n_d)
        out_start = np.r_[0, np.cumsum(rep_len)[:-1]]
        total = int(rep_len.sum())
        src = np.arange(total) - np.repeat(out_start - rep_start, rep_len)
        k_new = np.repeat(np.arange(self.n_frames * n_d), rep_len)
        shift = np.asarray(offsets, dtype=np.float32)[k_new % n_d]
        return _Near(
            k_new, self.X[src] - shift, self.Y[src], self.Z[src], self.idx[src], self.n_frames * n_d
        )

    def select(self, frames: np.ndarray) -> _Near:
        """The entries of the frames ``frames`` (sorted indices), renumbered 0..len-1."""
        new = np.full(self.n_frames, -1, dtype=np.int64)
        new[frames] = np.arange(len(frames))
        m = new[self.k] >= 0
        return _Near(new[self.k[m]], self.X[m], self.Y[m], self.Z[m], self.idx[m], len(frames))

    def reduce(self, ufunc: np.ufunc, values: np.ndarray, empty: float) -> np.ndarray:
        """Per-frame ``ufunc.reduce`` of ``values`` (``empty`` for frames without entries)."""
        return _per_frame(ufunc, self.k, values, self.n_frames, empty)


def _per_frame(
    ufunc: np.ufunc, k: np.ndarray, values: np.ndarray, n_frames: int, empty: float
) -> np.ndarray:
    """``ufunc.reduce`` of ``values`` per frame index ``k`` (sorted), ``empty`` elsewhere."""
    out = np.full(n_frames, empty, dtype=values.dtype)
    if len(k):
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        out[k[starts]] = ufunc.reduceat(values, starts)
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


def _z_reach(gripper: GripperModel, cfg: SamplerConfig) -> float:
    cap = max(cfg.clearance_cap, cfg.collision_margin)
    return max(gripper.finger_breadth, gripper.palm_breadth) / 2 + cap


def _fit_span(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """How far from the centre along the closing axis the jaw fit looks."""
    return gripper.max_width / 2 + cfg.width_margin / 2 + gripper.finger_thickness


def _reach(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """Radius around a grasp centre beyond which no point matters to any test here."""
    cap = max(cfg.clearance_cap, cfg.collision_margin)
    x = max(
        gripper.finger_tip_beyond_centre,
        gripper.palm_depth - gripper.finger_base_x,
    )
    y = max(gripper.max_width / 2 + gripper.finger_thickness, _fit_span(gripper, cfg))
    return math.sqrt((x + cap) ** 2 + (y + cap) ** 2 + _z_reach(gripper, cfg) ** 2) + 1e-3


@dataclass(frozen=True)
class _Inspection:
    free: np.ndarray  # (K,) bool: fits and collision-free
    clear2: np.ndarray  # (K,) squared clearance, capped
    between: np.ndarray  # (K,) points in the closing region
    widths: np.ndarray  # (K,) the final opening
    antipodal: np.ndarray  # (K,) contact score (module docstring, step 5)
    extent: np.ndarray  # (K,) closing-axis extent of the points between the pads
    one_sided: np.ndarray  # (K,) bool: exactly one pad touches a seen point


def _inspect(
    near: _Near,
    R: np.ndarray,
    w0: np.ndarray,
    normals: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    widen: bool,
    score_all: bool = False,
) -> _Inspection:
    """The exact test and the score terms of frames, from their near entries (the contact
    terms only of frames that pass, unless ``score_all``).

    With ``widen``, the opening starts at ``w0`` and widens so that the farthest point already
    between the pads (in the pad column: finger ``x`` range and breadth) keeps
    ``width_margin / 2`` from them -- a curved or noisy surface reaches past the two contacts.
    It widens by at most ``width_margin / 2`` (the most the coarse pass allows for) and never
    beyond the gripper's maximum; a frame that needs more is rejected. Without, the opening is
    ``w0`` (capped at the maximum; wider is not free). Then no point outside the closing
    region may lie within ``collision_margin`` of (or in) a finger or the palm. Also returns
    the clearance (nearest point outside the closing region, capped at ``clearance_cap``), the
    number of points in the closing region and the contact terms.
    """
    f32 = np.float32
    X, Ys, Z, k = near.X, near.Y, near.Z, near.k
    Y = np.abs(Ys)
    th = f32(gripper.finger_thickness)
    f_cx = f32(gripper.finger_tip_beyond_centre - gripper.finger_length / 2)
    f_hx = f32(gripper.finger_length / 2)
    p_cx = f32(gripper.finger_base_x - gripper.palm_depth / 2)
    p_hx = f32(gripper.palm_depth / 2)
    dx_f = np.maximum(np.abs(X - f_cx) - f_hx, 0)
    dz_f = np.maximum(Z - f32(gripper.finger_breadth / 2), 0)
    column = (dx_f == 0) & (dz_f == 0)
    half0 = (w0 / 2).astype(f32)
    if widen:
        reach = near.reduce(np.maximum, np.where(column & (Y < half0[k]), Y, f32(0)), 0.0)
        half_k = np.maximum(half0, reach + f32(cfg.width_margin / 2))
    else:
        half_k = half0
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
    between = np.bincount(k[closing], minlength=len(R))
    # contacts only where they can matter (every frame when scoring given grasps)
    wanted = None if score_all else np.asarray(free) & (between >= cfg.min_points_between)
    antipodal, extent, one_sided = _contacts(near, closing, R, half_k, normals, cfg, wanted)
    return _Inspection(
        free=np.asarray(free),
        clear2=np.minimum(nearest, f32(cfg.clearance_cap**2)).astype(np.float64),
        between=between,
        widths=2.0 * half_k.astype(np.float64),
        antipodal=antipodal,
        extent=extent,
        one_sided=one_sided,
    )


def _contacts(
    near: _Near,
    closing: np.ndarray,
    R: np.ndarray,
    half_k: np.ndarray,
    normals: np.ndarray,
    cfg: SamplerConfig,
    wanted: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: the antipodal term, the extent between the pads, and whether exactly one
    pad touches a seen point (module docstring, step 5); zeros outside ``wanted``."""
    n = near.n_frames
    if wanted is not None:
        closing = closing & wanted[near.k]
    k, Y = near.k[closing], near.Y[closing]
    if len(k) == 0:
        return np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool)
    extent = np.maximum(
        _per_frame(np.maximum, k, Y, n, -np.inf).astype(np.float64)
        - _per_frame(np.minimum, k, Y, n, np.inf),
        0.0,
    )
    extent[~np.isfinite(extent)] = 0.0
    r2 = np.float32(cfg.contact_radius**2)
    X, Z = near.X[closing], near.Z[closing]
    line = X * X + Z * Z <= r2
    k, Y, idx = k[line], Y[line], near.idx[closing][line]
    y_hi = _per_frame(np.maximum, k, Y, n, -np.inf)
    y_lo = _per_frame(np.minimum, k, Y, n, np.inf)
    band = np.float32(cfg.contact_band)
    closing_axis = R[:, :, 1].astype(np.float32)
    cos = np.abs(np.einsum("ij,ij->i", normals[idx], closing_axis[k]))
    cone = math.radians(cfg.max_normal_angle_deg)

    def side(mask: np.ndarray) -> np.ndarray:
        total = np.bincount(k[mask], weights=cos[mask], minlength=n)
        count = np.bincount(k[mask], minlength=n)
        mean = np.clip(total / np.maximum(count, 1), 0.0, 1.0)
        return np.clip(1.0 - np.arccos(mean) / cone, 0.0, 1.0)

    term_hi = side(Y >= y_hi[k] - band)
    term_lo = side(Y <= y_lo[k] + band)
    gap = np.float32(cfg.contact_gap)
    touch_hi = (half_k - y_hi) <= gap
    touch_lo = (half_k + y_lo) <= gap
    seen_one = np.where(touch_hi, term_hi, term_lo) * cfg.unseen_contact_weight
    antipodal = np.where(
        touch_hi & touch_lo,
        np.minimum(term_hi, term_lo),
        np.where(touch_hi | touch_lo, seen_one, 0.0),
    )
    return antipodal, extent, touch_hi ^ touch_lo


def _fit_jaws(
    near: _Near,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    far_extent: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit the jaws of each frame to the run of points around its centre (module docstring,
    step 3): ``(shift along the closing axis (K,), opening (K,), ok (K,))``.

    ``far_extent`` (K,): the run reaches at least this far on the ``-y`` side of the run's
    ``+y`` end (a single contact's inferred thickness; NaN = nothing inferred).
    """
    f32 = np.float32
    n = near.n_frames
    clear = cfg.width_margin / 2
    b = cfg.fit_bin
    need = clear + gripper.finger_thickness + cfg.collision_margin
    n_free = int(math.ceil(need / b)) + 1
    span = _fit_span(gripper, cfg) + need
    n_half = int(math.ceil(span / b))
    n_bins = 2 * n_half + 1  # bin n_half holds Y = 0
    col = (near.X >= f32(gripper.finger_base_x)) & (near.X <= f32(gripper.finger_tip_beyond_centre))
    col &= near.Z <= f32(gripper.finger_breadth / 2 + cfg.collision_margin)
    k, Y = near.k[col], near.Y[col]
    bins = np.floor(Y / f32(b) + f32(0.5)).astype(np.int64) + n_half
    inside = (bins >= 0) & (bins < n_bins)
    occ = np.zeros((n, n_bins + 2 * n_free), dtype=bool)  # free padding at both ends
    occ[k[inside], bins[inside] + n_free] = True
    j = np.arange(occ.shape[1])
    centre = n_half + n_free
    # +y: the first bin at or above the centre that starts n_free empty bins
    nxt = np.minimum.accumulate(np.where(occ, j, occ.shape[1])[:, ::-1], axis=1)[:, ::-1]
    up = np.argmax(((nxt - j) >= n_free) & (j >= centre), axis=1)
    # -y: the last bin at or below the centre that ends n_free empty bins
    prv = np.maximum.accumulate(np.where(occ, j, -1), axis=1)
    ok_dn = ((j - prv) >= n_free) & (j <= centre)
    dn = occ.shape[1] - 1 - np.argmax(ok_dn[:, ::-1], axis=1)
    kb = bins + n_free
    run = (kb < up[k]) & (kb > dn[k])
    kr, Yr = k[run], Y[run].astype(np.float64)
    hi = _per_frame(np.maximum, kr, Yr, n, -np.inf)
    lo = _per_frame(np.minimum, kr, Yr, n, np.inf)
    has = np.isfinite(hi)
    if far_extent is not None:
        lo = np.where(has & np.isfinite(far_extent), np.minimum(lo, hi - far_extent), lo)
    shift = np.zeros(n)
    width = np.zeros(n)
    shift[has] = (hi[has] + lo[has]) / 2
    width[has] = hi[has] - lo[has] + 2 * clear
    ok = has & (width <= gripper.max_width + 1e-9)
    return shift, width, ok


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


# ---- hypotheses ------------------------------------------------------------------------------


def _rolled_frames(
    axis: np.ndarray, hint: np.ndarray, phis: np.ndarray, *, axis_is: Literal["x", "y"]
) -> np.ndarray:
    """``(P, R, 3, 3)`` gripper rotations with one column fixed to ``axis`` (P, 3) and the
    other two turned by ``phis`` (P, R) about it, starting from ``hint`` projected off it."""
    u0 = _orthonormal_perp(axis, hint)
    v0 = np.cross(axis, u0) if axis_is == "x" else np.cross(u0, axis)
    c, s = np.cos(phis)[..., None], np.sin(phis)[..., None]
    u = c * u0[:, None, :] + s * v0[:, None, :]  # (P, R, 3)
    a = np.broadcast_to(axis[:, None, :], u.shape)
    if axis_is == "x":  # u is the closing axis y, z = x × y
        return np.stack([a, u, np.cross(a, u)], axis=3)
    # axis is the closing axis y, u the approach x, z = x × y
    return np.stack([u, a, np.cross(u, a)], axis=3)


def _frames_with_depths(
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


def _roll_angles(n: int, n_rolls: int, turn: float, jitter: np.ndarray) -> np.ndarray:
    return turn * (np.arange(n_rolls)[None, :] + jitter[:, None]) / n_rolls


def _check_pairs(
    scene: _Scene,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> tuple[np.ndarray, _Inspection]:
    """Contact-pair frames: the coarse pass, then the exact test (widening) of survivors.
    Returns the indices of the survivors of the coarse pass and their inspection."""
    widen = cfg.width_margin / 2
    hit = np.zeros(len(R), dtype=bool)
    for sl in _chunks(len(R), len(scene.coarse), cfg.chunk_entries):
        hit[sl] = _collides(scene.coarse, R[sl], t[sl], w0[sl], gripper, widen)
    alive = np.flatnonzero(~hit)
    return alive, _inspect_chunked(scene, R[alive], t[alive], w0[alive], gripper, cfg, widen=True)


def _inspect_chunked(
    scene: _Scene,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    widen: bool,
    score_all: bool = False,
) -> _Inspection:
    parts = []
    for sl in _chunks(len(R), len(scene.collide), cfg.chunk_entries):
        near = _Near.build(
            scene.collide, R[sl], t[sl], _z_reach(gripper, cfg), _reach(gripper, cfg)
        )
        parts.append(
            _inspect(
                near, R[sl], w0[sl], scene.normals, gripper, cfg, widen=widen, score_all=score_all
            )
        )
    return _concat_inspections(parts)


def _concat_inspections(parts: list[_Inspection]) -> _Inspection:
    names = tuple(_Inspection.__dataclass_fields__)
    if not parts:
        return _Inspection(
            free=np.zeros(0, dtype=bool),
            clear2=np.zeros(0),
            between=np.zeros(0, dtype=np.int64),
            widths=np.zeros(0),
            antipodal=np.zeros(0),
            extent=np.zeros(0),
            one_sided=np.zeros(0, dtype=bool),
        )
    return _Inspection(*(np.concatenate([getattr(p, f) for p in parts]) for f in names))


@dataclass(frozen=True)
class _Fitted:
    """Frames after fitting and testing (see :func:`_check_fitted`)."""

    R: np.ndarray  # (F, 3, 3) every frame tried
    centres: np.ndarray  # (F, 3) fitted centres (the input centre where not fitted)
    widths: np.ndarray  # (F,) fitted openings (0 where not fitted)
    fitted: np.ndarray  # (F,) bool
    kept: np.ndarray  # (M,) indices of the frames that passed every test
    ins: _Inspection  # (M,) their inspection


def _check_fitted(
    scene: _Scene,
    R: np.ndarray,
    t: np.ndarray,
    depths: tuple[float, ...],
    gripper: GripperModel,
    cfg: SamplerConfig,
    far_extent: np.ndarray | None = None,
) -> _Fitted:
    """Fit the jaws of frames (module docstring, step 3), then test the fitted ones: in
    unseen space (when the viewpoint is known), then exactly against the collision cloud.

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
    parts: list[_Inspection] = []
    reach = _reach(gripper, cfg) + float(np.max(np.abs(dep)))
    for sl in _chunks(len(R), n_d * len(scene.collide), cfg.chunk_entries):
        base = _Near.build(scene.collide, R[sl], t[sl], _z_reach(gripper, cfg), reach)
        near = base.at_depths(dep)
        rows = np.arange(n_all)[sl.start * n_d : min(sl.stop, len(R)) * n_d]
        Rc = R_all[rows]
        far = None if far_all is None else far_all[rows]
        shift, width, ok = _fit_jaws(near, gripper, cfg, far_extent=far)
        centres[rows] += np.where(ok, shift, 0.0)[:, None] * Rc[:, :, 1]
        widths[rows], fitted[rows] = np.where(ok, width, 0.0), ok
        go = np.flatnonzero(ok)
        if scene.view is not None and len(go):
            go = go[~_hidden_frames(scene.view, Rc[go], centres[rows][go], width[go], gripper, cfg)]
        if len(go) == 0:
            continue
        sub = near.select(go).shifted(shift[go])
        ins = _inspect(sub, Rc[go], width[go], scene.normals, gripper, cfg, widen=False)
        good = ins.free & (ins.between >= cfg.min_points_between)
        kept.append(rows[go[good]])
        parts.append(_take(ins, good))
    idx = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    return _Fitted(R_all, centres, widths, fitted, idx, _concat_inspections(parts))


def _take(ins: _Inspection, index: np.ndarray) -> _Inspection:
    return _Inspection(*(getattr(ins, f)[index] for f in _Inspection.__dataclass_fields__))


def _outside(R: np.ndarray, t: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    to_c = centroid - t
    to_c_n = np.linalg.norm(to_c, axis=1)
    cos_out = np.einsum("ij,ij->i", R[:, :, 0], to_c) / np.maximum(to_c_n, 1e-12)
    cos_out[to_c_n <= 1e-12] = 1.0
    return (1.0 + np.clip(cos_out, -1.0, 1.0)) / 2.0


def _terms(R: np.ndarray, t: np.ndarray, ins: _Inspection, scene: _Scene) -> dict[str, np.ndarray]:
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


def _s_geo(terms: dict[str, np.ndarray], cfg: SamplerConfig) -> np.ndarray:
    return np.clip(
        cfg.w_antipodal * terms["antipodal"]
        + cfg.w_support * terms["support"]
        + cfg.w_clearance * terms["clearance"] / cfg.clearance_cap
        + cfg.w_outside * terms["outside"],
        0.0,
        1.0,
    )


def _round(
    clouds: _Clouds,
    seeds: np.ndarray,
    kinds: tuple[str, ...],
    gripper: GripperModel,
    cfg: SamplerConfig,
    rng: np.random.Generator,
) -> list[tuple[np.ndarray, np.ndarray, _Inspection, int]]:
    """The collision-free grasps of one round of seeds for the hypothesis ``kinds``:
    ``(R, t, inspection, kind code)`` per kind."""
    scene = clouds.scene
    pts, nrm = clouds.sample, clouds.normals
    # neighbouring seeds together, so each chunk of frames looks at a small part of the cloud
    cell = np.floor(pts[seeds] / (2 * _reach(gripper, cfg))).astype(np.int64)
    seeds = seeds[np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0]))]
    out: list[tuple[np.ndarray, np.ndarray, _Inspection, int]] = []

    def keep(R: np.ndarray, t: np.ndarray, ins: _Inspection, kind: str) -> None:
        if len(R):
            out.append((R, t, ins, HYPOTHESIS_KINDS.index(kind)))

    def jitter(n: int) -> np.ndarray:
        return rng.uniform(-0.5, 0.5, size=n) if cfg.roll_jitter else np.zeros(n)

    if "contact_pair" in kinds:
        max_distance = gripper.max_width - cfg.width_margin
        i, j = _antipodal_pairs(pts, nrm, seeds, max_distance=max_distance, config=cfg, rng=rng)
        jit = jitter(len(i))
        if len(i):
            centres = (pts[i] + pts[j]) / 2
            span = pts[j] - pts[i]
            cdist = np.linalg.norm(span, axis=1)
            y = span / cdist[:, None]
            phis = _roll_angles(len(i), cfg.n_rolls, 2 * math.pi, jit)
            R4 = _rolled_frames(y, scene.centroid - centres, phis, axis_is="y")
            R, t, owner = _frames_with_depths(R4, centres, cfg.depths)
            w0 = np.minimum(cdist + cfg.width_margin, gripper.max_width)[owner]
            alive, ins = _check_pairs(scene, R, t, w0, gripper, cfg)
            good = ins.free & (ins.between >= cfg.min_points_between)
            keep(R[alive[good]], t[alive[good]], _take(ins, good), "contact_pair")
    one_face = "normal_approach" in kinds or "single_contact" in kinds
    if not one_face or len(seeds) == 0:
        return out
    p, n = pts[seeds], nrm[seeds]
    approach, valid = _approaches(p, n, scene.view, cfg)  # (S, A, 3), (S, A)
    a_flat = approach[valid]
    owner_a = np.nonzero(valid)[0]
    jit = jitter(len(a_flat))
    phis = _roll_angles(len(a_flat), cfg.approach_rolls, math.pi, jit)
    hint = np.broadcast_to(np.array([0.0, 0.0, 1.0]), a_flat.shape)
    R4 = _rolled_frames(a_flat, hint, phis, axis_is="x")
    R, t, owner = _frames_with_depths(R4, p[owner_a], (0.0,))
    fit = _check_fitted(scene, R, t, cfg.approach_depths, gripper, cfg)
    owner = np.repeat(owner_a[owner], len(cfg.approach_depths))
    if "normal_approach" in kinds:
        keep(fit.R[fit.kept], fit.centres[fit.kept], fit.ins, "normal_approach")
    if "single_contact" not in kinds:
        return out
    # the structure's local thickness: its narrowest fitted width across the seen surface
    thick = np.full(len(seeds), np.inf)
    np.minimum.at(thick, owner[fit.fitted], fit.widths[fit.fitted] - cfg.width_margin)
    has = np.flatnonzero(np.isfinite(thick) & (thick > cfg.min_contact_distance))
    if len(has) == 0:
        return out
    jit = jitter(len(has))
    phis = _roll_angles(len(has), cfg.single_contact_rolls, 2 * math.pi, jit)
    R4 = _rolled_frames(n[has], scene.centroid - p[has], phis, axis_is="y")
    R, t, owner = _frames_with_depths(R4, p[has], (0.0,))
    fit = _check_fitted(scene, R, t, cfg.depths, gripper, cfg, far_extent=thick[has][owner])
    keep(fit.R[fit.kept], fit.centres[fit.kept], fit.ins, "single_contact")
    return out


def _approaches(
    points: np.ndarray, normals: np.ndarray, view: _View | None, cfg: SamplerConfig
) -> tuple[np.ndarray, np.ndarray]:
    """``(S, A, 3)`` approach directions of ``normal_approach`` seeds and ``(S, A)`` which
    are used (distinct): against the normal;
    with a known viewpoint, from the camera's ray through the seed turned towards the normal
    by each of ``view_tilts_deg`` (at most as far as the normal), since only space in front of
    what the camera saw is known to be free."""
    against = -normals
    if view is None:
        return against[:, None, :], np.ones((len(points), 1), dtype=bool)
    ray = points - view.camera
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos = np.clip(np.einsum("ij,ij->i", ray, against), -1.0, 1.0)
    theta = np.arccos(cos)
    side = _orthonormal_perp(ray, against)  # towards the normal, in their plane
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


# ---- the sampler -----------------------------------------------------------------------------


def _empty_candidates(names: tuple[str, ...] = SAMPLER_FIELDS) -> GraspSet:
    return GraspSet(
        np.zeros((0, 3, 3)),
        np.zeros((0, 3)),
        np.zeros(0),
        {name: np.zeros(0) for name in names},
    )


def _check_common(
    cloud: FeatureCloud, gripper: GripperModel, config: SamplerConfig | None
) -> SamplerConfig:
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    if not isinstance(gripper, GripperModel):
        raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
    cfg = DEFAULT_SAMPLER_CONFIG if config is None else config
    if not isinstance(cfg, SamplerConfig):
        raise InputError(f"config: expected a SamplerConfig, got {type(cfg).__name__}")
    return cfg


def _check_viewpoint(viewpoint: np.ndarray | None) -> np.ndarray | None:
    if viewpoint is None:
        return None
    return as_array(viewpoint, "viewpoint", shape=(3,)).astype(np.float64)


def sample_candidates(
    cloud: FeatureCloud,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    n_candidates: int = 500,
    seed: int = 0,
    config: SamplerConfig | None = None,
    viewpoint: np.ndarray | None = None,
) -> GraspSet:
    """Sample up to ``n_candidates`` collision-free grasps on ``cloud``.

    See the module docstring for the method. The result is in the cloud's frame, sorted by
    ``s_geo`` (best first), and has these fields (``(N,)`` float64):

    * ``s_geo`` -- geometric quality in [0, 1] (the weighted sum of the four terms below),
      the same as :func:`evaluate_grasps` gives these grasps;
    * ``antipodal`` -- the contact term in [0, 1] (module docstring, step 5);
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
    ``config.hypotheses``) and the seen-space test (module docstring, step 4). Do not pass one
    for a cloud fused from several views: space behind the first view's surfaces was seen by
    the others.

    Fewer than ``n_candidates`` (possibly zero) come back when the cloud does not offer more;
    an empty result keeps the fields (with length 0).
    """
    cfg = _check_common(cloud, gripper, config)
    view = _check_viewpoint(viewpoint)
    if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 0:
        raise InputError(f"n_candidates: must be an integer >= 0, got {n_candidates!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputError(f"seed: must be an integer, got {seed!r}")
    if n_candidates == 0 or len(cloud) < 3:
        return _empty_candidates()

    # The products here are thin ((K, 3) @ (3, N)): a threaded BLAS spends more time waking
    # threads than computing (measured 2-30x slower on a loaded 2-core machine), so one thread.
    with threadpool_limits(limits=1, user_api="blas"):
        return _sample(cloud, gripper, n_candidates, seed, cfg, view)


def _sample(
    cloud: FeatureCloud,
    gripper: GripperModel,
    n_candidates: int,
    seed: int,
    cfg: SamplerConfig,
    viewpoint: np.ndarray | None,
) -> GraspSet:
    rng = np.random.default_rng(seed)
    clouds = _prepare_clouds(cloud, cfg, gripper, viewpoint, rng)
    scene = clouds.scene
    n_sample = len(clouds.sample)

    # each pass visits every sample point once as a seed (fresh partners and rolls each time),
    # spread out: one seed per seed_spacing voxel first, then the second of each, ...
    cell = np.floor(clouds.sample / cfg.seed_spacing).astype(np.int64)
    _, voxel = np.unique(cell, axis=0, return_inverse=True)
    voxel = voxel.ravel()
    orders = []
    for _ in range(cfg.passes):
        perm = rng.permutation(n_sample)
        by_voxel = perm[np.argsort(voxel[perm], kind="stable")]
        first = np.r_[True, voxel[by_voxel][1:] != voxel[by_voxel][:-1]]
        rank = np.arange(n_sample) - np.maximum.accumulate(np.where(first, np.arange(n_sample), 0))
        pos = np.empty(n_sample, dtype=np.int64)
        pos[perm] = np.arange(n_sample)
        rank_of = np.empty(n_sample, dtype=np.int64)
        rank_of[by_voxel] = rank
        orders.append(np.lexsort((pos, rank_of)))
    seed_order = np.concatenate(orders)
    # Contact pairs first, exactly as without the one-face kinds (their two seen contacts make
    # them the better-founded grasps: measured, letting the one-face kinds share the stopping
    # rule cut the pairs explored and P@200 on rendered ACRONYM views from 0.56 to 0.51); then
    # the one-face kinds, over the first sweep of seeds, at least one round, until enough.
    kinds = cfg.active_hypotheses(scene.view is not None)
    one_face = tuple(k for k in kinds if k != "contact_pair")
    phases: list[tuple[tuple[str, ...], np.ndarray]] = []
    if "contact_pair" in kinds:
        phases.append((("contact_pair",), seed_order))
    if one_face:
        phases.append((one_face, seed_order[:n_sample]))
    found: list[tuple[np.ndarray, np.ndarray, _Inspection, int]] = []
    n_found = 0
    kept = np.zeros(0, dtype=np.int64)
    cat: dict[str, np.ndarray] = {}
    s_geo = np.zeros(0)
    for phase_kinds, order in phases:
        target = n_found + int(math.ceil(cfg.oversample * max(n_candidates - len(kept), 1)))
        for start in range(0, len(order), cfg.seeds_per_round):
            seeds = order[start : start + cfg.seeds_per_round]
            got = _round(clouds, seeds, phase_kinds, gripper, cfg, rng)
            found.extend(got)
            n_found += sum(len(g[0]) for g in got)
            last_round = start + cfg.seeds_per_round >= len(order)
            if n_found == 0 or (n_found < target and not last_round):
                continue
            R = np.concatenate([g[0] for g in found])
            t = np.concatenate([g[1] for g in found])
            ins = _concat_inspections([g[2] for g in found])
            cat = {"R": R, "t": t, "w": ins.widths}
            cat.update(_terms(R, t, ins, scene))
            cat["kind"] = np.concatenate([np.full(len(g[0]), float(g[3])) for g in found])
            s_geo = _s_geo(cat, cfg)
            rank = np.lexsort((np.arange(len(s_geo)), -s_geo))  # best first, ties by birth
            kept = _nms(
                cat["R"],
                cat["t"],
                rank,
                distance=cfg.nms_distance,
                angle=math.radians(cfg.nms_angle_deg),
                limit=n_candidates,
            )
            if len(kept) >= n_candidates:
                break
            target = max(2 * target, n_found + 1)
    if len(kept) == 0:
        return _empty_candidates()
    # The returned scores are the scorer's (evaluate_grasps) on the final poses: fitted frames
    # were tested on entries shifted in float32, and a point on a box face may flip.
    R, t, w = cat["R"][kept], cat["t"][kept], cat["w"][kept]
    ins = _inspect_chunked(scene, R, t, w, gripper, cfg, widen=False)
    terms = _terms(R, t, ins, scene)
    s_final = _s_geo(terms, cfg)
    ok = ins.free & (ins.between >= cfg.min_points_between)
    order = np.flatnonzero(ok)[np.lexsort((np.flatnonzero(ok), -s_final[ok]))]
    fields = {"s_geo": s_final[order]}
    fields.update({k: terms[k][order] for k in SCORE_FIELDS if k != "s_geo"})
    fields["kind"] = cat["kind"][kept][order]
    return GraspSet(R[order], t[order], w[order], fields)


# ---- scoring and fitting any grasp -----------------------------------------------------------


def evaluate_grasps(
    cloud: FeatureCloud,
    grasps: GraspSet,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    config: SamplerConfig | None = None,
    viewpoint: np.ndarray | None = None,
) -> GraspSet:
    """Score arbitrary grasps on ``cloud`` with the sampler's own collision check and
    ``s_geo`` (module docstring, steps 4-5), so a grasp from anywhere (a transferred one, an
    external candidate) is comparable with :func:`sample_candidates`' grasps.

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
    reaches into space the camera did not see (module docstring, step 4); it does not change
    ``collision_free`` or ``s_geo``.
    """
    cfg = _check_common(cloud, gripper, config)
    view = _check_viewpoint(viewpoint)
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if len(grasps) == 0:
        return grasps.with_fields(**{k: np.zeros(0) for k in EVALUATION_FIELDS})
    R = np.asarray(grasps.rotations, dtype=np.float64)
    t = np.asarray(grasps.translations, dtype=np.float64)
    with threadpool_limits(limits=1, user_api="blas"):
        scene = _prepare_scene(cloud, cfg, gripper, view)
        w = np.asarray(grasps.widths, dtype=np.float64)
        ins = _inspect_chunked(scene, R, t, w, gripper, cfg, widen=False, score_all=True)
    over = w > gripper.max_width + 1e-9
    free = ins.free & ~over
    terms = _terms(R, t, ins, scene)
    s_geo = np.where(free, _s_geo(terms, cfg), 0.0)
    out = grasps.with_fields(s_geo=s_geo, collision_free=free.astype(np.float64), **terms)
    if scene.view is not None:
        hidden = _hidden_frames(scene.view, R, t, np.minimum(w, gripper.max_width), gripper, cfg)
        out = out.with_fields(occluded=hidden.astype(np.float64))
    return out


def fit_grasps(
    cloud: FeatureCloud,
    grasps: GraspSet,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    config: SamplerConfig | None = None,
) -> GraspSet:
    """Fit each grasp's jaws to ``cloud`` the way the sampler fits its own (module docstring,
    step 3): the centre moves along the closing axis to the middle of the run of points
    between the pads around it, and the opening becomes that run's extent + ``width_margin``.
    Orientation and the position along the approach stay.

    Returns the grasps in input order with a field ``fitted`` (1 where fitted; 0 where the run
    is empty or wider than the gripper opens -- those keep their pose and width). Score the
    result with :func:`evaluate_grasps`.
    """
    cfg = _check_common(cloud, gripper, config)
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if len(grasps) == 0:
        return grasps.with_fields(fitted=np.zeros(0))
    R = np.asarray(grasps.rotations, dtype=np.float64)
    t = np.asarray(grasps.translations, dtype=np.float64)
    with threadpool_limits(limits=1, user_api="blas"):
        scene = _prepare_scene(cloud, cfg, gripper, None)
        centres = t.copy()
        widths = np.asarray(grasps.widths, dtype=np.float64).copy()
        fitted = np.zeros(len(R), dtype=bool)
        for sl in _chunks(len(R), len(scene.collide), cfg.chunk_entries):
            near = _Near.build(
                scene.collide, R[sl], t[sl], _z_reach(gripper, cfg), _reach(gripper, cfg)
            )
            shift, width, ok = _fit_jaws(near, gripper, cfg)
            centres[sl] = np.where(ok[:, None], t[sl] + shift[:, None] * R[sl, :, 1], t[sl])
            widths[sl] = np.where(ok, width, widths[sl])
            fitted[sl] = ok
    out = GraspSet(R, centres, widths, dict(grasps.fields))
    return out.with_fields(fitted=fitted.astype(np.float64))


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
