"""grim.io.grasps on ACRONYM's own .h5: the real file reads into the same internal grasps as its
transforms saved as .npy/.npz, with its success labels and mesh scale; bad files (not HDF5,
missing or misshapen datasets, absurd declared sizes, links out of the file, no h5py) are one
LoadError that names the file and the expected dataset, never the file's own text."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from grim.errors import LoadError
from grim.gripper import acronym_to_internal
from grim.io import MAX_POINTS, load_acronym_h5, load_grasps, save_grasps
from grim.io.grasps import ACRONYM_SCALE, ACRONYM_SUCCESS, ACRONYM_TRANSFORMS
from grim.types import GraspSet
from grim_studio.cli import main

h5py = pytest.importorskip("h5py")


@pytest.fixture(scope="module")
def acronym_h5(shared_data: Path) -> Path:
    (h5,) = (shared_data / "acronym").glob("Mug_*.h5")
    return h5


def _write(path: Path, datasets: dict[str, object]) -> Path:
    with h5py.File(path, "w") as f:
        for key, val in datasets.items():
            f.create_dataset(key, data=val)
    return path


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = q
    out[:, :3, 3] = rng.normal(size=(n, 3)) * 0.1
    return out


# ---- the real file ---------------------------------------------------------------------------


@pytest.mark.realdata
def test_real_h5_reads_the_same_grasps_as_its_transforms_saved_as_npy_and_npz(
    acronym_h5: Path, tmp_path: Path
) -> None:
    with h5py.File(acronym_h5, "r") as f:
        transforms = np.asarray(f[ACRONYM_TRANSFORMS])
        labels = np.asarray(f[ACRONYM_SUCCESS])
        scale = float(f[ACRONYM_SCALE][()])
    np.save(tmp_path / "t.npy", transforms)
    np.savez(tmp_path / "t.npz", poses=transforms)
    from_npy = load_grasps(tmp_path / "t.npy", "acronym")
    from_npz = load_grasps(tmp_path / "t.npz", "acronym")
    from_h5 = load_grasps(acronym_h5, "acronym")
    assert len(from_h5) == len(transforms)
    np.testing.assert_array_equal(from_h5.poses(), from_npy.poses())
    np.testing.assert_array_equal(from_h5.poses(), from_npz.poses())
    np.testing.assert_array_equal(from_h5.widths, from_npy.widths)
    np.testing.assert_allclose(from_h5.poses(), acronym_to_internal(transforms), atol=0)
    # the success labels come through, as a field and as the record's bool array
    np.testing.assert_array_equal(from_h5.fields["success"], (labels == 1).astype(float))
    record = load_acronym_h5(acronym_h5)
    assert record.success is not None and record.success.dtype == bool
    np.testing.assert_array_equal(record.success, labels == 1)
    assert 0 < record.success.sum() < len(labels)  # real labels: some held, some did not
    assert record.object_scale == scale
    np.testing.assert_array_equal(record.grasps.poses(), from_h5.poses())


@pytest.mark.realdata
def test_a_truncated_real_h5_is_one_load_error(acronym_h5: Path, tmp_path: Path) -> None:
    data = acronym_h5.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LoadError, match=r"cut\.h5: not a readable"):
        load_grasps(cut, "acronym")


@pytest.mark.realdata
def test_memory_add_takes_one_grasp_from_an_acronym_h5(acronym_h5: Path, tmp_path: Path) -> None:
    """The CLI's grasp readers take .h5 too (here `memory add`, which needs exactly one)."""
    with h5py.File(acronym_h5, "r") as f:
        one = np.asarray(f[ACRONYM_TRANSFORMS][:1])
    h5 = _write(tmp_path / "one.h5", {ACRONYM_TRANSFORMS: one, ACRONYM_SUCCESS: [1]})
    rng = np.random.default_rng(0)
    np.save(tmp_path / "cloud.npy", rng.normal(size=(500, 3)) * 0.05)
    args = [
        "memory",
        "add",
        "--memory",
        str(tmp_path / "mem"),
        "--cloud",
        str(tmp_path / "cloud.npy"),
    ]
    args += ["--grasp", str(h5), "--task", "pour", "--object", "mug", "--no-features"]
    res = CliRunner().invoke(main, [*args, "--grasp-format", "acronym"])
    assert res.exit_code == 0, res.output
    bad = CliRunner().invoke(main, [*args, "--grasp-format", "internal"])
    assert bad.exit_code == 1 and "Error:" in bad.output and "format acronym" in bad.output


