"""grim.io.grasps: grasp files in the four conventions round-trip (real TaskGrasp, ACRONYM and
graspnet-layout grasps included) and bad files are refused with a message naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from grim.errors import InputError, LoadError
from grim.gripper import DEFAULT_GRIPPER, acronym_to_internal
from grim.io import GRASP_FORMATS, grasps_to_format, load_grasps, save_grasps
from grim.types import GraspSet


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def _grasps(rng: np.random.Generator, n: int = 12) -> GraspSet:
    return GraspSet(
        _rotations(rng, n),
        rng.normal(size=(n, 3)) * 0.1,
        rng.random(n) * 0.08,
        {"score": rng.random(n)},
    )


# ---- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", GRASP_FORMATS)
def test_npy_round_trip_in_every_format_keeps_the_poses(tmp_path: Path, rng, fmt) -> None:
    grasps = _grasps(rng)
    save_grasps(tmp_path / "g.npy", grasps, fmt)
    back = load_grasps(tmp_path / "g.npy", fmt)
    np.testing.assert_allclose(back.poses(), grasps.poses(), atol=1e-12)
    if fmt == "graspnet":  # rows carry the width and the named columns
        np.testing.assert_array_equal(back.widths, grasps.widths)
        np.testing.assert_array_equal(back.fields["score"], grasps.fields["score"])
    else:  # a 4x4 carries no width
        np.testing.assert_array_equal(back.widths, DEFAULT_GRIPPER.max_width)


def test_internal_npz_keeps_widths_and_every_field(tmp_path: Path, rng) -> None:
    grasps = _grasps(rng).with_fields(s_geo=rng.random(12))
    save_grasps(tmp_path / "g.npz", grasps, "internal")
    back = load_grasps(tmp_path / "g.npz", "internal")
    np.testing.assert_array_equal(back.rotations, grasps.rotations)
    np.testing.assert_array_equal(back.translations, grasps.translations)
    np.testing.assert_array_equal(back.widths, grasps.widths)
    assert set(back.fields) == {"score", "s_geo"}
    np.testing.assert_array_equal(back.fields["s_geo"], grasps.fields["s_geo"])


def test_npz_with_poses_reads_in_any_4x4_convention(tmp_path: Path, rng) -> None:
    grasps = _grasps(rng, 5)
    np.savez(tmp_path / "p.npz", poses=grasps_to_format(grasps, "acronym"), widths=grasps.widths)
    back = load_grasps(tmp_path / "p.npz", "acronym")
    np.testing.assert_allclose(back.poses(), grasps.poses(), atol=1e-12)
    np.testing.assert_array_equal(back.widths, grasps.widths)


def test_one_4x4_pose_and_one_graspnet_row_load_as_one_grasp(tmp_path: Path, rng) -> None:
    g = _grasps(rng, 1)
    np.save(tmp_path / "one.npy", grasps_to_format(g, "taskgrasp")[0])
    assert len(load_grasps(tmp_path / "one.npy", "taskgrasp")) == 1
    np.save(tmp_path / "row.npy", grasps_to_format(g, "graspnet")[0])
    assert len(load_grasps(tmp_path / "row.npy", "graspnet")) == 1


def test_graspnet_rows_without_fields_get_graspnet_defaults(rng) -> None:
    g = GraspSet(_rotations(rng, 3), np.zeros((3, 3)), np.full(3, 0.05))
    rows = grasps_to_format(g, "graspnet")
    assert rows.shape == (3, 17)
    np.testing.assert_array_equal(rows[:, [0, 1, 2, 3, 16]], [[0.0, 0.05, 0.02, 0.02, -1.0]] * 3)


# ---- real data -------------------------------------------------------------------------------


def test_real_annotated_grasps_round_trip_taskgrasp_internal_taskgrasp_exactly(
    mug_scan: Path, tmp_path: Path
) -> None:
    files = sorted((mug_scan / "grasps").glob("*/grasp.npy"), key=lambda p: int(p.parent.name))
    assert len(files) == 25
    for f in files:
        internal = load_grasps(f, "taskgrasp")
        save_grasps(tmp_path / "back.npy", internal, "taskgrasp")
        np.testing.assert_array_equal(np.load(tmp_path / "back.npy")[0], np.load(f))
        np.testing.assert_array_equal(grasps_to_format(internal, "taskgrasp")[0], np.load(f))


def test_real_acronym_transforms_round_trip_acronym_internal_acronym(
    shared_data: Path, tmp_path: Path
) -> None:
    h5py = pytest.importorskip("h5py")
    (h5,) = (shared_data / "acronym").glob("Mug_*.h5")
    with h5py.File(h5, "r") as f:
        transforms = np.asarray(f["grasps/transforms"])
    np.save(tmp_path / "acronym.npy", transforms)
    internal = load_grasps(tmp_path / "acronym.npy", "acronym")
    assert len(internal) == 2000
    np.testing.assert_allclose(internal.poses(), acronym_to_internal(transforms), atol=0)
    np.testing.assert_allclose(grasps_to_format(internal, "acronym"), transforms, atol=1e-12)
    save_grasps(tmp_path / "again.npy", internal, "acronym")
    np.testing.assert_allclose(np.load(tmp_path / "again.npy"), transforms, atol=1e-12)


def test_graspnet_rows_built_from_real_grasps_round_trip_exactly(
    mug_scan: Path, tmp_path: Path, rng
) -> None:
    poses = np.load(mug_scan / "fused_grasps_clean.npy")
    n = len(poses)
    rows = np.zeros((n, 17))
    rows[:, 0] = rng.random(n)  # score
    rows[:, 1] = rng.uniform(0.01, 0.1, n)  # width
    rows[:, 2] = 0.02  # height
    rows[:, 3] = rng.choice([0.01, 0.02, 0.03, 0.04], n)  # depth
    rows[:, 4:13] = poses[:, :3, :3].reshape(n, 9)
    rows[:, 13:16] = poses[:, :3, 3]
    rows[:, 16] = 18.0  # object id
    np.save(tmp_path / "rows.npy", rows)
    g = load_grasps(tmp_path / "rows.npy", "graspnet")
    assert set(g.fields) == {"score", "height", "depth", "object_id"}
    np.testing.assert_array_equal(g.rotations, poses[:, :3, :3])
    np.testing.assert_array_equal(grasps_to_format(g, "graspnet"), rows)
    save_grasps(tmp_path / "back.npy", g, "graspnet")
    np.testing.assert_array_equal(np.load(tmp_path / "back.npy"), rows)


# ---- bad input -------------------------------------------------------------------------------


def test_unknown_format_lists_the_choices(tmp_path: Path) -> None:
    np.save(tmp_path / "g.npy", np.eye(4))
    with pytest.raises(
        InputError, match="'gpd' is not one of internal, taskgrasp, graspnet, acronym"
    ):
        load_grasps(tmp_path / "g.npy", "gpd")  # type: ignore[arg-type]


def test_4x4_poses_read_as_graspnet_suggest_a_4x4_format(tmp_path: Path) -> None:
    np.save(tmp_path / "p.npy", np.stack([np.eye(4)] * 2))
    with pytest.raises(LoadError, match=r"p\.npy: graspnet grasps must have shape .* 4x4 poses"):
        load_grasps(tmp_path / "p.npy", "graspnet")


def test_graspnet_rows_read_as_4x4_suggest_graspnet(tmp_path: Path) -> None:
    np.save(tmp_path / "r.npy", np.zeros((3, 17)))
    with pytest.raises(LoadError, match=r"r\.npy: internal grasps .* use format graspnet"):
        load_grasps(tmp_path / "r.npy", "internal")


@pytest.mark.parametrize(
    ("arr", "pattern"),
    [
        (np.zeros((0, 4, 4)), r"g\.npy: grasp array is empty"),
        (np.zeros((2, 3, 3)), r"g\.npy: taskgrasp grasps must have shape \(4, 4\) or \(N, 4, 4\)"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), r"g\.npy: taskgrasp poses: 1 matrices are not proper"),
        (2 * np.eye(4), r"g\.npy: pose 0 is not a rigid transform"),
        (np.full((4, 4), np.nan), r"g\.npy: grasp array contains 16 NaN values"),
        (np.array([["x"] * 4] * 4), r"g\.npy: grasp array has dtype <U1"),
    ],
    ids=["empty", "3x3", "reflection", "last-row", "nan", "strings"],
)
def test_bad_grasp_arrays_are_refused_by_name(tmp_path: Path, arr, pattern) -> None:
    np.save(tmp_path / "g.npy", arr)
    with pytest.raises(LoadError, match=pattern):
        load_grasps(tmp_path / "g.npy", "taskgrasp")


def test_negative_graspnet_width_is_refused(tmp_path: Path) -> None:
    row = np.concatenate([[0.5, -0.01, 0.02, 0.02], np.eye(3).reshape(9), [0, 0, 0], [0]])
    np.save(tmp_path / "w.npy", row)
    with pytest.raises(LoadError, match=r"w\.npy: widths: must be non-negative"):
        load_grasps(tmp_path / "w.npy", "graspnet")


def test_pickled_and_truncated_grasp_files_are_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "obj.npy", np.array([None, {"pose": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(LoadError, match=r"obj\.npy: holds a pickled"):
        load_grasps(tmp_path / "obj.npy", "internal")
    np.save(tmp_path / "cut.npy", np.stack([np.eye(4)] * 50))
    data = (tmp_path / "cut.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(LoadError, match=r"cut\.npy: not a readable NumPy file, truncated"):
        load_grasps(tmp_path / "cut.npy", "internal")


def test_npz_missing_keys_are_listed(tmp_path: Path) -> None:
    np.savez(tmp_path / "g.npz", rotations=np.eye(3)[None], widths=np.ones(1))
    with pytest.raises(
        LoadError, match=r"g\.npz: missing key 'translations' \(has: rotations, widths\)"
    ):
        load_grasps(tmp_path / "g.npz", "internal")
    with pytest.raises(LoadError, match=r"g\.npz: a \.npz in format 'acronym' needs key 'poses'"):
        load_grasps(tmp_path / "g.npz", "acronym")


def test_unknown_suffix_lists_the_supported_ones(tmp_path: Path) -> None:
    (tmp_path / "g.json").write_text("[]")
    with pytest.raises(LoadError, match=r"g\.json: .*\(supported: \.npy, \.npz, \.h5, \.hdf5\)"):
        load_grasps(tmp_path / "g.json", "internal")


def test_saving_refuses_empty_sets_and_npz_outside_internal(tmp_path: Path, rng) -> None:
    with pytest.raises(InputError, match="empty grasp set"):
        save_grasps(tmp_path / "e.npy", GraspSet.empty(), "internal")
    with pytest.raises(InputError, match="internal-format only"):
        save_grasps(tmp_path / "a.npz", _grasps(rng), "acronym")
    assert not any(tmp_path.iterdir())
