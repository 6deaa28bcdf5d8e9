"""grim.io.scenes: a scene folder reads into one SceneFrame whose target is the masked object,
with or without scene.json; a hostile scene.json is refused with a LoadError naming the key."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from grim.errors import LoadError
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
