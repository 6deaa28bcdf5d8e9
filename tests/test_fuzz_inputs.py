"""Fuzzing the loaders and the bundle reader (issue 12): random bytes and mutated valid files
never crash (only a :class:`~grim.errors.GrimError` may come out), never allocate more than a
bound, and a refused bundle never changes the store.

Hypothesis runs derandomized (the same examples every run: CI must not depend on luck); each
example is also bounded in time by pytest-timeout.
"""

from __future__ import annotations

import io
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from fixtures.memory import make_entry, tree_hash
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grim.errors import GrimError
from grim.io import load_cloud_bytes, save_cloud
from grim.memory import MemoryStore, export_bundle, import_bundle, read_bundle
from grim.types import FeatureCloud

FUZZ = settings(
    derandomize=True,
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
PEAK_BYTES = 256 * 2**20
"""The most Python/NumPy memory one fuzzed input may make a loader allocate."""


def _valid_files(tmp: Path) -> dict[str, bytes]:
    """One small valid cloud in every format the loaders read."""
    rng = np.random.default_rng(0)
    cloud = FeatureCloud(
        rng.normal(scale=0.05, size=(40, 3)),
        colors=rng.integers(0, 256, size=(40, 3), dtype=np.uint8),
    )
    out = {}
    for suffix in (".ply", ".npz"):
        path = tmp / f"c{suffix}"
        save_cloud(path, cloud)
        out[suffix] = path.read_bytes()
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    for kind, ascii_ in ((".pcd", False), (".ascii.pcd", True)):
        o3d.io.write_point_cloud(str(tmp / "c.pcd"), pcd, write_ascii=ascii_)
        out[kind] = (tmp / "c.pcd").read_bytes()
    buf = io.BytesIO()
    np.save(buf, np.hstack([cloud.points, cloud.colors]).astype(np.float64))
    out[".npy"] = buf.getvalue()
    ascii_ply = ["ply", "format ascii 1.0", "element vertex 40", "property float x",
                 "property float y", "property float z", "end_header"]  # fmt: skip
    ascii_ply += [" ".join(f"{v:.5f}" for v in p) for p in cloud.points]
    out[".ascii.ply"] = ("\n".join(ascii_ply) + "\n").encode()
    return out


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory) -> dict[str, bytes]:
    return _valid_files(tmp_path_factory.mktemp("fuzz"))


def _mutate(data: bytes, edits: list[tuple[int, int]], cut: int | None) -> bytes:
    buf = bytearray(data)
    for pos, val in edits:
        buf[pos % len(buf)] = val
    if cut is not None:
        buf = buf[: cut % (len(buf) + 1)]
    return bytes(buf)


def _load_bounded(data: bytes, filename: str) -> None:
    """Load; only a GrimError may come out, and the peak allocation stays under the bound."""
    tracemalloc.start()
    try:
        load_cloud_bytes(data, filename)
    except GrimError:
        pass
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < PEAK_BYTES, f"{filename}: {peak / 2**20:.0f} MiB allocated"


EDITS = st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=8)
CUT = st.none() | st.integers(0, 1 << 20)


@pytest.mark.parametrize("kind", [".ply", ".ascii.ply", ".pcd", ".ascii.pcd", ".npz", ".npy"])
@FUZZ
@given(edits=EDITS, cut=CUT)
def test_mutated_cloud_files_load_or_give_a_grim_error(valid_files, kind, edits, cut):
    suffix = kind.replace(".ascii", "")
    _load_bounded(_mutate(valid_files[kind], edits, cut), f"fuzz{suffix}")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npz", ".npy"])
@FUZZ
@given(data=st.binary(max_size=4096))
def test_random_bytes_load_or_give_a_grim_error(suffix, data):
    _load_bounded(data, f"random{suffix}")


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@FUZZ
@given(n=st.integers(10**6, 10**12), fmt=st.sampled_from(["ascii", "binary_little_endian"]))
def test_declared_counts_far_beyond_the_file_are_refused_without_allocating(suffix, n, fmt):
    if suffix == ".ply":
        head = f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\n"
        head += "property float y\nproperty float z\nend_header\n"
    else:
        data_kind = "ascii" if fmt == "ascii" else "binary"
        head = (
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_kind}\n"
        )
    _load_bounded(head.encode() + b"\x00" * 1200, f"big{suffix}")


@pytest.fixture(scope="module")
def bundle_bytes(tmp_path_factory) -> bytes:
    store = MemoryStore(tmp_path_factory.mktemp("fuzzsrc") / "m")
    for i in range(2):
        store.add(make_entry(i, n_points=24))
    out = tmp_path_factory.mktemp("fuzzb") / "b.zip"
    export_bundle(store, out)
    return out.read_bytes()


@FUZZ
@given(edits=EDITS, cut=CUT)
def test_mutated_bundles_are_refused_cleanly_and_never_change_the_store(
    tmp_path, bundle_bytes, edits, cut
):
    data = _mutate(bundle_bytes, edits, cut)
    root = tmp_path / "target"
    store = MemoryStore(root)
    if not store.ids():
        store.add(make_entry(70))
    before = tree_hash(root)
    tracemalloc.start()
    try:
        read_bundle(data)
        ids = import_bundle(store, data, on_duplicate="new-id")
        assert len(ids) == 2  # a mutation that still validates imports whole
        assert store.verify() == []
        for eid in ids:
            store.delete(eid)  # keep the next example's store as it was (trash aside)
    except GrimError:
        assert tree_hash(root) == before
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < PEAK_BYTES
