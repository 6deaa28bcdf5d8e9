"""grim.io.clouds: every cloud format round-trips, and bad files are refused with a message that
names the file and the problem (never unpickled, never half-written)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from grim.errors import InputError, LoadError
from grim.io import CLOUD_SUFFIXES, load_cloud, load_cloud_bytes, save_cloud
from grim.types import FeatureCloud


class _Bomb:
    """Pickling this stores "call Path.touch(marker)": unpickling it would create the marker."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (Path.touch, (self.marker,))


def _cloud(rng: np.random.Generator, n: int = 200, **extra) -> FeatureCloud:  # type: ignore[no-untyped-def]
    return FeatureCloud(
        points=rng.normal(size=(n, 3)) * 0.1,
        colors=rng.integers(0, 256, size=(n, 3)),
        **extra,
    )


def _write_o3d(path: Path, pts: np.ndarray, colors: np.ndarray | None, ascii: bool) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors)
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii)


# ---- good files ------------------------------------------------------------------------------


def test_npy_xyz_loads_as_float32_points_without_colours(tmp_path: Path, rng) -> None:
    pts = rng.normal(size=(50, 3))
    np.save(tmp_path / "c.npy", pts)
    cloud = load_cloud(tmp_path / "c.npy")
    assert cloud.points.dtype == np.float32 and cloud.colors is None
    np.testing.assert_allclose(cloud.points, pts, rtol=1e-6)


@pytest.mark.parametrize("scale", [255.0, 1.0])
def test_npy_xyzrgb_colours_in_either_range_become_uint8(tmp_path: Path, rng, scale) -> None:
    rgb = rng.integers(0, 256, size=(40, 3))
    arr = np.hstack([rng.normal(size=(40, 3)), rgb * (scale / 255.0)])
    np.save(tmp_path / "c.npy", arr)
    cloud = load_cloud(tmp_path / "c.npy")
    assert cloud.colors is not None and cloud.colors.dtype == np.uint8
    np.testing.assert_array_equal(cloud.colors, rgb)


def test_npz_round_trip_keeps_everything_a_feature_cloud_holds(tmp_path: Path, rng) -> None:
    n = 120
    cloud = _cloud(
        rng,
        n,
        normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
        features=rng.normal(size=(n, 8)),
        feature_model="efficientnet-lite0",
        feature_filled=rng.random(n) < 0.3,
    )
    save_cloud(tmp_path / "c.npz", cloud)
    back = load_cloud(tmp_path / "c.npz")
    for attr in ("points", "colors", "normals", "features", "feature_filled"):
        np.testing.assert_array_equal(getattr(back, attr), getattr(cloud, attr))
    assert back.feature_model == "efficientnet-lite0"


def test_npz_accepts_the_xyz_and_rgb_key_aliases(tmp_path: Path, rng) -> None:
    rgb = rng.integers(0, 256, size=(30, 3)).astype(np.uint8)
    np.savez(tmp_path / "c.npz", xyz=rng.normal(size=(30, 3)), rgb=rgb)
    np.testing.assert_array_equal(load_cloud(tmp_path / "c.npz").colors, rgb)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii", [False, True])
def test_open3d_formats_read_points_and_uint8_colours(tmp_path: Path, rng, suffix, ascii) -> None:
    pts = rng.normal(size=(64, 3))
    rgb = rng.integers(0, 256, size=(64, 3))
    _write_o3d(tmp_path / f"c{suffix}", pts, rgb / 255.0, ascii)
    cloud = load_cloud(tmp_path / f"c{suffix}")
    np.testing.assert_allclose(cloud.points, pts, atol=1e-5)
    np.testing.assert_array_equal(cloud.colors, rgb)


def test_ply_round_trip_keeps_points_colours_and_normals(tmp_path: Path, rng) -> None:
    n = 80
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = _cloud(rng, n, normals=normals)
    save_cloud(tmp_path / "c.ply", cloud)
    back = load_cloud(tmp_path / "c.ply")
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_allclose(back.normals, cloud.normals, atol=1e-6)


@pytest.mark.parametrize("suffix", CLOUD_SUFFIXES)
def test_upload_bytes_load_like_the_file(tmp_path: Path, rng, suffix) -> None:
    cloud = _cloud(rng, 60)
    path = tmp_path / f"c{suffix}"
    if suffix == ".npy":
        np.save(path, np.hstack([cloud.points, cloud.colors]))
    elif suffix == ".npz":
        save_cloud(path, cloud)
    else:
        _write_o3d(path, cloud.points.astype(np.float64), cloud.colors / 255.0, False)
    got = load_cloud_bytes(path.read_bytes(), f"upload{suffix}")
    np.testing.assert_array_equal(got.points, load_cloud(path).points)
    np.testing.assert_array_equal(got.colors, cloud.colors)