# ---- written files: what is read, what is refused --------------------------------------------


def test_labels_and_scale_are_optional_and_read_when_present(tmp_path: Path, rng) -> None:
    poses = _poses(rng, 7)
    bare = load_acronym_h5(_write(tmp_path / "bare.h5", {ACRONYM_TRANSFORMS: poses}))
    assert (
        bare.success is None and bare.object_scale is None and "success" not in bare.grasps.fields
    )
    np.testing.assert_allclose(bare.grasps.poses(), acronym_to_internal(poses), atol=0)
    labels = np.array([1, 0, 1, 1, 0, 0, 1])
    full = load_acronym_h5(
        _write(
            tmp_path / "full.h5",
            {ACRONYM_TRANSFORMS: poses, ACRONYM_SUCCESS: labels, ACRONYM_SCALE: 0.25},
        )
    )
    np.testing.assert_array_equal(full.success, labels == 1)
    assert full.object_scale == 0.25


@pytest.mark.parametrize(
    ("datasets", "expected"),
    [
        ({"other/thing": np.zeros(3)}, r"no dataset 'grasps/transforms'"),
        ({"grasps/transforms/inner": np.zeros((2, 4, 4))}, r"must be a dataset, not a group"),
        (
            {ACRONYM_TRANSFORMS: np.zeros((3, 3, 4))},
            r"must have shape \(N, 4, 4\), got \(3, 3, 4\)",
        ),
        ({ACRONYM_TRANSFORMS: np.zeros((4, 4))}, r"must have shape \(N, 4, 4\)"),
        ({ACRONYM_TRANSFORMS: np.full((2, 4, 4), np.nan)}, r"NaN"),
        ({ACRONYM_TRANSFORMS: np.ones((2, 4, 4))}, r"not a rigid transform|rotation"),
        ({ACRONYM_TRANSFORMS: np.zeros((0, 4, 4))}, r"is empty"),
        ({ACRONYM_TRANSFORMS: np.array([b"a", b"b"])}, r"expected numbers"),
        ({"grasps": np.zeros(3)}, r"'grasps' must be a group"),
    ],
)
def test_bad_contents_are_one_load_error_naming_the_dataset(
    tmp_path: Path, datasets: dict, expected: str
) -> None:
    path = _write(tmp_path / "bad.h5", datasets)
    with pytest.raises(LoadError, match=r"bad\.h5: .*" + expected):
        load_grasps(path, "acronym")


def test_labels_of_the_wrong_length_or_a_bad_scale_are_refused(tmp_path: Path, rng) -> None:
    poses = _poses(rng, 5)
    short = _write(tmp_path / "a.h5", {ACRONYM_TRANSFORMS: poses, ACRONYM_SUCCESS: [1, 0]})
    with pytest.raises(
        LoadError, match=r"'grasps/qualities/flex/object_in_gripper' must have shape \(5\)"
    ):
        load_grasps(short, "acronym")
    neg = _write(tmp_path / "b.h5", {ACRONYM_TRANSFORMS: poses, ACRONYM_SCALE: -1.0})
    with pytest.raises(LoadError, match=r"'object/scale' must be positive"):
        load_acronym_h5(neg)


