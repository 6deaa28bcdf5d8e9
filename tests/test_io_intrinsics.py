"""grim.io.rgbd.load_intrinsics on the files robotics users bring: open3d's
PinholeCameraIntrinsic JSON (written by open3d itself; its matrix is column-major, so an
asymmetric K must come out un-transposed), a ROS CameraInfo as JSON and as the YAML that
``rostopic echo`` / ``ros2 topic echo`` / camera_calibration write. A stated image size must
match the images. Bad files are one LoadError naming the expected field, never the file's text."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from grim.errors import LoadError
from grim.io import load_intrinsics, load_rgbd
from grim.io.rgbd import MAX_INTRINSICS_BYTES

FX, FY, CX, CY = 600.0, 610.0, 320.5, 240.25  # every entry distinct: a transpose shows
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
ROW_MAJOR = K.reshape(-1).tolist()

ROSTOPIC_ECHO = f"""header:
  seq: 41
  stamp:
    secs: 1612345678
    nsecs: 123456789
  frame_id: "camera_color_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [{FX}, 0.0, {CX}, 0.0, {FY}, {CY}, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [{FX}, 0.0, {CX}, 0.0, 0.0, {FY}, {CY}, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
"""

ROS2_TOPIC_ECHO = f"""header:
  stamp:
    sec: 1612345678
    nanosec: 123456789
  frame_id: camera_color_optical_frame
height: 480
width: 640
distortion_model: plumb_bob
d:
- 0.0
- 0.0
- 0.0
- 0.0
- 0.0
k:
- {FX}
- 0.0
- {CX}
- 0.0
- {FY}
- {CY}
- 0.0
- 0.0
- 1.0
r:
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
binning_x: 0
binning_y: 0
---
"""

CAMERA_CALIBRATION = f"""image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [{FX}, 0, {CX}, 0, {FY}, {CY}, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def _frame(tmp_path: Path, w: int, h: int) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    cpath, dpath = tmp_path / "c.png", tmp_path / "d.npy"
    cv2.imwrite(str(cpath), rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8))
    np.save(dpath, rng.integers(400, 1500, size=(h, w)).astype(np.uint16))
    return cpath, dpath


# ---- each format gives the same K ------------------------------------------------------------


def test_open3d_pinhole_json_written_by_open3d_comes_out_untransposed(tmp_path: Path) -> None:
    import open3d as o3d

    path = tmp_path / "camera_intrinsic.json"
    o3d.io.write_pinhole_camera_intrinsic(
        str(path), o3d.camera.PinholeCameraIntrinsic(640, 480, FX, FY, CX, CY)
    )
    stored = json.loads(path.read_text())["intrinsic_matrix"]
    assert stored != ROW_MAJOR  # open3d stores it column-major: the trap is real
    np.testing.assert_array_equal(load_intrinsics(path), K)


def test_open3d_matrix_given_row_major_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "o3d.json"
    path.write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": ROW_MAJOR}))
    with pytest.raises(LoadError, match=r"o3d\.json: 'intrinsic_matrix' read column-major is not"):
        load_intrinsics(path)


