"""grim.io.rgbd: RGB-D frames load from every supported file kind, back-projection and
projection are inverses pixel for pixel, real TaskGrasp depth gives a table-top-sized cloud,
and bad frames are refused by name."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from grim.errors import InputError, LoadError
from grim.geometry import project_points
from grim.io import load_intrinsics, load_rgbd, rgbd_to_cloud

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])


def _pose(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def _frame(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, Path, np.ndarray]:
    """A colour PNG and a uint16-mm depth .npy with some invalid (0) pixels."""
    color = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth_mm = rng.integers(400, 1500, size=(H, W)).astype(np.uint16)
    depth_mm[rng.random((H, W)) < 0.1] = 0
    cpath, dpath = tmp_path / "c.png", tmp_path / "d.npy"
    cv2.imwrite(str(cpath), color[:, :, ::-1])  # OpenCV writes BGR
    np.save(dpath, depth_mm)
    return cpath, dpath, color


def test_colour_comes_back_rgb_and_depth_in_metres(tmp_path: Path, rng) -> None:
    cpath, dpath, color = _frame(tmp_path, rng)
    view = load_rgbd(cpath, dpath, K)
    np.testing.assert_array_equal(view.color, color)
    np.testing.assert_allclose(view.depth, np.load(dpath) / 1000.0, rtol=1e-6)
    assert view.T_world_from_camera is None and view.name == "c"


def test_sixteen_bit_png_depth_and_float_metre_npy_match_the_uint16_npy(
    tmp_path: Path, rng
) -> None:
    cpath, dpath, _ = _frame(tmp_path, rng)
    mm = np.load(dpath)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.save(tmp_path / "m.npy", mm / 1000.0)
    ref = load_rgbd(cpath, dpath, K).depth
    np.testing.assert_array_equal(load_rgbd(cpath, tmp_path / "d.png", K).depth, ref)
    np.testing.assert_allclose(load_rgbd(cpath, tmp_path / "m.npy", K).depth, ref, rtol=1e-6)
    np.testing.assert_allclose(
        load_rgbd(cpath, tmp_path / "d.png", K, depth_scale=4000.0).depth, ref / 4, rtol=1e-6
    )


def test_nan_in_float_depth_means_no_measurement(tmp_path: Path, rng) -> None:
    cpath, _, _ = _frame(tmp_path, rng)
    d = np.full((H, W), 0.8)
    d[3, 4] = np.nan
    np.save(tmp_path / "nan.npy", d)
    view = load_rgbd(cpath, tmp_path / "nan.npy", K)
    assert view.depth[3, 4] == 0.0 and view.depth[0, 0] == pytest.approx(0.8)


@pytest.mark.parametrize("kind", ["array", "four", "npy", "json", "json-K"])
def test_intrinsics_from_every_accepted_source_give_the_same_K(tmp_path: Path, kind) -> None:
    src: object
    if kind == "array":
        src = K
    elif kind == "four":
        src = np.array([60.0, 62.0, 31.5, 23.5])
    elif kind == "npy":
        np.save(tmp_path / "k.npy", K)
        src = tmp_path / "k.npy"
    elif kind == "json":
        (tmp_path / "k.json").write_text(json.dumps({"fx": 60, "fy": 62, "cx": 31.5, "cy": 23.5}))
        src = tmp_path / "k.json"
    else:
        (tmp_path / "k.json").write_text(json.dumps({"K": K.tolist()}))
        src = str(tmp_path / "k.json")
    np.testing.assert_array_equal(load_intrinsics(src), K)  # type: ignore[arg-type]


def test_back_projecting_then_projecting_returns_the_same_pixels(tmp_path: Path, rng) -> None:
    cpath, dpath, color = _frame(tmp_path, rng)
    T = _pose(rng)
    np.save(tmp_path / "pose.npy", T)
    view = load_rgbd(cpath, dpath, K, pose=tmp_path / "pose.npy")
    cloud, pix = rgbd_to_cloud(view)
    assert len(cloud) == np.count_nonzero(view.depth > 0) == len(pix)
    uv, depth, inside = project_points(cloud.points, view.K, T, view.shape)
    assert inside.all()
    np.testing.assert_allclose(uv[:, ::-1], pix, atol=1e-3)  # float32 points: sub-mpx error
    np.testing.assert_array_equal(np.round(uv[:, ::-1]).astype(int), pix)
    np.testing.assert_allclose(depth, view.depth[pix[:, 0], pix[:, 1]], rtol=1e-5)
    np.testing.assert_array_equal(cloud.colors, color[pix[:, 0], pix[:, 1]])


def test_without_a_pose_the_cloud_is_in_the_camera_frame(tmp_path: Path, rng) -> None:
    cpath, dpath, _ = _frame(tmp_path, rng)
    cloud, pix = rgbd_to_cloud(load_rgbd(cpath, dpath, K))
    r, c = pix[0]
    z = np.load(dpath)[r, c] / 1000.0
    np.testing.assert_allclose(
        cloud.points[0], [(c - K[0, 2]) * z / K[0, 0], (r - K[1, 2]) * z / K[1, 1], z], rtol=1e-6
    )


def test_mask_depth_range_and_stride_select_pixels(tmp_path: Path, rng) -> None:
    cpath, dpath, _ = _frame(tmp_path, rng)
    view = load_rgbd(cpath, dpath, K)
    mask = np.zeros((H, W), dtype=bool)
    mask[10:20, 5:30] = True
    _, pix = rgbd_to_cloud(view, mask=mask, depth_min=0.6, depth_max=1.2, stride=2)
    d = view.depth[pix[:, 0], pix[:, 1]]
    assert mask[pix[:, 0], pix[:, 1]].all() and np.all((d >= 0.6) & (d <= 1.2))
    assert np.all(pix % 2 == 0) and len(pix) > 0
    with pytest.raises(InputError, match="no pixel has depth in"):
        rgbd_to_cloud(view, depth_min=3.0, depth_max=4.0)
    with pytest.raises(InputError, match=r"mask: expected \(48, 64\) bool"):
        rgbd_to_cloud(view, mask=np.ones((4, 4), bool))
    with pytest.raises(InputError, match="stride: must be an integer >= 1"):
        rgbd_to_cloud(view, stride=0)


def test_real_taskgrasp_view_0_depth_gives_a_table_top_cloud(mug_scan: Path) -> None:
    from scipy.spatial import cKDTree

    view = load_rgbd(
        mug_scan / "0_color.png", mug_scan / "0_depth.npy", mug_scan / "0_camerainfo.npy"
    )
    assert view.shape == (480, 640)
    cloud, _ = rgbd_to_cloud(view, stride=2)
    z = cloud.points[:, 2]
    assert len(cloud) > 50_000
    assert 0.3 < float(np.median(z)) < 1.0  # an arm's-length table-top capture
    assert np.all(np.ptp(cloud.points, axis=0) < 6.0)
    # the segmented mug cloud of this view came from these pixels: the same point spacing
    # (a wrong depth scale or K would change it by orders of magnitude)
    mug = np.load(mug_scan / "0_pc.npy")[:, :3]
    spacing_mug = np.median(cKDTree(mug).query(mug, k=2)[0][:, 1])
    full, _ = rgbd_to_cloud(view, depth_min=0.3, depth_max=0.6)
    pts = full.points.astype(np.float64)
    spacing_depth = np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])
    assert 0.5 < spacing_depth / spacing_mug < 2.0, (spacing_depth, spacing_mug)


# ---- bad frames ------------------------------------------------------------------------------


def test_colour_and_depth_of_different_sizes_are_refused_naming_both(tmp_path: Path, rng) -> None:
    cpath, _, _ = _frame(tmp_path, rng)
    np.save(tmp_path / "small.npy", np.ones((10, 10), np.uint16))
    with pytest.raises(LoadError, match=r"small\.npy: depth is 10x10 but colour .*c\.png is 64x48"):
        load_rgbd(cpath, tmp_path / "small.npy", K)


@pytest.mark.parametrize(
    ("make", "pattern"),
    [
        (lambda p: np.save(p / "d.npy", np.zeros((H, W), np.uint16)), r"d\.npy: no valid depth"),
        (lambda p: np.save(p / "d.npy", np.ones((H, W, 2))), r"d\.npy: depth must be an \(H, W\)"),
        (lambda p: np.save(p / "d.npy", np.full((H, W), "a")), r"d\.npy: depth has dtype <U1"),
        (lambda p: np.save(p / "d.npy", -np.ones((H, W))), r"d\.npy: 3072 negative depth"),
        (
            lambda p: np.save(p / "d.npy", np.array([None], object), allow_pickle=True),
            r"d\.npy: holds a pickled",
        ),
    ],
    ids=["all-zero", "two-channel", "strings", "negative", "pickled"],
)
def test_bad_depth_arrays_are_refused_by_name(tmp_path: Path, rng, make, pattern) -> None:
    cpath, _, _ = _frame(tmp_path, rng)
    make(tmp_path)
    with pytest.raises(LoadError, match=pattern):
        load_rgbd(cpath, tmp_path / "d.npy", K)


def test_eight_bit_png_is_not_accepted_as_depth(tmp_path: Path, rng) -> None:
    cpath, _, _ = _frame(tmp_path, rng)
    cv2.imwrite(str(tmp_path / "d8.png"), np.full((H, W), 100, np.uint8))
    with pytest.raises(LoadError, match=r"d8\.png: a depth PNG must be single-channel 16-bit"):
        load_rgbd(cpath, tmp_path / "d8.png", K)


def test_truncated_or_missing_images_are_refused(tmp_path: Path, rng) -> None:
    cpath, dpath, _ = _frame(tmp_path, rng)
    data = cpath.read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 3])
    with pytest.raises(LoadError, match=r"cut\.png: not a readable image"):
        load_rgbd(tmp_path / "cut.png", dpath, K)
    with pytest.raises(LoadError, match=r"none\.png: no such file"):
        load_rgbd(tmp_path / "none.png", dpath, K)
    with pytest.raises(LoadError, match=r"c\.bmp: colour image must be one of \.png, \.jpg"):
        load_rgbd(tmp_path / "c.bmp", dpath, K)
    with pytest.raises(LoadError, match=r"d\.exr: depth must be one of \.npy, \.png"):
        load_rgbd(cpath, tmp_path / "d.exr", K)


def test_bad_intrinsics_and_poses_are_refused(tmp_path: Path, rng) -> None:
    cpath, dpath, _ = _frame(tmp_path, rng)
    (tmp_path / "k.json").write_text(json.dumps({"fx": 1, "fy": 1}))
    with pytest.raises(
        LoadError, match=r"k\.json: missing key\(s\) cx, cy \(expected fx, fy, cx, cy; K or k;"
    ):
        load_rgbd(cpath, dpath, tmp_path / "k.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(LoadError, match=r"bad\.json: not valid JSON"):
        load_rgbd(cpath, dpath, tmp_path / "bad.json")
    with pytest.raises(LoadError, match=r"intrinsics must be a \(3, 3\) K or \(fx, fy, cx, cy\)"):
        load_rgbd(cpath, dpath, np.eye(2))
    with pytest.raises(LoadError, match="fx, fy > 0"):
        load_rgbd(cpath, dpath, np.diag([-1.0, 1.0, 1.0]))
    np.save(tmp_path / "p.npy", np.eye(3))
    with pytest.raises(LoadError, match=r"p\.npy: pose must be a \(4, 4\) T_world_from_camera"):
        load_rgbd(cpath, dpath, K, pose=tmp_path / "p.npy")
    with pytest.raises(LoadError, match="not proper rotations"):
        load_rgbd(cpath, dpath, K, pose=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="depth_scale: must be a positive number"):
        load_rgbd(cpath, dpath, K, depth_scale=0)


def test_rgbd_to_cloud_wants_a_view() -> None:
    with pytest.raises(InputError, match="view: expected an RGBDView"):
        rgbd_to_cloud(np.zeros((4, 4)))  # type: ignore[arg-type]
