"""Collision, contacts and jaw fitting of gripper frames against the collision cloud.

Every test works on :class:`~grim.candidates.near.NearPoints` (the cloud in the frames'
coordinates), in float32, vectorised over all frames of a chunk. A frame is free when no point
lies in (or within ``collision_margin`` of) a finger or palm box of :meth:`GripperModel.boxes`;
its *contacts* are the points between the pads near the closing line through its centre; the
jaw fit moves a frame along its closing axis onto the run of points around its centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from grim.candidates.config import SamplerConfig
from grim.candidates.near import NearPoints, chunks, fit_span, per_frame, reach, z_reach
from grim.candidates.prepare import CollisionScene
from grim.gripper import GripperModel


@dataclass(frozen=True)
class Inspection:
    """The exact test and the score terms of K frames."""

    free: np.ndarray  # (K,) bool: fits and collision-free
    clear2: np.ndarray  # (K,) squared clearance, capped
    between: np.ndarray  # (K,) points in the closing region
    widths: np.ndarray  # (K,) the final opening
    antipodal: np.ndarray  # (K,) contact score
    extent: np.ndarray  # (K,) closing-axis extent of the points between the pads
    one_sided: np.ndarray  # (K,) bool: exactly one pad touches a seen point

    def take(self, index: np.ndarray) -> Inspection:
        """The inspection of the frames ``index`` (indices or a mask)."""
        return Inspection(*(getattr(self, f.name)[index] for f in fields(self)))

    def is_grasp(self, cfg: SamplerConfig) -> np.ndarray:
        """``(K,)`` True where the frame is a grasp: free, with at least
        ``min_points_between`` points between the pads."""
        return np.asarray(self.free & (self.between >= cfg.min_points_between))


def concat_inspections(parts: list[Inspection]) -> Inspection:
    """The inspections of consecutive batches of frames, joined."""
    if not parts:
        return Inspection(
            free=np.zeros(0, dtype=bool),
            clear2=np.zeros(0),
            between=np.zeros(0, dtype=np.int64),
            widths=np.zeros(0),
            antipodal=np.zeros(0),
            extent=np.zeros(0),
            one_sided=np.zeros(0, dtype=bool),
        )
    names = [f.name for f in fields(Inspection)]
    return Inspection(*(np.concatenate([getattr(p, name) for p in parts]) for name in names))


# ---- collision -------------------------------------------------------------------------------


def sure_collisions(
    pts: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    widen: float,
) -> np.ndarray:
    """``(K,)`` True where a point of ``pts`` is sure to collide, whatever the final opening
    (between ``w0`` and ``w0 + 2·widen``, see :func:`inspect`): inside the smallest palm, or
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


