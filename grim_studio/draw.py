"""Pure drawing and picking helpers of the studio (no viser server, no state).

Everything here maps GRIM's records to what the viewer draws -- poses to (wxyz, position) pairs,
scores to colours, grasps to gripper meshes -- and back from what the viewer reports (a click
ray) to a point of a cloud. None of it is part of the algorithm: the studio draws what
:mod:`grim` computed and never re-computes it.

Frames: the viewer's world frame is the frame of the loaded scene cloud. Viser cameras follow
the OpenCV convention (``x`` right, ``y`` down, ``z`` forward) with ``wxyz``/``position`` being
``T_world_from_camera``.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Literal

import numpy as np
import viser.transforms as vtf
from numpy.typing import ArrayLike

from grim.gripper import DEFAULT_GRIPPER, GripperModel

MAX_DISPLAY_POINTS = 100_000
"""Clouds larger than this are drawn from a fixed random subset (display only)."""

# Viridis from 0.25 to 1 at 9 anchors (matplotlib's table), interpolated linearly: blue, teal,
# green, yellow. Its purple end is left out, as it reads as the magenta G_S; no anchor is red,
# orange or magenta (the chosen, memory and transferred grasps).
_RAMP = np.array(
    [
        [59, 82, 139],
        [47, 107, 142],
        [38, 130, 142],
        [31, 152, 139],
        [40, 174, 128],
        [78, 195, 107],
        [132, 212, 75],
        [194, 223, 35],
        [253, 231, 37],
    ],
    dtype=np.float64,
)

TRANSFERRED_COLOR = (230, 0, 180)
"""Magenta: the memory grasp mapped into the scene (``G_S = T_scene_from_memory · G_M``)."""
CHOSEN_COLOR = (230, 40, 30)
"""Red: the grasp GRIM chose (best ``S_final``)."""
MEMORY_GRASP_COLOR = (255, 140, 0)
"""Orange: a memory entry's own grasp, drawn on the memory cloud."""
DEMO_COLOR = (20, 160, 255)
"""Blue: the gripper of a demonstration being placed."""
MEMORY_CLOUD_TINT = (255, 140, 0)
"""Orange tint for a memory cloud without colours."""


def display_indices(
    n_points: int, max_points: int = MAX_DISPLAY_POINTS, seed: int = 0
) -> np.ndarray:
    """Indices of the points to draw: all of them, or a fixed sorted random subset of
    ``max_points`` when the cloud is larger (the data itself is never downsampled)."""
    if n_points <= max_points:
        return np.arange(n_points)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_points, size=max_points, replace=False))


def cloud_colors(
    colors: np.ndarray | None, n_points: int, tint: Sequence[int] = (150, 150, 150)
) -> np.ndarray:
    """``(N, 3)`` uint8 colours to draw: the cloud's own, or a flat ``tint``."""
    if colors is not None:
        return np.asarray(colors, dtype=np.uint8)
    return np.tile(np.asarray(tint, dtype=np.uint8), (n_points, 1))


# Distinct colours for clusters (tab10 without its orange, which marks the memory cloud).
_PALETTE = np.array(
    [
        [31, 119, 180],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [188, 189, 34],
        [23, 190, 207],
        [127, 127, 127],
    ],
    dtype=np.uint8,
)
_FADED = np.array([205, 205, 205], dtype=np.uint8)


def scene_display_colors(
    base: np.ndarray, object_index: np.ndarray, labels: np.ndarray | None = None
) -> np.ndarray:
    """``(N, 3)`` uint8 colours of a scene cloud: with cluster ``labels`` one distinct colour per
    cluster (plane / noise ``-1`` grey); otherwise ``base`` with the points outside the target
    object (``object_index``) faded."""
    colors = np.array(base, dtype=np.uint8, copy=True)
    n = len(colors)
    if labels is not None:
        return np.where(
            labels[:, None] >= 0, _PALETTE[np.maximum(labels, 0) % len(_PALETTE)], _FADED
        )
    if len(object_index) < n:
        keep = np.zeros(n, dtype=bool)
        keep[object_index] = True
        colors[~keep] = (0.35 * colors[~keep] + 0.65 * _FADED).astype(np.uint8)
    return colors


