"""How often does GRIM's alignment find the right pose on real scans, against open3d's global
registration, in one run?

Pairs (memory cloud, scene cloud) of ONE real object, the scene moved by a seeded random rigid
motion whose relative rotation is at least 5 deg from every rotation of GRIM's 8x8x8 Euler grid
(so the grid cannot hit it by luck) and a translation of up to 25 cm per axis:

* **mug view->fused** -- TaskGrasp ``018_mug``: memory = the fused scan (``fused_pc_clean``),
  scene = one captured view ``i`` (``{i}_pc.npy``, a real partial RGB-D view). Ground truth:
  ``{i}_to_fused.npy`` (registration-derived, good to ~2 mm; ``../shared/data/README.md``).
  3 pairs per seed.
* **mug view->view** -- the same scan, memory = view ``i``, scene = view ``j != i`` (partial
  against partial; the object was moved between captures). 6 ordered pairs per seed.
* **crops** -- ``realsense/{mug_1,pan_1,spat_1}`` and the TaskGrasp demo ``pan``, ``spatula``,
  ``tongs``: memory = the whole cloud, scene = a partial crop of it as a second camera would see
  it: a half-space cut along a seeded random direction keeping 50-70 % of the points, then 30 %
  random point dropout. Ground truth: the motion itself. 6 pairs per seed.

Every cloud is first reduced to at most 10,000 points (seeded subsample).

Features (EfficientNet-Lite0, 112-d, real ImageNet weights), for GRIM's semantic alignment only:

* TaskGrasp views: lifted from each view's OWN colour image with its camera pose recovered by
  :func:`grim.features.recover_camera_pose`; the fused cloud of pair "view i -> fused": lifted
  from the OTHER two views, posed in the fused frame (``{j}_to_fused @ T_view_from_camera``), so
  that the memory carries no feature from the scene's own image (points only view i saw get the
  nearest seen point's feature).
* Whole crop-object clouds: :func:`grim.features.featurize_cloud` with 6 rendered virtual views
  (the RealSense captures store no intrinsics, the demo objects no images).
* Crops, two ways, both reported: **own features** -- the MOVED crop is featurized by itself
  (rendered views of the crop in the scene frame: what a second featurized view would give;
  the honest column); **shared features** -- the crop keeps the per-point features of the full
  cloud it was cut from (an idealisation: identical features at corresponding points). Methods
  without features see identical inputs in both columns, so they run once and are listed in both.

Features are computed once and cached under ``.cache/bench_alignment/`` (keyed by a hash of the
inputs), so reruns spend their time on registration only. Feature lifting is NOT in the timings
below (GRIM's pipeline lifts the scene anyway, for retrieval): measured here, ~0.4 s per real view
and ~3-5 s per rendered 6-view featurization on the shared 2-core machine.

Methods, each followed by the SAME refinement (open3d point-to-point ICP, scene -> memory, both
clouds voxel-downsampled at ``voxel / 2``, correspondence distance ``voxel``, 50 iterations), with
``voxel = memory bounding-box diagonal / 40`` (5 mm on the mug, 1 cm on the demo pan):

* ``grim`` -- :func:`grim.align.align` with ``AlignConfig()`` (semantic: features + geometry);
* ``grim geometry-only`` -- ``AlignConfig(use_features=False)``, the ablation;
* ``fpfh+ransac`` -- open3d's global registration tutorial, scaled by ``voxel``: voxel
  down-sampling, normals (radius ``2 voxel``, 30 nn), FPFH (radius ``5 voxel``, 100 nn),
  ``registration_ransac_based_on_feature_matching`` (mutual filter, distance ``1.5 voxel``,
  ``ransac_n = 3``, edge-length 0.9 and distance checkers, 100000 iterations / 0.999);
* ``fgr`` -- the same FPFH, ``registration_fgr_based_on_feature_matching`` with
  ``maximum_correspondence_distance = 0.5 voxel``.

Timings are wall time of the method (open3d: down-sampling, normals and FPFH of BOTH clouds
included) plus the common ICP.

**Success** (issue 7): after refinement, rotation error < 10 deg and translation error < 1 cm,
where the translation error is measured at the memory cloud's centroid,
``|T_est c - T_true c|`` (the raw translation part of ``T_scene_from_memory`` depends on where
the memory frame's origin is -- 0.5 m from the object in a camera frame -- and would mostly
measure rotation error again). Rotation error is ill-defined for a (near-)symmetric object -- a
mug whose handle a view does not show, a flat spatula flipped over -- so ADD-S (mean distance of
each memory point, moved by the estimate, to the nearest memory point moved by the truth) is
reported beside it, with success at ADD-S < 5 mm; the headline stays the issue's criterion.

Usage: ``python benchmarks/bench_alignment.py [--seeds 4] [--quick] [--json]
[--cache-dir DIR] [--translation-search N]``. ``--quick``: one seed, two pairs (mug view 1 ->
view 2 and the mug_1 crop). ``--translation-search N`` runs GRIM (both rows) with
``AlignConfig(translation_search=N)``.
The machine is shared: the load average is printed beside the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from grim.align import AlignConfig, align, distinct_grid_rotations  # noqa: E402
from grim.types import FeatureCloud  # noqa: E402

SHARED = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
DEFAULT_CACHE = ROOT / ".cache" / "bench_alignment"
BACKBONE = "efficientnet-lite0"
CACHE_VERSION = "1"  # bump when the way this script makes features changes
# the library code that makes features: its source is part of every cache key, so that a change
# there recomputes the cache instead of mixing old and new features
FEATURE_SOURCES = ("grim/features/lifting.py", "grim/features/backbones.py", "grim/io/rgbd.py")

MAX_POINTS = 10_000
ROT_THRESHOLD_DEG = 10.0
TRANS_THRESHOLD_M = 0.01
ADDS_THRESHOLD_M = 0.005
OFF_GRID_DEG = 5.0
MAX_TRANSLATION_M = 0.25
VOXEL_PER_DIAGONAL = 1.0 / 40.0  # the common ICP's scale
FPFH_VOXEL_PER_DIAGONAL = 1.0 / 40.0  # the open3d baselines' scale (docs: 1/60, 1/80 measured)
ICP_ITERATIONS = 50
CROP_KEEP = (0.5, 0.7)
CROP_DROPOUT = 0.3

METHODS = ("grim", "grim geometry-only", "fpfh+ransac", "fgr")
FEATURE_METHODS = ("grim",)  # the methods that read per-point features
G_VIEW_FUSED = "mug view->fused"
G_VIEW_VIEW = "mug view->view"
G_CROP_OWN = "crops, own features"
G_CROP_SHARED = "crops, shared features"
GROUPS = (G_VIEW_FUSED, G_VIEW_VIEW, G_CROP_OWN, G_CROP_SHARED)
# the overall column counts every distinct pair once: the crops with their own features
OVERALL_GROUPS = (G_VIEW_FUSED, G_VIEW_VIEW, G_CROP_OWN)
CROP_OBJECTS = (
    ("mug_1", "realsense/mug_1/fused_pc_clean.npy"),
    ("pan_1", "realsense/pan_1/fused_pc_clean.npy"),
    ("spat_1", "realsense/spat_1/fused_pc_clean.npy"),
    ("demo pan", "taskgrasp/demo_objects/pan/fused_pc.npy"),
    ("demo spatula", "taskgrasp/demo_objects/spatula/fused_pc.npy"),
    ("demo tongs", "taskgrasp/demo_objects/tongs/fused_pc.npy"),
)
MUG = Path("taskgrasp/scans/018_mug")


# ---- errors and the success criterion --------------------------------------------------------


def rotation_error_deg(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """Geodesic angle between the rotation parts, degrees."""
    R = np.asarray(T_est)[:3, :3].T @ np.asarray(T_true)[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def translation_error_m(T_est: np.ndarray, T_true: np.ndarray, centre: np.ndarray) -> float:
    """Distance between where the two transforms put the memory point ``centre``, metres."""
    c = np.append(np.asarray(centre, dtype=np.float64), 1.0)
    return float(np.linalg.norm((np.asarray(T_est) @ c - np.asarray(T_true) @ c)[:3]))


def adds_m(T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: mean distance of each point moved by ``T_est`` to the nearest point moved by
    ``T_true`` (symmetry-tolerant), metres."""
    p = np.asarray(points, dtype=np.float64)
    a = p @ T_est[:3, :3].T + T_est[:3, 3]
    b = p @ T_true[:3, :3].T + T_true[:3, 3]
    return float(cKDTree(b).query(a, k=1)[0].mean())


