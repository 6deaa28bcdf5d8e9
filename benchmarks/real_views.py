"""Every real single view of an object in ``../shared/data``, read the same way for the tests
and the benchmarks (``bench_real.py``, ``bench_sampler.py``, ``bench_query.py``).

What each source gives (the data README has the details):

* ``taskgrasp/018_mug/{0,1,2}`` -- one RGB-D frame each (K stored), the segmented view cloud in
  its own frame; the camera is recovered by registering the depth back-projection to the cloud
  (:func:`grim.features.load_scan_views`). The fused 3-view scan, mapped into the view's frame
  with ``{i}_to_fused.npy``, is the reference for collisions with what the camera did not see.
* ``realsense/{mug_1,pan_1,spat_1}`` -- one RGB-D frame, camera pose stored, intrinsics not:
  they are fitted here so that the depth back-projects onto ``fused_pc_clean`` (the object's
  points of that frame, world frame; median error ~0 mm, checked by :func:`fit_intrinsics`).
* ``taskgrasp/demo_objects/{pan,spatula,tongs}`` -- object clouds only (no image, no camera).
* ``graspnet_scene`` -- one cluttered RGB-D frame (K stored): the objects are the clusters of
  its workspace cloud after the table is removed (:func:`grim.segmentation.segment_objects`).

Each :class:`RealView` has the object's cloud (coloured, in the view's world frame), the camera
centre there when known, and -- where there is an image -- the posed RGB-D view and the
object's pixel mask, so a caller can lift features from the real image or hand the folder-level
inputs to ``grim-studio predict``. Nothing is written; everything is read from
``../shared/data`` (``GRIM_SHARED_DATA`` overrides it), never copied into the project.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from grim.geometry import invert_homogeneous
from grim.io import load_rgbd, rgbd_to_cloud
from grim.types import FeatureCloud, RGBDView

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
MASK_DISTANCE = 0.004
"""A depth pixel belongs to the object when its point lies this close (metres) to the object's
given cloud."""
REALSENSE_K0 = (608.2, 607.8, 326.2, 244.8)
"""The data README's fit for mug_1 (fx, fy, cx, cy): the start of each capture's own fit."""


@dataclass(frozen=True, eq=False)
class RealView:
    """One real single view of one object.

    Attributes:
        name: ``source/object[/view]``, e.g. ``"taskgrasp/018_mug/0"``, ``"realsense/pan_1"``.
        group: the object's category (``mug``, ``pan``, ``spatula``, ``tongs``) or
            ``"graspnet"`` for the clutter scene's unnamed objects.
        cloud: the object's points (metres, with the image's colours), world frame of the view.
        viewpoint: ``(3,)`` the camera centre in that frame, or ``None`` (no camera known).
        view: the posed RGB-D frame (``T_world_from_camera`` set), or ``None`` (no image).
        mask: ``(H, W)`` bool, the object's pixels in ``view``, or ``None``.
        reference: ``(M, 3)`` a fuller scan of the same object in the same frame (what the
            camera did not see included), or ``None``.
    """

    name: str
    group: str
    cloud: FeatureCloud
    viewpoint: np.ndarray | None
    view: RGBDView | None = None
    mask: np.ndarray | None = None
    reference: np.ndarray | None = None


def available() -> bool:
    """Whether ``../shared/data`` is here (it is not on a user's machine)."""
    return DATA.is_dir()


def _mask_near(view: RGBDView, points: np.ndarray, distance: float = MASK_DISTANCE) -> np.ndarray:
    """Pixels of ``view`` whose back-projected point lies within ``distance`` of ``points``."""
    cloud, pixels = rgbd_to_cloud(view)
    near = cKDTree(points).query(cloud.points, distance_upper_bound=distance)[0] < distance
    mask = np.zeros(view.shape, dtype=bool)
    mask[pixels[near, 0], pixels[near, 1]] = True
    return mask


def fit_intrinsics(
    depth_m: np.ndarray, points_world: np.ndarray, T_world_from_camera: np.ndarray
) -> tuple[np.ndarray, float]:
    """``K`` such that the object's world points, projected into the camera, land on depth
    pixels of the same depth: Nelder-Mead on (fx, fy, cx, cy) from :data:`REALSENSE_K0`,
    minimising the mean depth error capped at 2 cm. Returns ``(K, median error in metres)``."""
    cam = (
        invert_homogeneous(T_world_from_camera) @ np.c_[points_world, np.ones(len(points_world))].T
    ).T
    cam = cam[cam[:, 2] > 0.05, :3]
    h, w = depth_m.shape

    def errors(p: np.ndarray) -> np.ndarray:
        fx, fy, cx, cy = p
        u = np.round(fx * cam[:, 0] / cam[:, 2] + cx).astype(int)
        v = np.round(fy * cam[:, 1] / cam[:, 2] + cy).astype(int)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        err = np.full(len(cam), 0.02)
        d = depth_m[v[ok], u[ok]]
        err[ok] = np.where(d > 0, np.minimum(np.abs(d - cam[ok, 2]), 0.02), 0.02)
        return err

    res = minimize(
        lambda p: float(errors(p).mean()),
        np.array(REALSENSE_K0),
        method="Nelder-Mead",
        options={"xatol": 0.05, "fatol": 1e-7, "maxiter": 400},
    )
    fx, fy, cx, cy = res.x
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, float(np.median(errors(res.x)))


@functools.cache
def realsense(name: str) -> RealView:
    """``realsense/<name>`` (``mug_1``, ``pan_1``, ``spat_1``)."""
    folder = DATA / "realsense" / name
    obj = np.load(folder / "fused_pc_clean.npy", allow_pickle=False)
    T = np.load(folder / "0_camera_pose.npy", allow_pickle=False).astype(np.float64)
    depth = np.load(folder / "0_depth.npy", allow_pickle=False).astype(np.float32) / 1000.0
    K, _ = fit_intrinsics(depth, obj[:, :3].astype(np.float64), T)
    view = load_rgbd(folder / "0_color.png", folder / "0_depth.npy", K, depth_scale=1000.0)
    view = dataclasses.replace(view, T_world_from_camera=T, name=f"realsense/{name}")
    cloud = FeatureCloud(obj[:, :3].astype(np.float64), colors=obj[:, 3:6].astype(np.uint8))
    group = {"mug_1": "mug", "pan_1": "pan", "spat_1": "spatula"}[name]
    return RealView(
        name=f"realsense/{name}",
        group=group,
        cloud=cloud,
        viewpoint=T[:3, 3].copy(),
        view=view,
        mask=_mask_near(view, cloud.points),
    )


@functools.cache
def taskgrasp_mug(index: int) -> RealView:
    """``taskgrasp/018_mug/<index>`` (0, 1, 2), posed in the view cloud's own frame."""
    from grim.features import load_scan_views

    folder = DATA / "taskgrasp" / "scans" / "018_mug"
    (sv,) = load_scan_views(folder, frame="view", indices=[index])
    fused = np.load(folder / "fused_pc_clean.npy", allow_pickle=False)[:, :3].astype(np.float64)
    assert sv.T_fused_from_view is not None
    T_view_from_fused = invert_homogeneous(np.asarray(sv.T_fused_from_view))
    reference = fused @ T_view_from_fused[:3, :3].T + T_view_from_fused[:3, 3]
    T = np.asarray(sv.view.T_world_from_camera)
    cloud = FeatureCloud(
        np.asarray(sv.cloud.points, np.float64),
        colors=None if sv.cloud.colors is None else np.asarray(sv.cloud.colors),
    )
    return RealView(
        name=f"taskgrasp/018_mug/{index}",
        group="mug",
        cloud=cloud,
        viewpoint=T[:3, 3].copy(),
        view=sv.view,
        mask=_mask_near(sv.view, cloud.points),
        reference=reference,
    )


@functools.cache
def demo_object(name: str) -> RealView:
    """``taskgrasp/demo_objects/<name>`` (``pan``, ``spatula``, ``tongs``): a cloud, no camera."""
    arr = np.load(DATA / "taskgrasp" / "demo_objects" / name / "fused_pc.npy", allow_pickle=False)
    cloud = FeatureCloud(arr[:, :3].astype(np.float64), colors=arr[:, 3:6].astype(np.uint8))
    return RealView(name=f"taskgrasp/demo/{name}", group=name, cloud=cloud, viewpoint=None)


GRASPNET_MIN_POINTS = 800
"""Clusters of the clutter scene with fewer points are fragments, not objects."""


@functools.cache
def graspnet_objects() -> tuple[RealView, ...]:
    """The objects of ``graspnet_scene`` (camera frame): the workspace cloud without the table
    (:func:`grim.segmentation.segment_objects`), its points split among the annotated objects by
    the nearest object position of ``meta.mat`` (the objects touch, so clusters alone merge
    them), each object kept when it has at least :data:`GRASPNET_MIN_POINTS` points."""
    import cv2
    import scipy.io

    from grim.segmentation import segment_objects

    folder = DATA / "graspnet_scene"
    meta = scipy.io.loadmat(folder / "meta.mat")
    K = np.asarray(meta["intrinsic_matrix"], np.float64)
    factor = float(np.asarray(meta["factor_depth"]).ravel()[0])
    view = load_rgbd(folder / "color.png", folder / "depth.png", K, depth_scale=factor)
    view = dataclasses.replace(view, T_world_from_camera=np.eye(4), name="graspnet_scene")
    workspace = cv2.imread(str(folder / "workspace_mask.png"), cv2.IMREAD_UNCHANGED) > 0
    scene, pixels = rgbd_to_cloud(view, mask=workspace, depth_max=1.5)
    seg = segment_objects(scene, viewpoint=np.zeros(3))
    on_objects = np.flatnonzero(seg.labels >= 0)
    centres = np.asarray(meta["poses"], np.float64)[:, 3, :].T
    classes = np.asarray(meta["cls_indexes"]).ravel()
    dist, owner = cKDTree(centres).query(scene.points[on_objects])
    out = []
    for k, cls in enumerate(classes):
        idx = on_objects[(owner == k) & (dist < 0.15)]
        if len(idx) < GRASPNET_MIN_POINTS:
            continue
        mask = np.zeros(view.shape, dtype=bool)
        mask[pixels[idx, 0], pixels[idx, 1]] = True
        out.append(
            RealView(
                name=f"graspnet/object_{int(cls)}",
                group="graspnet",
                cloud=scene.subset(idx),
                viewpoint=np.zeros(3),
                view=view,
                mask=mask,
            )
        )
    return tuple(out)


def single_views(*, graspnet: bool = True) -> list[RealView]:
    """Every real single view above, in a fixed order."""
    views = [taskgrasp_mug(i) for i in (0, 1, 2)]
    views += [realsense(n) for n in ("mug_1", "pan_1", "spat_1")]
    views += [demo_object(n) for n in ("pan", "spatula", "tongs")]
    if graspnet:
        views += list(graspnet_objects())
    return views
