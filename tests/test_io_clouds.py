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


# ---- issue 12: declared sizes are checked before anything is allocated -----------------------


@pytest.fixture
def no_open3d_read(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if open3d is asked to read: the header check must refuse first."""
    import open3d as o3d

    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("open3d was asked to read a file the header check should refuse")

    monkeypatch.setattr(o3d.io, "read_point_cloud", refuse)


def test_an_npy_header_declaring_a_trillion_rows_is_refused_before_allocating(
    tmp_path: Path,
) -> None:
    path = tmp_path / "huge.npy"
    with open(path, "wb") as fh:
        header = {"descr": "<f8", "fortran_order": False, "shape": (10**12, 3)}
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 240)
    assert path.stat().st_size < 400
    with pytest.raises(LoadError, match=r"huge\.npy: declares a 1000000000000x3 array"):
        load_cloud(path)


def test_a_short_npy_is_refused_from_its_header(tmp_path: Path) -> None:
    path = tmp_path / "short.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f8", "fortran_order": False, "shape": (1000, 3)}
        )
        fh.write(b"\0" * 100)
    with pytest.raises(LoadError, match=r"short\.npy: .*truncated .*24,000 data bytes"):
        load_cloud(path)


def test_a_binary_ply_declaring_1e8_vertices_in_6_kb_is_refused_before_reading(
    tmp_path: Path, no_open3d_read: None
) -> None:
    path = tmp_path / "liar.ply"
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 100000000\n"
    head += b"property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(head + b"\0" * 6000)
    with pytest.raises(LoadError, match=r"liar\.ply: truncated: the header declares 100,000,000"):
        load_cloud(path)


def test_a_ply_over_the_point_limit_is_refused(
    tmp_path: Path, no_open3d_read: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import grim.io.clouds as clouds

    monkeypatch.setattr(clouds, "MAX_POINTS", 10)
    path = tmp_path / "big.ply"
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 11\n"
    head += b"property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(head + b"\0" * (11 * 12))
    with pytest.raises(LoadError, match=r"big\.ply: 11 vertices is over the 10 point limit"):
        load_cloud(path)


@pytest.mark.parametrize("kind", ["binary", "ascii", "binary_compressed"])
def test_a_pcd_declaring_more_points_than_it_holds_is_refused(
    tmp_path: Path, no_open3d_read: None, kind: str
) -> None:
    path = tmp_path / "liar.pcd"
    head = (
        "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH 100000000\nHEIGHT 1\nPOINTS 100000000\nDATA {kind}\n"
    ).encode()
    body = b"0 0 0\n" * 10 if kind == "ascii" else b"\x10\0\0\0\0\0\0\x10" + b"\0" * 500
    path.write_bytes(head + body)
    with pytest.raises(LoadError, match=r"liar\.pcd: (truncated|the compressed data)"):
        load_cloud(path)


def _zip_declaring(path: Path, sizes: dict[str, int]) -> None:
    """A real ``.npz`` whose zip directory then claims each member is ``sizes[name]`` bytes."""
    import struct
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in sizes:
            with zf.open(name, "w") as fh:
                np.lib.format.write_array(fh, np.zeros((4, 3)))
    data = bytearray(path.read_bytes())
    at = data.find(b"PK\x01\x02")
    while at >= 0:
        name_len = struct.unpack_from("<H", data, at + 28)[0]
        name = data[at + 46 : at + 46 + name_len].decode()
        struct.pack_into("<I", data, at + 24, sizes[name])  # uncompressed size
        at = data.find(b"PK\x01\x02", at + 1)
    path.write_bytes(bytes(data))


def test_an_npz_zip_bomb_is_refused_from_its_directory(tmp_path: Path) -> None:
    path = tmp_path / "bomb.npz"
    _zip_declaring(path, {"points.npy": 0xF0000000, "colors.npy": 0xF0000000})
    assert path.stat().st_size < 2000
    with pytest.raises(LoadError, match=r"bomb\.npz: its arrays declare 8,053,063,680 bytes"):
        load_cloud(path)


def test_an_npz_member_whose_header_lies_is_refused_before_decompressing(tmp_path: Path) -> None:
    import zipfile

    path = tmp_path / "liar.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("points.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(
                fh, {"descr": "<f8", "fortran_order": False, "shape": (10**8, 3)}
            )
            fh.write(b"\0" * 64)
    with pytest.raises(LoadError, match=r"liar\.npz\['points'\]: the header declares"):
        load_cloud(path)


# ---- issue 12: a malformed number is an error naming the line, never a zero ------------------

_PLY_ASCII_HEAD = (
    "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 4\n"
    "property float x\nproperty float y\nproperty float z\nend_header\n"
)
_PCD_ASCII_HEAD = (
    "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
    "WIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n"
)


@pytest.mark.parametrize(
    ("rows", "line", "what"),
    [
        (["0 0 0", "abc 0 0", "1 1 1", "2 2 2"], 2, "is not 3 numbers"),
        (["0 0 0", "1 1 1", "2 2 2", "3 0x 3"], 4, "is not 3 numbers"),
        (["0 0 0", "1 1 1", "2 2", "3 3 3"], 3, "is not 3 numbers"),
        (["0 0 0", "1 nan 1", "2 2 2", "3 3 3"], 2, "holds a NaN or infinite value"),
    ],
)
@pytest.mark.parametrize("fmt", ["ply", "pcd"])
def test_a_bad_number_in_an_ascii_cloud_names_its_line(
    tmp_path: Path, fmt: str, rows: list[str], line: int, what: str
) -> None:
    head = _PLY_ASCII_HEAD if fmt == "ply" else _PCD_ASCII_HEAD
    path = tmp_path / f"bad.{fmt}"
    path.write_text(head + "\n".join(rows) + "\n")
    n_head = head.count("\n")
    kind = "vertex" if fmt == "ply" else "point"
    with pytest.raises(LoadError, match=rf"bad\.{fmt}: {kind} at line {n_head + line} {what}"):
        load_cloud(path)


def test_an_error_never_quotes_the_bad_token(tmp_path: Path) -> None:
    path = tmp_path / "bad.ply"
    path.write_text(_PLY_ASCII_HEAD + "0 0 0\nSECRET 0 0\n1 1 1\n2 2 2\n")
    with pytest.raises(LoadError) as err:
        load_cloud(path)
    assert "SECRET" not in str(err.value)


def test_a_good_ascii_cloud_still_loads(tmp_path: Path) -> None:
    for fmt, head in (("ply", _PLY_ASCII_HEAD), ("pcd", _PCD_ASCII_HEAD)):
        path = tmp_path / f"ok.{fmt}"
        path.write_text(head + "0 0 0\n1 1 1\n\n2 2 2\n-3.5e-1 3 3\n")
        cloud = load_cloud(path)
        np.testing.assert_allclose(cloud.points[-1], [-0.35, 3, 3], rtol=1e-6)