def test_real_taskgrasp_fused_cloud_loads_with_its_colours(mug_scan: Path) -> None:
    raw = np.load(mug_scan / "fused_pc_clean.npy")
    cloud = load_cloud(mug_scan / "fused_pc_clean.npy")
    assert len(cloud) == len(raw) == 52479
    np.testing.assert_allclose(cloud.points, raw[:, :3], atol=1e-6)
    np.testing.assert_array_equal(cloud.colors, np.round(raw[:, 3:]).astype(np.uint8))


# ---- saving is atomic ------------------------------------------------------------------------


def test_save_leaves_no_temporary_files_and_replaces_the_old_file(tmp_path: Path, rng) -> None:
    save_cloud(tmp_path / "c.npz", _cloud(rng, 10))
    save_cloud(tmp_path / "c.npz", _cloud(rng, 20))
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]
    assert len(load_cloud(tmp_path / "c.npz")) == 20


def test_refused_save_keeps_the_previous_file_intact(tmp_path: Path, rng) -> None:
    save_cloud(tmp_path / "c.ply", _cloud(rng, 10))
    before = (tmp_path / "c.ply").read_bytes()
    featured = _cloud(rng, 10, features=np.ones((10, 2)), feature_model="m")
    with pytest.raises(InputError, match=r"c\.ply: PLY cannot hold per-point features"):
        save_cloud(tmp_path / "c.ply", featured)
    assert (tmp_path / "c.ply").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]


def test_save_to_an_unknown_suffix_lists_the_writable_ones(tmp_path: Path, rng) -> None:
    with pytest.raises(LoadError, match=r"c\.xyz: .*\(supported: \.npz, \.ply\)"):
        save_cloud(tmp_path / "c.xyz", _cloud(rng, 5))
    assert not any(tmp_path.iterdir())


# ---- bad files -------------------------------------------------------------------------------


def _bad_npy(tmp_path: Path, name: str, arr: np.ndarray) -> Path:
    path = tmp_path / name
    np.save(path, arr)
    return path


def test_nan_values_are_counted_in_the_message(tmp_path: Path, rng) -> None:
    arr = rng.normal(size=(20, 3))
    arr[[1, 5, 7], [0, 1, 2]] = np.nan
    path = _bad_npy(tmp_path, "scene.npy", arr)
    with pytest.raises(LoadError, match=r"scene\.npy: array contains 3 NaN values"):
        load_cloud(path)


def test_infinite_values_are_refused(tmp_path: Path, rng) -> None:
    arr = rng.normal(size=(20, 6))
    arr[2, 4] = np.inf
    with pytest.raises(LoadError, match=r"inf\.npy: array contains 1 infinite value"):
        load_cloud(_bad_npy(tmp_path, "inf.npy", arr))


@pytest.mark.parametrize(
    ("arr", "pattern"),
    [
        (np.zeros((0, 3)), r"e\.npy: array is empty"),
        (
            np.zeros((10, 4)),
            r"e\.npy: array has shape \(10, 4\); expected \(N, 3\) xyz or \(N, 6\)",
        ),
        (np.zeros(9), r"e\.npy: array has shape \(9,\)"),
        (np.array([["a", "b", "c"]]), r"e\.npy: array has dtype <U1 \(expected integer or float"),
        (np.ones((4, 3), dtype=complex), r"e\.npy: array has dtype complex128"),
        (np.ones((4, 3), dtype=bool), r"e\.npy: array has dtype bool"),
        (
            np.hstack([np.zeros((3, 3)), np.full((3, 3), 300.0)]),
            r"e\.npy: colours must lie in 0-255 \(or 0-1\), got 300 to 300",
        ),
    ],
    ids=["empty", "four-columns", "one-dimensional", "strings", "complex", "bool", "rgb>255"],
)
def test_wrong_shape_dtype_or_range_is_refused(tmp_path: Path, arr, pattern) -> None:
    with pytest.raises(LoadError, match=pattern):
        load_cloud(_bad_npy(tmp_path, "e.npy", arr))


