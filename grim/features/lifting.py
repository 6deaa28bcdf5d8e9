"""Lifting dense image features onto 3-D points, from real or rendered RGB-D views.

The pipeline for one cloud:

1. **Views.** Real RGB-D views with intrinsics and a camera pose (``RGBDView``), or -- for a
   cloud with no images -- virtual views rendered here by :func:`render_views` (software
   z-buffered point splatting in NumPy; no GPU, no display).
2. **Visibility.** Each point is projected into each view; it counts as seen by the view when it
   lands inside the image and the view's depth image, within one pixel of the projection,
   holds a depth within ``depth_tolerance`` of the point's own depth (a depth test; for
   rendered views the depth image is the z-buffer).
3. **Crop and extract.** By default the backbone sees an object-centred square crop of each
   view (the bounding square of the visible points plus a margin, resized to ``crop_size``):
   the object then spans many feature cells instead of a few (at stride 16 a whole 640x480
   frame gives a mug about a dozen cells across).
4. **Sample and average.** The feature map is sampled bilinearly at each visible point
   (``torch.nn.functional.grid_sample``), L2-normalised per view, averaged over the views that
   saw the point, and normalised again: lifted features are unit vectors.
5. **Fill.** Points no view saw take the feature of the nearest seen point and are flagged.

:func:`recover_camera_pose` recovers the pose of a TaskGrasp view (not stored in the dataset) by
registering the view's back-projected depth to its segmented world-frame cloud.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import InputError, PipelineError
from grim.features.backbones import ImageBackbone
from grim.geometry import invert_transform, project_points, transform_points
from grim.io.rgbd import rgbd_to_cloud
from grim.types import FeatureCloud, RGBDView

__all__ = [
    "LiftResult",
    "correspondence_share",
    "featurize_cloud",
    "lift_cloud",
    "lift_features",
    "recover_camera_pose",
    "render_views",
    "visible_in_view",
]


@dataclass(frozen=True, eq=False)
class LiftResult:
    """Per-point features lifted from a set of views.

    Attributes:
        features: ``(N, C)`` float32 unit-length features.
        seen_count: ``(N,)`` int32, how many views saw each point (passed the depth test).
        filled: ``(N,)`` bool, True where ``seen_count == 0`` and the feature was copied from
            the nearest seen point.
        feature_model: the backbone id.
    """

    features: np.ndarray
    seen_count: np.ndarray
    filled: np.ndarray
    feature_model: str

    def __post_init__(self) -> None:
        for name in ("features", "seen_count", "filled"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name))))

    @property
    def seen_share(self) -> float:
        """Share of points seen by at least one view."""
        return float(np.mean(self.seen_count > 0))


# ---- projection ------------------------------------------------------------------------------


def visible_in_view(
    points_world: np.ndarray, view: RGBDView, *, depth_tolerance: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Which points a view sees, by a depth test against its depth image.

    A point is visible when it lies in front of the camera, projects inside the image, and some
    valid depth pixel in the 3x3 neighbourhood of its projection is within ``depth_tolerance``
    metres of the point's depth (the neighbourhood absorbs sub-pixel projection error at
    silhouettes). Returns ``(visible (N,) bool, uv (N, 2) float64)``.
    """
    pts = as_array(points_world, "points", shape=(None, 3))
    h, w = view.shape
    uv, z, inside = project_points(pts, view.K, view.T_world_from_camera, (h, w))
    ui = np.round(np.nan_to_num(uv[:, 0])).astype(np.int64)
    vi = np.round(np.nan_to_num(uv[:, 1])).astype(np.int64)
    visible = np.zeros(len(pts), dtype=bool)
    idx = np.nonzero(inside)[0]
    if len(idx) == 0:
        return visible, uv
    depth = view.depth
    best = np.full(len(idx), np.inf)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            uu = np.clip(ui[idx] + du, 0, w - 1)
            vv = np.clip(vi[idx] + dv, 0, h - 1)
            d = depth[vv, uu].astype(np.float64)
            diff = np.where(d > 0, np.abs(d - z[idx]), np.inf)
            best = np.minimum(best, diff)
    visible[idx] = best <= float(depth_tolerance)
    return visible, uv