def object_feature_colors(
    scene_rgb: np.ndarray | None, n_points: int, object_index: np.ndarray, object_colors: np.ndarray
) -> np.ndarray:
    """``(N, 3)`` uint8 colours of a scene whose target object is coloured by its features: the
    object points get ``object_colors``, the rest faded RGB (grey without colours), so the
    object stands out."""
    if scene_rgb is None:
        out = np.full((n_points, 3), 190, dtype=np.uint8)
    else:
        out = (0.3 * scene_rgb.astype(np.float64) + 0.7 * 215.0).astype(np.uint8)
    out[object_index] = object_colors
    return out


def point_size_for(points: np.ndarray, shown: int | None = None) -> float:
    """A point size (metres) that makes a cloud look solid without overdraw: 1.3 times the
    30th-percentile nearest-neighbour spacing of the drawn points (measured on a fixed subset;
    the low percentile follows the dense near-camera part of a depth frame), clamped to 1-6 mm.
    ``shown`` is how many of the points are drawn (spacing grows when fewer are)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.003
    from scipy.spatial import cKDTree

    sample = pts[display_indices(len(pts), 2000, seed=1)]
    d, _ = cKDTree(pts).query(sample, k=2)
    spacing = float(np.percentile(d[:, 1], 30))
    n_shown = len(pts) if shown is None else max(int(shown), 1)
    spacing *= np.sqrt(len(pts) / n_shown)  # a surface thinned by f has spacing / sqrt(f)
    return float(np.clip(1.3 * spacing, 0.001, 0.006))


# ---- poses -----------------------------------------------------------------------------------


def pose_to_wxyz_position(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A rigid 4x4 as viser's ``(wxyz, position)`` (scalar-first quaternion, translation)."""
    T = np.asarray(T, dtype=np.float64)
    wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
    return np.asarray(wxyz, dtype=np.float64), T[:3, 3].copy()


def wxyz_position_to_pose(wxyz: ArrayLike, position: ArrayLike) -> np.ndarray:
    """Viser's ``(wxyz, position)`` as a rigid 4x4 (rotation re-orthonormalised)."""
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = vtf.SO3(q).as_matrix()
    T[:3, 3] = np.asarray(position, dtype=np.float64)
    return T