def test_absurd_declared_sizes_are_refused_before_anything_is_read(tmp_path: Path) -> None:
    """A few-kB file can declare 10^9 grasps (HDF5 allocates on write): refused from the shape."""
    path = tmp_path / "huge.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset(ACRONYM_TRANSFORMS, shape=(10**9, 4, 4), dtype="f8")
    assert path.stat().st_size < 100_000
    with pytest.raises(LoadError, match=rf"declares 1,000,000,000 rows, over the {MAX_POINTS:,}"):
        load_grasps(path, "acronym")
    wide = tmp_path / "wide.h5"
    with h5py.File(wide, "w") as f:
        f.create_dataset(ACRONYM_TRANSFORMS, shape=(10, 4, 4), dtype="f8")
        f.create_dataset(ACRONYM_SUCCESS, shape=(10,), dtype="S1000000000")
    with pytest.raises(LoadError, match=r"expected numbers"):
        load_grasps(wide, "acronym")


def test_links_out_of_the_file_are_not_followed(tmp_path: Path, rng) -> None:
    other = _write(tmp_path / "other.h5", {ACRONYM_TRANSFORMS: _poses(rng, 3)})
    path = tmp_path / "linked.h5"
    with h5py.File(path, "w") as f:
        f["grasps/transforms"] = h5py.ExternalLink(str(other), "/grasps/transforms")
    with pytest.raises(LoadError, match=r"is a link to elsewhere"):
        load_grasps(path, "acronym")
    raw = tmp_path / "raw.bin"
    raw.write_bytes(np.eye(4)[None].repeat(3, axis=0).tobytes())
    ext = tmp_path / "external.h5"
    with h5py.File(ext, "w") as f:
        f.create_dataset(
            ACRONYM_TRANSFORMS, shape=(3, 4, 4), dtype="<f8", external=[(str(raw), 0, 384)]
        )
    with pytest.raises(LoadError, match=r"keeps its data in other files"):
        load_grasps(ext, "acronym")


@pytest.mark.parametrize(
    ("content", "expected"),
    [(b"", r"empty"), (b"SECRET-MARKER not hdf5 at all\n" * 10, r"not a readable HDF5 file")],
)
def test_a_file_that_is_not_hdf5_is_one_load_error(
    tmp_path: Path, content: bytes, expected: str
) -> None:
    path = tmp_path / "fake.h5"
    path.write_bytes(content)
    with pytest.raises(LoadError, match=expected) as info:
        load_grasps(path, "acronym")
    assert "SECRET-MARKER" not in str(info.value)


def test_messages_never_quote_the_files_own_names(tmp_path: Path) -> None:
    path = _write(tmp_path / "named.h5", {"SECRET-MARKER/data": np.zeros((2, 4, 4))})
    with pytest.raises(LoadError) as info:
        load_grasps(path, "acronym")
    assert "SECRET-MARKER" not in str(info.value)
    assert "grasps/transforms" in str(info.value)


def test_h5_is_read_only_as_acronym_and_never_written(tmp_path: Path, rng) -> None:
    path = _write(tmp_path / "g.h5", {ACRONYM_TRANSFORMS: _poses(rng, 2)})
    with pytest.raises(LoadError, match=r"g\.h5: .*use format acronym"):
        load_grasps(path, "internal")
    grasps = GraspSet.from_poses(_poses(rng, 2))
    with pytest.raises(LoadError, match=r"cannot write grasps with '\.h5'"):
        save_grasps(tmp_path / "out.h5", grasps, "acronym")
    assert not (tmp_path / "out.h5").exists()


def test_without_h5py_the_error_names_the_extra(tmp_path: Path, rng, monkeypatch) -> None:
    path = _write(tmp_path / "g.h5", {ACRONYM_TRANSFORMS: _poses(rng, 2)})
    monkeypatch.setitem(sys.modules, "h5py", None)  # what `import h5py` meets when not installed
    with pytest.raises(
        LoadError, match=r"g\.h5: .*needs h5py: pip install 'grim-studio\[acronym\]'"
    ):
        load_grasps(path, "acronym")
