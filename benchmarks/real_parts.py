"""Part labels of real single-view clouds from their geometry alone, for ``bench_real.py``.

A real view has no part annotation, but for a mug, a pan and a spatula the part a task needs
follows from the shape, so it is measured here instead of drawn by hand. Each labeller first
keeps the main object (:func:`main_object`: a depth camera also sees the table through and
beside thin parts, centimetres away from the object); what it drops is ``other``.

* **mug** (:func:`label_mug`): the body is a cylinder. For each of 150 axis directions a
  circle is fitted (RANSAC) to the wall points seen along it (normals perpendicular to the
  direction) and scored by inliers times the share of the circle they cover -- a cylinder is
  seen all round (the outside of the near wall, the inside of the far one), the side outline of
  a mug seen across its axis only in patches; the best few are refined by least squares. The
  *handle* sticks out of the wall, within the body's height, in one sector around the axis; the
  *rim* is the top band. Which end is the top is checked, not assumed: the base is the end with
  points near the axis, else the open top is the end whose wall is seen further round.
* **pan** (:func:`label_pan`): the body is a disc seen along its normal (the shortest principal
  axis, or the middle one when the wide end projects rounder along it, then the body's own
  shortest axis); a circle is fitted to the outline of the wide end; the *handle* is what lies
  outside the circle on the handle's side.
* **spatula** (:func:`label_spatula`): the points near the dominant line (RANSAC), their width
  profile along it: the *blade* is the wide end up to where the width falls halfway to the
  handle's, the *handle* the narrow rest.

:func:`grasp_part` names the part a grasp holds: the majority label of the cloud points
between its pads (:meth:`grim.gripper.GripperModel.closing_region`), else the label of the
point nearest its centre. Every function takes plain ``(N, 3)`` arrays (metres) and is
deterministic (seeded RANSAC). Pictures of the labelled real views: ``docs/benchmarks/real.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from grim.errors import InputError
from grim.geometry import estimate_normals
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.types import Grasp

OTHER = "other"
MUG_PARTS = ("body", "rim", "handle", OTHER)
PAN_PARTS = ("body", "handle", OTHER)
SPATULA_PARTS = ("blade", "handle", OTHER)

WALL_TOLERANCE = 0.003
"""Metres: a wall point lies this close to the fitted cylinder (real noise is 1-2 mm)."""
MUG_RADIUS = (0.02, 0.09)
"""Plausible mug body radii, metres (RANSAC circles outside are rejected)."""
PAN_RADIUS = (0.03, 0.2)
"""Plausible pan body radii, metres."""
HANDLE_REACH = 0.06
"""Metres beyond the mug wall a handle can reach; farther points are ``other``."""
HANDLE_SECTOR_DEG = 35.0
"""Half-angle around the axis of the mug handle's sector (handles are planar loops)."""
LINE_TOLERANCE = 0.035
"""Metres from a spatula's dominant line its points lie within (half a blade's width)."""


# ---- records ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cylinder:
    """A mug body: ``centre`` on the axis, unit ``axis`` (towards the top when ``up_checked``),
    ``radius``, and the axial coordinates ``bottom < top`` of the wall, all metres."""

    centre: np.ndarray
    axis: np.ndarray
    radius: float
    bottom: float
    top: float
    up_checked: bool

    def axial(self, points: np.ndarray) -> np.ndarray:
        return (points - self.centre) @ self.axis

    def radial(self, points: np.ndarray) -> np.ndarray:
        rel = points - self.centre
        return np.linalg.norm(rel - np.outer(rel @ self.axis, self.axis), axis=1)


