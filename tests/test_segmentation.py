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