def rotations_to_wxyz(rotations: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations as ``(N, 4)`` wxyz quaternions (batched)."""
    rot = np.asarray(rotations, dtype=np.float64)
    if len(rot) == 0:
        return np.zeros((0, 4))
    return np.asarray(vtf.SO3.from_matrix(rot).wxyz, dtype=np.float64).reshape(-1, 4)


# ---- scores ----------------------------------------------------------------------------------


def score_colors(
    values: np.ndarray, vmin: float | None = None, vmax: float | None = None
) -> np.ndarray:
    """``(N, 3)`` uint8 colours for scores, low = blue to high = yellow (:data:`_RAMP`).

    When all scores are equal (one gripper shown) they get the high end: the best shown."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo = float(np.min(v)) if vmin is None else float(vmin)
    hi = float(np.max(v)) if vmax is None else float(vmax)
    t = np.ones_like(v) if hi <= lo else np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    pos = t * (len(_RAMP) - 1)
    i0 = np.minimum(np.floor(pos).astype(int), len(_RAMP) - 2)
    frac = (pos - i0)[:, None]
    rgb = _RAMP[i0] * (1.0 - frac) + _RAMP[i0 + 1] * frac
    return np.round(rgb).astype(np.uint8)


def colorbar_html(label: str, vmin: float, vmax: float) -> str:
    """An HTML colour bar for :func:`score_colors` between ``vmin`` and ``vmax``."""
    stops = ", ".join(
        f"rgb({r},{g},{b}) {100 * i / (len(_RAMP) - 1):.0f}%"
        for i, (r, g, b) in enumerate(_RAMP.astype(int))
    )
    return (
        '<div style="font-size:0.8em;padding:0 0.5em">'
        f"<div>{html.escape(label)}</div>"
        f'<div style="height:12px;border-radius:3px;background:linear-gradient(to right, {stops})">'
        "</div>"
        '<div style="display:flex;justify-content:space-between">'
        f"<span>{vmin:.3f}</span><span>{vmax:.3f}</span></div></div>"
    )


LegendKind = Literal["solid", "outline", "ramp"]


def legend_html(entries: Sequence[tuple[LegendKind, Sequence[int], str, str]]) -> str:
    """An HTML legend, one row per ``(kind, rgb, name, description)``: a swatch filled with
    ``rgb`` (``"solid"``), drawn as its outline (``"outline"``) or the score ramp
    (``"ramp"``), then the name in bold and the description (all escaped)."""
    ramp = ", ".join(f"rgb({r},{g},{b})" for r, g, b in _RAMP.astype(int))
    rows = []
    for kind, rgb, name, text in entries:
        c = "rgb({},{},{})".format(*(int(x) for x in rgb))
        fill = {
            "solid": f"background:{c};border:2px solid {c}",
            "outline": f"background:transparent;border:2px solid {c}",
            "ramp": f"background:linear-gradient(to right, {ramp});border:2px solid transparent",
        }[kind]
        rows.append(
            '<div style="display:flex;align-items:center;gap:6px;margin:2px 0">'
            f'<span data-legend="{html.escape(kind)}" style="flex:none;width:22px;height:10px;'
            f'border-radius:3px;{fill}"></span>'
            f"<span><b>{html.escape(name)}</b> {html.escape(text)}</span></div>"
        )
    return f'<div style="font-size:0.8em;padding:0 0.5em">{"".join(rows)}</div>'


# ---- gripper ---------------------------------------------------------------------------------


def gripper_mesh(
    width: float | None = None, gripper: GripperModel = DEFAULT_GRIPPER, marker: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V,3) float32, faces (F,3) uint32)`` of the Franka-like hand in its own
    frame, split at its sharp edges so that it shades crisply. With ``marker`` a ball sits on
    its wrist (:data:`CHOSEN_MARKER_RADIUS`): the chosen grasp differs in shape, not only hue."""
    import trimesh

    mesh = gripper.mesh(width).smooth_shaded
    if marker:
        ball = trimesh.creation.icosphere(subdivisions=1, radius=CHOSEN_MARKER_RADIUS)
        ball.apply_translation([float(mesh.vertices[:, 0].min()) - CHOSEN_MARKER_RADIUS, 0, 0])
        joined = trimesh.util.concatenate([mesh, ball])
        assert isinstance(joined, trimesh.Trimesh)
        mesh = joined
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32)


CHOSEN_MARKER_RADIUS = 0.014
"""Metres: the ball on the chosen grasp's wrist."""


def gripper_outline(
    width: float | None = None, gripper: GripperModel = DEFAULT_GRIPPER, angle_deg: float = 30.0
) -> np.ndarray:
    """``(S, 2, 3)`` float32 line segments of the hand's outline in its own frame: the edges
    where the surface bends by more than ``angle_deg`` (no triangulation diagonals), to draw a
    grasp as a wire copy of the hand."""
    mesh = gripper.mesh(width)
    sharp = mesh.face_adjacency_angles > np.radians(angle_deg)
    edges = mesh.face_adjacency_edges[sharp]
    return np.asarray(mesh.vertices[edges], dtype=np.float32)