# ---- cropping and sampling -------------------------------------------------------------------


def _crop_square(
    uv_visible: np.ndarray, shape: tuple[int, int], margin: float
) -> tuple[float, float, float]:
    """Left, top (continuous pixel edges) and side of a square around the visible points."""
    h, w = shape
    lo = uv_visible.min(axis=0) - 0.5
    hi = uv_visible.max(axis=0) + 0.5
    centre = (lo + hi) / 2.0
    side = float(max(hi - lo)) * (1.0 + 2.0 * margin)
    side = max(side, 16.0)
    side = min(side, float(max(h, w)) * 1.5)
    return float(centre[0] - side / 2.0), float(centre[1] - side / 2.0), side


def _warp_crop(color: np.ndarray, left: float, top: float, side: float, size: int) -> np.ndarray:
    """The square ``[left, left+side) x [top, top+side)`` of ``color`` resized to ``size``."""
    import cv2

    s = size / side
    # dst + 0.5 = s * (src + 0.5 - edge)  (pixel centres at integers on both sides)
    M = np.array(
        [[s, 0.0, s * (0.5 - left) - 0.5], [0.0, s, s * (0.5 - top) - 0.5]], dtype=np.float64
    )
    interp = cv2.INTER_AREA if s < 1.0 else cv2.INTER_LINEAR
    return cv2.warpAffine(
        np.ascontiguousarray(color),
        M,
        (size, size),
        flags=interp,
        borderMode=cv2.BORDER_REPLICATE,
    )


