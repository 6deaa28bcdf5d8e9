"""Plane removal + clustering of scene clouds (grim.segmentation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from grim.errors import InputError
from grim.segmentation import segment_objects
from grim.types import FeatureCloud


def _grid(x0: float, x1: float, y0: float, y1: float, z: float, step: float) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1)


def _box(
    centre: tuple[float, float, float], size: float, rng: np.random.Generator, n: int = 2500
) -> np.ndarray:
    # points on the five visible faces of a cube standing on z = 0
    pts = rng.uniform(-0.5, 0.5, size=(n, 3))
    face = rng.integers(0, 5, size=n)
    axis, sign = np.array([0, 0, 1, 1, 2])[face], np.array([-1, 1, -1, 1, 1])[face]
    pts[np.arange(n), axis] = 0.5 * sign
    return pts * size + np.array(centre) + np.array([0, 0, size / 2])


def _table_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    table = _grid(-0.4, 0.4, -0.4, 0.4, 0.0, 0.005)
    floor = _grid(-1.0, 1.0, -1.0, 1.0, -0.7, 0.02)
    a = _box((-0.15, 0.0, 0.0), 0.08, rng)
    b = _box((0.15, 0.05, 0.0), 0.06, rng, n=1500)
    pts = np.concatenate([table, floor, a, b])
    truth = np.concatenate(
        [np.full(len(table) + len(floor), -1), np.zeros(len(a)), np.ones(len(b))]
    )
    return pts, truth.astype(int)


def test_two_boxes_on_a_table_above_a_floor_are_two_clusters(rng: np.random.Generator) -> None:
    pts, truth = _table_scene(rng)
    seg = segment_objects(FeatureCloud(points=pts))
    assert seg.n_clusters == 2
    assert seg.sizes[0] >= seg.sizes[1]  # largest first
    assert seg.plane is not None and seg.plane[2] > 0.99  # the table, normal up
    # Box points off the table plane get their box's label; table and floor are never objects.
    off_table = pts[:, 2] > 0.009  # clear of the 8 mm plane band
    for k in (0, 1):
        assert set(np.unique(seg.labels[(truth == k) & off_table])) == {k}
    assert np.all(seg.labels[truth == -1] == -1)
    assert np.array_equal(seg.cluster(1), np.flatnonzero(seg.labels == 1))


def test_segmentation_is_deterministic(rng: np.random.Generator) -> None:
    pts, _ = _table_scene(rng)
    a = segment_objects(pts)
    b = segment_objects(pts.copy())
    assert np.array_equal(a.labels, b.labels)


def test_without_plane_removal_everything_clusters(rng: np.random.Generator) -> None:
    pts = np.concatenate([_box((0, 0, 0), 0.05, rng), _box((0.3, 0, 0), 0.05, rng)])
    seg = segment_objects(pts, remove_plane=False)
    assert seg.plane is None and seg.n_clusters == 2
    assert not seg.plane_mask.any()


def test_real_cluttered_scene_keeps_every_annotated_object(shared_data: Path) -> None:
    """graspnet's real RealSense scene: the 9 annotated objects stand on a table seen from
    above; none of them may be removed as plane, and the plane faces the camera."""
    import scipy.io as sio

    from grim.io import load_rgbd, rgbd_to_cloud

    d = shared_data / "graspnet_scene"
    meta = sio.loadmat(d / "meta.mat")
    view = load_rgbd(
        d / "color.png",
        d / "depth.png",
        meta["intrinsic_matrix"],
        depth_scale=float(meta["factor_depth"].ravel()[0]),
    )
    cloud, _ = rgbd_to_cloud(view, depth_max=1.2, stride=2)
    seg = segment_objects(cloud, viewpoint=np.zeros(3))
    assert seg.plane is not None and seg.plane[3] > 0  # the camera (origin) is on the up side
    objects = cKDTree(cloud.points[seg.labels >= 0])
    poses = meta["poses"]
    for i in range(poses.shape[2]):
        dist, _ = objects.query(poses[:, 3, i])
        assert dist < 0.03, f"object {i}: nothing within 3 cm of its origin is an object"
    assert seg.n_clusters >= 3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cluster_eps": 0.0}, "cluster_eps"),
        ({"plane_distance": -1.0}, "plane_distance"),
        ({"voxel_size": np.nan}, "voxel_size"),
    ],
)
def test_bad_arguments_are_refused(kwargs: dict, match: str, rng: np.random.Generator) -> None:
    with pytest.raises(InputError, match=match):
        segment_objects(rng.normal(size=(100, 3)), **kwargs)
    with pytest.raises(InputError, match="at least 10"):
        segment_objects(np.zeros((5, 3)))


# ---- select_target: the target object of one frame -------------------------------------------

REALSENSE_K = np.array([608.2, 607.8, 326.2, 244.8])
SHIPPED_SCENE = Path(__file__).resolve().parents[1] / "examples" / "scenes" / "mug_and_bowl"


@pytest.fixture(scope="module")
def realsense_frames(shared_data: Path) -> dict:
    from grim.io import load_scene_folder

    folder = shared_data / "realsense"
    return {
        n: load_scene_folder(folder / n, intrinsics=REALSENSE_K)
        for n in ("mug_1", "pan_1", "spat_1")
    }


def _share_on(points: np.ndarray, reference: np.ndarray, distance: float = 0.004) -> float:
    return float(np.mean(cKDTree(reference).query(points)[0] < distance))


@pytest.mark.parametrize("name", ["mug_1", "pan_1", "spat_1"])
def test_the_largest_object_of_a_realsense_frame_is_the_captured_object(
    realsense_frames: dict, shared_data: Path, name: str
) -> None:
    """No mask: plane removal + clusters with the camera as viewpoint; the largest cluster must
    be the object whose clean cloud (world frame) the capture ships."""
    from grim.segmentation import select_target

    frame = realsense_frames[name]
    choice = select_target(frame)
    assert choice.source == "segmentation" and choice.rule == "largest"
    assert choice.object_id == 0 and choice.n_objects >= 1
    obj = np.load(shared_data / "realsense" / name / "fused_pc_clean.npy")[:, :3]
    assert _share_on(frame.cloud.points[choice.indices], obj) > 0.8
    assert len(choice.indices) < 0.2 * len(frame.cloud)  # not the table


def test_a_real_frame_segments_the_same_way_every_time(realsense_frames: dict) -> None:
    """The plane fit is seeded RANSAC in NumPy: open3d's threaded ``segment_plane`` gave a
    slightly different plane (and clusters) from run to run on this frame."""
    frame = realsense_frames["mug_1"]
    a = segment_objects(frame.cloud, viewpoint=frame.viewpoint)
    b = segment_objects(frame.cloud, viewpoint=frame.viewpoint)
    assert a.plane is not None and b.plane is not None
    assert np.array_equal(a.plane, b.plane) and np.array_equal(a.labels, b.labels)
    other_seed = segment_objects(frame.cloud, viewpoint=frame.viewpoint, seed=1)
    assert other_seed.plane is not None and abs(float(other_seed.plane[:3] @ a.plane[:3])) > 0.999


def test_a_pick_chooses_the_object_nearest_it_and_a_far_pick_is_refused(
    realsense_frames: dict, shared_data: Path
) -> None:
    from grim.segmentation import select_target

    frame = realsense_frames["mug_1"]
    obj = np.load(shared_data / "realsense" / "mug_1" / "fused_pc_clean.npy")[:, :3]
    choice = select_target(frame, pick=obj.mean(axis=0))
    assert choice.rule == "pick" and choice.pick_distance is not None
    assert choice.pick_distance < 0.05
    assert _share_on(frame.cloud.points[choice.indices], obj) > 0.8
    # the other (small) object of the frame, picked on one of its points
    largest = set(select_target(frame).indices.tolist())
    seg = segment_objects(frame.cloud, viewpoint=frame.viewpoint)
    other = next(k for k in range(seg.n_clusters) if not set(seg.cluster(k)) & largest)
    pts = frame.cloud.points[seg.cluster(other)]
    point = pts[np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1))]
    picked = select_target(frame, pick=point)
    assert picked.pick_distance == 0.0 and _share_on(frame.cloud.points[picked.indices], obj) < 0.1
    with pytest.raises(InputError, match=r"nearest object is \d+\.\d cm away"):
        select_target(frame, pick=obj.mean(axis=0) + [0.0, 0.0, 0.5])
    with pytest.raises(InputError, match="pick"):
        select_target(frame, pick=[0.0, np.nan, 0.0])


def test_the_largest_object_of_a_taskgrasp_view_is_the_mug(mug_scan: Path) -> None:
    """The TaskGrasp view has no pose (camera frame = world); its segmented cloud ``0_pc`` is
    in another frame, so the comparison goes through the camera recovered by registration."""
    from fixtures import load_script

    from grim.io import load_scene_folder
    from grim.segmentation import select_target

    rv = load_script("benchmarks/real_views.py").taskgrasp_mug(0)
    frame = load_scene_folder(mug_scan, view=0)
    choice = select_target(frame)
    T = np.asarray(rv.view.T_world_from_camera)
    pts = frame.cloud.points[choice.indices] @ T[:3, :3].T + T[:3, 3]
    assert _share_on(pts, rv.cloud.points) > 0.95
    assert _share_on(rv.cloud.points, pts) > 0.95


def test_with_a_mask_the_target_comes_from_it(tmp_path: Path) -> None:
    import shutil

    import cv2

    from grim.io import load_scene_folder
    from grim.segmentation import select_target

    frame = load_scene_folder(SHIPPED_SCENE)
    named = select_target(frame)
    assert (named.source, named.rule, named.object_id) == ("mask", "target", 1)
    assert np.array_equal(named.indices, frame.target_indices)
    assert frame.mask is not None
    bowl = np.flatnonzero(frame.mask[frame.pixels[:, 0], frame.pixels[:, 1]] == 2)
    picked = select_target(frame, pick=frame.cloud.points[bowl].mean(axis=0))
    assert (picked.rule, picked.object_id) == ("pick", 2) and np.array_equal(picked.indices, bowl)
    # a mask without scene.json naming a target: the largest masked object
    bare = tmp_path / "scene"
    shutil.copytree(SHIPPED_SCENE, bare)
    (bare / "scene.json").unlink()
    largest = select_target(load_scene_folder(bare))
    assert largest.rule == "largest"
    sizes = {
        k: int(np.count_nonzero(frame.mask[frame.pixels[:, 0], frame.pixels[:, 1]] == k))
        for k in (1, 2)
    }
    assert largest.object_id == max(sizes, key=lambda k: sizes[k])
    # a mask that marks nothing
    cv2.imwrite(str(bare / "mask.png"), np.zeros(frame.view.shape, np.uint8))
    with pytest.raises(InputError, match="the mask marks no object"):
        select_target(load_scene_folder(bare))