def is_success(rot_err_deg: float, trans_err_m: float) -> bool:
    """Issue 7's criterion: rotation error < 10 deg and translation error < 1 cm."""
    return bool(rot_err_deg < ROT_THRESHOLD_DEG and trans_err_m < TRANS_THRESHOLD_M)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray, memory_points: np.ndarray) -> dict:
    """Rotation error (deg), translation error at the memory centroid (m), ADD-S (m) on a
    fixed subsample of the memory points, and both success flags."""
    pts = np.asarray(memory_points, dtype=np.float64)
    rot = rotation_error_deg(T_est, T_true)
    trans = translation_error_m(T_est, T_true, pts.mean(axis=0))
    sub = pts[:: max(1, len(pts) // 1000)]
    add_s = adds_m(T_est, T_true, sub)
    return {
        "rot_deg": rot,
        "trans_m": trans,
        "adds_m": add_s,
        "success": is_success(rot, trans),
        "success_adds": bool(add_s < ADDS_THRESHOLD_M),
    }


# ---- poses and crops -------------------------------------------------------------------------


def _h(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    return _h(T[:3, :3].T, -T[:3, :3].T @ T[:3, 3])


def grid_distance_deg(R: np.ndarray) -> float:
    """Angle from ``R`` to the nearest rotation of GRIM's 8x8x8 Euler grid, degrees."""
    _, grid, _, _ = distinct_grid_rotations(8)
    cos = (np.einsum("kij,ij->k", grid, R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min())


def random_motion(rng: np.random.Generator, R_base: np.ndarray) -> np.ndarray:
    """A seeded rigid motion ``M`` whose product ``M_R @ R_base`` (the rotation the aligner has
    to find) is at least ``OFF_GRID_DEG`` from every grid rotation."""
    while True:
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        if grid_distance_deg(R @ R_base) >= OFF_GRID_DEG:
            return _h(R, rng.uniform(-MAX_TRANSLATION_M, MAX_TRANSLATION_M, 3))


def crop_mask(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A second camera's share of a cloud: a half-space cut along a random direction keeping
    ``CROP_KEEP`` of the points, then ``CROP_DROPOUT`` random point dropout."""
    p = np.asarray(points, dtype=np.float64)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    proj = (p - p.mean(axis=0)) @ d
    keep = rng.uniform(*CROP_KEEP)
    mask = proj >= np.quantile(proj, 1.0 - keep)
    mask &= rng.random(len(p)) >= CROP_DROPOUT
    return mask


def cap(cloud: FeatureCloud, n: int = MAX_POINTS, seed: int = 0) -> FeatureCloud:
    if len(cloud) <= n:
        return cloud
    return cloud.subset(np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False)))


# ---- features, cached ------------------------------------------------------------------------


class FeatureCache:
    """Per-point features on disk, keyed by a hash of everything that made them.

    Values are stored as float16 and ALWAYS read back from the file, so a first run and a
    cached rerun see the same numbers."""

    def __init__(self, folder: Path, backbone_name: str = BACKBONE) -> None:
        self.folder = Path(folder)
        self.backbone_name = backbone_name
        self._backbone: Any = None
        self.hits = 0
        self.misses = 0
        self.compute_s = 0.0

    @property
    def backbone(self) -> Any:
        if self._backbone is None:
            from grim.features import get_backbone

            self._backbone = get_backbone(self.backbone_name)
        return self._backbone

    def key(self, *parts: Any) -> str:
        h = hashlib.sha1(f"{CACHE_VERSION}|{self.backbone_name}".encode())
        for src in FEATURE_SOURCES:
            h.update(file_digest(ROOT / src).encode())
        for p in parts:
            if isinstance(p, np.ndarray):
                h.update(str(p.dtype).encode() + str(p.shape).encode())
                h.update(np.ascontiguousarray(p).tobytes())
            else:
                h.update(repr(p).encode())
        return h.hexdigest()[:20]

    def get(self, cloud: FeatureCloud, key: str, make: Callable[[], Any]) -> FeatureCloud:
        """``cloud`` with the features cached under ``key``; ``make()`` returns a
        :class:`grim.features.LiftResult` (or a featurized cloud) on a miss."""
        path = self.folder / f"{key}.npz"
        if not path.is_file():
            self.misses += 1
            t0 = time.perf_counter()
            got = make()
            self.compute_s += time.perf_counter() - t0
            feats = np.asarray(got.features)
            filled = got.filled if hasattr(got, "filled") else got.feature_filled
            model = got.feature_model
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(
                tmp,
                features=feats.astype(np.float16),
                filled=np.asarray(filled, dtype=bool),
                model=np.array(model),
            )
            os.replace(tmp, path)
        else:
            self.hits += 1
        with np.load(path, allow_pickle=False) as z:
            feats = z["features"].astype(np.float32)
            filled = z["filled"]
            model = str(z["model"])
        if feats.shape[0] != len(cloud):
            raise RuntimeError(f"cache entry {path} does not fit the cloud; delete the folder")
        return cloud.with_features(feats, model, filled)


def file_digest(path: Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


def align_digest() -> str:
    """One digest of every source file of the ``grim/align/`` package (names and contents)."""
    h = hashlib.sha1()
    for path in sorted((ROOT / "grim" / "align").glob("*.py")):
        h.update(path.name.encode())
        h.update(file_digest(path).encode())
    return h.hexdigest()


# ---- pairs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pair:
    """One registration problem before the random motion.

    ``scene`` is in its own frame and ``T_scene_from_memory`` the ground truth in that frame;
    crop pairs (``group == "crop"``) have no scene: it is cut from the memory per seed."""

    group: str
    name: str
    memory: FeatureCloud
    scene: FeatureCloud | None
    T_scene_from_memory: np.ndarray


@dataclass
class MugScan:
    views: dict[int, FeatureCloud]  # each lifted from its own image, own frames
    T_fused_from_view: dict[int, np.ndarray]
    fused_without: dict[int, FeatureCloud]  # fused frame, lifted from every view BUT the key


def load_mug(cache: FeatureCache, indices: Sequence[int], with_fused: bool) -> MugScan:
    """The 018_mug views (each lifted from its own image) and, optionally, the fused cloud once
    per view ``i``, lifted from the OTHER views only (leave-one-out: the memory of pair
    "view i -> fused" must not carry features from the scene's own image). Camera poses are
    recovered only on a cache miss."""
    from grim.io import load_cloud, load_taskgrasp_views

    folder = SHARED / MUG
    raw = {v.index: v for v in load_taskgrasp_views(folder)}
    need = sorted(set(indices) | (set(raw) if with_fused else set()))
    posed: dict[int, Any] = {}

    def pose(i: int) -> Any:
        if i not in posed:
            from grim.features import recover_camera_pose

            T, _, _ = recover_camera_pose(raw[i].view, raw[i].cloud)
            posed[i] = T
        return posed[i]

    views: dict[int, FeatureCloud] = {}
    T_fv: dict[int, np.ndarray] = {}
    img = {i: file_digest(folder / f"{i}_color.png") for i in need}
    for i in need:
        T_fv[i] = np.asarray(raw[i].T_fused_from_view, dtype=np.float64)
        c = cap(raw[i].cloud)
        key = cache.key("view", c.points, img[i])

        def make(i: int = i, c: FeatureCloud = c) -> Any:
            from grim.features import lift_features

            v = dataclasses.replace(raw[i].view, T_world_from_camera=pose(i))
            return lift_features(c.points, [v], cache.backbone)

        views[i] = cache.get(c, key, make)
    fused_without: dict[int, FeatureCloud] = {}
    if with_fused:
        f = cap(load_cloud(folder / "fused_pc_clean.npy"))
        for i in indices:
            others = [j for j in need if j != i]
            key = cache.key(
                "fused", f.points, *[img[j] for j in others], *[T_fv[j] for j in others]
            )

            def make_fused(others: list[int] = others) -> Any:
                from grim.features import lift_features

                vs = [
                    dataclasses.replace(raw[j].view, T_world_from_camera=T_fv[j] @ pose(j))
                    for j in others
                ]
                return lift_features(f.points, vs, cache.backbone)

            fused_without[i] = cache.get(f, key, make_fused)
    return MugScan({i: views[i] for i in indices}, T_fv, fused_without)


def rendered(cache: FeatureCache, cloud: FeatureCloud, tag: str) -> FeatureCloud:
    """``cloud`` featurized from 6 rendered views (cached)."""
    key = cache.key("render6", tag, cloud.points, cloud.colors)

    def make() -> Any:
        from grim.features import featurize_cloud

        return featurize_cloud(cloud, cache.backbone)

    return cache.get(cloud, key, make)


def build_pairs(cache: FeatureCache, quick: bool) -> list[Pair]:
    from grim.io import load_cloud

    pairs: list[Pair] = []
    view_ids = [1, 2] if quick else [0, 1, 2]
    mug = load_mug(cache, view_ids, with_fused=not quick)
    for i, fused in mug.fused_without.items():
        T = _inv(mug.T_fused_from_view[i])  # view_i <- fused
        pairs.append(Pair(G_VIEW_FUSED, f"view {i} -> fused", fused, mug.views[i], T))
    for i in view_ids:
        for j in view_ids:
            if i == j or (quick and (i, j) != (1, 2)):
                continue
            T = _inv(mug.T_fused_from_view[j]) @ mug.T_fused_from_view[i]  # view_j <- view_i
            pairs.append(Pair(G_VIEW_VIEW, f"view {i} -> view {j}", mug.views[i], mug.views[j], T))
    for name, rel in CROP_OBJECTS[:1] if quick else CROP_OBJECTS:
        full = cap(load_cloud(SHARED / rel))
        pairs.append(Pair("crop", name, rendered(cache, full, name), None, np.eye(4)))
    return pairs


# ---- methods ---------------------------------------------------------------------------------


def _o3d_cloud(points: np.ndarray) -> Any:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def voxel_size(memory: FeatureCloud, per_diagonal: float | None = None) -> float:
    """``per_diagonal`` (default ``VOXEL_PER_DIAGONAL``) times the memory's bounding-box
    diagonal, metres."""
    p = memory.points.astype(np.float64)
    ratio = VOXEL_PER_DIAGONAL if per_diagonal is None else per_diagonal
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) * ratio


def _fpfh(points: np.ndarray, voxel: float) -> tuple[Any, Any]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    down = _o3d_cloud(points).voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    f = reg.compute_fpfh_feature(  # type: ignore[call-arg]
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return down, f


def o3d_global(memory: FeatureCloud, scene: FeatureCloud, voxel: float, kind: str, seed: int):
    """open3d's tutorial global registration (``"ransac"`` or ``"fgr"``) -> T_scene_from_memory."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, f_src = _fpfh(memory.points, voxel)
    tgt, f_tgt = _fpfh(scene.points, voxel)
    if kind == "ransac":
        o3d.utility.random.seed(seed)
        dist = 1.5 * voxel
        r = reg.registration_ransac_based_on_feature_matching(
            src,
            tgt,
            f_src,
            f_tgt,
            True,
            dist,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(dist),
            ],
            reg.RANSACConvergenceCriteria(100000, 0.999),
        )
    else:
        r = reg.registration_fgr_based_on_feature_matching(
            src,
            tgt,
            f_src,
            f_tgt,
            reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * voxel),
        )
    return np.asarray(r.transformation, dtype=np.float64)


def refine(memory: FeatureCloud, scene: FeatureCloud, T0: np.ndarray, voxel: float) -> np.ndarray:
    """The common refinement: open3d point-to-point ICP of the scene onto the memory (every
    point of a partial scene has a partner on the memory object), clouds voxel-downsampled at
    ``voxel / 2``, correspondence distance ``voxel``, ``ICP_ITERATIONS`` iterations."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = _o3d_cloud(scene.points).voxel_down_sample(voxel / 2)
    tgt = _o3d_cloud(memory.points).voxel_down_sample(voxel / 2)
    r = reg.registration_icp(
        src,
        tgt,
        voxel,
        _inv(T0),
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS),
    )
    return _inv(np.asarray(r.transformation, dtype=np.float64))


@dataclass(frozen=True)
class MethodRun:
    """One method on one pair: its own estimate, the refined one, and the times (ms)."""

    T_initial: np.ndarray
    T_refined: np.ndarray
    method_ms: float
    refine_ms: float
    stages_ms: dict[str, float] = dataclasses.field(default_factory=dict)


def run_method(
    method: str,
    memory: FeatureCloud,
    scene: FeatureCloud,
    voxel: float,
    seed: int,
    grim_config: AlignConfig | None = None,
) -> MethodRun:
    """Run ``method`` (one of ``METHODS``) on one pair, then the common refinement.
    ``grim_config``: GRIM's options (default ``AlignConfig()``; ``use_features`` is set by the
    method)."""
    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    if method in ("grim", "grim geometry-only"):
        cfg = dataclasses.replace(grim_config or AlignConfig(), use_features=method == "grim")
        res = align(memory, scene, cfg)
        T0 = res.T_scene_from_memory
        stages = {k: round(v, 2) for k, v in res.trace.timings_ms.items()}
    elif method in ("fpfh+ransac", "fgr"):
        v = voxel_size(memory, FPFH_VOXEL_PER_DIAGONAL)
        T0 = o3d_global(memory, scene, v, "ransac" if method == "fpfh+ransac" else "fgr", seed)
    else:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    t1 = time.perf_counter()
    T0 = np.asarray(T0, dtype=np.float64)
    T1 = refine(memory, scene, T0, voxel)
    t2 = time.perf_counter()
    return MethodRun(T0, T1, (t1 - t0) * 1e3, (t2 - t1) * 1e3, stages)


# ---- the run ---------------------------------------------------------------------------------


def _record(
    group: str,
    pair_name: str,
    seed: int,
    method: str,
    memory: FeatureCloud,
    T_true: np.ndarray,
    out: MethodRun,
    reused: bool = False,
) -> dict:
    final = pose_errors(out.T_refined, T_true, memory.points)
    initial = pose_errors(out.T_initial, T_true, memory.points)
    return {
        "group": group,
        "pair": pair_name,
        "seed": seed,
        "method": method,
        "success": final["success"],
        "success_adds": final["success_adds"],
        "rot_deg": round(final["rot_deg"], 3),
        "trans_cm": round(final["trans_m"] * 100, 3),
        "adds_mm": round(final["adds_m"] * 1000, 3),
        "success_before_refine": initial["success"],
        "rot_deg_before_refine": round(initial["rot_deg"], 3),
        "time_ms": round(out.method_ms + out.refine_ms, 2),
        "method_ms": round(out.method_ms, 2),
        "refine_ms": round(out.refine_ms, 2),
        "stages_ms": out.stages_ms,
        "reused": reused,
    }


def run(
    seeds: int,
    quick: bool,
    cache_dir: Path,
    log: Callable[[str], None],
    translation_search: int = 0,
) -> dict:
    import open3d as o3d
    import torch

    torch.set_num_threads(1)
    # open3d prints its warnings on stdout (e.g. "too few correspondences after mutual
    # filter, fall back ..."), which would break --json
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    grim_config = AlignConfig(translation_search=translation_search)
    cache = FeatureCache(cache_dir)
    t_start = time.perf_counter()
    pairs = build_pairs(cache, quick)
    log(f"built {len(pairs)} pairs ({cache.hits} cached, {cache.misses} computed feature sets)")
    n_seeds = 1 if quick else int(seeds)
    records: list[dict] = []
    for seed in range(n_seeds):
        for k, pair in enumerate(pairs):
            rng = np.random.default_rng([seed, k])
            voxel = voxel_size(pair.memory)
            if pair.group == "crop":
                full = pair.memory
                mask = crop_mask(full.points, rng)
                M = random_motion(rng, np.eye(3))
                T_true = M
                shared = full.subset(mask).transformed(M)  # keeps the full cloud's features
                geo_scene = dataclasses.replace(
                    shared, features=None, feature_model=None, feature_filled=None
                )
                own = rendered(cache, geo_scene, f"{pair.name}/crop")  # featurized by itself
                for method in METHODS:
                    if method in FEATURE_METHODS:
                        for group, scene in ((G_CROP_OWN, own), (G_CROP_SHARED, shared)):
                            out = run_method(method, full, scene, voxel, seed, grim_config)
                            records.append(
                                _record(group, pair.name, seed, method, full, T_true, out)
                            )
                    else:
                        out = run_method(method, full, geo_scene, voxel, seed, grim_config)
                        for group in (G_CROP_OWN, G_CROP_SHARED):
                            records.append(
                                _record(
                                    group,
                                    pair.name,
                                    seed,
                                    method,
                                    full,
                                    T_true,
                                    out,
                                    reused=group == G_CROP_SHARED,
                                )
                            )
            else:
                assert pair.scene is not None
                M = random_motion(rng, pair.T_scene_from_memory[:3, :3])
                T_true = M @ pair.T_scene_from_memory
                scene = pair.scene.transformed(M)
                for method in METHODS:
                    out = run_method(method, pair.memory, scene, voxel, seed, grim_config)
                    records.append(
                        _record(pair.group, pair.name, seed, method, pair.memory, T_true, out)
                    )
        log(f"seed {seed + 1}/{n_seeds} done ({time.perf_counter() - t_start:.0f} s)")
    return {
        "seeds": n_seeds,
        "quick": bool(quick),
        "pairs_per_seed": {
            g: sum(
                1 for p in pairs if p.group == g or (p.group == "crop" and g.startswith("crops"))
            )
            for g in GROUPS
        },
        "summary": summarize(records),
        "records": records,
        "feature_cache": {
            "folder": str(cache_dir),
            "hits": cache.hits,
            "computed": cache.misses,
            "compute_s": round(cache.compute_s, 1),
        },
        "wall_s": round(time.perf_counter() - t_start, 1),
        "code": _code_state(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "settings": {
            "backbone": BACKBONE,
            "max_points": MAX_POINTS,
            "voxel_per_diagonal": VOXEL_PER_DIAGONAL,
            "icp": f"open3d point-to-point, scene->memory, distance = voxel, {ICP_ITERATIONS} it",
            "success": f"rot < {ROT_THRESHOLD_DEG} deg and trans (at memory centroid) "
            f"< {TRANS_THRESHOLD_M * 100:g} cm",
            "success_adds": f"ADD-S < {ADDS_THRESHOLD_M * 1000:g} mm",
            "off_grid_deg": OFF_GRID_DEG,
            "crop": {"keep": CROP_KEEP, "dropout": CROP_DROPOUT},
            "grim_translation_search": translation_search,
        },
    }


def _code_state() -> dict:
    """The commit and the digest of the ``grim/align/`` package the numbers came from."""
    import subprocess

    def git(*a: str) -> str:
        try:
            return subprocess.run(
                ["git", *a], cwd=ROOT, capture_output=True, text=True, check=False
            ).stdout.strip()
        except OSError:
            return ""

    return {
        "commit": git("rev-parse", "--short", "HEAD"),
        "align_sha1": align_digest()[:12],
        "align_modified": bool(git("status", "--porcelain", "--", "grim/align")),
    }


def summarize(records: list[dict]) -> dict:
    """Per method and group (and ``"overall"``): success counts/rates and median times."""
    out: dict[str, dict] = {}
    for method in METHODS:
        mine = [r for r in records if r["method"] == method]
        cols: dict[str, dict] = {}
        for group in (*GROUPS, "overall"):
            rs = (
                [r for r in mine if r["group"] in OVERALL_GROUPS]
                if group == "overall"
                else [r for r in mine if r["group"] == group]
            )
            if not rs:
                continue
            n = len(rs)
            ok = sum(r["success"] for r in rs)
            ok_adds = sum(r["success_adds"] for r in rs)
            cols[group] = {
                "n": n,
                "success": ok,
                "success_rate": ok / n,
                "success_adds": ok_adds,
                "success_adds_rate": ok_adds / n,
                "success_before_refine": sum(r["success_before_refine"] for r in rs),
                "median_time_ms": statistics.median(r["time_ms"] for r in rs),
                "median_method_ms": statistics.median(r["method_ms"] for r in rs),
                "median_rot_deg": statistics.median(r["rot_deg"] for r in rs),
            }
            stages = sorted({k for r in rs for k in r["stages_ms"]})
            if stages:
                cols[group]["median_stages_ms"] = {
                    k: statistics.median(r["stages_ms"][k] for r in rs) for k in stages
                }
        out[method] = cols
    return out


def markdown(result: dict) -> str:
    s = result["summary"]
    groups = [g for g in (*GROUPS, "overall") if any(g in s[m] for m in METHODS)]

    def table(title: str, cell: Callable[[dict], str]) -> list[str]:
        lines = [f"**{title}**", "", "| method | " + " | ".join(groups) + " |"]
        lines.append("|---|" + "---:|" * len(groups))
        for m in METHODS:
            lines.append(
                f"| {m} | " + " | ".join(cell(s[m][g]) if g in s[m] else "-" for g in groups) + " |"
            )
        return [*lines, ""]

    def rate(key: str) -> Callable[[dict], str]:
        return lambda c: f"{100 * c[key] / c['n']:.0f}% ({c[key]}/{c['n']})"

    out = table(
        f"Success: rotation < {ROT_THRESHOLD_DEG:g} deg and translation < "
        f"{TRANS_THRESHOLD_M * 100:g} cm after the common ICP",
        rate("success"),
    )
    out += table(
        "Median time per alignment, ms (method + common ICP)",
        lambda c: f"{c['median_time_ms']:.0f}",
    )
    out += table(
        f"Symmetry-tolerant success: ADD-S < {ADDS_THRESHOLD_M * 1000:g} mm",
        rate("success_adds"),
    )
    out += table(
        "Success before the common ICP (method's own output)", rate("success_before_refine")
    )
    out.append(
        f"{result['seeds']} seed(s); pairs per seed: "
        + ", ".join(f"{g} {n}" for g, n in result["pairs_per_seed"].items())
        + f"; wall {result['wall_s']} s; load average {result['load_average']}; "
        f"feature sets cached {result['feature_cache']['hits']}, computed "
        f"{result['feature_cache']['computed']} ({result['feature_cache']['compute_s']} s); "
        f"commit {result['code']['commit']}, grim/align/ {result['code']['align_sha1']}"
        + (" (uncommitted changes)" if result["code"]["align_modified"] else "")
        + (
            f"; GRIM with translation_search={ts}"
            if (ts := result["settings"].get("grim_translation_search", 0))
            else ""
        )
        + "."
    )
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="random motions (and crops) per pair")
    ap.add_argument("--quick", action="store_true", help="one seed, two pairs")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE, help="feature cache folder")
    ap.add_argument(
        "--translation-search",
        type=int,
        default=0,
        help="GRIM's AlignConfig.translation_search (0: the paper, the default)",
    )
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.translation_search < 0:
        ap.error(f"--translation-search must be >= 0, got {args.translation_search}")
    if not (SHARED / MUG).is_dir():
        print(f"real data folder {SHARED} is absent (set GRIM_SHARED_DATA)", file=sys.stderr)
        return 2

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    result = run(args.seeds, args.quick, args.cache_dir, log, args.translation_search)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
