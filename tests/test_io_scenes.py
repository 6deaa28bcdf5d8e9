"""grim.io.scenes: a scene folder reads into one SceneFrame whose target is the masked object,
with or without scene.json; a hostile scene.json is refused with a LoadError naming the key."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from grim.errors import InputError, LoadError
from grim.io import load_scene_folder, rgbd_to_cloud

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "examples" / "scenes" / "mug_and_bowl"


@pytest.fixture()
def scene(tmp_path: Path) -> Path:
    dest = tmp_path / "mug_and_bowl"
    shutil.copytree(SHIPPED, dest)
    return dest


def _rewrite(folder: Path, **changes: object) -> None:
    meta = json.loads((folder / "scene.json").read_text())
    meta.update(changes)
    (folder / "scene.json").write_text(json.dumps(meta))


def test_a_shipped_scene_reads_with_its_target_and_tasks() -> None:
    s = load_scene_folder(SHIPPED)
    assert s.name == "mug_and_bowl" and s.description.startswith("A mug")
    assert s.target_object is not None and s.target_object["key"] == "025_mug"
    assert s.tasks == ("drink", "pour")
    assert s.mask is not None and s.mask.shape == s.view.shape
    assert s.view.T_world_from_camera is not None
    # the target is the masked object, the same points as its indices into the full cloud
    assert s.target is not None and s.target_indices is not None
    assert np.array_equal(s.cloud.subset(s.target_indices).points, s.target.points)
    expect, _ = rgbd_to_cloud(s.view, mask=s.mask == s.target_object["mask_id"])
    assert np.array_equal(expect.points, s.target.points)
    assert len(s.cloud) == len(s.pixels) > len(s.target)


def test_a_folder_without_scene_json_uses_the_conventional_names(scene: Path) -> None:
    (scene / "scene.json").unlink()
    s = load_scene_folder(scene)
    assert s.name == "mug_and_bowl" and s.meta == {} and s.tasks == ()
    assert s.view.T_world_from_camera is not None  # camera_pose.npy
    assert s.mask is not None and s.target is None and s.target_object is None


def test_the_first_object_marked_target_is_used_without_a_target_index(scene: Path) -> None:
    meta = json.loads((scene / "scene.json").read_text())
    del meta["target"]
    (scene / "scene.json").write_text(json.dumps(meta))
    s = load_scene_folder(scene)
    assert s.target_object is not None and s.target_object["key"] == "025_mug"


def test_depth_scale_is_applied(scene: Path) -> None:
    base = load_scene_folder(scene)
    _rewrite(scene, depth_scale=2000)
    half = load_scene_folder(scene)
    np.testing.assert_allclose(half.view.depth, base.view.depth / 2)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"files": {"color": "../../etc/passwd"}}, r"files\.color .* outside the scene folder"),
        ({"files": {"color": "/etc/passwd"}}, r"files\.color must be a relative path"),
        ({"files": {"colour": "color.png"}}, r"unknown 'files' keys \['colour'\]"),
        ({"files": {"depth": "missing.png"}}, r"files\.depth"),
        ({"files": "color.png"}, r"'files' must be an object"),
        ({"depth_scale": "1000"}, r"'depth_scale' must be a positive number"),
        ({"depth_scale": True}, r"'depth_scale' must be a positive number"),
        ({"depth_scale": -1}, r"'depth_scale' must be a positive number"),
        ({"target": 7}, r"'target' must index 'objects'"),
        ({"target": "0"}, r"'target' must index 'objects'"),
        ({"target": 1}, r"objects\[1\] says target: false"),
        ({"objects": {"mask_id": 1}}, r"'objects' must be a list"),
        ({"objects": [{"mask_id": 1}] * 65}, r"'objects' must be a list of at most 64"),
        ({"objects": [{"mask_id": "1"}]}, r"objects\[0\]\.mask_id must be an integer"),
        ({"objects": [{"mask_id": 1, "target": "yes"}]}, r"objects\[0\]\.target must be true"),
        ({"tasks": [{"task": 3}]}, r"every item of 'tasks' needs a 'task' string"),
        ({"tasks": ["pour"]}, r"every item of 'tasks' must be a JSON object"),
        ({"name": ["x"]}, r"'name' must be a string"),
        ({"description": "x" * 3000}, r"'description' must be a string of at most 2000"),
    ],
)
def test_a_hostile_scene_json_is_refused_naming_the_key(
    scene: Path, changes: dict, match: str
) -> None:
    _rewrite(scene, **changes)
    with pytest.raises(LoadError, match=match):
        load_scene_folder(scene)


@pytest.mark.parametrize(
    "changes",
    [
        {"files": {"color": "/SECRET-1234"}},
        {"files": {"color": "../../SECRET-1234"}},
        {"files": {"color": ["SECRET-1234"]}},
        {"depth_scale": "SECRET-1234"},
        {"depth_scale": {"SECRET-1234": 1}},
    ],
)
def test_no_error_quotes_a_value_of_the_scene_file(scene: Path, changes: dict) -> None:
    """Issue 12: an error names the key and the kind of value, never the value's text (a
    studio user can point the reader at any file inside the allowed folders)."""
    _rewrite(scene, **changes)
    with pytest.raises(LoadError) as err:
        load_scene_folder(scene)
    assert "SECRET" not in str(err.value) and "scene.json" in str(err.value)


def test_unreadable_or_huge_scene_json_is_refused(scene: Path) -> None:
    (scene / "scene.json").write_text("{not json")
    with pytest.raises(LoadError, match=r"scene\.json: not readable JSON"):
        load_scene_folder(scene)
    (scene / "scene.json").write_text("[1, 2]")
    with pytest.raises(LoadError, match="expected a JSON object, got list"):
        load_scene_folder(scene)
    (scene / "scene.json").write_text(" " * (2 << 20) + "{}")
    with pytest.raises(LoadError, match="a scene.json may hold at most"):
        load_scene_folder(scene)


def test_a_mask_of_another_size_or_kind_is_refused(scene: Path) -> None:
    import cv2

    cv2.imwrite(str(scene / "mask.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(LoadError, match=r"mask\.png: mask is \(10, 10\) but the frame is"):
        load_scene_folder(scene)
    cv2.imwrite(str(scene / "mask.png"), np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(LoadError, match="single-channel integer image"):
        load_scene_folder(scene)


def test_a_folder_that_is_not_a_frame_is_refused(tmp_path: Path) -> None:
    with pytest.raises(LoadError, match="not a scene folder"):
        load_scene_folder(tmp_path / "nowhere")
    with pytest.raises(LoadError, match="not an RGB-D frame folder"):
        load_scene_folder(tmp_path)


# ---- the indexed layout: TaskGrasp scan folders and RealSense captures ----------------------

REALSENSE_K = (608.2, 607.8, 326.2, 244.8)
"""fx, fy, cx, cy fitted for the RealSense captures (the data README, benchmarks/real_views)."""


def _copy(src: Path, dest: Path, names: list[str]) -> Path:
    dest.mkdir()
    for n in names:
        shutil.copyfile(src / n, dest / n)
    return dest


def test_a_taskgrasp_folder_reads_one_view_in_the_camera_frame(mug_scan: Path) -> None:
    from grim.io import load_rgbd

    first = load_scene_folder(mug_scan)
    assert first.layout == "indexed" and first.view_index == 0 and first.name == "018_mug/0"
    assert first.view.T_world_from_camera is None  # no pose: the camera frame is the world
    assert np.array_equal(first.viewpoint, np.zeros(3))
    assert first.mask is None and first.target is None and first.tasks == ()
    two = load_scene_folder(mug_scan, view=2)
    ref = load_rgbd(
        mug_scan / "2_color.png", mug_scan / "2_depth.npy", mug_scan / "2_camerainfo.npy"
    )
    assert two.view_index == 2 and np.array_equal(two.view.depth, ref.depth)
    assert np.array_equal(two.cloud.points, rgbd_to_cloud(ref)[0].points)
    assert not np.array_equal(two.view.depth, first.view.depth)
    # a table-top view: metres in front of the camera
    assert 0.2 < float(np.median(two.cloud.points[:, 2])) < 1.5


def test_a_taskgrasp_view_needs_only_its_three_files(mug_scan: Path, tmp_path: Path) -> None:
    bare = _copy(mug_scan, tmp_path / "scan", ["1_color.png", "1_depth.npy", "1_camerainfo.npy"])
    s = load_scene_folder(bare)
    assert s.view_index == 1
    assert np.array_equal(s.cloud.points, load_scene_folder(mug_scan, view=1).cloud.points)


def test_a_realsense_capture_takes_its_intrinsics_from_an_argument_or_a_file(
    shared_data: Path, tmp_path: Path
) -> None:
    folder = shared_data / "realsense" / "mug_1"
    with pytest.raises(LoadError, match="no camera intrinsics"):
        load_scene_folder(folder)
    fx, fy, cx, cy = REALSENSE_K
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    np.save(tmp_path / "K.npy", K)
    (tmp_path / "fxfy.json").write_text(
        json.dumps(dict(zip(("fx", "fy", "cx", "cy"), REALSENSE_K, strict=True)))
    )
    (tmp_path / "K.json").write_text(json.dumps({"K": K.tolist()}))
    frames = [
        load_scene_folder(folder, intrinsics=k)
        for k in (
            np.array(REALSENSE_K),
            tmp_path / "K.npy",
            tmp_path / "fxfy.json",
            tmp_path / "K.json",
        )
    ]
    for f in frames[1:]:
        assert np.array_equal(f.cloud.points, frames[0].cloud.points)
    s = frames[0]
    pose = np.load(folder / "0_camera_pose.npy")
    assert np.allclose(s.view.T_world_from_camera, pose) and np.allclose(s.viewpoint, pose[:3, 3])
    # posed into the world: the object's own cloud (world frame) lies on the back-projection
    obj = np.load(folder / "fused_pc_clean.npy")[:, :3]
    dist, _ = cKDTree(s.cloud.points).query(obj)
    assert np.median(dist) < 0.002
    # an intrinsics file beside the images is found too
    copy = _copy(folder, tmp_path / "rs", ["0_color.png", "0_depth.npy", "0_camera_pose.npy"])
    shutil.copyfile(tmp_path / "fxfy.json", copy / "intrinsics.json")
    assert np.array_equal(load_scene_folder(copy).cloud.points, s.cloud.points)


def test_a_view_number_is_checked(mug_scan: Path) -> None:
    with pytest.raises(LoadError, match=r"no view 7 \(it has views 0, 1, 2\)"):
        load_scene_folder(mug_scan, view=7)
    with pytest.raises(InputError, match="holds one frame"):
        load_scene_folder(SHIPPED, view=0)


def test_a_view_without_depth_or_of_another_size_is_refused(mug_scan: Path, tmp_path: Path) -> None:
    bare = _copy(mug_scan, tmp_path / "scan", ["0_color.png", "0_camerainfo.npy"])
    with pytest.raises(LoadError, match="view 0 has 0_color.png but no 0_depth.npy"):
        load_scene_folder(bare)
    np.save(bare / "0_depth.npy", np.load(mug_scan / "0_depth.npy")[:240, :320])
    with pytest.raises(LoadError, match=r"depth is 320x240 but colour .* is 640x480"):
        load_scene_folder(bare)


def test_image_sizes_are_checked_from_the_headers_before_decoding(
    mug_scan: Path, tmp_path: Path
) -> None:
    """A depth .npy whose header claims 10^10 pixels (and holds no data) is refused by its
    header: decoding it would need 20 GB."""
    bare = _copy(mug_scan, tmp_path / "scan", ["0_color.png", "0_camerainfo.npy"])
    with (bare / "0_depth.npy").open("wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<u2", "fortran_order": False, "shape": (100_000, 100_000)}
        )
    with pytest.raises(LoadError, match="pixel limit"):
        load_scene_folder(bare)


def test_files_linked_from_outside_the_folder_are_refused(mug_scan: Path, tmp_path: Path) -> None:
    bare = _copy(mug_scan, tmp_path / "scan", ["0_color.png", "0_depth.npy"])
    (bare / "0_camerainfo.npy").symlink_to(mug_scan / "0_camerainfo.npy")
    with pytest.raises(LoadError, match="points outside the scene folder"):
        load_scene_folder(bare)


def test_a_scene_folder_without_intrinsics_takes_them_as_an_argument(scene: Path) -> None:
    K = json.loads((scene / "intrinsics.json").read_text())
    base = load_scene_folder(scene)
    meta = json.loads((scene / "scene.json").read_text())
    del meta["files"]["intrinsics"]
    (scene / "scene.json").write_text(json.dumps(meta))
    (scene / "intrinsics.json").unlink()
    with pytest.raises(LoadError, match="no camera intrinsics"):
        load_scene_folder(scene)
    again = load_scene_folder(scene, intrinsics=np.array([K[k] for k in ("fx", "fy", "cx", "cy")]))
    assert np.array_equal(again.cloud.points, base.cloud.points)
    assert again.layout == "scene" and again.view_index is None
    assert np.allclose(again.viewpoint, base.view.T_world_from_camera[:3, 3])