def default_demo_frame(inward_normal: np.ndarray, view_right: np.ndarray) -> np.ndarray:
    """A ``(3, 3)`` gripper rotation approaching along ``inward_normal`` (the ``x`` column),
    closing along the part of ``view_right`` orthogonal to it (``y``), ``z = x × y``.

    ``view_right`` is the camera's right vector, so the fingers open across the screen and
    both stay visible; any vector not parallel to the normal works."""
    x = np.asarray(inward_normal, dtype=np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(view_right, dtype=np.float64)
    y = y - (y @ x) * x
    if np.linalg.norm(y) < 1e-6:  # the view's right vector is along the normal
        helper = np.eye(3)[int(np.argmin(np.abs(x)))]
        y = helper - (helper @ x) * x
    y = y / np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


# ---- picking ---------------------------------------------------------------------------------


def pick_point(
    points: np.ndarray,
    ray_origin: ArrayLike,
    ray_direction: ArrayLike,
    tolerance_rad: float,
) -> int | None:
    """Index of the cloud point a click ray hits, or ``None``.

    A point is under the cursor when it lies in front of the camera and its angle to the ray is
    below ``tolerance_rad`` (a few pixels' worth of the camera's field of view); of those the
    nearest along the ray wins, so a click lands on the visible front surface. Vectorised over
    the points."""
    pts = np.asarray(points, dtype=np.float64)
    o = np.asarray(ray_origin, dtype=np.float64)
    d = np.asarray(ray_direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    rel = pts - o
    along = rel @ d
    perp = np.linalg.norm(rel - along[:, None] * d, axis=1)
    ok = (along > 1e-6) & (perp <= np.tan(tolerance_rad) * np.maximum(along, 1e-6))
    if not np.any(ok):
        return None
    idx = np.flatnonzero(ok)
    # Front-most within the cone, but tolerate the cloud's own thickness: among points within
    # 5 mm of the nearest depth pick the one closest to the ray.
    near = along[idx]
    front = idx[near <= near.min() + 0.005]
    return int(front[np.argmin(perp[front])])


def pixel_tolerance_rad(fov_rad: float, image_height: int, pixels: float = 6.0) -> float:
    """The angle spanned by ``pixels`` pixels at the centre of a camera image."""
    h = max(int(image_height), 1)
    return float(np.arctan(pixels * 2.0 * np.tan(fov_rad / 2.0) / h))


def world_to_pixel(
    point: ArrayLike,
    camera_wxyz: ArrayLike,
    camera_position: ArrayLike,
    fov_rad: float,
    width: int,
    height: int,
) -> tuple[float, float] | None:
    """Pixel ``(u, v)`` (from the top-left corner) where a world point appears in a viser camera
    with vertical field of view ``fov_rad`` and an image of ``width × height``; ``None`` when the
    point is behind the camera."""
    T = wxyz_position_to_pose(camera_wxyz, camera_position)
    p_cam = T[:3, :3].T @ (np.asarray(point, dtype=np.float64) - T[:3, 3])
    if p_cam[2] <= 1e-9:
        return None
    f = (height / 2.0) / np.tan(fov_rad / 2.0)
    return (
        float(width / 2.0 + f * p_cam[0] / p_cam[2]),
        float(height / 2.0 + f * p_cam[1] / p_cam[2]),
    )


# ---- tables ----------------------------------------------------------------------------------


def html_table(
    headers: Sequence[str],
    rows: Sequence[Sequence[object]],
    highlight: int | None = None,
    max_height_px: int | None = None,
) -> str:
    """A compact HTML table (every cell escaped); row ``highlight`` is shaded; with
    ``max_height_px`` it scrolls inside a box of that height."""
    head = "".join(
        f'<th style="text-align:left;padding:2px 6px;position:sticky;top:0;background:white">'
        f"{html.escape(str(h))}</th>"
        for h in headers
    )
    body = []
    for i, row in enumerate(rows):
        style = ' style="background:rgba(34,139,230,0.15)"' if i == highlight else ""
        cells = "".join(f'<td style="padding:2px 6px">{html.escape(str(c))}</td>' for c in row)
        body.append(f"<tr{style}>{cells}</tr>")
    table = (
        '<table style="border-collapse:collapse;font-size:0.8em;width:100%">'
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
    )
    if max_height_px is None:
        return table
    return f'<div style="max-height:{int(max_height_px)}px;overflow-y:auto">{table}</div>'
