"""Local candidates: grasps around the transferred grasp ``G_S``, fitted to the scene.

On single views the global sampler often finds few grasps near ``G_S`` even when ``G_S`` lies
on a graspable surface, and the re-ranking then has to choose a grasp elsewhere.
:func:`local_candidates` perturbs ``G_S`` on a small grid -- shifts of the centre along its
approach (depths) and closing axis, turns about its approach and closing axes -- fits each
perturbation's jaws to the points between its fingers (as :func:`fit_grasps` does), tests and
scores it with the sampler's collision check and ``s_geo`` (as :func:`evaluate_grasps` does),
and keeps the distinct grasps (the sampler's NMS). This goes beyond the paper, which only
re-ranks the global candidates; :class:`grim.pipeline.GrimConfig` switches it
(``local_candidates``).

The collision cloud, the centroid, the pad density and the seen space are those
:func:`evaluate_grasps` builds, but only the collision points within reach of the
perturbations are tested and normals are estimated only where a contact can be (the costly
parts of preparing a scene), so the step costs a fraction of a global sampling while a local
grasp's ``s_geo`` is exactly the one :func:`evaluate_grasps` gives it. Measurements:
``docs/benchmarks/local_candidates.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from grim.candidates.config import GRASP_KINDS, SAMPLER_FIELDS, SamplerConfig
from grim.candidates.contacts import (
    Inspection,
    _FitBins,
    concat_inspections,
    fit_jaws,
    inspect,
    inspect_chunked,
)
from grim.candidates.near import NearPoints, chunks, reach, z_reach
from grim.candidates.prepare import (
    CollisionScene,
    _full_pad,
    _normals_of,
    check_inputs,
    check_viewpoint,
)
from grim.candidates.scoring import best_first, nms, s_geo, score_terms
from grim.candidates.seen_space import Completion, SeenSpace, facing_camera, hidden_frames
from grim.errors import InputError
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.types import FeatureCloud, Grasp, GraspSet


@dataclass(frozen=True, kw_only=True)
class LocalConfig:
    """The perturbation grid of :func:`local_candidates` (metres, degrees; keyword-only).

    Every combination is tried: ``len(depths) · len(closing_shifts) · len(rolls_deg) ·
    len(pitches_deg)`` frames, 90 by default. Turns about the approach go wide (to 90°): they
    find a closing direction whose two contacts the camera saw, where turns within ±30° do
    not. No closing shifts by default: the jaw fit centres the jaws along the closing axis
    anyway; ±1 cm shifts reached ``G_S`` in no more of 34 cases at 1.3x the time
    (``docs/benchmarks/local_candidates.md``).

    Attributes:
        depths: shifts of the centre along ``G_S``'s approach (positive: deeper).
        closing_shifts: shifts along its closing axis before the jaw fit (which then centres
            the jaws on the run of points around the shifted centre).
        rolls_deg: turns about the approach axis (after the pitch: about the tilted one).
        pitches_deg: turns about ``G_S``'s closing axis, tilting the approach.
        completion_clearance: with a ``completion`` (:func:`local_candidates`), unseen space
            within this of one of its points counts as filled.
    """

    depths: tuple[float, ...] = (-0.01, -0.005, 0.0, 0.005, 0.01)
    closing_shifts: tuple[float, ...] = (0.0,)
    rolls_deg: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0, 90.0)
    pitches_deg: tuple[float, ...] = (-20.0, 0.0, 20.0)
    completion_clearance: float = 0.005

    def __post_init__(self) -> None:
        limits = {"depths": 0.05, "closing_shifts": 0.05, "rolls_deg": 180.0, "pitches_deg": 90.0}
        for name, limit in limits.items():
            object.__setattr__(self, name, _checked_offsets(name, getattr(self, name), limit))
        gap = self.completion_clearance
        if not (_is_number(gap) and 0 < gap <= 0.05):
            raise InputError(
                f"LocalConfig.completion_clearance: need a number in (0, 0.05] m, got {gap!r}"
            )

    @property
    def n_frames(self) -> int:
        """How many perturbations are tried."""
        return (
            len(self.depths) * len(self.closing_shifts) * len(self.rolls_deg)
            * len(self.pitches_deg)
        )  # fmt: skip

    @property
    def max_shift(self) -> float:
        """The farthest a perturbed centre starts from ``G_S``'s, metres."""
        return math.hypot(max(map(abs, self.depths)), max(map(abs, self.closing_shifts)))