@pytest.mark.parametrize("key", ["K", "k"])
@pytest.mark.parametrize("nested", [False, True])
def test_ros_camera_info_json_is_row_major(tmp_path: Path, key: str, nested: bool) -> None:
    path = tmp_path / "camera_info.json"
    val = K.tolist() if nested else ROW_MAJOR
    path.write_text(
        json.dumps({"header": {"frame_id": "cam"}, "height": 480, "width": 640, key: val})
    )
    np.testing.assert_array_equal(load_intrinsics(path), K)


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("rostopic.yaml", ROSTOPIC_ECHO),
        ("ros2_topic.yml", ROS2_TOPIC_ECHO),
        ("ost.yaml", CAMERA_CALIBRATION),
    ],
)
def test_ros_yaml_files_give_the_row_major_K(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    np.testing.assert_array_equal(load_intrinsics(path), K)


def test_a_second_echoed_message_does_not_matter(tmp_path: Path) -> None:
    """``rostopic echo`` without ``-n 1`` prints message after message, the last one cut short
    where it was stopped; the first is read."""
    path = tmp_path / "many.yaml"
    second = ROSTOPIC_ECHO.replace(f"{FX}", "1.0")
    path.write_text(ROSTOPIC_ECHO + second[: len(second) // 2] + "\n  [{")  # cut short
    np.testing.assert_array_equal(load_intrinsics(path), K)


# ---- a stated image size is checked against the images --------------------------------------


@pytest.mark.parametrize("text", [ROSTOPIC_ECHO, CAMERA_CALIBRATION])
def test_stated_size_must_match_the_images(tmp_path: Path, text: str) -> None:
    path = tmp_path / "info.yaml"
    path.write_text(text)
    cpath, dpath = _frame(tmp_path, 640, 480)
    view = load_rgbd(cpath, dpath, path)
    np.testing.assert_array_equal(view.K, K)
    (tmp_path / "small").mkdir()
    small_c, small_d = _frame(tmp_path / "small", 320, 240)
    with pytest.raises(
        LoadError, match=r"info\.yaml: states another image size than c\.png \(320x240\)"
    ):
        load_rgbd(small_c, small_d, path)


def test_a_scene_folder_reads_an_intrinsics_yaml_beside_its_images(tmp_path: Path) -> None:
    from grim.io import load_scene_folder

    _frame(tmp_path, 640, 480)
    (tmp_path / "c.png").rename(tmp_path / "0_color.png")
    (tmp_path / "d.npy").rename(tmp_path / "0_depth.npy")
    (tmp_path / "intrinsics.yaml").write_text(ROSTOPIC_ECHO)
    np.testing.assert_array_equal(load_scene_folder(tmp_path).view.K, K)


# ---- bad files -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        ("a.json", json.dumps({"K": ROW_MAJOR[:8]}), r"'K' must be 9 numbers or 3 rows of 3"),
        ("b.json", json.dumps({"k": ["SECRET-MARKER"] * 9}), r"'k' must hold numbers only"),
        ("c.json", json.dumps({"K": [True] * 9}), r"'K' must hold numbers only"),
        (
            "d.json",
            json.dumps({"intrinsic_matrix": K.tolist()}),
            r"'intrinsic_matrix' must be a list of 9",
        ),
        (
            "e.json",
            json.dumps({"K": ROW_MAJOR, "width": -3, "height": 480}),
            r"'width' and 'height' must both be whole",
        ),
        (
            "f.json",
            json.dumps({"K": ROW_MAJOR, "width": 640.0, "height": 480}),
            r"'width' and 'height'",
        ),
        ("g.json", json.dumps({"K": ROW_MAJOR, "width": 640}), r"'width' and 'height'"),
        (
            "h.json",
            json.dumps({"K": K.T.reshape(-1).tolist()}),
            r"'K' read row-major is not a pinhole",
        ),
        ("i.json", json.dumps({"K": [-FX, 0, CX, 0, FY, CY, 0, 0, 1]}), r"fx, fy > 0"),
        ("j.json", '{"K": [NaN, 0, 1, 0, 1, 1, 0, 0, 1]}', r"'K' holds a non-finite number"),
        (
            "k.json",
            json.dumps({"SECRET-MARKER": 1}),
            r"no intrinsics \(expected fx, fy, cx, cy; K or k",
        ),
        ("l.json", json.dumps(["SECRET-MARKER"]), r"expected a mapping with fx, fy, cx, cy"),
        (
            "m.yaml",
            "camera_matrix: SECRET-MARKER\n",
            r"'camera_matrix' must be a mapping with 'data'",
        ),
        ("n.yaml", "K: [1, 2\n  SECRET-MARKER: {", r"not valid YAML"),
        (
            "o.yaml",
            "K: !!python/object/apply:os.system ['touch SECRET-MARKER']\n",
            r"not valid YAML",
        ),
        ("p.yaml", "# SECRET-MARKER only a comment\n", r"expected a mapping"),
        ("q.yaml", "K: [.nan, 0, 1, 0, 1, 1, 0, 0, 1]\n", r"non-finite"),
        ("r.txt", "fx: 1\n", r"intrinsics file must be one of \.npy, \.json, \.yaml, \.yml"),
    ],
)
def test_bad_files_are_one_load_error_that_never_quotes_them(
    tmp_path: Path, name: str, text: str, expected: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(
        LoadError, match=rf"{name.replace('.', chr(92) + '.')}: .*{expected}"
    ) as info:
        load_intrinsics(path)
    assert "SECRET-MARKER" not in str(info.value)
    assert not (Path.cwd() / "SECRET-MARKER").exists() and not (tmp_path / "SECRET-MARKER").exists()


def test_a_yaml_alias_bomb_is_refused_without_being_expanded(tmp_path: Path) -> None:
    """Nine levels of nine-fold aliases would be 9^9 strings if walked; only the top is read."""
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 9):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    lines.append("K: *a8")
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LoadError, match=r"'K' must hold numbers only"):
        load_intrinsics(path)


def test_an_oversized_file_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    path = tmp_path / "big.json"
    path.write_text('{"K": [' + " " * MAX_INTRINSICS_BYTES + "]}")
    with pytest.raises(LoadError, match=r"big\.json: .*an intrinsics file may hold at most"):
        load_intrinsics(path)
