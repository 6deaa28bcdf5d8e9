"""``featurize --views-from`` reads what a single-view capture holds: a RealSense folder
(``0_color.png``, ``0_depth.npy``, ``0_camera_pose.npy``; intrinsics from ``--intrinsics``) is
used as posed, and a TaskGrasp folder of one view needs no ``0_to_fused.npy`` (its own frame is
the frame of its cloud). Real captures from ../shared/data; wrong combinations are one
``Error:`` line and write nothing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from grim_studio.cli import main

# fitted for realsense/mug_1 (the capture stores none; see ../shared/data/README.md)
MUG_1_INTRINSICS = {"fx": 608.2, "fy": 607.8, "cx": 326.2, "cy": 244.8}


def _featurize(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["featurize", *args, "--image-size", "224"])
    return res.exit_code, res.output


@pytest.fixture
def mug_1(shared_data: Path) -> Path:
    return shared_data / "realsense" / "mug_1"


@pytest.fixture
def intrinsics(tmp_path: Path) -> Path:
    path = tmp_path / "k.json"
    path.write_text(json.dumps(MUG_1_INTRINSICS))
    return path


@pytest.mark.realdata
def test_a_realsense_capture_is_lifted_with_its_stored_camera_pose(
    mug_1: Path, intrinsics: Path, tmp_path: Path
) -> None:
    out = tmp_path / "mug.npz"
    cloud = mug_1 / "fused_pc_clean.npy"
    code, text = _featurize(
        "--cloud", str(cloud), "--views-from", str(mug_1), "--intrinsics", str(intrinsics),
        "--out", str(out), "--json",
    )  # fmt: skip
    assert code == 0, text
    summary = json.loads(text)
    assert summary["frame"] == "camera_pose" and summary["views"] == 1
    assert summary["poses"] == [{"view": 0, "pose": "stored"}]
    assert summary["seen_share"] > 0.9
    with np.load(out, allow_pickle=False) as z:
        assert z["features"].shape == (len(np.load(cloud)), 112)
        seen = z["seen_count"] > 0
        np.testing.assert_allclose(np.linalg.norm(z["features"][seen], axis=1), 1.0, atol=1e-4)


@pytest.mark.realdata
def test_the_stored_pose_is_what_places_the_view(
    mug_1: Path, intrinsics: Path, tmp_path: Path
) -> None:
    """The same cloud in the camera frame (the pose undone) is not seen: the pose was used."""
    arr = np.load(mug_1 / "fused_pc_clean.npy")
    T_camera_from_world = np.linalg.inv(np.load(mug_1 / "0_camera_pose.npy"))
    arr[:, :3] = arr[:, :3] @ T_camera_from_world[:3, :3].T + T_camera_from_world[:3, 3]
    np.save(tmp_path / "in_camera.npy", arr)
    out = tmp_path / "x.npz"
    code, text = _featurize(
        "--cloud", str(tmp_path / "in_camera.npy"), "--views-from", str(mug_1),
        "--intrinsics", str(intrinsics), "--out", str(out),
    )  # fmt: skip
    # lifting sees none of it (or, when a few points stray into view, featurize says too few)
    assert code == 1 and ("share one frame" in text or "camera poses" in text), text
    assert text.count("Error:") == 1 and not out.exists()


@pytest.mark.realdata
def test_a_realsense_capture_without_intrinsics_asks_for_them(mug_1: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.npz"
    cloud = mug_1 / "fused_pc_clean.npy"
    code, text = _featurize("--cloud", str(cloud), "--views-from", str(mug_1), "--out", str(out))
    assert code == 1 and "no camera intrinsics" in text and "--intrinsics" in text, text
    assert "to_fused" not in text and "Traceback" not in text and not out.exists()


@pytest.mark.realdata
def test_a_taskgrasp_folder_of_one_view_needs_no_to_fused(mug_scan: Path, tmp_path: Path) -> None:
    scan = tmp_path / "one_view"
    scan.mkdir()
    for name in ("color.png", "depth.npy", "camerainfo.npy", "pc.npy"):  # no 0_to_fused.npy
        shutil.copy2(mug_scan / f"0_{name}", scan / f"0_{name}")
    out = tmp_path / "mug.npz"
    code, text = _featurize(
        "--cloud", str(mug_scan / "0_pc.npy"), "--views-from", str(scan), "--out", str(out),
        "--json",
    )  # fmt: skip
    assert code == 0, text
    summary = json.loads(text)
    assert summary["frame"] == "view" and summary["views"] == 1
    assert summary["poses"][0]["fitness"] > 0.9 and summary["seen_share"] > 0.9


@pytest.mark.realdata
def test_several_taskgrasp_views_still_need_their_to_fused(mug_scan: Path, tmp_path: Path) -> None:
    """Two views in two frames cannot light one cloud without the map between them."""
    scan = tmp_path / "two_views"
    scan.mkdir()
    for i in (0, 1):
        for name in ("color.png", "depth.npy", "camerainfo.npy", "pc.npy"):
            shutil.copy2(mug_scan / f"{i}_{name}", scan / f"{i}_{name}")
    out = tmp_path / "x.npz"
    cloud = mug_scan / "fused_pc_clean.npy"
    code, text = _featurize("--cloud", str(cloud), "--views-from", str(scan), "--out", str(out))
    assert code == 1 and "0_to_fused.npy: missing" in text, text
    assert not out.exists()


# ---- wrong combinations (small written files) ------------------------------------------------


def _cloud(tmp_path: Path) -> Path:
    np.save(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(50, 3)))
    return tmp_path / "c.npy"


def test_views_with_and_without_a_camera_pose_are_refused(tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in (0, 1):
        (folder / f"{i}_color.png").write_bytes(b"")
        np.save(folder / f"{i}_depth.npy", np.ones((4, 4), np.uint16))
    np.save(folder / "0_camera_pose.npy", np.eye(4))
    out = tmp_path / "x.npz"
    code, text = _featurize(
        "--cloud", str(_cloud(tmp_path)), "--views-from", str(folder), "--out", str(out)
    )
    assert code == 1 and "view(s) [1] have no {i}_camera_pose.npy while others do" in text, text
    assert not out.exists()


def test_intrinsics_are_refused_where_they_would_be_ignored(tmp_path: Path) -> None:
    (tmp_path / "k.json").write_text(json.dumps(MUG_1_INTRINSICS))
    out = tmp_path / "x.npz"
    cloud = str(_cloud(tmp_path))
    code, text = _featurize(
        "--cloud", cloud, "--intrinsics", str(tmp_path / "k.json"), "--out", str(out)
    )
    assert code == 1 and "--intrinsics: only with --views-from" in text, text
    scan = tmp_path / "scan"
    scan.mkdir()
    (scan / "0_color.png").write_bytes(b"")
    code, text = _featurize(
        "--cloud", cloud, "--views-from", str(scan), "--intrinsics", str(tmp_path / "k.json"),
        "--out", str(out),
    )  # fmt: skip
    assert code == 1 and "--intrinsics: only for views that store their camera pose" in text, text
    assert not out.exists()