def _checked_offsets(name: str, vals: object, limit: float) -> tuple[float, ...]:
    """``vals`` as a tuple of distinct floats, each within ``±limit``."""
    if not isinstance(vals, tuple | list) or not vals or not all(map(_is_number, vals)):
        raise InputError(
            f"LocalConfig.{name}: need a non-empty tuple of finite numbers, got {vals!r}"
        )
    out = tuple(dict.fromkeys(float(v) for v in vals))
    if max(abs(v) for v in out) > limit:
        raise InputError(f"LocalConfig.{name}: every value must lie within ±{limit}, got {vals!r}")
    return out


def _is_number(val: object) -> bool:
    return isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val)


DEFAULT_LOCAL_CONFIG = LocalConfig()


@dataclass(frozen=True, eq=False)
class LocalCandidates:
    """What :func:`local_candidates` found, and how many perturbations each test let through
    (each count is a subset of the one before).

    Attributes:
        grasps: the kept grasps, best ``s_geo`` first, with the fields of
            :func:`sample_candidates` (:data:`SAMPLER_FIELDS`; ``kind`` is ``"local"``).
        n_tried: perturbations of ``G_S`` tried.
        n_fitted: those whose jaws fit a run of points within the gripper's opening.
        n_free: those also collision-free.
        n_held: those also holding at least ``min_points_between`` points.
        n_seen: those also allowed by the seen space (= ``n_held`` without a viewpoint).
    """

    grasps: GraspSet
    n_tried: int
    n_fitted: int
    n_free: int
    n_held: int
    n_seen: int

    def summary(self) -> str:
        """One line saying how many were kept, or which test removed the last ones."""
        if len(self.grasps):
            return (
                f"{len(self.grasps)} local candidates around the transferred grasp were added "
                f"({self.n_seen} of {self.n_tried} perturbations are grasps, then NMS)"
            )
        why = (
            (self.n_fitted, "no perturbation has points between its fingers"),
            (self.n_free, "every fitted perturbation collides with the scene"),
            (self.n_held, "no collision-free perturbation holds enough points between its pads"),
            (self.n_seen, "every grasp among them reaches into space the camera did not see"),
        )
        reason = next(text for count, text in why if count == 0)
        return f"no local candidates around the transferred grasp: {reason}"


def local_candidates(
    cloud: FeatureCloud,
    grasp: Grasp,
    *,
    gripper: GripperModel = DEFAULT_GRIPPER,
    viewpoint: np.ndarray | None = None,
    config: LocalConfig | None = None,
    sampler_config: SamplerConfig | None = None,
    completion: np.ndarray | None = None,
) -> LocalCandidates:
    """Grasps on ``cloud`` around ``grasp`` (the transferred ``G_S``, cloud frame).

    Each perturbation of ``config`` (:class:`LocalConfig`) is fitted to the points between its
    fingers and kept when it is collision-free, holds at least
    ``sampler_config.min_points_between`` points and, with a ``viewpoint`` (the camera centre
    of a single-view ``cloud``), obeys the sampler's seen-space rule: a grasp that reaches
    into space the camera did not see is kept only when both pads touch seen points (like the
    sampler's contact pairs; its one-face grasps must stay in seen space). ``completion``
    (``(N, 3)`` points, cloud frame: the aligned memory object that placed ``G_S``) relaxes
    that rule to unseen space the completed object fills (:class:`~grim.candidates.seen_space.Completion` says why):
    on a single view a finger closing behind a thin handle is always in the handle's shadow.
    Near duplicates are removed with the sampler's NMS. Deterministic: the same inputs give
    the same grasps.
    """
    cfg = check_inputs(cloud, gripper, sampler_config)
    view = check_viewpoint(viewpoint)
    if not isinstance(grasp, Grasp):
        raise InputError(f"grasp: expected a Grasp, got {type(grasp).__name__}")
    local = DEFAULT_LOCAL_CONFIG if config is None else config
    if not isinstance(local, LocalConfig):
        raise InputError(f"config: expected a LocalConfig, got {type(local).__name__}")
    filled = None
    if completion is not None and view is not None:
        filled = Completion.of(completion, local.completion_clearance)
    R, t = perturbations(grasp, local)
    with threadpool_limits(limits=1, user_api="blas"):  # thin products: see sample_candidates
        radius = reach(gripper, cfg) + local.max_shift + fit_shift(gripper, cfg)
        region = local_region(cloud, grasp.pose[:3, 3], radius, cfg, gripper, view)
        if len(region.scene.collide) == 0:  # G_S is nowhere near the cloud
            return LocalCandidates(_no_grasps(), len(R), 0, 0, 0, 0)
        return _tested(cloud, region, R, t, gripper, cfg, filled)


