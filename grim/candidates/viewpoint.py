"""The camera of a single-view cloud, estimated from the cloud alone.

A depth camera sees only what faces it: from its direction no point of a single-view cloud
lies behind another one, while a complete object (or a cloud fused from views around it) hides
about half of itself from every direction. :func:`estimate_viewpoint` looks at the cloud from
evenly spread directions (a Fibonacci sphere, no randomness but the seeded subsample), counts in
each the points that lie clearly behind a nearer point of the same image cell (an orthographic
z-buffer whose cells hold a few points), and calls the cloud a single view when some direction
sees nearly all of it. Every direction that does as well as the best one up to a small slack
sees the whole cloud; their mean, the centre of that cone, is the estimated viewing direction.

An orthographic view cannot tell the camera's distance, and a real view is a perspective one:
the centre is the one of a few typical RGB-D working distances along the cap's centre and its
best directions from which (in perspective) most of the cloud is seen, and that share decides.
The default threshold, 93 %, is what real single views need (flying pixels, grazing rims: the
TaskGrasp demo pan is seen 94 % from its best camera); clouds fused from views 90 degrees or
more apart stay below 89 %, and a cloud taken for one view by mistake only gains one-face
grasps kept in front of its surfaces (docs/benchmarks/sampler.md).

A cloud straight from a depth camera is usually in that camera's frame (Open3D's RGB-D clouds,
ROS optical frames, GraspNet's captures): when the frame's origin lies outside the cloud and
sees at least as much of it as the threshold asks, the origin is the estimate. That also settles
the one thing the directions cannot: from which of a thin shell's two sides it was seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from grim._validate import as_array
from grim.errors import InputError


@dataclass(frozen=True)
class ViewpointEstimate:
    """A camera centre for a cloud that looks like one view, and how sure the estimate is.

    Attributes:
        centre: ``(3,)`` float64 the estimated camera centre, in the cloud's frame.
        direction: ``(3,)`` unit vector from the cloud's centroid towards ``centre``.
        visible: share in [0, 1] of the (subsampled) points that no nearer point hides when the
            cloud is seen from ``direction`` -- near 1 for a single view.
        cone_deg: half-angle (degrees) of the cone of directions that see the cloud as well as
            the best one (up to the slack): how loosely the direction is pinned down; 0 when
            the frame's origin was taken.
        reason: one line saying why the cloud was taken for a single view.
    """

    centre: np.ndarray
    direction: np.ndarray
    visible: float
    cone_deg: float
    reason: str


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``(n, 3)`` unit vectors spread evenly over the sphere (deterministic)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _image_axes(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to each direction (image u and v)."""
    helper = np.where(
        (np.abs(directions[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]
    )
    u = np.cross(directions, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(directions, u)


def visible_shares(
    points: np.ndarray, directions: np.ndarray, cell: float, tolerance: float
) -> np.ndarray:
    """``(D,)`` share of ``points`` seen from each direction (orthographic, looking along
    ``-direction``): a point is hidden when the nearest point of its ``cell``-wide image cell
    is nearer than it by more than ``tolerance``."""
    centred = points - points.mean(axis=0)
    u, v = _image_axes(directions)
    depth = -(directions @ centred.T)  # (D, N), larger is farther from the camera
    cu = np.floor((u @ centred.T) / cell).astype(np.int64)
    cv = np.floor((v @ centred.T) / cell).astype(np.int64)
    cu -= cu.min(axis=1, keepdims=True)
    cv -= cv.min(axis=1, keepdims=True)
    width = int(cv.max()) + 1
    per_dir = (int(cu.max()) + 1) * width
    key = (np.arange(len(directions))[:, None] * per_dir + cu * width + cv).ravel()
    front = np.full(len(directions) * per_dir, np.inf)
    np.minimum.at(front, key, depth.ravel())
    hidden = depth.ravel() > front[key] + tolerance
    return np.asarray(1.0 - hidden.reshape(depth.shape).mean(axis=1))


def perspective_shares(
    points: np.ndarray, centres: np.ndarray, cell: float, tolerance: float
) -> np.ndarray:
    """``(C,)`` share of ``points`` seen from each camera centre ``(C, 3)`` looking at their
    centroid (perspective; cells ``cell`` wide at the centroid's distance): hidden as in
    :func:`visible_shares`, with depth along each point's ray."""
    centroid = points.mean(axis=0)
    axis = centroid - centres
    dist = np.linalg.norm(axis, axis=1)
    axis /= dist[:, None]
    u, v = _image_axes(axis)
    rel = points[None, :, :] - centres[:, None, :]  # (C, N, 3)
    depth = np.linalg.norm(rel, axis=2)
    forward = np.maximum(np.einsum("cnj,cj->cn", rel, axis), 1e-6)
    pitch = (cell / dist)[:, None]
    cu = np.floor(np.einsum("cnj,cj->cn", rel, u) / forward / pitch).astype(np.int64)
    cv = np.floor(np.einsum("cnj,cj->cn", rel, v) / forward / pitch).astype(np.int64)
    cu -= cu.min(axis=1, keepdims=True)
    cv -= cv.min(axis=1, keepdims=True)
    width = int(cv.max()) + 1
    per_cam = (int(cu.max()) + 1) * width
    key = (np.arange(len(centres))[:, None] * per_cam + cu * width + cv).ravel()
    front = np.full(len(centres) * per_cam, np.inf)
    np.minimum.at(front, key, depth.ravel())
    hidden = depth.ravel() > front[key] + tolerance
    return np.asarray(1.0 - hidden.reshape(depth.shape).mean(axis=1))


def estimate_viewpoint(
    points: np.ndarray,
    *,
    seed: int = 0,
    max_points: int = 3000,
    n_directions: int = 400,
    min_visible: float = 0.93,
    slack: float = 0.005,
    tolerance: float = 0.01,
    distances: tuple[float, ...] = (0.3, 0.4, 0.5, 0.7),
    n_refine: int = 8,
    prefer_origin: bool = True,
) -> ViewpointEstimate | None:
    """The camera of ``points`` ``(N, 3)`` when they look like one depth view, else ``None``.

    See the module docstring for the method. ``max_points`` points (a subsample seeded by
    ``seed``) are looked at from ``n_directions`` directions; the cloud is a single view when
    the best direction sees at least ``min_visible`` of them, and the estimate is the mean of
    the directions within ``slack`` of the best share (of the cap on the side chosen). The
    image cells are twice the median spacing of the subsample wide; a point is hidden when it
    lies more than ``tolerance`` metres behind the nearest point of its cell (what scan noise,
    grazing surfaces and flying pixels of one view stay within).
    Perspective cameras at each of ``distances`` (metres from the centroid, at least twice the
    cloud's radius) along the cap's centre and its ``n_refine`` best directions are then
    tried; the best is the estimate when it sees at least ``min_visible`` of the points.
    With ``prefer_origin``, the frame's origin comes first: it is the estimate when it lies at
    least twice the cloud's radius and at most ``ORIGIN_MAX_DISTANCE`` from the centroid and
    sees at least ``min_visible`` of the points in perspective. The same points and arguments
    give the same answer.

    Raises:
        InputError: ``points`` is not a finite ``(N, 3)`` array, or an argument is out of range.
    """
    pts = as_array(points, "points", shape=(None, 3))
    _check_arguments(seed, max_points, n_directions, min_visible, slack, tolerance, distances)
    if not isinstance(prefer_origin, bool):
        raise InputError(f"prefer_origin: must be True or False, got {prefer_origin!r}")
    if len(pts) < 10:
        return None
    if len(pts) > max_points:
        pick = np.random.default_rng(seed).choice(len(pts), size=max_points, replace=False)
        pts = pts[np.sort(pick)]
    tree = cKDTree(pts)  # the spacing here, the rim's neighbours below
    spacing = float(np.median(tree.query(pts, k=2)[0][:, 1]))
    centred = pts - pts.mean(axis=0)
    radius = float(np.max(np.linalg.norm(centred, axis=1)))
    if spacing <= 0.0 or radius <= 0.0:
        return None
    cell = 2.0 * spacing
    if prefer_origin:
        at_origin = _origin_estimate(pts, radius, cell, tolerance, min_visible)
        if at_origin is not None:
            return at_origin
    dirs = _fibonacci_sphere(n_directions)
    shares = visible_shares(pts, dirs, cell, tolerance)
    lead = dirs[int(np.argmax(shares))]
    # A shell seen from its back hides nothing either: the directions near the best form a
    # cap, or two opposite caps. The cap that sees more wins; when they tie, the side towards
    # which the cloud's rim turns (a camera sees the near side of convex objects).
    other = -lead
    gap = float(shares.max()) - float(visible_shares(pts, other[None], cell, tolerance)[0])
    if gap <= slack and _rim_turn(pts, tree, lead) < 0.0:
        lead = other
    side = dirs @ lead > 0
    cap = dirs[side & (shares >= float(shares[side].max()) - slack)]
    mean = cap.sum(axis=0) / np.linalg.norm(cap.sum(axis=0))
    # A real view is a perspective one: the centre is the best of a few distances along the
    # cap's centre and its best directions.
    top = dirs[side][np.argsort(-shares[side], kind="stable")[:n_refine]]
    tries = np.concatenate([mean[None], top])
    ranges = np.maximum(np.asarray(distances, dtype=np.float64), 2.0 * radius)
    centres = (pts.mean(axis=0) + tries[:, None, :] * ranges[None, :, None]).reshape(-1, 3)
    persp = perspective_shares(pts, centres, cell, tolerance)
    best_i = int(np.argmax(persp))
    visible = float(persp[best_i])
    if visible < min_visible:
        return None
    centre = centres[best_i]
    direction = (centre - pts.mean(axis=0)) / np.linalg.norm(centre - pts.mean(axis=0))
    cone = float(np.degrees(np.max(np.arccos(np.clip(cap @ mean, -1.0, 1.0)))))
    reason = (
        f"{visible:.1%} of the cloud lies in front seen from one camera (single-view "
        f"threshold {min_visible:.0%}); {len(cap)} of {n_directions} directions within "
        f"{slack:.1%} of the best share on its side"
    )
    return ViewpointEstimate(centre, direction, visible, cone, reason)


ORIGIN_MAX_DISTANCE = 3.0
"""Metres: the farthest the frame's origin may lie from the centroid to be taken for the camera
(beyond any RGB-D working range)."""


def _origin_estimate(
    pts: np.ndarray, radius: float, cell: float, tolerance: float, min_visible: float
) -> ViewpointEstimate | None:
    """The frame's origin as the camera, when it lies outside the cloud at a camera's range
    and sees at least ``min_visible`` of it in perspective; else ``None``."""
    centroid = pts.mean(axis=0)
    dist = float(np.linalg.norm(centroid))
    if not 2.0 * radius <= dist <= ORIGIN_MAX_DISTANCE:
        return None
    share = float(perspective_shares(pts, np.zeros((1, 3)), cell, tolerance)[0])
    if share < min_visible:
        return None
    reason = (
        f"{share:.1%} of the cloud lies in front seen from the frame's origin, {dist:.2f} m "
        f"away (single-view threshold {min_visible:.0%}): the cloud is taken to be in its "
        "camera's frame"
    )
    return ViewpointEstimate(np.zeros(3), -centroid / dist, share, 0.0, reason)


def _rim_turn(pts: np.ndarray, tree: cKDTree, direction: np.ndarray, k: int = 16) -> float:
    """Mean offset along ``direction`` from each point to the centroid of its ``k`` nearest
    neighbours (``tree`` holds ``pts``): positive when the cloud's rim turns away from
    ``direction``.

    A camera sees the near side of a convex object and loses it where the surface turns away:
    at the rim of the view a point's neighbours lie nearer the camera than it (inside the view
    the offset is second order). Concave views (a pan seen from above) fool it; how often it
    picks the camera's side, against the depth-vs-radius correlation used before, is in
    docs/benchmarks/sampler.md.
    """
    _, idx = tree.query(pts, k=min(k, len(pts)))
    return float(((pts[idx].mean(axis=1) - pts) @ direction).mean())


def _check_arguments(
    seed: object,
    max_points: object,
    n_directions: object,
    min_visible: object,
    slack: object,
    tolerance: object,
    distances: object,
) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputError(f"seed: must be an integer, got {seed!r}")
    for name, val in (("max_points", max_points), ("n_directions", n_directions)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 10:
            raise InputError(f"{name}: must be an integer >= 10, got {val!r}")
    for name, val, lo, hi in (
        ("min_visible", min_visible, 0.0, 1.0),
        ("slack", slack, 0.0, 1.0),
    ):
        if not _is_real(val) or not lo <= float(val) <= hi:  # type: ignore[arg-type]
            raise InputError(f"{name}: must be a number in [{lo:g}, {hi:g}], got {val!r}")
    if not _is_real(tolerance) or float(tolerance) <= 0:  # type: ignore[arg-type]
        raise InputError(f"tolerance: must be a positive number, got {tolerance!r}")
    if (
        not isinstance(distances, tuple | list)
        or not distances
        or not all(_is_real(d) and float(d) > 0 for d in distances)
    ):
        raise InputError(
            f"distances: need a non-empty tuple of positive numbers, got {distances!r}"
        )


def _is_real(val: object) -> bool:
    return isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val)
