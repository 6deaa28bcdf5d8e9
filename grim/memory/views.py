"""Partial memory entries, and adding views of the same object to an entry later.

The paper aligns a *complete* memory object to a partial scene. An entry taught from one RGB-D
frame holds only the side its camera saw, so its provenance records how many views its cloud was
built from and where the cameras were (:class:`EntryViews`, one ``views:`` line), and
:func:`merge_view` grows it with another view of the same object:

1. **Register** the view to the entry (:func:`register_view`): GRIM's own alignment
   (:func:`grim.align.align`, the entry as the memory cloud, the view as the scene) gives
   ``T_scene_from_memory``; point-to-plane ICP on voxel-thinned clouds refines it. The view is
   refused with :class:`~grim.errors.RegistrationError` when too few of its points then lie near
   the entry (another object, or too little shared surface): a bad merge would corrupt the entry.
2. **Map** the view into the entry's frame (points, normals, the camera), keep only its points
   farther than ``duplicate_distance`` from the entry (the surface the entry lacks), thinned to
   the entry's own spacing when the view is much denser (an entry at the memory's point budget).
3. **Merge** the clouds, every point with its own colour and feature, and voxel-thin the result
   to the point budget when it is over it (per voxel the point that a camera saw, the entry's
   first). The grasp stays as it is: it lives in the entry's frame, which does not move.

:meth:`grim.memory.MemoryStore.add_view` stores the result as a new revision of the same entry.
The thresholds are measured on real views in ``docs/benchmarks/view_merge.md``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim.align import AlignConfig, AlignmentResult, align
from grim.errors import InputError, RegistrationError
from grim.geometry import invert_transform, transform_points
from grim.types import FeatureCloud, MemoryEntry

VIEWS_LINE = "views:"
"""The provenance line an :class:`EntryViews` is written as (the last one counts)."""
DEFAULT_MAX_POINTS = 40_000
"""Point budget of a merged entry (two single object views of a RealSense / TaskGrasp frame);
an entry that already has more keeps its own count as the budget."""
DENSER_VIEW = 1.5
"""A view whose points lie closer than the entry's by more than this factor is thinned to the
entry's spacing before the merge (:func:`at_entry_density`)."""
PARTIAL_UNSEEN = 0.25
"""An entry is partial while more than this share of the directions around it faced no camera."""
GRAZING_COS = 0.17
"""A surface direction counts as seen by a camera when it faces it by more than ~80 degrees."""
_SPHERE_DIRECTIONS = 256


