"""Cloud points near a batch of gripper frames, in those frames' coordinates.

Every test and score of a grasp reads only the points near it. One ``(3K, 3) @ (3, N)``
product expresses the whole cloud in all K frames at once (no loop over frames or points);
the entries near a frame's finger plane are kept flat, sorted by frame, so per-frame
reductions are ``reduceat`` over segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from grim.candidates.config import SamplerConfig
from grim.gripper import GripperModel


@dataclass(frozen=True)
class NearPoints:
    """Points near a batch of gripper frames, as flat entries (frame ``k``, coordinates).

    Only points within ``z_reach`` of a frame's finger plane (``|Z|``, the gripper's thin
    direction; typically a fifth of them) are entries.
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
    ) -> NearPoints:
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
        # flat indices: np.flatnonzero + a gather beats a 2-D np.nonzero (docs/benchmarks/sampler.md)
        flat = np.flatnonzero(Z <= f32(z_reach))
        k, idx = np.divmod(flat, n_pts)
        flat_x = 3 * n_pts * k + idx  # row 3k of proj
        whole = proj.ravel()
        X = whole[flat_x] - off[k, 0]
        Y = whole[flat_x + n_pts] - off[k, 1]
        if sub is not None:
            idx = sub[idx]
        return cls(k, X, Y, Z.ravel()[flat], idx, n_frames)

    def shifted(self, dy: np.ndarray) -> NearPoints:
        """The same entries seen from frames moved by ``dy`` (K,) along their closing axes."""
        return NearPoints(
            self.k, self.X, self.Y - dy.astype(np.float32)[self.k], self.Z, self.idx, self.n_frames
        )

    def at_depths(self, offsets: np.ndarray) -> NearPoints:
        """Each frame repeated at every offset along its approach axis (frame ``k`` becomes
        ``k·D + j`` for offset ``j``): only ``X`` changes, so one projection serves all."""
        n_d = len(offsets)
        if n_d == 1:
            return NearPoints(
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
        return NearPoints(
            k_new, self.X[src] - shift, self.Y[src], self.Z[src], self.idx[src], self.n_frames * n_d
        )

    def select(self, frames: np.ndarray) -> NearPoints:
        """The entries of the frames ``frames`` (sorted indices), renumbered 0..len-1."""
        new = np.full(self.n_frames, -1, dtype=np.int64)
        new[frames] = np.arange(len(frames))
        m = new[self.k] >= 0
        return NearPoints(new[self.k[m]], self.X[m], self.Y[m], self.Z[m], self.idx[m], len(frames))

    def reduce(self, ufunc: np.ufunc, values: np.ndarray, empty: float) -> np.ndarray:
        """Per-frame ``ufunc.reduce`` of ``values`` (``empty`` for frames without entries)."""
        return per_frame(ufunc, self.k, values, self.n_frames, empty)


def per_frame(
    ufunc: np.ufunc, k: np.ndarray, values: np.ndarray, n_frames: int, empty: float
) -> np.ndarray:
    """``ufunc.reduce`` of ``values`` per frame index ``k`` (sorted), ``empty`` elsewhere."""
    out = np.full(n_frames, empty, dtype=values.dtype)
    if len(k):
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        out[k[starts]] = ufunc.reduceat(values, starts)
    return out


def z_reach(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """How far off a frame's finger plane a point can still matter (boxes, clearance)."""
    cap = max(cfg.clearance_cap, cfg.collision_margin)
    return max(gripper.finger_breadth, gripper.palm_breadth) / 2 + cap


def fit_span(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """How far from the centre along the closing axis the jaw fit looks."""
    return gripper.max_width / 2 + cfg.width_margin / 2 + gripper.finger_thickness


def reach(gripper: GripperModel, cfg: SamplerConfig) -> float:
    """Radius around a grasp centre beyond which no point matters to any test here."""
    cap = max(cfg.clearance_cap, cfg.collision_margin)
    x = max(
        gripper.finger_tip_beyond_centre,
        gripper.palm_depth - gripper.finger_base_x,
    )
    y = max(gripper.max_width / 2 + gripper.finger_thickness, fit_span(gripper, cfg))
    return math.sqrt((x + cap) ** 2 + (y + cap) ** 2 + z_reach(gripper, cfg) ** 2) + 1e-3


def chunks(n_rows: int, n_cols: int, budget: int) -> list[slice]:
    """Row slices of an ``n_rows x n_cols`` job with at most ``budget`` entries each."""
    step = max(1, budget // max(n_cols, 1))
    return [slice(s, s + step) for s in range(0, n_rows, step)]