def _half_opening(
    near: NearPoints,
    Y: np.ndarray,
    column: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    widen: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: half the final opening (capped at the gripper's) and whether it fits.
    With ``widen``, the farthest pad-column point already between the pads keeps
    ``width_margin / 2`` from them."""
    f32 = np.float32
    half0 = (w0 / 2).astype(f32)
    if widen:
        k = near.k
        farthest = near.reduce(np.maximum, np.where(column & (Y < half0[k]), Y, f32(0)), 0.0)
        half_k = np.maximum(half0, farthest + f32(cfg.width_margin / 2))
    else:
        half_k = half0
    fits = half_k <= f32(gripper.max_width / 2 + 1e-7)
    return np.minimum(half_k, f32(gripper.max_width / 2)), fits


def _pad_offsets(near: NearPoints, gripper: GripperModel) -> tuple[np.ndarray, np.ndarray]:
    """Per entry: how far outside the fingers' ``x`` range and breadth it lies (0 inside);
    both 0 is the pads' column."""
    f32 = np.float32
    f_cx = f32(gripper.finger_tip_beyond_centre - gripper.finger_length / 2)
    dx_f = np.maximum(np.abs(near.X - f_cx) - f32(gripper.finger_length / 2), 0)
    dz_f = np.maximum(near.Z - f32(gripper.finger_breadth / 2), 0)
    return dx_f, dz_f


def _box_distance2(
    near: NearPoints,
    Y: np.ndarray,
    half: np.ndarray,
    pad_offsets: tuple[np.ndarray, np.ndarray],
    gripper: GripperModel,
) -> np.ndarray:
    """Per entry: squared distance to the nearest finger or palm box (0 inside), with the
    fingers at ``±half`` (per entry)."""
    f32 = np.float32
    dx_f, dz_f = pad_offsets
    th = f32(gripper.finger_thickness)
    p_cx = f32(gripper.finger_base_x - gripper.palm_depth / 2)
    p_hx = f32(gripper.palm_depth / 2)
    dy_f = np.maximum(np.abs(Y - (half + th / 2)) - th / 2, 0)
    d2 = dx_f * dx_f + dy_f * dy_f + dz_f * dz_f
    dx_p = np.maximum(np.abs(near.X - p_cx) - p_hx, 0)
    dy_p = np.maximum(Y - (half + th), 0)
    dz_p = np.maximum(near.Z - f32(gripper.palm_breadth / 2), 0)
    np.minimum(d2, dx_p * dx_p + dy_p * dy_p + dz_p * dz_p, out=d2)
    return d2


def inspect(
    near: NearPoints,
    R: np.ndarray,
    w0: np.ndarray,
    normals: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    widen: bool,
    score_all: bool = False,
) -> Inspection:
    """The exact test and the score terms of frames, from their near entries (the contact
    terms only of frames that are grasps, unless ``score_all``).

    With ``widen``, the opening starts at ``w0`` and widens so that the farthest point already
    between the pads keeps ``width_margin / 2`` from them -- a curved or noisy surface reaches
    past the two contacts. It widens by at most ``width_margin / 2`` (the most the coarse pass
    allows for) and never beyond the gripper's maximum; a frame that needs more is rejected.
    Without, the opening is ``w0`` (capped at the maximum; wider is not free). Then no point
    outside the closing region may lie within ``collision_margin`` of (or in) a finger or the
    palm. Clearance is the nearest point outside the closing region, capped at
    ``clearance_cap``.
    """
    f32 = np.float32
    k = near.k
    Y = np.abs(near.Y)
    pad_offsets = _pad_offsets(near, gripper)
    column = (pad_offsets[0] == 0) & (pad_offsets[1] == 0)
    half_k, fits = _half_opening(near, Y, column, w0, gripper, cfg, widen)
    half = half_k[k]
    closing = column & (Y < half)
    d2 = _box_distance2(near, Y, half, pad_offsets, gripper)
    d2[closing] = np.inf
    nearest = near.reduce(np.minimum, d2, np.inf)
    margin2 = f32(cfg.collision_margin**2)
    free = np.asarray(fits & ((nearest > margin2) if cfg.collision_margin > 0 else (nearest > 0)))
    between = np.bincount(k[closing], minlength=len(R))
    wanted = None if score_all else free & (between >= cfg.min_points_between)
    antipodal, extent, one_sided = contact_terms(near, closing, R, half_k, normals, cfg, wanted)
    return Inspection(
        free=free,
        clear2=np.minimum(nearest, f32(cfg.clearance_cap**2)).astype(np.float64),
        between=between,
        widths=2.0 * half_k.astype(np.float64),
        antipodal=antipodal,
        extent=extent,
        one_sided=one_sided,
    )


def inspect_chunked(
    scene: CollisionScene,
    R: np.ndarray,
    t: np.ndarray,
    w0: np.ndarray,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    widen: bool,
    score_all: bool = False,
) -> Inspection:
    """:func:`inspect` of frames ``(R, t)`` with openings ``w0`` on the collision cloud, in
    chunks of at most ``chunk_entries`` frames x points."""
    parts = []
    for sl in chunks(len(R), len(scene.collide), cfg.chunk_entries):
        near = NearPoints.build(
            scene.collide, R[sl], t[sl], z_reach(gripper, cfg), reach(gripper, cfg)
        )
        ins = inspect(
            near, R[sl], w0[sl], scene.normals, gripper, cfg, widen=widen, score_all=score_all
        )
        parts.append(ins)
    return concat_inspections(parts)


# ---- contacts --------------------------------------------------------------------------------


def _side_term(k: np.ndarray, cos: np.ndarray, mask: np.ndarray, n: int, cone: float) -> np.ndarray:
    """Per frame: ``1 - angle / cone`` of the mean ``|normal·closing|`` of one side's
    contacts (``mask``), in [0, 1]."""
    total = np.bincount(k[mask], weights=cos[mask], minlength=n)
    count = np.bincount(k[mask], minlength=n)
    mean = np.clip(total / np.maximum(count, 1), 0.0, 1.0)
    return np.asarray(np.clip(1.0 - np.arccos(mean) / cone, 0.0, 1.0))


def _extent_between(k: np.ndarray, Y: np.ndarray, n: int) -> np.ndarray:
    """Per frame: how far the points between the pads span along the closing axis."""
    extent = np.maximum(
        per_frame(np.maximum, k, Y, n, -np.inf).astype(np.float64)
        - per_frame(np.minimum, k, Y, n, np.inf),
        0.0,
    )
    extent[~np.isfinite(extent)] = 0.0
    return extent


def contact_terms(
    near: NearPoints,
    closing: np.ndarray,
    R: np.ndarray,
    half_k: np.ndarray,
    normals: np.ndarray,
    cfg: SamplerConfig,
    wanted: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: the antipodal term, the extent between the pads, and whether exactly one
    pad touches a seen point; zeros outside ``wanted``.

    The contacts of a side are the points between the pads within ``contact_radius`` of the
    closing line and ``contact_band`` of the outermost such point; a side whose outermost one
    is farther than ``contact_gap`` from its pad is unseen and counts
    ``unseen_contact_weight`` times the seen side's term (0 when both are unseen)."""
    n = near.n_frames
    if wanted is not None:
        closing = closing & wanted[near.k]
    k, Y = near.k[closing], near.Y[closing]
    if len(k) == 0:
        return np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool)
    extent = _extent_between(k, Y, n)
    r2 = np.float32(cfg.contact_radius**2)
    X, Z = near.X[closing], near.Z[closing]
    line = X * X + Z * Z <= r2
    k, Y, idx = k[line], Y[line], near.idx[closing][line]
    y_hi = per_frame(np.maximum, k, Y, n, -np.inf)
    y_lo = per_frame(np.minimum, k, Y, n, np.inf)
    band = np.float32(cfg.contact_band)
    closing_axis = R[:, :, 1].astype(np.float32)
    cos = np.abs(np.einsum("ij,ij->i", normals[idx], closing_axis[k]))
    cone = math.radians(cfg.max_normal_angle_deg)
    term_hi = _side_term(k, cos, Y >= y_hi[k] - band, n, cone)
    term_lo = _side_term(k, cos, Y <= y_lo[k] + band, n, cone)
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


# ---- jaw fitting -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _FitBins:
    """The closing-axis histogram of the jaw fit: ``n_bins`` bins of ``fit_bin`` (bin
    ``n_half`` holds ``Y = 0``), padded with ``n_free`` empty bins at both ends; a gap of
    ``n_free`` empty bins lets a finger in."""

    n_free: int
    n_half: int
    n_bins: int

    @classmethod
    def of(cls, gripper: GripperModel, cfg: SamplerConfig) -> _FitBins:
        need = cfg.width_margin / 2 + gripper.finger_thickness + cfg.collision_margin
        n_half = int(math.ceil((fit_span(gripper, cfg) + need) / cfg.fit_bin))
        return cls(int(math.ceil(need / cfg.fit_bin)) + 1, n_half, 2 * n_half + 1)


def _run_around_centre(
    kb: np.ndarray, k: np.ndarray, n: int, bins: _FitBins
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the padded bins just beyond the run of occupied bins around the centre
    (``(up, dn)``: the first finger-wide gap at or above it, the last at or below)."""
    occ = np.zeros((n, bins.n_bins + 2 * bins.n_free), dtype=bool)
    occ[k, kb] = True
    j = np.arange(occ.shape[1])
    centre = bins.n_half + bins.n_free
    nxt = np.minimum.accumulate(np.where(occ, j, occ.shape[1])[:, ::-1], axis=1)[:, ::-1]
    up = np.argmax(((nxt - j) >= bins.n_free) & (j >= centre), axis=1)
    prv = np.maximum.accumulate(np.where(occ, j, -1), axis=1)
    ok_dn = ((j - prv) >= bins.n_free) & (j <= centre)
    dn = occ.shape[1] - 1 - np.argmax(ok_dn[:, ::-1], axis=1)
    return up, dn


def fit_jaws(
    near: NearPoints,
    gripper: GripperModel,
    cfg: SamplerConfig,
    *,
    far_extent: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit the jaws of each frame to the run of points around its centre: ``(shift along the
    closing axis (K,), opening (K,), ok (K,))``.

    The pad column is binned along the closing axis (``fit_bin``); from the centre the run
    stops at the first gap wide enough for a finger (its thickness + clearance). The centre
    moves to the middle of the run and the opening becomes its extent + ``width_margin``; a
    run wider than the gripper opens is not ok. ``far_extent`` (K,): the run reaches at least
    this far on the ``-y`` side of its ``+y`` end (a single contact's inferred thickness; NaN =
    nothing inferred).
    """
    f32 = np.float32
    n = near.n_frames
    bins = _FitBins.of(gripper, cfg)
    col = (near.X >= f32(gripper.finger_base_x)) & (near.X <= f32(gripper.finger_tip_beyond_centre))
    col &= near.Z <= f32(gripper.finger_breadth / 2 + cfg.collision_margin)
    k, Y = near.k[col], near.Y[col]
    b = np.floor(Y / f32(cfg.fit_bin) + f32(0.5)).astype(np.int64) + bins.n_half
    inside = (b >= 0) & (b < bins.n_bins)
    up, dn = _run_around_centre(b[inside] + bins.n_free, k[inside], n, bins)
    kb = b + bins.n_free
    run = (kb < up[k]) & (kb > dn[k])
    kr, Yr = k[run], Y[run].astype(np.float64)
    hi = per_frame(np.maximum, kr, Yr, n, -np.inf)
    lo = per_frame(np.minimum, kr, Yr, n, np.inf)
    has = np.isfinite(hi)
    if far_extent is not None:
        lo = np.where(has & np.isfinite(far_extent), np.minimum(lo, hi - far_extent), lo)
    clear = cfg.width_margin / 2
    shift = np.zeros(n)
    width = np.zeros(n)
    shift[has] = (hi[has] + lo[has]) / 2
    width[has] = hi[has] - lo[has] + 2 * clear
    ok = has & (width <= gripper.max_width + 1e-9)
    return shift, width, ok
