"""grim/candidates/viewpoint.py: the camera of a single-view cloud, estimated from the cloud.

On the real single views of ``../shared/data`` (``benchmarks/real_views.py``) the estimate
lands near the true camera direction where that is known; on clouds fused from views around
an object (rendered ACRONYM views) and on a complete sampled mesh there is none; and the
sampler, given no viewpoint, fills the set on the views it finds a camera for. The views are subsampled (seeded) to keep the file quick.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import trimesh
from fixtures import ROOT, load_script

from grim.candidates import (
    SamplerConfig,
    estimate_viewpoint,
    sample_candidates,
    sample_candidates_with_view,
)
from grim.errors import InputError
from grim.types import FeatureCloud

VIEW_POINTS = 6000
"""Points each real view is subsampled to (seeded) here."""
MAX_ANGLE_DEG = 25.0
"""How far the estimated viewing direction may lie from the true one."""


def _subsample(cloud: FeatureCloud, n: int = VIEW_POINTS) -> FeatureCloud:
    if len(cloud) <= n:
        return cloud
    return cloud.subset(np.sort(np.random.default_rng(0).choice(len(cloud), n, replace=False)))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


class _Views:
    """The real views by name, each read when first asked for (the catalogue's readers are
    cached), so a test reads only the sources it needs."""

    def __init__(self) -> None:
        self.rv = load_script("benchmarks/real_views.py")

    def __getitem__(self, name: str) -> Any:
        source, _, rest = name.partition("/")
        if source == "taskgrasp":
            return self.rv.taskgrasp_mug(int(rest.rsplit("/", 1)[1]))
        if source == "realsense":
            return self.rv.realsense(rest)
        return {v.name: v for v in self.rv.graspnet_objects()}[name]


@pytest.fixture(scope="module")
def real_views(shared_data: object) -> _Views:
    return _Views()


# Where the estimator finds a camera today (docs/benchmarks/sampler.md, real views). Not here:
# graspnet object 23 (55 degrees off), RealSense pan_1 and spat_1 (a pan seen from above is
# concave and a whisk is wire: the rim test picks their back).
ESTIMATED = (
    "taskgrasp/018_mug/0",
    "taskgrasp/018_mug/1",
    "taskgrasp/018_mug/2",
    "realsense/mug_1",
    "graspnet/object_1",
    "graspnet/object_3",
    "graspnet/object_9",
    "graspnet/object_39",
)
"""Views whose true camera is known and whose estimate lands within ``MAX_ANGLE_DEG``."""


@pytest.mark.parametrize("name", ESTIMATED)
def test_the_estimate_points_at_the_true_camera(real_views: _Views, name: str) -> None:
    view = real_views[name]
    cloud = _subsample(view.cloud)
    est = estimate_viewpoint(cloud.points)
    assert est is not None, name
    centroid = cloud.points.mean(axis=0)
    assert _angle_deg(est.direction, view.viewpoint - centroid) < MAX_ANGLE_DEG
    assert est.visible >= 0.93
    assert _angle_deg(est.direction, est.centre - centroid) < 1.0


@pytest.fixture(scope="module")
def acronym_views(shared_data: Any) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """Rendered single views (points, camera centre) of the ACRONYM mug by azimuth."""
    bench = load_script("benchmarks/bench_sampler.py")
    mesh, _ = bench.load_acronym(shared_data / "acronym")
    out = {}
    for az in (0.0, 90.0, 120.0, 240.0):
        cloud, camera = bench.rendered_view(mesh, az, 35.0)
        out[az] = (cloud.points, camera)
    return out


@pytest.mark.parametrize("azimuths", [(0.0, 90.0), (0.0, 120.0, 240.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_views_fused_around_an_object_are_no_single_view(
    acronym_views: dict, azimuths: tuple[float, ...], seed: int
) -> None:
    fused = np.concatenate([acronym_views[a][0] for a in azimuths])
    assert estimate_viewpoint(fused, seed=seed) is None


def test_one_rendered_view_is_recognised_from_its_camera(acronym_views: dict) -> None:
    pts, camera = acronym_views[0.0]
    est = estimate_viewpoint(pts)
    assert est is not None
    assert _angle_deg(est.direction, camera - pts.mean(axis=0)) < MAX_ANGLE_DEG


@pytest.mark.parametrize("name", ["graspnet/object_6", "graspnet/object_27", "graspnet/object_52"])
def test_a_cloud_in_its_cameras_frame_gets_the_origin(real_views: _Views, name: str) -> None:
    """GraspNet's objects are in the camera's frame: the origin is the true camera (searched
    over directions, object 52 flickers about the threshold, 91-95 %, with the subsample)."""
    view = real_views[name]
    assert np.array_equal(view.viewpoint, np.zeros(3))
    cloud = _subsample(view.cloud)
    est = estimate_viewpoint(cloud.points)
    assert est is not None and np.array_equal(est.centre, np.zeros(3))
    assert "frame's origin" in est.reason
    searched = estimate_viewpoint(cloud.points, prefer_origin=False)
    assert searched is None or "frame's origin" not in searched.reason


@pytest.mark.parametrize("scene", ["hammer_and_wrench", "mug_and_bowl", "power_drill"])
def test_a_view_in_the_world_frame_is_seen_from_the_side_its_rim_turns_towards(
    scene: str,
) -> None:
    """The example scenes' targets are in a world frame, their camera away from the origin.
    Both sides of these views hide nothing; the depth-vs-radius correlation used before put
    the camera behind the hammer, the mug and the drill (165-173 degrees off)."""
    from grim.io import load_scene_folder

    frame = load_scene_folder(ROOT / "examples" / "scenes" / scene)
    pts = frame.target.points
    est = estimate_viewpoint(pts)
    assert est is not None and "frame's origin" not in est.reason
    assert _angle_deg(est.direction, frame.viewpoint - pts.mean(axis=0)) < MAX_ANGLE_DEG


@pytest.mark.parametrize("name", ["graspnet/object_6", "graspnet/object_27"])
def test_without_the_origin_the_search_finds_the_camera_side_of_a_thin_shell(
    real_views: _Views, name: str
) -> None:
    cloud = _subsample(real_views[name].cloud)
    est = estimate_viewpoint(cloud.points, prefer_origin=False)
    assert est is not None
    assert _angle_deg(est.direction, -cloud.points.mean(axis=0)) < MAX_ANGLE_DEG


def test_the_origin_is_not_taken_from_inside_the_cloud_or_where_it_sees_too_little(
    real_views: _Views,
) -> None:
    """A single view centred on the origin (the origin inside it) and a view in a robot's
    frame (TaskGrasp: the origin 0.44 m away sees 81 % of it) get the searched camera."""
    view = real_views["taskgrasp/018_mug/0"]
    cloud = _subsample(view.cloud)
    est = estimate_viewpoint(cloud.points)
    assert est is not None and "frame's origin" not in est.reason
    centred = cloud.points - cloud.points.mean(axis=0)
    moved = estimate_viewpoint(centred)
    assert moved is not None and "frame's origin" not in moved.reason
    camera = view.viewpoint - cloud.points.mean(axis=0)
    assert _angle_deg(moved.direction, camera) < MAX_ANGLE_DEG


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_one_sided_fused_scan_is_taken_for_one_view_and_fills_its_set(
    mug_scan: Any, seed: int
) -> None:
    """TaskGrasp's 018_mug scan fuses three views from one side: 98 % of it is seen from one
    camera. It counts as one view; its candidates then fill the set (without: ~100)."""
    fused = np.load(mug_scan / "fused_pc_clean.npy", allow_pickle=False)[:, :3]
    est = estimate_viewpoint(fused, seed=seed)
    assert est is not None and est.visible < 0.99
    if seed == 0:
        grasps = sample_candidates(FeatureCloud(points=fused), n_candidates=500)
        assert len(grasps) >= 300


def test_a_complete_sampled_mesh_is_no_single_view() -> None:
    mesh = trimesh.creation.annulus(0.037, 0.04, 0.1)  # a mug's wall, inside and out
    pts, _ = trimesh.sample.sample_surface(mesh, 6000, seed=0)
    assert estimate_viewpoint(np.asarray(pts)) is None


def test_a_single_view_of_a_box_is_recognised_from_its_camera() -> None:
    """A box is convex: the points seen from a camera are those of its faces turned to it."""
    mesh = trimesh.creation.box([0.06, 0.04, 0.1])
    camera = np.array([0.3, 0.25, 0.2])
    pts, faces = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    facing = np.einsum("ij,ij->i", mesh.face_normals[faces], camera - pts) > 0
    seen = np.asarray(pts)[facing]
    est = estimate_viewpoint(seen)
    assert est is not None
    assert _angle_deg(est.direction, camera - seen.mean(axis=0)) < MAX_ANGLE_DEG


@pytest.mark.parametrize(
    "name", ["taskgrasp/018_mug/1", "realsense/mug_1", "graspnet/object_9", "graspnet/object_39"]
)
def test_without_a_viewpoint_the_sampler_fills_a_real_view(real_views: _Views, name: str) -> None:
    cloud = _subsample(real_views[name].cloud)
    grasps, est = sample_candidates_with_view(cloud, n_candidates=500)
    assert est is not None
    assert len(grasps) >= 300
    # without the estimate (today's contact pairs only) a real view gives far fewer
    off = sample_candidates(cloud, n_candidates=500, config=SamplerConfig(estimate_viewpoint=False))
    assert len(off) < len(grasps)


def test_a_given_viewpoint_is_used_as_given(real_views: _Views) -> None:
    view = real_views["realsense/mug_1"]
    cloud = _subsample(view.cloud, 3000)
    grasps, est = sample_candidates_with_view(cloud, n_candidates=50, viewpoint=view.viewpoint)
    assert est is None
    same = sample_candidates(cloud, n_candidates=50, viewpoint=view.viewpoint)
    assert np.array_equal(grasps.rotations, same.rotations)


def test_the_estimate_is_deterministic_for_a_seed(real_views: _Views) -> None:
    pts = _subsample(real_views["taskgrasp/018_mug/0"].cloud).points
    a, b = estimate_viewpoint(pts, seed=3), estimate_viewpoint(pts, seed=3)
    assert a is not None and b is not None
    assert np.array_equal(a.centre, b.centre) and a.visible == b.visible


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((5, 2))}, "points: expected shape"),
        ({"points": np.full((20, 3), np.nan)}, "non-finite"),
        ({"points": np.zeros((20, 3)), "min_visible": 1.5}, "min_visible"),
        ({"points": np.zeros((20, 3)), "tolerance": 0.0}, "tolerance"),
        ({"points": np.zeros((20, 3)), "distances": ()}, "distances"),
        ({"points": np.zeros((20, 3)), "seed": 1.5}, "seed"),
        ({"points": np.zeros((20, 3)), "n_directions": 3}, "n_directions"),
        ({"points": np.zeros((20, 3)), "prefer_origin": 1}, "prefer_origin"),
    ],
)
def test_bad_inputs_are_refused_with_the_reason(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(InputError, match=match):
        estimate_viewpoint(**kwargs)


def test_the_config_flag_must_be_a_bool() -> None:
    with pytest.raises(InputError, match="estimate_viewpoint"):
        SamplerConfig(estimate_viewpoint=1)  # type: ignore[arg-type]