def perturbations(grasp: Grasp, config: LocalConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(R (K, 3, 3), t (K, 3))``: ``grasp`` pitched about its closing axis, then rolled
    about its (tilted) approach, its centre then moved along the new approach and closing
    axes."""
    rolls, pitches = np.meshgrid(config.rolls_deg, config.pitches_deg, indexing="ij")
    turns = Rotation.from_euler("xy", np.c_[rolls.ravel(), pitches.ravel()], degrees=True)
    R_turned = grasp.pose[:3, :3] @ turns.as_matrix()  # (T, 3, 3)
    depths, sides = np.meshgrid(config.depths, config.closing_shifts, indexing="ij")
    depth, side = depths.ravel(), sides.ravel()  # (S,)
    R = np.repeat(R_turned, len(depth), axis=0)
    shift = np.tile(depth, len(R_turned))[:, None] * R[:, :, 0]
    shift += np.tile(side, len(R_turned))[:, None] * R[:, :, 1]
    return R, grasp.pose[:3, 3] + shift


def fit_shift(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """The farthest the jaw fit can move a centre along its closing axis: the end of the fit's
    histogram (it looks no farther)."""
    bins = _FitBins.of(gripper, cfg)
    return (bins.n_half + bins.n_free + 1) * cfg.fit_bin


def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """:func:`grim.candidates.prepare.voxel_thin` (the first point of each occupied voxel, in
    input order), with the voxel keys packed into one integer for a fast 1-D ``unique``."""
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    dims = keys.max(axis=0) + 1
    packed = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(packed, return_index=True)
    return np.sort(first)


@dataclass(frozen=True)
class Region:
    """The collision points near ``G_S``: a :class:`CollisionScene` whose normals are not yet
    estimated (zeros: :func:`with_contact_normals` fills those the contact terms read)."""

    scene: CollisionScene
    index: np.ndarray  # (C,) the cloud index of each of ``scene.collide``
    viewpoint: np.ndarray | None


def local_region(
    cloud: FeatureCloud,
    centre: np.ndarray,
    radius: float,
    cfg: SamplerConfig,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
) -> Region:
    """The collision scene :func:`evaluate_grasps` builds (same voxel grid, centroid, pad
    density, seen space) with only the collision points within ``radius`` of ``centre``."""
    pts = cloud.points.astype(np.float64)
    voxel = cfg.voxel_size
    keep = _voxel_thin(pts, voxel)
    while len(keep) > cfg.max_collision_points:
        voxel *= 1.25
        keep = _voxel_thin(pts, voxel)
    collide = pts[keep]
    centroid = collide.mean(axis=0)
    inner = np.linalg.norm(collide - centre, axis=1) <= radius
    seen = None if viewpoint is None else SeenSpace.build(pts, viewpoint, centroid, cfg)
    near = collide[inner].astype(np.float32)
    full_pad = _full_pad(collide, voxel, gripper, cfg)
    scene = CollisionScene(near, np.zeros_like(near), near, centroid, full_pad, seen)
    return Region(scene, keep[inner], viewpoint)


def with_contact_normals(
    cloud: FeatureCloud,
    region: Region,
    centres: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
) -> CollisionScene:
    """``region.scene`` with the normals :func:`evaluate_grasps` gives every point that can be
    a contact of a grasp centred at one of ``centres`` (the contact terms read no other: a
    contact lies between the pads, within ``contact_radius`` of the closing line). Each is
    estimated from its own neighbourhood, so from the points within ``normal_radius`` of it."""
    scene = region.scene
    normals = np.zeros_like(scene.collide)
    if len(centres) == 0:
        return dataclasses.replace(scene, normals=normals)
    pts = scene.collide.astype(np.float64)
    contact_reach = math.hypot(gripper.max_width / 2, cfg.contact_radius) + 1e-4
    d, _ = cKDTree(centres).query(pts, distance_upper_bound=contact_reach + cfg.normal_radius)
    ring = np.flatnonzero(np.isfinite(d))
    nrm = _normals_of(cloud, region.index[ring], pts[ring], cfg)  # the cloud's own, if any
    if region.viewpoint is not None:
        nrm = facing_camera(nrm, pts[ring], region.viewpoint)
    contact = d[ring] <= contact_reach
    normals[ring[contact]] = nrm[contact]
    return dataclasses.replace(scene, normals=normals)


def _no_grasps() -> GraspSet:
    """An empty set with the fields of :func:`sample_candidates`."""
    return GraspSet(
        np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), {k: np.zeros(0) for k in SAMPLER_FIELDS}
    )


@dataclass(frozen=True)
class _Fits:
    """The jaw fits of a batch of frames, with the near points of each chunk of them."""

    fitted: np.ndarray  # (F,) indices of the frames that fit
    centres: np.ndarray  # (F, 3) their fitted centres
    widths: np.ndarray  # (F,) their openings
    near: list[NearPoints]  # per chunk, the fitted frames' near points moved with the jaws


def _fit(
    scene: CollisionScene, R: np.ndarray, t: np.ndarray, gripper: GripperModel, cfg: SamplerConfig
) -> _Fits:
    """The jaws fitted as :func:`fit_grasps` fits them (one projection per chunk serves the
    fit and, moved with the jaws, the inspection: as the sampler's one-face hypotheses do)."""
    look = reach(gripper, cfg) + fit_shift(gripper, cfg)
    fitted, centres, widths, nears = [], [], [], []
    for sl in chunks(len(R), len(scene.collide), cfg.chunk_entries):
        near = NearPoints.build(scene.collide, R[sl], t[sl], z_reach(gripper, cfg), look)
        shift, width, ok = fit_jaws(near, gripper, cfg)
        go = np.flatnonzero(ok)
        nears.append(near.select(go).shifted(shift[go]))
        fitted.append(np.arange(len(R))[sl][go])
        centres.append(t[sl][go] + shift[go, None] * R[sl][go][:, :, 1])
        widths.append(width[go])
    return _Fits(np.concatenate(fitted), np.concatenate(centres), np.concatenate(widths), nears)


def _inspected(
    scene: CollisionScene, R: np.ndarray, fits: _Fits, gripper: GripperModel, cfg: SamplerConfig
) -> Inspection:
    """The exact test and score terms of the fitted frames, from their moved near points."""
    parts, start = [], 0
    for near in fits.near:
        rows = fits.fitted[start : start + near.n_frames]
        widths = fits.widths[start : start + near.n_frames]
        parts.append(inspect(near, R[rows], widths, scene.normals, gripper, cfg, widen=False))
        start += near.n_frames
    return concat_inspections(parts)


def _allowed(
    scene: CollisionScene,
    R: np.ndarray,
    t: np.ndarray,
    w: np.ndarray,
    ins: Inspection,
    gripper: GripperModel,
    cfg: SamplerConfig,
    completion: Completion | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``(held, allowed, score terms)``: grasps that are free and hold enough points, and
    those among them the seen space allows (see :func:`local_candidates`)."""
    held = ins.is_grasp(cfg) & (w <= gripper.max_width + 1e-9)
    terms = score_terms(R, t, ins, scene)
    allowed = held.copy()
    if scene.seen is not None:
        two_sided = (terms["one_sided"] == 0) & (terms["antipodal"] > 0)
        check = np.flatnonzero(held & ~two_sided)
        allowed[check] = ~hidden_frames(
            scene.seen, R[check], t[check], w[check], gripper, cfg, completion
        )
    return held, allowed, terms


def _tested(
    cloud: FeatureCloud,
    region: Region,
    R: np.ndarray,
    t: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    completion: Completion | None = None,
) -> LocalCandidates:
    """Fit, test and score the frames; the distinct grasps among them, best first, tested
    again on their final poses (a point on a box face may flip between the moved near
    points and a fresh projection, so a grasp that no longer passes is dropped)."""
    fits = _fit(region.scene, R, t, gripper, cfg)
    scene = with_contact_normals(cloud, region, fits.centres, gripper, cfg)
    ins = _inspected(scene, R, fits, gripper, cfg)
    Rf, tf, wf = R[fits.fitted], fits.centres, fits.widths
    held, allowed, terms = _allowed(scene, Rf, tf, wf, ins, gripper, cfg, completion)
    ok = np.flatnonzero(allowed)
    order = best_first(s_geo(terms, cfg)[ok])
    angle = math.radians(cfg.nms_angle_deg)
    distinct = ok[nms(Rf[ok], tf[ok], order, distance=cfg.nms_distance, angle=angle, limit=len(ok))]
    Rk, tk, wk = Rf[distinct], tf[distinct], wf[distinct]
    again = inspect_chunked(scene, Rk, tk, wk, gripper, cfg, widen=False, score_all=True)
    _, still, terms = _allowed(scene, Rk, tk, wk, again, gripper, cfg, completion)
    fields = {k: v[still] for k, v in terms.items()}
    fields["s_geo"] = s_geo(terms, cfg)[still]
    fields["kind"] = np.full(int(still.sum()), float(GRASP_KINDS.index("local")))
    grasps = GraspSet(Rk[still], tk[still], wk[still], {k: fields[k] for k in SAMPLER_FIELDS})
    return LocalCandidates(
        grasps=grasps.take(best_first(grasps.fields["s_geo"])),
        n_tried=len(R),
        n_fitted=len(fits.fitted),
        n_free=int(ins.free.sum()),
        n_held=int(held.sum()),
        n_seen=len(ok),
    )
