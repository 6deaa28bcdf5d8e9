"""grim.io.taskgrasp: the real 018_mug scan loads in the official layout (fused cloud, 25
object-centred annotated grasps, three RGB-D views with their own-frame clouds), and damaged
scan folders are refused naming the bad file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from grim.errors import LoadError
from grim.gripper import DEFAULT_GRIPPER
from grim.io import TaskGraspScan, load_taskgrasp_scan, load_taskgrasp_views


@pytest.fixture(scope="module")
def scan(mug_scan: Path) -> TaskGraspScan:
    return load_taskgrasp_scan(mug_scan)


def test_the_mug_scan_loads_its_fused_cloud_with_colours(scan: TaskGraspScan, mug_scan) -> None:
    raw = np.load(mug_scan / "fused_pc_clean.npy")
    assert scan.name == scan.object_id == "018_mug"
    assert len(scan.cloud) == len(raw)
    assert scan.cloud.colors is not None
    np.testing.assert_allclose(scan.object_centre, raw[:, :3].mean(axis=0), atol=1e-12)


def test_the_25_annotated_grasps_load_in_id_order_and_object_centred_frame(
    scan: TaskGraspScan, mug_scan: Path
) -> None:
    assert scan.grasp_ids == tuple(range(25))
    for i in (0, 7, 24):
        np.testing.assert_array_equal(
            scan.grasps.poses()[i], np.load(mug_scan / "grasps" / str(i) / "grasp.npy")
        )
    np.testing.assert_array_equal(scan.grasps.widths, DEFAULT_GRIPPER.max_width)
    # the README's statement: they are rows of fused_grasps_clean with the centre subtracted
    fused = np.load(mug_scan / "fused_grasps_clean.npy")
    shifted = scan.grasps.transformed(scan.T_fused_from_object).poses()
    err = np.abs(fused[None] - shifted[:, None]).max(axis=(2, 3)).min(axis=1)
    assert err.max() < 1e-12


def test_the_object_centred_cloud_surrounds_the_grasps(scan: TaskGraspScan) -> None:
    from scipy.spatial import cKDTree

    cloud = scan.object_centred_cloud()
    np.testing.assert_allclose(cloud.centroid, 0.0, atol=1e-6)
    dist, _ = cKDTree(cloud.points).query(scan.grasps.translations)
    assert dist.max() < 0.03  # every grasp centre is within 3 cm of the mug's surface


def test_three_views_load_with_depth_intrinsics_own_clouds_and_transforms(mug_scan: Path) -> None:
    views = load_taskgrasp_views(mug_scan)
    assert [v.index for v in views] == [0, 1, 2]
    for v in views:
        assert v.view.shape == (480, 640) and v.view.T_world_from_camera is None
        np.testing.assert_array_equal(v.view.K, np.load(mug_scan / f"{v.index}_camerainfo.npy"))
        np.testing.assert_allclose(
            v.view.depth, np.load(mug_scan / f"{v.index}_depth.npy") / 1000.0, rtol=1e-6
        )
        assert len(v.cloud) == len(np.load(mug_scan / f"{v.index}_pc.npy"))
        assert v.T_fused_from_view is not None
    # view 1 is the fused frame; view 0 was turned ~57 degrees about the vertical
    T1 = views[1].T_fused_from_view
    assert T1 is not None and np.abs(T1 - np.eye(4)).max() < 0.02
    T0 = views[0].T_fused_from_view
    assert T0 is not None
    angle = np.degrees(np.arccos((np.trace(T0[:3, :3]) - 1) / 2))
    assert 50 < angle < 65


def _copy_scan(mug_scan: Path, dest: Path, with_views: bool = False) -> Path:
    out = dest / "018_mug"
    out.mkdir()
    shutil.copy(mug_scan / "fused_pc_clean.npy", out)
    shutil.copytree(mug_scan / "grasps", out / "grasps")
    if with_views:
        for f in mug_scan.glob("0_*"):
            shutil.copy(f, out)
    return out


def test_a_missing_or_bad_grasp_file_is_named(mug_scan: Path, tmp_path: Path) -> None:
    out = _copy_scan(mug_scan, tmp_path)
    (out / "grasps" / "7" / "grasp.npy").unlink()
    with pytest.raises(LoadError, match=r"grasps/7/grasp\.npy: missing"):
        load_taskgrasp_scan(out)
    np.save(out / "grasps" / "7" / "grasp.npy", np.full((4, 4), np.nan))
    with pytest.raises(LoadError, match=r"grasps/7/grasp\.npy: grasp array contains 16 NaN"):
        load_taskgrasp_scan(out)


def test_a_missing_fused_cloud_or_folder_is_named(mug_scan: Path, tmp_path: Path) -> None:
    with pytest.raises(LoadError, match=r"nope: not a TaskGrasp scan folder"):
        load_taskgrasp_scan(tmp_path / "nope")
    out = _copy_scan(mug_scan, tmp_path)
    (out / "fused_pc_clean.npy").unlink()
    with pytest.raises(LoadError, match=r"fused_pc_clean\.npy: missing"):
        load_taskgrasp_scan(out)


def test_a_truncated_fused_cloud_is_refused(mug_scan: Path, tmp_path: Path) -> None:
    out = _copy_scan(mug_scan, tmp_path)
    data = (out / "fused_pc_clean.npy").read_bytes()
    (out / "fused_pc_clean.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(LoadError, match=r"fused_pc_clean\.npy: not a readable NumPy file"):
        load_taskgrasp_scan(out)


def test_a_view_without_its_depth_is_named(mug_scan: Path, tmp_path: Path) -> None:
    out = _copy_scan(mug_scan, tmp_path, with_views=True)
    assert [v.index for v in load_taskgrasp_views(out)] == [0]
    (out / "0_depth.npy").unlink()
    with pytest.raises(LoadError, match=r"0_depth\.npy: missing \(view 0 has 0_color\.png\)"):
        load_taskgrasp_views(out)


def test_a_non_rigid_view_transform_is_refused(mug_scan: Path, tmp_path: Path) -> None:
    out = _copy_scan(mug_scan, tmp_path, with_views=True)
    np.save(out / "0_to_fused.npy", 2 * np.eye(4))
    with pytest.raises(LoadError, match=r"0_to_fused\.npy: .*last row"):
        load_taskgrasp_views(out)