@dataclass(frozen=True)
class Disc:
    """A pan body: ``centre`` (3,), unit ``normal``, ``radius`` (metres) of its outline seen
    along the normal, and the unit in-plane ``handle_direction`` from the centre."""

    centre: np.ndarray
    normal: np.ndarray
    radius: float
    handle_direction: np.ndarray

    def in_plane(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` offsets from the centre with the normal component removed."""
        rel = points - self.centre
        return rel - np.outer(rel @ self.normal, self.normal)


@dataclass(frozen=True)
class Stick:
    """A spatula: ``origin`` (3,) on its line, unit ``axis`` from the handle end towards the
    blade end, unit ``width_axis``; ``boundary``: the axial coordinate where the blade begins;
    ``profile``: ``(B, 2)`` rows ``(axial coordinate, width)`` of the width profile."""

    origin: np.ndarray
    axis: np.ndarray
    width_axis: np.ndarray
    boundary: float
    profile: np.ndarray


@dataclass(frozen=True, eq=False)
class PartLabels:
    """The parts of one cloud: ``labels[i]`` indexes ``names`` for point ``i``; ``fit`` is the
    shape they were read from."""

    category: str
    names: tuple[str, ...]
    labels: np.ndarray
    fit: Cylinder | Disc | Stick

    def mask(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise InputError(f"no part {name!r} for a {self.category}; parts: {self.names}")
        return self.labels == self.names.index(name)

    def fraction(self, name: str) -> float:
        return float(self.mask(name).mean())

    def name_of(self, index: np.ndarray) -> np.ndarray:
        return np.asarray(self.names, dtype=object)[self.labels[index]]


# ---- small geometry --------------------------------------------------------------------------


def _checked_points(points: np.ndarray, min_points: int = 50) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < min_points:
        raise InputError(
            f"points: expected an (N, 3) array with N >= {min_points}, got {pts.shape}"
        )
    if not np.isfinite(pts).all():
        raise InputError("points: contains NaN or infinite values")
    return pts


def _hemisphere(n: int) -> np.ndarray:
    """``(n, 3)`` unit directions spread evenly over the upper hemisphere (Fibonacci)."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _plane_basis(d: np.ndarray) -> np.ndarray:
    """``(2, 3)`` orthonormal rows spanning the plane perpendicular to unit ``d``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(d, e1)])


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and ``(3, 3)`` rows = principal axes, longest first."""
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    return mean, vt


def _circle_lsq(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares (Kasa) circle through 2D points: centre, radius."""
    A = np.c_[2.0 * xy, np.ones(len(xy))]
    b = (xy**2).sum(axis=1)
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    centre = sol[:2]
    return centre, float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))


def _ransac_circle(
    xy: np.ndarray, radius_range: tuple[float, float], rng: np.random.Generator, trials: int = 200
) -> tuple[np.ndarray, float, int]:
    """The circle through three of ``xy`` with the most points within :data:`WALL_TOLERANCE`
    (radius in ``radius_range``), refit to its inliers: centre, radius, inlier count."""
    if len(xy) < 3:
        return np.zeros(2), 0.0, 0
    tri = xy[rng.integers(0, len(xy), size=(trials, 3))]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]))
    d += 2.0 * c[:, 0] * (a[:, 1] - b[:, 1])
    ok = np.abs(d) > 1e-12
    sq = [(p**2).sum(axis=1) for p in (a, b, c)]
    ux = sq[0] * (b[:, 1] - c[:, 1]) + sq[1] * (c[:, 1] - a[:, 1]) + sq[2] * (a[:, 1] - b[:, 1])
    uy = sq[0] * (c[:, 0] - b[:, 0]) + sq[1] * (a[:, 0] - c[:, 0]) + sq[2] * (b[:, 0] - a[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        centres = np.c_[ux / d, uy / d]
    radii = np.linalg.norm(centres - a, axis=1)
    ok &= (radii >= radius_range[0]) & (radii <= radius_range[1])
    if not ok.any():
        return np.zeros(2), 0.0, 0
    centres, radii = centres[ok], radii[ok]
    dist = np.linalg.norm(xy[None, :, :] - centres[:, None, :], axis=2)
    counts = (np.abs(dist - radii[:, None]) < WALL_TOLERANCE).sum(axis=1)
    k = int(np.argmax(counts))
    inliers = np.abs(dist[k] - radii[k]) < WALL_TOLERANCE
    centre, radius = _circle_lsq(xy[inliers]) if inliers.sum() >= 3 else (centres[k], radii[k])
    return centre, radius, int(counts[k])


def main_object(points: np.ndarray, link: float = 0.03, voxel: float = 0.005) -> np.ndarray:
    """``(N,)`` bool: the points of the largest cluster whose pieces lie within ``link``
    metres of each other (single linkage on ``voxel`` cells). What it drops is what a depth
    camera sees through or beside a thin object: the table several centimetres below."""
    cells, inverse = np.unique(
        np.floor(points / voxel).astype(np.int64), axis=0, return_inverse=True
    )
    inverse = inverse.ravel()
    centres = np.zeros((len(cells), 3))
    np.add.at(centres, inverse, points)
    centres /= np.bincount(inverse, minlength=len(cells))[:, None]
    pairs = cKDTree(centres).query_pairs(link, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(cells), len(cells))
    )
    _, cluster = connected_components(graph, directed=False)
    sizes = np.bincount(cluster[inverse])
    return cluster[inverse] == int(np.argmax(sizes))


# ---- mug -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Circle:
    """A wall circle seen along ``axis``: ``centre`` (3D, in the plane through the origin),
    ``radius``, inlier count and the share of 10-degree sectors around it with inliers."""

    axis: np.ndarray
    centre: np.ndarray
    radius: float
    inliers: int
    coverage: float

    @property
    def score(self) -> float:
        """Inliers times coverage: a true cylinder is seen all round (the outside of the near
        wall, the inside of the far one), the side outline of a box-like shape only in
        patches."""
        return self.inliers * self.coverage


def _circle_along(
    points: np.ndarray,
    normals: np.ndarray,
    d: np.ndarray,
    rng: np.random.Generator,
    max_points: int | None = None,
    trials: int = 200,
) -> _Circle:
    """The wall circle seen along ``d``, fitted (RANSAC) to the points whose normal is
    perpendicular to ``d``, at most ``max_points`` of them (a seeded subsample)."""
    wall = np.flatnonzero(np.abs(normals @ d) < 0.3)
    if max_points is not None and len(wall) > max_points:
        wall = rng.choice(wall, max_points, replace=False)
    basis = _plane_basis(d)
    xy = points[wall] @ basis.T
    centre, radius, count = _ransac_circle(xy, MUG_RADIUS, rng, trials)
    inl = np.abs(np.linalg.norm(xy - centre, axis=1) - radius) < WALL_TOLERANCE
    azimuth = np.arctan2(xy[inl, 1] - centre[1], xy[inl, 0] - centre[0])
    sector = ((azimuth + np.pi) / (2 * np.pi) * 36).astype(int) % 36
    coverage = float((np.bincount(sector, minlength=36) >= 2).mean())
    return _Circle(d, centre @ basis, radius, count, coverage)


def _axis_candidates(
    points: np.ndarray, normals: np.ndarray, rng: np.random.Generator, keep: int = 3
) -> list[_Circle]:
    """The best wall circles over a coarse grid of 150 directions (about 10 degrees apart;
    600 wall points and 60 RANSAC trials each), ``keep`` of them at least 15 degrees apart."""
    circles = [_circle_along(points, normals, d, rng, 600, 60) for d in _hemisphere(150)]
    chosen: list[_Circle] = []
    for c in sorted(circles, key=lambda c: -c.score):
        if all(abs(c.axis @ k.axis) < np.cos(np.radians(15.0)) for k in chosen):
            chosen.append(c)
        if len(chosen) == keep:
            break
    return chosen


def _refine_cylinder(points: np.ndarray, circle: _Circle) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares (soft L1) of the distance to the axis minus the radius over the points
    near the circle's cylinder: axis direction, a centre point and the radius."""
    d, basis = circle.axis, _plane_basis(circle.axis)
    near = np.abs(_radial(points, circle.centre, d) - circle.radius) < 3 * WALL_TOLERANCE
    pts = points[near]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        axis = d + x[0] * basis[0] + x[1] * basis[1]
        axis /= np.linalg.norm(axis)
        return axis, circle.centre + x[2] * basis[0] + x[3] * basis[1], float(x[4])

    def residual(x: np.ndarray) -> np.ndarray:
        axis, c, r = unpack(x)
        return _radial(pts, c, axis) - r

    x0 = np.array([0.0, 0.0, 0.0, 0.0, circle.radius])
    fit = least_squares(residual, x0, loss="soft_l1", f_scale=WALL_TOLERANCE)
    return unpack(fit.x)


def _radial(points: np.ndarray, centre: np.ndarray, axis: np.ndarray) -> np.ndarray:
    rel = points - centre
    return np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)


def fit_cylinder(points: np.ndarray, normals: np.ndarray, seed: int = 0) -> Cylinder:
    """The mug body's cylinder (module docstring): the best circles of a coarse direction
    search, each refined by least squares and scored again on all the wall points; raises
    :class:`InputError` when no direction shows a wall circle of a mug's size."""
    rng = np.random.default_rng(seed)
    best: _Circle | None = None
    for coarse in _axis_candidates(points, normals, rng):
        if coarse.inliers < 20:
            continue
        axis, _, _ = _refine_cylinder(points, coarse)
        circle = _circle_along(points, normals, axis, rng, 3000)
        if best is None or circle.score > best.score:
            best = circle
    if best is None or best.inliers < 30:
        raise InputError("no cylinder of a mug's size found in the cloud")
    axis, centre, radius = _refine_cylinder(points, best)
    wall = np.abs(_radial(points, centre, axis) - radius) < WALL_TOLERANCE
    bottom, top = np.percentile((points[wall] - centre) @ axis, [1.0, 99.0])
    axis, bottom, top, checked = _orient(points, centre, axis, radius, bottom, top)
    return Cylinder(centre + axis * bottom, axis, radius, 0.0, float(top - bottom), checked)


def _orient(
    points: np.ndarray,
    centre: np.ndarray,
    axis: np.ndarray,
    radius: float,
    bottom: float,
    top: float,
) -> tuple[np.ndarray, float, float, bool]:
    """Flip the axis so it points from the base to the open top, by the first of two checks
    that decides: the base is the end near which points lie close to the axis (the base seen
    from inside or out); the open top is the end whose wall is seen further round (through
    the opening the far wall's inside shows). Unchecked (kept as is) when neither decides."""
    h = (points - centre) @ axis
    r = _radial(points, centre, axis)
    inside = (r < 0.5 * radius) & (h > bottom - 0.01) & (h < top + 0.01)
    if inside.sum() >= max(20, 0.01 * len(points)):
        flip = bool(np.median(h[inside]) > 0.5 * (bottom + top))
    else:
        band = 0.25 * (top - bottom)
        wall = np.abs(r - radius) < 0.01
        low = _azimuth_coverage(points[wall & (h < bottom + band)], centre, axis)
        high = _azimuth_coverage(points[wall & (h > top - band)], centre, axis)
        if abs(high - low) < 0.15:
            return axis, bottom, top, False
        flip = low > high
    return (-axis, -top, -bottom, True) if flip else (axis, bottom, top, True)


def _azimuth_coverage(points: np.ndarray, centre: np.ndarray, axis: np.ndarray) -> float:
    """Share of the 36 sectors around the axis that hold at least 3 of ``points``."""
    basis = _plane_basis(axis)
    xy = (points - centre) @ basis.T
    sector = ((np.arctan2(xy[:, 1], xy[:, 0]) + np.pi) / (2 * np.pi) * 36).astype(int) % 36
    return float((np.bincount(sector, minlength=36) >= 3).mean())


def _handle_sector(azimuth: np.ndarray) -> np.ndarray:
    """Mask of the azimuths (radians) within :data:`HANDLE_SECTOR_DEG` of their densest
    direction (a handle is a loop in one plane through the axis)."""
    if len(azimuth) == 0:
        return np.zeros(0, dtype=bool)
    bins = np.linspace(-np.pi, np.pi, 73)
    hist = np.histogram(azimuth, bins)[0].astype(float)
    smooth = sum(np.roll(hist, k) for k in (-2, -1, 0, 1, 2))
    mode = 0.5 * (bins[:-1] + bins[1:])[int(np.argmax(smooth))]
    diff = np.angle(np.exp(1j * (azimuth - mode)))
    return np.abs(diff) < np.radians(HANDLE_SECTOR_DEG)


def label_mug(points: np.ndarray, seed: int = 0) -> PartLabels:
    """Body, rim, handle (and ``other``) of a mug cloud (module docstring)."""
    pts = _checked_points(points)
    keep = main_object(pts)
    cyl = fit_cylinder(pts[keep], estimate_normals(pts[keep]), seed)
    h, excess = cyl.axial(pts), cyl.radial(pts) - cyl.radius
    height = cyl.top - cyl.bottom
    handle = (excess > max(0.008, 0.15 * cyl.radius)) & (excess < HANDLE_REACH)
    handle &= (h > cyl.bottom + 0.1 * height) & (h < cyl.top + 0.015) & keep
    rel = (pts[handle] - cyl.centre) @ _plane_basis(cyl.axis).T
    handle[handle] = _handle_sector(np.arctan2(rel[:, 1], rel[:, 0]))
    other = (excess > 0.015) | (h < cyl.bottom - 0.01) | (h > cyl.top + 0.015) | ~keep
    labels = np.full(len(pts), MUG_PARTS.index("body"))
    labels[h > cyl.top - max(0.008, 0.12 * height)] = MUG_PARTS.index("rim")
    labels[other] = MUG_PARTS.index(OTHER)
    labels[handle] = MUG_PARTS.index("handle")
    return PartLabels("mug", MUG_PARTS, labels, cyl)


# ---- pan -------------------------------------------------------------------------------------


def _width_profile(s: np.ndarray, w: np.ndarray, n_bins: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Bin centres along ``s`` and the width (5th to 95th percentile of ``w``) in each bin;
    NaN where a bin holds fewer than 5 points."""
    lo, hi = np.percentile(s, [0.5, 99.5])
    edges = np.linspace(float(lo), float(hi), n_bins + 1)
    which = np.clip(np.searchsorted(edges, s) - 1, 0, n_bins - 1)
    widths = np.full(n_bins, np.nan)
    for k in range(n_bins):
        wk = w[which == k]
        if len(wk) >= 5:
            lo, hi = np.percentile(wk, [5.0, 95.0])
            widths[k] = hi - lo
    return 0.5 * (edges[:-1] + edges[1:]), widths


def _wide_end_sign(centres: np.ndarray, widths: np.ndarray) -> float:
    """+1 when the object is wider at its high-``s`` end (mean width of the outer thirds)."""
    third = max(1, len(widths) // 3)
    low, high = np.nanmean(widths[:third]), np.nanmean(widths[-third:])
    return 1.0 if high > low else -1.0


def _outline_circle(
    xy: np.ndarray, centre: np.ndarray, away: np.ndarray
) -> tuple[np.ndarray, float]:
    """A circle fitted to the outline of a disc: the farthest point from ``centre`` in each
    10-degree sector, leaving out the sectors within 45 degrees of the unit direction
    ``away`` (where the handle leaves) and outline points beyond 1.4 times their median."""
    rel = xy - centre
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    dist = np.linalg.norm(rel, axis=1)
    sector = ((angle + np.pi) / (2 * np.pi) * 36).astype(int) % 36
    far = np.full(36, -1)
    for k in np.unique(sector):
        idx = np.flatnonzero(sector == k)
        far[k] = idx[np.argmax(dist[idx])]
    far = far[far >= 0]
    toward = rel[far] @ away / np.maximum(dist[far], 1e-12) > np.cos(np.radians(45.0))
    far = far[~toward & (dist[far] < 1.4 * np.median(dist[far]))]
    if len(far) < 3:
        return centre, float(np.median(dist))
    return _circle_lsq(xy[far])


def fit_disc(points: np.ndarray) -> Disc:
    """The pan body (module docstring): the disc normal is the shortest principal axis, or
    the middle one when the wide end projects rounder along it; its circle is fitted to the
    outline of the wide end; then the normal is the shortest principal axis of the body alone
    (a handle rising from the rim tilts the whole cloud's) and the circle is fitted again."""
    mean, axes = _principal_axes(points)
    disc, _ = min((_disc_along(points, mean, axes[0], n) for n in (axes[2], axes[1])), key=_second)
    body = np.linalg.norm(disc.in_plane(points), axis=1) < disc.radius
    if body.sum() >= 10:
        normal = _principal_axes(points[body])[1][2]
        disc, _ = _disc_along(points, mean, axes[0], normal * np.sign(normal @ disc.normal))
    if not PAN_RADIUS[0] <= disc.radius <= PAN_RADIUS[1]:
        raise InputError(f"no pan body found: the disc's radius {disc.radius:.3f} m is implausible")
    return disc


def _second(pair: tuple[Disc, float]) -> float:
    return pair[1]


def _disc_along(
    points: np.ndarray, mean: np.ndarray, long_axis: np.ndarray, normal: np.ndarray
) -> tuple[Disc, float]:
    """The disc seen along ``normal`` and how far from round its wide end's outline is (RMS
    outline residual over the radius)."""
    e1 = long_axis - (long_axis @ normal) * normal
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(normal, e1)])
    xy = (points - mean) @ basis.T
    centres, widths = _width_profile(xy[:, 0], xy[:, 1])
    sign = _wide_end_sign(centres, widths)
    wide = centres[np.nan_to_num(widths) > 0.6 * np.nanmax(widths)]
    body = (xy[:, 0] * sign >= (wide * sign).min()) & (xy[:, 0] * sign <= (wide * sign).max())
    centre = xy[body].mean(axis=0)
    away = np.array([-sign, 0.0])
    for _ in range(3):
        centre, radius = _outline_circle(xy[body], centre, away)
    ring = np.linalg.norm(xy[body] - centre, axis=1)
    outline = np.sort(ring)[-max(3, len(ring) // 20) :]
    roundness = float(np.sqrt(np.mean((outline - radius) ** 2)) / max(radius, 1e-6))
    centre3 = mean + centre @ basis
    return Disc(centre3, normal, float(radius), basis[0] * -sign), roundness


def label_pan(points: np.ndarray) -> PartLabels:
    """Body, handle (and ``other``) of a pan cloud (module docstring)."""
    pts = _checked_points(points)
    keep = main_object(pts)
    disc = fit_disc(pts[keep])
    rel = disc.in_plane(pts)
    dist = np.linalg.norm(rel, axis=1)
    outside = dist > disc.radius + max(0.005, 0.05 * disc.radius)
    toward = rel @ disc.handle_direction > dist * np.cos(np.radians(40.0))
    labels = np.full(len(pts), PAN_PARTS.index("body"))
    labels[(dist > disc.radius + 0.015) & ~toward] = PAN_PARTS.index(OTHER)
    labels[outside & toward] = PAN_PARTS.index("handle")
    labels[~keep] = PAN_PARTS.index(OTHER)
    return PartLabels("pan", PAN_PARTS, labels, disc)


# ---- spatula ---------------------------------------------------------------------------------


def _ransac_line(
    points: np.ndarray, rng: np.random.Generator, trials: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """The line through two of ``points`` with the most points within
    :data:`LINE_TOLERANCE` (lines shorter than 5 cm between the pair are skipped), refitted to
    its inliers: a point on it and its unit direction."""
    i, j = rng.integers(0, len(points), size=(2, trials))
    d = points[j] - points[i]
    length = np.linalg.norm(d, axis=1)
    ok = length > 0.05
    best, best_count = None, -1
    for k in np.flatnonzero(ok):
        u = d[k] / length[k]
        rel = points - points[i[k]]
        count = int((np.linalg.norm(rel - np.outer(rel @ u, u), axis=1) < LINE_TOLERANCE).sum())
        if count > best_count:
            best, best_count = (points[i[k]], u), count
    if best is None:
        raise InputError("no spatula found: the cloud is shorter than 5 cm")
    origin, u = best
    rel = points - origin
    inliers = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1) < LINE_TOLERANCE
    mean, axes = _principal_axes(points[inliers])
    return mean, axes[0]


def fit_stick(points: np.ndarray, seed: int = 0) -> tuple[Stick, np.ndarray]:
    """The spatula's line, width axis and blade boundary (module docstring), and the mask of
    the points near its line."""
    origin, axis = _ransac_line(points, np.random.default_rng(seed))
    rel = points - origin
    along = rel @ axis
    near = np.linalg.norm(rel - np.outer(along, axis), axis=1) < LINE_TOLERANCE
    across = rel[near] - np.outer(along[near], axis)
    width_axis = _principal_axes(across)[1][0]
    centres, widths = _width_profile(along[near], across @ width_axis)
    sign = _wide_end_sign(centres, widths)
    axis, centres, widths = axis * sign, centres * sign, widths
    order = np.argsort(-centres)  # from the blade end inwards
    centres, widths = centres[order], widths[order]
    valid = ~np.isnan(widths)
    half = len(widths) // 2
    blade_width = np.nanpercentile(widths[:half], 90)
    handle_width = np.nanmedian(widths[half:]) if valid[half:].any() else 0.0
    threshold = 0.5 * (blade_width + handle_width)
    start = int(np.nanargmax(np.where(valid[:half], widths[:half], -np.inf)))
    below = np.flatnonzero(valid & (np.arange(len(widths)) > start) & (widths < threshold))
    boundary = centres[below[0]] if len(below) else centres[-1]
    bin_half = 0.5 * abs(centres[0] - centres[1]) if len(centres) > 1 else 0.0
    profile = np.c_[centres, widths][::-1]
    stick = Stick(origin, axis, width_axis, float(boundary + bin_half), profile)
    return stick, near


def label_spatula(points: np.ndarray, seed: int = 0) -> PartLabels:
    """Blade, handle (and ``other``) of a spatula cloud (module docstring)."""
    pts = _checked_points(points)
    keep = main_object(pts)
    stick, near = fit_stick(pts[keep], seed)
    along = (pts - stick.origin) @ stick.axis
    labels = np.full(len(pts), SPATULA_PARTS.index("handle"))
    labels[along >= stick.boundary] = SPATULA_PARTS.index("blade")
    outside = np.ones(len(pts), dtype=bool)
    outside[np.flatnonzero(keep)[near]] = False
    labels[outside] = SPATULA_PARTS.index(OTHER)
    return PartLabels("spatula", SPATULA_PARTS, labels, stick)


# ---- the parts a grasp holds -----------------------------------------------------------------


def between_pads(
    points: np.ndarray, grasp: Grasp, gripper: GripperModel = DEFAULT_GRIPPER
) -> np.ndarray:
    """``(N,)`` bool: the points inside the box the finger pads sweep when ``grasp`` closes."""
    R, t = grasp.pose[:3, :3], grasp.pose[:3, 3]
    local = (np.asarray(points, dtype=np.float64) - t) @ R
    centre, half = gripper.closing_region(grasp.width)
    return np.all(np.abs(local - centre) <= half, axis=1)


def grasp_part(
    grasp: Grasp,
    points: np.ndarray,
    parts: PartLabels,
    gripper: GripperModel = DEFAULT_GRIPPER,
) -> str:
    """The part ``grasp`` holds: the majority label of the points between its pads, else the
    label of the point nearest its centre."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) != len(parts.labels):
        raise InputError(f"points: {len(pts)} rows, but the labels are for {len(parts.labels)}")
    inside = between_pads(pts, grasp, gripper)
    if inside.any():
        counts = np.bincount(parts.labels[inside], minlength=len(parts.names))
        return parts.names[int(np.argmax(counts))]
    nearest = int(np.argmin(np.linalg.norm(pts - grasp.pose[:3, 3], axis=1)))
    return parts.names[int(parts.labels[nearest])]


LABELLERS: Mapping[str, Callable[[np.ndarray], PartLabels]] = MappingProxyType(
    {"mug": label_mug, "pan": label_pan, "spatula": label_spatula}
)