@dataclass(frozen=True, eq=False)
class EntryViews:
    """How many views an entry's cloud was built from, and where their cameras were.

    Attributes:
        count: the number of views (clouds) merged into the entry, at least 1.
        camera_directions: ``(k, 3)`` unit vectors, entry frame, from each camera whose pose is
            known (``k <= count``) towards the object's centre.
    """

    count: int
    camera_directions: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.count, int) or isinstance(self.count, bool) or self.count < 1:
            raise InputError(f"views: count must be an integer >= 1, got {self.count!r}")
        dirs = np.asarray(self.camera_directions, dtype=np.float64).reshape(-1, 3)
        if len(dirs) > self.count or not np.all(np.isfinite(dirs)):
            raise InputError(
                f"views: {len(dirs)} camera directions for {self.count} views (or not finite)"
            )
        norms = np.linalg.norm(dirs, axis=1, keepdims=True)
        if np.any(norms < 1e-9):
            raise InputError("views: a camera direction is the zero vector")
        dirs = dirs / norms
        dirs.flags.writeable = False
        object.__setattr__(self, "camera_directions", dirs)

    def _unseen(self) -> np.ndarray:
        """The directions of a Fibonacci sphere that faced no known camera."""
        sphere = _fibonacci_sphere(_SPHERE_DIRECTIONS)
        if not len(self.camera_directions):
            return sphere
        facing = sphere @ (-self.camera_directions).T  # > 0: the surface faces that camera
        return sphere[np.max(facing, axis=1) <= GRAZING_COS]

    @property
    def unseen_fraction(self) -> float:
        """Share of the directions around the object that faced no known camera (1.0 when no
        camera pose is known)."""
        return len(self._unseen()) / _SPHERE_DIRECTIONS

    @property
    def partial(self) -> bool:
        """Whether a large side of the object was never seen (:data:`PARTIAL_UNSEEN`)."""
        return self.unseen_fraction > PARTIAL_UNSEEN

    @property
    def unseen_side(self) -> np.ndarray | None:
        """``(3,)`` unit vector, entry frame, towards the middle of the unseen side; ``None``
        when no camera is known or nothing large is unseen."""
        if not len(self.camera_directions) or not self.partial:
            return None
        mean = self._unseen().sum(axis=0)
        n = float(np.linalg.norm(mean))
        return None if n < 1e-9 else mean / n

    def line(self) -> str:
        """The provenance line, e.g. ``views: 1 · partial · unseen side (+0.12, +0.98, -0.10)
        · cameras (+0.12, +0.98, -0.10)``; :func:`entry_views` reads it back."""
        parts = [f"{VIEWS_LINE} {self.count}", "partial" if self.partial else "complete"]
        side = self.unseen_side
        if side is not None:
            parts.append(f"unseen side {_vec(side)}")
        if len(self.camera_directions):
            parts.append("cameras " + " ".join(_vec(d) for d in self.camera_directions))
        return " · ".join(parts)

    def describe(self) -> str:
        """One sentence for a person: how many views, and which side is missing."""
        n = f"{self.count} view{'s' if self.count != 1 else ''}"
        if not self.partial:
            return f"{n}; no large side left unseen"
        side = self.unseen_side
        if side is None:
            return f"{n}; partial (no camera pose known: the unseen side is not known)"
        away = (
            "the side facing away from the camera"
            if self.count == 1
            else "the side no camera faced"
        )
        return f"{n}; partial: {away} is missing (direction {_vec(side)} in the entry's frame)"

    def added(self, camera_direction: np.ndarray | None) -> EntryViews:
        """These views and one more (whose camera direction, entry frame, may be unknown)."""
        dirs = self.camera_directions
        if camera_direction is not None:
            dirs = np.vstack([dirs, np.asarray(camera_direction, dtype=np.float64).reshape(1, 3)])
        return EntryViews(self.count + 1, dirs)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * i
    return np.c_[np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


_TRIPLE = re.compile(r"\(\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*\)")
_LINE = re.compile(rf"^{VIEWS_LINE} ([0-9]+)\b(.*)$", re.MULTILINE)


def entry_views(provenance: str) -> EntryViews | None:
    """The :class:`EntryViews` recorded in a provenance text (its last ``views:`` line), or
    ``None`` when it records none (an entry from before views were recorded, or an import)."""
    found = list(_LINE.finditer(provenance))
    if not found:
        return None
    count, rest = int(found[-1].group(1)), found[-1].group(2)
    _, _, cams = rest.partition("cameras")
    dirs = [[float(x) for x in m.groups()] for m in _TRIPLE.finditer(cams)]
    try:
        return EntryViews(max(count, 1), np.array(dirs, dtype=np.float64).reshape(-1, 3))
    except InputError:
        return EntryViews(max(count, 1), np.zeros((0, 3)))  # a hand-edited line: count only


def with_views(provenance: str, views: EntryViews) -> str:
    """``provenance`` with its ``views:`` line(s) replaced by ``views.line()`` (appended when
    it has none)."""
    kept = [ln for ln in provenance.splitlines() if not _LINE.match(ln)]
    return "\n".join([*kept, views.line()]) if any(kept) else views.line()


def camera_direction(points: np.ndarray, camera_position: np.ndarray | None) -> np.ndarray | None:
    """The unit vector from ``camera_position`` to the centre of ``points``' bounding box (same
    frame), or ``None`` when the camera is unknown."""
    if camera_position is None:
        return None
    cam = np.asarray(camera_position, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64)
    d = (pts.min(axis=0) + pts.max(axis=0)) / 2.0 - cam
    n = float(np.linalg.norm(d))
    if not np.isfinite(n) or n < 1e-9:
        raise InputError("camera_position: lies at the object's centre (or is not finite)")
    return d / n


def single_view(points: np.ndarray, camera_position: np.ndarray | None) -> EntryViews:
    """The :class:`EntryViews` of a cloud from one RGB-D frame whose camera sat at
    ``camera_position`` (same frame as ``points``; ``None`` when unknown)."""
    d = camera_direction(points, camera_position)
    return EntryViews(1, np.zeros((0, 3)) if d is None else d.reshape(1, 3))


# ---- registering a view to an entry ----------------------------------------------------------


@dataclass(frozen=True)
class ViewMergeConfig:
    """Options of :func:`register_view` and :func:`merge_view` (metres where a length).

    Attributes:
        align: options of GRIM's alignment (the coarse registration); ``AlignConfig()``.
            The view shows the entry's own object, so it is never scaled
            (``memory_scale="none"`` whatever this says).
        icp_voxel: both clouds are voxel-thinned to this for the ICP refinement.
        icp_distances: correspondence cut-offs of the successive point-to-plane ICP stages.
        icp_iterations: iteration cap of each stage.
        inlier_distance: a view point is registered when an entry point lies this close.
        min_fitness: the view is refused when a smaller share of its points is registered.
        duplicate_distance: a view point farther than this from the entry is new surface;
            ``None``: twice the entry's median point spacing.
        max_points: point budget of the merged cloud; ``None``: the larger of
            :data:`DEFAULT_MAX_POINTS` and the entry's own count.
        min_new_share: the view is refused when a smaller share of its points is new surface
            (it shows what the entry already has, e.g. the very view it was taught on).
    """

    align: AlignConfig | None = None
    icp_voxel: float = 0.002
    icp_distances: tuple[float, ...] = (0.01, 0.005, 0.003)
    icp_iterations: int = 30
    inlier_distance: float = 0.005
    min_fitness: float = 0.7
    duplicate_distance: float | None = None
    max_points: int | None = None
    min_new_share: float = 0.02

    def __post_init__(self) -> None:
        lengths = [self.icp_voxel, self.inlier_distance, *self.icp_distances]
        if self.duplicate_distance is not None:
            lengths.append(self.duplicate_distance)
        if not self.icp_distances or not all(np.isfinite(v) and v > 0 for v in lengths):
            raise InputError("ViewMergeConfig: distances must be finite and > 0 metres")
        for name in ("min_fitness", "min_new_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"ViewMergeConfig: {name} {getattr(self, name)} not in [0, 1]")
        if self.icp_iterations < 1 or (self.max_points is not None and self.max_points < 10):
            raise InputError("ViewMergeConfig: icp_iterations >= 1 and max_points >= 10")


@dataclass(frozen=True, eq=False)
class ViewRegistration:
    """Where a view lies in an entry's frame, and how well it fits there.

    Attributes:
        T_entry_from_view: ``(4, 4)`` maps the view's points into the entry's frame.
        fitness: share of the view's points within ``inlier_distance`` of the entry.
        rmse: RMS distance of those points, metres.
        inlier_distance: the distance ``fitness`` was measured at, metres.
        alignment: GRIM's alignment of the entry to the view (before the ICP refinement).
    """

    T_entry_from_view: np.ndarray
    fitness: float
    rmse: float
    inlier_distance: float
    alignment: AlignmentResult


def _check_pair(entry_cloud: FeatureCloud, view: FeatureCloud) -> None:
    if not isinstance(view, FeatureCloud):
        raise InputError(f"view: expected a FeatureCloud, got {type(view).__name__}")
    if entry_cloud.features is None:
        raise InputError(
            "the entry has no per-point features: featurize it first "
            "(`grim-studio memory refeaturize`), then add views"
        )
    if view.features is None:
        raise InputError("the view has no per-point features: featurize it first")


def _o3d_cloud(points: np.ndarray, voxel: float) -> object:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
    return pc


def refine_icp(
    view_points: np.ndarray,
    entry_points: np.ndarray,
    T_entry_from_view: np.ndarray,
    config: ViewMergeConfig,
) -> np.ndarray:
    """Point-to-plane ICP (open3d) of the view onto the entry from ``T_entry_from_view``, one
    stage per cut-off of ``config.icp_distances``; returns the refined transform."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = _o3d_cloud(view_points, config.icp_voxel)
    tgt = _o3d_cloud(entry_points, config.icp_voxel)
    T = np.asarray(T_entry_from_view, dtype=np.float64)
    for dist in config.icp_distances:
        res = reg.registration_icp(
            src,
            tgt,
            float(dist),
            T,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations),
        )
        T = np.asarray(res.transformation, dtype=np.float64).copy()
    return T


def register_view(
    entry_cloud: FeatureCloud, view: FeatureCloud, config: ViewMergeConfig | None = None
) -> ViewRegistration:
    """Register ``view`` (another view of the entry's object, its own frame) to the entry's
    cloud: GRIM's alignment, then ICP (module docstring, step 1).

    Raises:
        InputError: a cloud without features.
        FeatureMismatchError: features of different backbones.
        RegistrationError: fewer than ``min_fitness`` of the view's points lie within
            ``inlier_distance`` of the entry after registration.
    """
    cfg = ViewMergeConfig() if config is None else config
    _check_pair(entry_cloud, view)
    # the same object: a rigid registration (a partial view's spread is no size estimate)
    rigid = dataclasses.replace(cfg.align or AlignConfig(), memory_scale="none")
    alignment = align(entry_cloud, view, rigid)
    view_pts = view.points.astype(np.float64)
    entry_pts = entry_cloud.points.astype(np.float64)
    T = refine_icp(view_pts, entry_pts, invert_transform(alignment.T_scene_from_memory), cfg)
    dist = cKDTree(entry_pts).query(transform_points(T, view_pts))[0]
    inliers = dist <= cfg.inlier_distance
    fitness = float(inliers.mean())
    rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float("inf")
    if fitness < cfg.min_fitness:
        raise RegistrationError(
            f"the view does not register to the entry: after alignment and ICP only "
            f"{100 * fitness:.0f}% of its points lie within {1e3 * cfg.inlier_distance:.0f} mm "
            f"of the entry (at least {100 * cfg.min_fitness:.0f}% needed). It shows another "
            "object, or too little of the surface the entry already has: capture a view that "
            "overlaps the entry more. The entry was not changed."
        )
    return ViewRegistration(T, fitness, rmse, cfg.inlier_distance, alignment)


# ---- merging ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MergedView:
    """The result of :func:`merge_view`.

    Attributes:
        entry: the entry with the merged cloud and the new ``views:`` line (same id and
            revision as the input; the store makes the new revision).
        registration: how the view was registered.
        views: the entry's views after the merge.
        new_points: view points that were new surface (before any thinning).
        n_points: points of the merged cloud.
    """

    entry: MemoryEntry
    registration: ViewRegistration
    views: EntryViews
    new_points: int
    n_points: int


def _spacing(points: np.ndarray, sample: int = 2000) -> float:
    """Median nearest-neighbour distance of ``points`` (on a seeded sample of them)."""
    idx = np.random.default_rng(0).permutation(len(points))[:sample]
    d = cKDTree(points).query(points[idx], k=2)[0][:, 1]
    return float(np.median(d)) if len(d) else 0.0


def _voxel_first(points: np.ndarray, order: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point, in ``order``, of each occupied voxel (sorted)."""
    cells = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int per voxel
    _, first = np.unique(keys[order], return_index=True)
    return np.sort(order[first])


def thin_to_budget(points: np.ndarray, priority: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``points`` (sorted): all of them when they fit,
    else one per voxel of the smallest voxel (bisection) that fits, the lowest ``priority``
    winning each voxel (ties: the earlier point)."""
    n = len(points)
    if n <= max_points:
        return np.arange(n)
    order = np.lexsort((np.arange(n), priority))
    lo, hi = 0.0, float(np.ptp(points, axis=0).max()) or 1.0
    best = _voxel_first(points, order, hi)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        idx = _voxel_first(points, order, mid)
        if len(idx) <= max_points:
            hi, best = mid, idx
        else:
            lo = mid
    return best


def _stack(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    return None if a is None or b is None else np.concatenate([a, b])


def _merged_cloud(
    entry_cloud: FeatureCloud, view: FeatureCloud, T: np.ndarray, keep: np.ndarray
) -> FeatureCloud:
    """The entry's points followed by the view's points ``keep`` mapped by ``T``."""
    part = view.subset(keep)
    normals = None
    if entry_cloud.normals is not None and part.normals is not None:
        normals = np.concatenate([entry_cloud.normals, part.normals @ T[:3, :3].T])
    filled = None
    if entry_cloud.feature_filled is not None or part.feature_filled is not None:
        filled = np.concatenate(
            [
                np.zeros(len(entry_cloud), bool)
                if entry_cloud.feature_filled is None
                else entry_cloud.feature_filled,
                np.zeros(len(part), bool) if part.feature_filled is None else part.feature_filled,
            ]
        )
    return FeatureCloud(
        points=np.concatenate([entry_cloud.points, transform_points(T, part.points)]),
        colors=_stack(entry_cloud.colors, part.colors),
        normals=normals,
        features=_stack(entry_cloud.features, part.features),
        feature_model=entry_cloud.feature_model,
        feature_filled=filled,
    )


def merge_view(
    entry: MemoryEntry,
    view: FeatureCloud,
    *,
    camera_position: np.ndarray | None = None,
    note: str = "",
    config: ViewMergeConfig | None = None,
    registration: ViewRegistration | None = None,
) -> MergedView:
    """``entry`` with another view of its object merged into its cloud (module docstring).

    Args:
        entry: a featurized memory entry.
        view: the new view's object cloud with features of the entry's backbone, in its own
            frame (the object may have moved since the entry was made).
        camera_position: ``(3,)`` the view's camera centre in the view's frame, or ``None``.
        note: where the view came from, for the provenance line of the merge.
        config: options (:class:`ViewMergeConfig`).
        registration: a :func:`register_view` result for this very pair, to skip registering.

    Raises:
        RegistrationError: the view does not register to the entry.
        InputError: the view adds almost no new surface (``min_new_share``).
    """
    cfg = ViewMergeConfig() if config is None else config
    reg = register_view(entry.cloud, view, cfg) if registration is None else registration
    T = reg.T_entry_from_view
    mapped = transform_points(T, view.points.astype(np.float64))
    entry_pts = entry.cloud.points.astype(np.float64)
    new = new_surface(entry_pts, mapped, cfg)
    keep = at_entry_density(entry_pts, mapped, new)
    merged = _thinned(_merged_cloud(entry.cloud, view, T, keep), len(entry.cloud), cfg)
    cam = (
        None
        if camera_position is None
        else transform_points(T, np.reshape(camera_position, (1, 3)))[0]
    )
    before = entry_views(entry.provenance) or EntryViews(1, np.zeros((0, 3)))
    views = before.added(camera_direction(mapped, cam))
    line = (
        f"[view {views.count} added{' from ' + note if note else ''}: registration fitness "
        f"{reg.fitness:.2f} at {1e3 * reg.inlier_distance:.0f} mm, RMSE {1e3 * reg.rmse:.1f} mm, "
        f"{len(new):,} new points, {len(merged):,} points in all]"
    )
    provenance = with_views(f"{entry.provenance}\n{line}" if entry.provenance else line, views)
    out = dataclasses.replace(entry, cloud=merged, provenance=provenance)
    return MergedView(out, reg, views, int(len(new)), len(merged))


def at_entry_density(entry_points: np.ndarray, mapped: np.ndarray, new: np.ndarray) -> np.ndarray:
    """``new`` (indices into the view's ``mapped`` points) thinned to one point per voxel of the
    entry's own point spacing when the view is more than :data:`DENSER_VIEW` times denser (an
    entry thinned to the memory's budget, :func:`grim.memory.thin_to_entry_budget`): the merged
    cloud keeps one density, so no dense patch outweighs the rest in the alignment and the same
    view added again is still seen as surface the entry has."""
    if len(new) < 2:
        return new
    spacing = _spacing(entry_points)
    if spacing <= DENSER_VIEW * _spacing(mapped):
        return new
    pts, order = mapped[new], np.arange(len(new))
    # the smallest voxel (bisection) whose thinned points lie as far apart as the entry's
    lo, hi = spacing, 4.0 * spacing
    best = _voxel_first(pts, order, hi)
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        idx = _voxel_first(pts, order, mid)
        if len(idx) < 2 or _spacing(pts[idx]) >= spacing:
            hi, best = mid, idx
        else:
            lo = mid
    return new[best]


def new_surface(
    entry_points: np.ndarray, mapped: np.ndarray, config: ViewMergeConfig
) -> np.ndarray:
    """Indices of the view's points (``mapped`` into the entry's frame) farther than
    ``duplicate_distance`` from the entry; refuses a view with too few of them."""
    dup = config.duplicate_distance
    if dup is None:
        dup = 2 * _spacing(entry_points)
    new = np.flatnonzero(cKDTree(entry_points).query(mapped)[0] > dup)
    if len(new) < config.min_new_share * len(mapped):
        raise InputError(
            f"the view adds almost no new surface ({len(new):,} of its {len(mapped):,} points "
            "are new): it shows what the entry already has. Capture the object from another "
            "side. The entry was not changed."
        )
    return new


def _thinned(merged: FeatureCloud, n_entry: int, config: ViewMergeConfig) -> FeatureCloud:
    """``merged`` (the entry's ``n_entry`` points first) thinned to the point budget: per voxel
    a point a camera saw beats a filled one, the entry's beats the view's."""
    budget = (
        config.max_points if config.max_points is not None else max(DEFAULT_MAX_POINTS, n_entry)
    )
    filled = merged.feature_filled
    seen_rank = np.zeros(len(merged), int) if filled is None else 2 * filled.astype(int)
    from_view = (np.arange(len(merged)) >= n_entry).astype(int)
    return merged.subset(thin_to_budget(merged.points, seen_rank + from_view, budget))