def _sample_torch(fmap: Any, uv: np.ndarray, width: float, height: float) -> Any:
    """Bilinear samples, a ``(M, C)`` float32 tensor, of a ``(C, h, w)`` tensor map covering a
    ``width x height`` image, at pixel coordinates ``uv`` (centres at integers)."""
    import torch
    import torch.nn.functional as F

    gx = (uv[:, 0] + 0.5) / width * 2.0 - 1.0
    gy = (uv[:, 1] + 0.5) / height * 2.0 - 1.0
    grid = torch.from_numpy(np.stack([gx, gy], axis=1).astype(np.float32)).view(1, 1, -1, 2)
    out = F.grid_sample(
        fmap[None], grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out[0, :, 0, :].T.contiguous()


def _sample(fmap: np.ndarray, uv: np.ndarray, width: float, height: float) -> np.ndarray:
    """NumPy version of :func:`_sample_torch`: ``(M, C)`` float32 samples."""
    import torch

    fm = torch.from_numpy(np.ascontiguousarray(fmap, dtype=np.float32))
    return np.asarray(_sample_torch(fm, uv, width, height).numpy())


def _nn_fill(points: np.ndarray, features: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Copy, IN PLACE, the feature of the nearest seen point onto every unseen point."""
    from scipy.spatial import cKDTree

    miss = np.nonzero(~seen)[0]
    if len(miss):
        hit = np.nonzero(seen)[0]
        _, nn = cKDTree(points[hit]).query(points[miss], k=1)
        features[miss] = features[hit[nn]]
    return features


def _unit_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def lift_features(
    points: np.ndarray,
    views: Sequence[RGBDView],
    backbone: ImageBackbone,
    *,
    depth_tolerance: float = 0.01,
    crop_size: int | None = 448,
    crop_margin: float = 0.15,
    batch_size: int = 4,
    on_progress: Callable[[int, int], None] | None = None,
) -> LiftResult:
    """Lift ``backbone`` features from ``views`` onto ``points``.

    Args:
        points: ``(N, 3)`` points in the world frame of the views' ``T_world_from_camera``
            (a view without a pose is taken to be in that frame already).
        views: one or more RGB-D views.
        backbone: an :class:`~grim.features.backbones.ImageBackbone`.
        depth_tolerance: metres; the depth test's tolerance (see :func:`visible_in_view`).
        crop_size: side of the object-centred square crop the backbone sees; ``None`` feeds
            each whole image instead.
        crop_margin: margin around the visible points' bounding square, as a share of its side.
        batch_size: crops per backbone call.
        on_progress: called ``(views done, views to do)`` after each backbone call (a CLI's
            progress bar; the views that see no point are not counted).

    Raises :class:`PipelineError` when no view sees any point (the frames do not agree).
    """
    pts = as_array(points, "points", shape=(None, 3), min_rows=1)
    views = list(views)
    if not views:
        raise InputError("views: need at least one RGB-D view")
    for i, v in enumerate(views):
        if not isinstance(v, RGBDView):
            raise InputError(f"views[{i}]: expected an RGBDView, got {type(v).__name__}")
    if not float(depth_tolerance) > 0:
        raise InputError(f"depth_tolerance: must be > 0 metres, got {depth_tolerance}")
    if crop_size is not None and int(crop_size) < 32:
        raise InputError(f"crop_size: must be >= 32 pixels or None, got {crop_size}")
    if not 0.0 <= float(crop_margin) <= 2.0:
        raise InputError(f"crop_margin: must be in [0, 2], got {crop_margin}")

    n = len(pts)
    import torch
    import torch.nn.functional as F

    # float32 torch accumulators: with 1280-d features NumPy float64 copies dominated the time
    acc = torch.zeros((n, int(backbone.feature_dim)), dtype=torch.float32)
    count = np.zeros(n, dtype=np.int32)

    # (visible indices, uv in the backbone's input image, input image, input size)
    jobs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for view in views:
        vis, uv = visible_in_view(pts, view, depth_tolerance=depth_tolerance)
        idx = np.nonzero(vis)[0]
        if len(idx) == 0:
            continue
        if crop_size is None:
            jobs.append((idx, uv[idx], np.asarray(view.color)))
        else:
            left, top, side = _crop_square(uv[idx], view.shape, crop_margin)
            s = int(crop_size) / side
            crop = _warp_crop(view.color, left, top, side, int(crop_size))
            uv_c = (uv[idx] + 0.5 - np.array([left, top])) * s - 0.5
            jobs.append((idx, uv_c, crop))
    if not jobs:
        raise PipelineError(
            f"none of the {n} points is visible in any of the {len(views)} views: check that "
            "the points and the views' camera poses share one frame"
        )

    def consume(batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        fmaps = torch.from_numpy(
            np.ascontiguousarray(backbone.extract_batch([img for _, _, img in batch]), np.float32)
        )
        with torch.inference_mode():
            for (idx, uv_in, img), fmap in zip(batch, fmaps, strict=True):
                h, w = img.shape[:2]
                f = F.normalize(_sample_torch(fmap, uv_in, float(w), float(h)), dim=1)
                acc.index_add_(0, torch.from_numpy(idx), f)
                count[idx] += 1

    step = 1 if crop_size is None else max(1, int(batch_size))  # whole images differ in size
    for start in range(0, len(jobs), step):
        consume(jobs[start : start + step])
        if on_progress is not None:
            on_progress(min(start + step, len(jobs)), len(jobs))

    seen = count > 0
    with torch.inference_mode():
        mean = F.normalize(acc, dim=1).numpy()  # the mean direction: same as normalising sum
    feats = _nn_fill(pts, np.array(mean, dtype=np.float32, copy=False), seen)
    return LiftResult(
        features=feats, seen_count=count, filled=~seen, feature_model=str(backbone.id)
    )


# ---- virtual views ---------------------------------------------------------------------------


_MAX_SPLAT = 8


def _fibonacci_directions(n: int) -> np.ndarray:
    """``n`` roughly uniform unit directions (deterministic)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``T_world_from_camera`` for an OpenCV camera at ``eye`` looking at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # image right; image down = z x x
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _point_spacing(points: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    sample = points[:: max(1, len(points) // 2000)]
    d, _ = cKDTree(points).query(sample, k=2)
    spacing = float(np.median(d[:, 1]))
    return spacing if spacing > 0 else 1e-3


def _estimate_normals(points: np.ndarray, spacing: float) -> np.ndarray:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=max(4 * spacing, 1e-3), max_nn=30)
    )
    return np.asarray(pc.normals, dtype=np.float64)


def render_views(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    *,
    normals: np.ndarray | None = None,
    n_views: int = 6,
    image_size: int = 448,
    fov_deg: float = 40.0,
    splat_radius: int | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
) -> list[RGBDView]:
    """Render ``n_views`` RGB-D views of a point cloud by z-buffered point splatting.

    Cameras sit on a Fibonacci sphere around the centroid, looking at it, at the distance where
    the bounding sphere fills ``fov_deg``; each view's focal length is then set so that the
    cloud's projection fills 95% of the image on its widest side. Each point is splatted as a
    square of side ``2 * r + 1`` pixels at its own depth, with ``r = splat_radius`` or, when
    ``None``, the projection of half the distance to the point's 8th nearest neighbour (1 to 8
    pixels); the nearest splat wins each pixel.

    Colour: the point colours when given. A colourless cloud is shaded by its normals (estimated
    when not given, oriented towards each camera): grey ``0.25 + 0.75 * max(0, n . l)`` with the
    light at the camera (a headlight) -- a plaster-cast rendering that shows the shape (edges,
    handles, concavities) to the backbone rather than a flat silhouette.

    Returns views with ``T_world_from_camera`` set, in the points' frame; ``depth`` is the
    z-buffer (0 = background).
    """
    import torch

    pts = as_array(points, "points", shape=(None, 3), min_rows=1)
    n = len(pts)
    cols = None if colors is None else as_array(colors, "colors", shape=(n, 3), dtype=None)
    if cols is not None:
        if cols.dtype.kind == "f":
            cols = np.round(np.clip(cols * (255.0 if cols.max() <= 1.0 else 1.0), 0, 255))
        cols = cols.astype(np.uint8)
    nrm = None if normals is None else as_array(normals, "normals", shape=(n, 3))
    if isinstance(n_views, bool) or int(n_views) < 1:
        raise InputError(f"n_views: must be >= 1, got {n_views}")
    if int(image_size) < 32:
        raise InputError(f"image_size: must be >= 32 pixels, got {image_size}")
    if not 5.0 <= float(fov_deg) <= 120.0:
        raise InputError(f"fov_deg: must be in [5, 120], got {fov_deg}")
    size = int(image_size)

    centre = pts.mean(axis=0)
    radius = float(np.max(np.linalg.norm(pts - centre, axis=1)))
    radius = max(radius, 1e-3)
    half = math.radians(float(fov_deg)) / 2.0
    dist = radius / math.sin(half) * 1.05
    f = (size / 2.0) / math.tan(half)
    K = np.array([[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    spacing = _point_spacing(pts)
    if splat_radius is None:
        # Each point covers half the distance to its 8th neighbour: wide enough to close the
        # gaps of an irregular sampling, so that surfaces behind do not show through.
        from scipy.spatial import cKDTree

        k = min(8, n - 1)
        splat_world = (
            0.75 * cKDTree(pts).query(pts, k=k + 1)[0][:, k] if k >= 1 else np.full(n, spacing)
        )
        fixed_rad = None
    else:
        fixed_rad = int(splat_radius)
        if fixed_rad < 0:
            raise InputError(f"splat_radius: must be >= 0, got {splat_radius}")
    if nrm is None:
        nrm = _estimate_normals(pts, spacing)
    else:
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    splat_limit = 1.5 * (splat_world if fixed_rad is None else np.full(n, np.inf))
    limit2 = (splat_limit**2).astype(np.float32)

    bg = np.asarray(background, dtype=np.uint8)
    views: list[RGBDView] = []
    for i, direction in enumerate(_fibonacci_directions(int(n_views))):
        eye = centre + dist * direction
        T_world_from_camera = _look_at(eye, centre)
        R, t = T_world_from_camera[:3, :3], T_world_from_camera[:3, 3]
        p_cam = (pts - t) @ R  # = R^T (p - t)
        z = p_cam[:, 2]
        front = z > 1e-6
        xn = p_cam[:, 0] / np.where(front, z, 1.0)
        yn = p_cam[:, 1] / np.where(front, z, 1.0)
        # Zoom so that the cloud fills the image (95% of the half-width on its widest side).
        extent = float(np.max(np.abs(np.concatenate([xn[front], yn[front]]))))
        fv = 0.95 * (size / 2.0) / max(extent, 1e-9)
        Kv = K.copy()
        Kv[0, 0] = Kv[1, 1] = fv
        u = np.round(fv * xn + K[0, 2]).astype(np.int64)
        v = np.round(fv * yn + K[1, 2]).astype(np.int64)
        if cols is not None:
            shade_rgb = cols
        else:
            assert nrm is not None
            to_cam = eye - pts
            to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
            lam = np.abs(np.sum(nrm * to_cam, axis=1))  # normals oriented towards the camera
            grey = np.round(255.0 * (0.25 + 0.75 * lam)).astype(np.uint8)
            shade_rgb = np.repeat(grey[:, None], 3, axis=1)
        # splat radius in pixels per point, then every (point, offset) pair
        if fixed_rad is None:
            rad = np.clip(np.ceil(fv * splat_world / np.where(front, z, 1.0)), 1, _MAX_SPLAT)
            rad = rad.astype(np.int64)
        else:
            rad = np.full(n, fixed_rad, dtype=np.int64)
        # Surfel splats: each pixel of a splat takes the depth where its ray meets the point's
        # tangent plane (so a slanted surface keeps its own depth across the splat and the
        # depth test can be tight); pixels whose ray meets the plane too far from the point,
        # or at a grazing angle, are dropped / kept flat.
        n_cam = nrm @ R  # normals in the camera frame
        n_cam *= np.where(np.sum(n_cam * p_cam, axis=1) > 0, -1.0, 1.0)[:, None]  # face camera
        plane_d = np.sum(n_cam * p_cam, axis=1)  # n . x = plane_d on the tangent plane
        n_cam32, p_cam32 = n_cam.astype(np.float32), p_cam.astype(np.float32)
        z32, plane_d32 = z.astype(np.float32), plane_d.astype(np.float32)
        parts_u, parts_v, parts_src, parts_z = [], [], [], []
        for r in np.unique(rad[front]):
            who = np.nonzero(front & (rad == r))[0]
            offs = np.arange(-r, r + 1)
            du, dv = (a.ravel() for a in np.meshgrid(offs, offs))
            gu = u[who, None] + du[None, :]
            gv = v[who, None] + dv[None, :]
            rx = ((gu - K[0, 2]) / fv).astype(np.float32)
            ry = ((gv - K[1, 2]) / fv).astype(np.float32)
            nw = n_cam32[who]
            denom = nw[:, 0:1] * rx + nw[:, 1:2] * ry + nw[:, 2:3]
            grazing = np.abs(denom) < 0.2
            zs = np.where(
                grazing, z32[who, None], plane_d32[who, None] / np.where(grazing, 1, denom)
            )
            pw = p_cam32[who]
            d2 = (rx * zs - pw[:, 0:1]) ** 2 + (ry * zs - pw[:, 1:2]) ** 2 + (zs - pw[:, 2:3]) ** 2
            keep = (d2 <= limit2[who, None]) & (zs > 1e-6)
            keep[:, len(du) // 2] = True  # a point always covers its own pixel
            zs[:, len(du) // 2] = z[who]
            parts_u.append(gu[keep])
            parts_v.append(gv[keep])
            parts_z.append(zs[keep])
            parts_src.append(np.broadcast_to(who[:, None], keep.shape)[keep])
        uu, vv, src, zz = (np.concatenate(p) for p in (parts_u, parts_v, parts_src, parts_z))
        ok = (uu >= 0) & (uu < size) & (vv >= 0) & (vv < size)
        uu, vv, src, zz = uu[ok], vv[ok], src[ok], zz[ok]
        # z-buffer: the nearest depth per pixel (scatter-min), then the winning point
        # (ties: the highest point index, so the result is deterministic)
        pix_t = torch.from_numpy(vv * size + uu)
        z_t = torch.from_numpy(np.ascontiguousarray(zz, dtype=np.float32))
        src_t = torch.from_numpy(np.ascontiguousarray(src, dtype=np.int64))
        zmin = torch.full((size * size,), float("inf")).scatter_reduce_(0, pix_t, z_t, "amin")
        win = z_t == zmin[pix_t]
        owner = torch.full((size * size,), -1, dtype=torch.int64)
        owner.scatter_reduce_(0, pix_t[win], src_t[win], "amax")
        owner_np = owner.numpy()
        win_pix = np.nonzero(owner_np >= 0)[0]
        color = np.empty((size * size, 3), dtype=np.uint8)
        color[:] = bg
        depth = np.zeros(size * size, dtype=np.float32)
        color[win_pix] = shade_rgb[owner_np[win_pix]]
        depth[win_pix] = zmin.numpy()[win_pix]
        views.append(
            RGBDView(
                color=color.reshape(size, size, 3),
                depth=depth.reshape(size, size),
                K=Kv,
                T_world_from_camera=T_world_from_camera,
                name=f"virtual{i}",
            )
        )
    return views


def lift_cloud(
    cloud: FeatureCloud,
    backbone: ImageBackbone,
    *,
    views: Sequence[RGBDView] | None = None,
    n_virtual_views: int = 6,
    image_size: int = 448,
    depth_tolerance: float | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> LiftResult:
    """Lift ``backbone`` features onto ``cloud``'s points (see :func:`featurize_cloud`;
    ``on_progress`` as in :func:`lift_features`)."""
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    pts = cloud.points.astype(np.float64)
    if views is None:
        vs = render_views(
            pts, cloud.colors, normals=cloud.normals, n_views=n_virtual_views, image_size=image_size
        )
        tol = (
            float(np.clip(3.0 * _point_spacing(pts), 0.002, 0.01))
            if depth_tolerance is None
            else float(depth_tolerance)
        )
    else:
        vs = list(views)
        tol = 0.01 if depth_tolerance is None else float(depth_tolerance)
    return lift_features(
        pts, vs, backbone, depth_tolerance=tol, crop_size=image_size, on_progress=on_progress
    )


def featurize_cloud(
    cloud: FeatureCloud,
    backbone: ImageBackbone,
    *,
    views: Sequence[RGBDView] | None = None,
    n_virtual_views: int = 6,
    image_size: int = 448,
    depth_tolerance: float | None = None,
) -> FeatureCloud:
    """``cloud`` with per-point features from ``backbone`` (``feature_model = backbone.id``).

    With ``views`` (real RGB-D views posed in the cloud's frame) the features come from them;
    without, from ``n_virtual_views`` views rendered by :func:`render_views` at ``image_size``
    (also the side of the crop the backbone sees). ``depth_tolerance`` defaults to 1 cm for
    real views and, for rendered views, to three point spacings clipped to 2..10 mm (so thin
    parts do not see through themselves). ``feature_filled`` flags the points no view saw.
    """
    res = lift_cloud(
        cloud,
        backbone,
        views=views,
        n_virtual_views=n_virtual_views,
        image_size=image_size,
        depth_tolerance=depth_tolerance,
    )
    return dataclasses.replace(
        cloud, features=res.features, feature_model=res.feature_model, feature_filled=res.filled
    )


# ---- evaluation helper -----------------------------------------------------------------------


def correspondence_share(
    points_a: np.ndarray,
    features_a: np.ndarray,
    points_b: np.ndarray,
    features_b: np.ndarray,
    *,
    overlap_radius: float = 0.003,
    hit_radius: float = 0.01,
    max_queries: int | None = 3000,
    seed: int = 0,
) -> tuple[float, int]:
    """How often feature-space nearest neighbours land at the right place.

    ``points_a`` and ``points_b`` are two clouds of one object in ONE frame (e.g. two views
    mapped into a fused frame). Queries: points of ``a`` with a point of ``b`` within
    ``overlap_radius`` (seen by both). For each query, the nearest neighbour by cosine
    similarity among all of ``b``'s features; a hit when that neighbour lies within
    ``hit_radius`` of the query point. Returns ``(share of hits, number of queries)``;
    ``max_queries`` draws a seeded subset of queries (``None`` = all).
    """
    import torch
    from scipy.spatial import cKDTree

    pa = as_array(points_a, "points_a", shape=(None, 3), min_rows=1)
    pb = as_array(points_b, "points_b", shape=(None, 3), min_rows=1)
    fa = as_array(features_a, "features_a", shape=(len(pa), None), dtype=np.float32)
    fb = as_array(features_b, "features_b", shape=(len(pb), fa.shape[1]), dtype=np.float32)
    d, _ = cKDTree(pb).query(pa, k=1, distance_upper_bound=float(overlap_radius))
    q = np.nonzero(np.isfinite(d))[0]
    if len(q) == 0:
        raise InputError(f"the two clouds have no points within {overlap_radius} m of each other")
    if max_queries is not None and len(q) > int(max_queries):
        q = np.sort(np.random.default_rng(seed).choice(q, int(max_queries), replace=False))
    A = torch.from_numpy(_unit_rows(fa[q].astype(np.float64)).astype(np.float32))
    B = torch.from_numpy(_unit_rows(fb.astype(np.float64)).astype(np.float32))
    nn = np.empty(len(q), dtype=np.int64)
    with torch.inference_mode():
        for s in range(0, len(q), 512):
            nn[s : s + 512] = torch.argmax(A[s : s + 512] @ B.T, dim=1).numpy()
    err = np.linalg.norm(pb[nn] - pa[q], axis=1)
    return float(np.mean(err <= float(hit_radius))), int(len(q))


# ---- camera pose recovery --------------------------------------------------------------------


def recover_camera_pose(
    view: RGBDView,
    cloud_in_view_frame: FeatureCloud | np.ndarray,
    *,
    voxel: float = 0.006,
    seeds: int = 4,
    final_distance: float = 0.003,
    good_fitness: float = 0.9,
    min_fitness: float = 0.5,
) -> tuple[np.ndarray, float, float]:
    """Recover ``T_world_from_camera`` of a view from its segmented world-frame cloud.

    The view's depth is back-projected with ``K`` (camera frame); the cloud (a segmented subset
    of that back-projection, in the "world" frame of the view) is registered onto it:
    candidates from identity, centroid alignment and ``seeds`` runs of FPFH + RANSAC global
    registration (open3d, seeded), tried in that order and each refined by point-to-point ICP on
    the downsampled clouds (until one reaches ``good_fitness``); the two best are refined at
    full resolution (ICP at ``final_distance`` against the depth points near them) and the
    fitter wins.

    Returns ``(T_world_from_camera (4, 4), fitness, rmse)``: fitness is the share of cloud
    points with a depth point within ``final_distance`` metres, rmse their RMS distance.
    Raises :class:`PipelineError` when the best fitness is below ``min_fitness``.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if isinstance(cloud_in_view_frame, FeatureCloud):
        world = cloud_in_view_frame.points.astype(np.float64)
    else:
        world = as_array(cloud_in_view_frame, "cloud_in_view_frame", shape=(None, 3), min_rows=1)
    if len(world) < 10:
        raise InputError(f"cloud_in_view_frame: needs at least 10 points, got {len(world)}")
    bare = dataclasses.replace(view, T_world_from_camera=None)
    cam = rgbd_to_cloud(bare)[0].points.astype(np.float64)  # camera frame
    if len(cam) < 10:
        raise InputError(f"view {view.name!r}: fewer than 10 valid depth pixels")

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(world))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cam))
    s_down = src.voxel_down_sample(voxel)
    t_down = tgt.voxel_down_sample(voxel)
    normal_param = o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30)
    fpfh_param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    for c in (s_down, t_down):
        c.estimate_normals(normal_param)
    f_src = reg.compute_fpfh_feature(s_down, fpfh_param)  # type: ignore[call-arg]
    f_tgt = reg.compute_fpfh_feature(t_down, fpfh_param)  # type: ignore[call-arg]

    dist = 1.5 * voxel
    checkers = [
        reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
        reg.CorrespondenceCheckerBasedOnDistance(dist),
    ]

    def _pose_candidates() -> Iterator[np.ndarray]:
        yield np.eye(4)  # the cloud may already be in the camera frame
        shift = np.eye(4)
        shift[:3, 3] = cam.mean(axis=0) - world.mean(axis=0)
        yield shift
        for seed in range(int(seeds)):
            o3d.utility.random.seed(seed)
            r = reg.registration_ransac_based_on_feature_matching(
                s_down,
                t_down,
                f_src,
                f_tgt,
                True,
                dist,
                reg.TransformationEstimationPointToPoint(False),
                3,
                checkers,
                reg.RANSACConvergenceCriteria(20000, 0.999),
            )
            yield np.asarray(r.transformation)

    p2p = reg.TransformationEstimationPointToPoint()
    # 1) coarse: every start refined on the downsampled clouds, ranked by a tight fitness
    coarse: list[tuple[float, np.ndarray]] = []
    for T0 in _pose_candidates():
        r1 = reg.registration_icp(s_down, t_down, 3 * voxel, T0, p2p)
        r2 = reg.registration_icp(s_down, t_down, dist, r1.transformation, p2p)
        coarse.append((float(r2.fitness), np.asarray(r2.transformation)))
        if r2.fitness >= float(good_fitness):
            break
    coarse.sort(key=lambda c: -c[0])
    # 2) fine: full resolution against the depth points near the coarse pose (a crop keeps the
    #    KD-tree small), for the best starts
    cam_np = np.asarray(tgt.points)
    best: tuple[float, float, np.ndarray] | None = None
    for fit_c, T_c in coarse[:2]:
        if fit_c < 0.3:
            break
        moved = transform_points(T_c, world)
        lo, hi = moved.min(axis=0) - 0.02, moved.max(axis=0) + 0.02
        near = np.all((cam_np >= lo) & (cam_np <= hi), axis=1)
        if near.sum() < 10:
            continue
        tgt_near = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cam_np[near]))
        fine = reg.registration_icp(
            src,
            tgt_near,
            float(final_distance),
            T_c,
            p2p,
            reg.ICPConvergenceCriteria(max_iteration=50),
        )
        key = (float(fine.fitness), -float(fine.inlier_rmse))
        if best is None or key > (best[0], -best[1]):
            best = (float(fine.fitness), float(fine.inlier_rmse), np.asarray(fine.transformation))
        if best[0] >= float(good_fitness):
            break
    if best is None:
        raise PipelineError(
            f"view {view.name!r}: could not register the cloud to the depth image (no start "
            "converged); is this the view's own cloud, in metres?"
        )
    assert best is not None
    fitness, rmse, T_camera_from_world = best
    if fitness < float(min_fitness):
        raise PipelineError(
            f"view {view.name!r}: could not register the cloud to the depth image "
            f"(best fitness {fitness:.2f} < {min_fitness}); is this the view's own cloud?"
        )
    return invert_transform(T_camera_from_world), fitness, rmse