def test_pickled_object_array_is_refused_and_never_unpickled(tmp_path: Path) -> None:
    marker = tmp_path / "UNPICKLED"
    path = tmp_path / "evil.npy"
    np.save(path, np.array([_Bomb(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(LoadError, match=r"evil\.npy: holds a pickled \(object\) array"):
        load_cloud(path)
    with pytest.raises(LoadError, match=r"evil\.npy: holds a pickled \(object\) array"):
        load_cloud_bytes(path.read_bytes(), "evil.npy")
    assert not marker.exists()


def test_pickled_member_of_an_npz_is_refused_and_never_unpickled(tmp_path: Path) -> None:
    marker = tmp_path / "UNPICKLED"
    path = tmp_path / "evil.npz"
    np.savez(path, points=np.array([_Bomb(marker)], dtype=object))
    with pytest.raises(LoadError, match=r"evil\.npz\['points'\]: holds a pickled"):
        load_cloud(path)
    assert not marker.exists()


def test_a_plain_pickle_renamed_npy_is_refused(tmp_path: Path) -> None:
    import pickle

    marker = tmp_path / "UNPICKLED"
    path = tmp_path / "p.npy"
    path.write_bytes(pickle.dumps(_Bomb(marker)))
    with pytest.raises(LoadError, match=r"p\.npy: holds a pickled"):
        load_cloud(path)
    assert not marker.exists()


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".ply-binary", ".ply-ascii", ".pcd-ascii"])
def test_truncated_files_are_refused(tmp_path: Path, rng, suffix) -> None:
    ext, _, mode = suffix.partition("-")
    path = tmp_path / f"cut{ext}"
    pts = rng.normal(size=(300, 3))
    if ext == ".npy":
        np.save(path, pts)
    elif ext == ".npz":
        np.savez(path, points=pts, colors=rng.integers(0, 256, (300, 3)).astype(np.uint8))
    else:
        _write_o3d(path, pts, rng.random((300, 3)), ascii=mode == "ascii")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(LoadError, match=rf"cut\{ext}: .*(truncated|corrupt|could be read)"):
        load_cloud(path)


def test_npz_without_points_lists_the_keys_it_has(tmp_path: Path) -> None:
    np.savez(tmp_path / "x.npz", a=np.zeros(3), b=np.zeros(3))
    with pytest.raises(LoadError, match=r"x\.npz: missing key 'points' \(has: a, b\)"):
        load_cloud(tmp_path / "x.npz")


def test_npz_features_need_the_model_id(tmp_path: Path) -> None:
    np.savez(tmp_path / "f.npz", points=np.zeros((4, 3)), features=np.ones((4, 2)))
    with pytest.raises(LoadError, match=r"f\.npz: has 'features' but no 'feature_model'"):
        load_cloud(tmp_path / "f.npz")


def test_npz_colours_of_the_wrong_length_are_refused(tmp_path: Path) -> None:
    np.savez(tmp_path / "c.npz", points=np.zeros((4, 3)), colors=np.zeros((5, 3), np.uint8))
    with pytest.raises(LoadError, match=r"c\.npz\['colors'\]: colours have shape \(5, 3\)"):
        load_cloud(tmp_path / "c.npz")


def test_npz_nan_in_features_is_refused(tmp_path: Path) -> None:
    feats = np.ones((4, 2))
    feats[0, 0] = np.nan
    np.savez(tmp_path / "f.npz", points=np.zeros((4, 3)), features=feats, feature_model="m")
    with pytest.raises(LoadError, match=r"f\.npz: 'features' contains 1 NaN value"):
        load_cloud(tmp_path / "f.npz")


@pytest.mark.parametrize("name", ["mesh.obj", "points.txt", "noext"])
def test_unknown_suffix_lists_the_supported_ones(tmp_path: Path, name) -> None:
    (tmp_path / name).write_bytes(b"v 0 0 0\n")
    with pytest.raises(LoadError, match=r"\(supported: \.ply, \.pcd, \.npy, \.npz\)") as info:
        load_cloud(tmp_path / name)
    assert name in str(info.value)
    with pytest.raises(LoadError, match=name):
        load_cloud_bytes(b"v 0 0 0\n", name)


def test_missing_and_zero_byte_files_say_so(tmp_path: Path) -> None:
    with pytest.raises(LoadError, match=r"gone\.ply: no such file"):
        load_cloud(tmp_path / "gone.ply")
    (tmp_path / "zero.npy").write_bytes(b"")
    with pytest.raises(LoadError, match=r"zero\.npy: file is empty \(0 bytes\)"):
        load_cloud(tmp_path / "zero.npy")
    with pytest.raises(LoadError, match=r"up\.pcd: file is empty"):
        load_cloud_bytes(b"", "up.pcd")


def test_ply_that_is_not_a_point_cloud_is_refused(tmp_path: Path) -> None:
    (tmp_path / "junk.ply").write_bytes(b"this is not a ply file at all\n" * 10)
    with pytest.raises(LoadError, match=r"junk\.ply: no points could be read"):
        load_cloud(tmp_path / "junk.ply")


def test_upload_messages_name_the_upload_not_the_temporary_file(rng) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, np.full((5, 3), np.nan))
    with pytest.raises(LoadError, match=r"^my scan\.npy: array contains 15 NaN values"):
        load_cloud_bytes(buf.getvalue(), "/some/dir/my scan.npy")


def test_npz_named_npy_is_explained(tmp_path: Path) -> None:
    np.savez(tmp_path / "wrong.npz", points=np.zeros((3, 3)))
    (tmp_path / "wrong.npz").rename(tmp_path / "wrong.npy")
    with pytest.raises(LoadError, match=r"wrong\.npy: is a \.npz archive"):
        load_cloud(tmp_path / "wrong.npy")
