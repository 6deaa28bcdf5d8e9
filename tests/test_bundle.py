"""grim.memory.bundle: export a selection, import it back, and refuse every kind of bad bundle
without touching the target store."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import shutil
import stat
import struct
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fixtures.memory import make_entry, same_entry, tree_hash

from grim.errors import BundleError
from grim.memory import MemoryStore, export_bundle, import_bundle, read_bundle

Members = list[tuple[str, bytes]]


@pytest.fixture(scope="module")
def source_store(tmp_path_factory) -> MemoryStore:
    """Built once; tests only read it (the conflict test works on a copy)."""
    store = MemoryStore(tmp_path_factory.mktemp("bundle") / "source")
    for i in range(8):
        store.add(make_entry(i, source="human_demo" if i % 2 else "expert_demo"))
    store.correct("mug-00000004", task="pour", provenance="grasp checked by hand")
    return store


@pytest.fixture(scope="module")
def good_bundle(tmp_path_factory, source_store) -> Path:
    out = tmp_path_factory.mktemp("bundle") / "mugs.zip"
    export_bundle(source_store, out, object_name="mug")
    return out


@pytest.fixture
def target(tmp_path) -> MemoryStore:
    store = MemoryStore(tmp_path / "target")
    store.add(make_entry(70))
    return store


def _members(path: Path) -> Members:
    with zipfile.ZipFile(path) as zf:
        return [(i.filename, zf.read(i)) for i in zf.infolist()]


def _zip(members: list[tuple[str | zipfile.ZipInfo, bytes]]) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names on purpose
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, data in members:
                zf.writestr(name, data)
    return buf.getvalue()


def _resealed(members: Members, edit: Callable[[dict], None] | None = None) -> Members:
    """Members with the manifest's checksums recomputed (so only the intended flaw remains)."""
    man = json.loads(dict(members)["manifest.json"])
    for name, data in members:
        if name in man["files"]:
            man["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    if edit:
        edit(man)
    return [("manifest.json", json.dumps(man).encode())] + [
        (n, d) for n, d in members if n != "manifest.json"
    ]


def _replace_npz(members: Members, make_npz: Callable[[bytes], bytes]) -> Members:
    """Replace the first entry's arrays.npz by ``make_npz(old bytes)``, fixing its entry.json
    record and the manifest, so that the array content is the only flaw."""
    first = next(n for n, _ in members if n.endswith("arrays.npz"))
    npz = make_npz(dict(members)[first])
    jname = first.replace("arrays.npz", "entry.json")
    meta = json.loads(dict(members)[jname])
    meta["arrays"].update(sha256=hashlib.sha256(npz).hexdigest(), size=len(npz))
    swap = {first: npz, jname: json.dumps(meta).encode()}
    return _resealed([(n, swap.get(n, d)) for n, d in members])


def _replace_arrays(members: Members, **arrays: np.ndarray) -> Members:
    """The first entry's arrays with some replaced or added (saved by numpy's own savez)."""

    def make(old_npz: bytes) -> bytes:
        with np.load(io.BytesIO(old_npz)) as old:
            merged = {k: old[k] for k in old.files}
        merged.update(arrays)
        buf = io.BytesIO()
        np.savez(buf, **merged)
        return buf.getvalue()

    return _replace_npz(members, make)


def _forged_shape(old_npz: bytes) -> bytes:
    """The npz with 'points' claiming 10^10 rows while holding 64."""
    buf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(old_npz)) as src, zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "points.npy":
                member = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    member, {"descr": "<f4", "fortran_order": False, "shape": (10**10, 3)}
                )
                data = member.getvalue() + bytes(64 * 3 * 4)
            dst.writestr(info.filename, data)
    return buf.getvalue()


def _lie_about_size(data: bytes, member: str, delta: int) -> bytes:
    """Lower the uncompressed size the central directory records for ``member``."""
    buf = bytearray(data)
    pos = buf.find(b"PK\x01\x02")
    while pos != -1:
        name_len = struct.unpack_from("<H", buf, pos + 28)[0]
        name = bytes(buf[pos + 46 : pos + 46 + name_len]).decode()
        if name == member:
            size = struct.unpack_from("<I", buf, pos + 24)[0]
            struct.pack_into("<I", buf, pos + 24, size - delta)
            return bytes(buf)
        pos = buf.find(b"PK\x01\x02", pos + 4)
    raise AssertionError(f"{member} not found")


# ---- export and round trip ---------------------------------------------------------------------


def test_a_filtered_export_imports_into_an_empty_store_unchanged(tmp_path, source_store):
    out = tmp_path / "human.zip"
    manifest = export_bundle(source_store, out, source="human_demo", object_name="knife")
    assert manifest.ids == ("knife-00000001", "knife-00000005")
    assert manifest.counts["entries"] == 2 and manifest.counts["files"] == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    empty = MemoryStore(tmp_path / "empty")
    assert import_bundle(empty, out) == ["knife-00000001", "knife-00000005"]
    for eid in manifest.ids:
        orig, got = source_store.get(eid), empty.get(eid)
        assert same_entry(got, orig, provenance=False)
        assert got.provenance.startswith(orig.provenance + "\n[imported from human.zip")
        assert f"original id {eid}, revision 1" in got.provenance
    assert empty.verify() == []


def test_a_corrected_entry_exports_its_current_revision_and_imports_as_revision_1(
    tmp_path, source_store, good_bundle
):
    empty = MemoryStore(tmp_path / "empty")
    ids = import_bundle(empty, good_bundle.read_bytes(), name="mugs.zip")
    assert ids == ["mug-00000000", "mug-00000004"]
    got, orig = empty.get("mug-00000004"), source_store.get("mug-00000004")
    assert orig.revision == 2 and got.revision == 1
    assert same_entry(got, dataclasses.replace(orig, revision=1), provenance=False)
    assert "grasp checked by hand" in got.provenance and "revision 2" in got.provenance
    assert np.array_equal(got.cloud.features, orig.cloud.features)


def test_export_by_ids_refuses_unknown_ids_and_empty_selections(tmp_path, source_store):
    m = export_bundle(source_store, tmp_path / "two.zip", ids=["pan-00000002", "mug-00000000"])
    assert set(m.ids) == {"pan-00000002", "mug-00000000"}
    with pytest.raises(BundleError, match="no such entries.*ghost"):
        export_bundle(source_store, tmp_path / "x.zip", ids=["ghost", "pan-00000002"])
    with pytest.raises(BundleError, match="nothing to export"):
        export_bundle(source_store, tmp_path / "x.zip", task="juggle")
    with pytest.raises(BundleError, match="does not exist"):
        export_bundle(source_store, tmp_path / "nowhere" / "x.zip")
    assert not (tmp_path / "x.zip").exists()


def test_conflicting_ids_get_new_ids_or_are_skipped_or_refuse_the_import(
    tmp_path, source_store, good_bundle
):
    shutil.copytree(source_store.root, tmp_path / "copy")
    source_store = MemoryStore(tmp_path / "copy", create=False)
    before = tree_hash(source_store.root)
    # the same entries again: on_duplicate="new-id" lets the id rules below decide
    again = {"on_duplicate": "new-id"}
    with pytest.raises(BundleError, match="already in"):
        import_bundle(source_store, good_bundle, on_conflict="error", **again)
    assert tree_hash(source_store.root) == before
    assert import_bundle(source_store, good_bundle, on_conflict="skip", **again) == []
    new = import_bundle(source_store, good_bundle, **again)
    assert len(new) == 2 and not set(new) & {"mug-00000000", "mug-00000004"}
    assert all(i.startswith("mug-") for i in new)
    assert same_entry(
        source_store.get(new[0]),
        dataclasses.replace(source_store.get("mug-00000000"), id=new[0]),
        provenance=False,
    )
    assert source_store.verify() == []


def test_a_bundle_imported_twice_is_refused_or_skipped_not_duplicated(tmp_path, good_bundle):
    store = MemoryStore(tmp_path / "m")
    first = import_bundle(store, good_bundle)
    before = tree_hash(store.root)
    with pytest.raises(BundleError, match=r"2 of its 2 entries are already in the memory"):
        import_bundle(store, good_bundle)
    assert tree_hash(store.root) == before
    assert import_bundle(store, good_bundle, on_duplicate="skip") == []
    assert tree_hash(store.root) == before
    assert len(import_bundle(store, good_bundle, on_duplicate="new-id")) == 2
    assert len(store) == 2 * len(first)


def test_a_bundle_of_another_backbone_is_refused_unless_allowed(tmp_path):
    store = MemoryStore(tmp_path / "m")
    for i in range(2):
        store.add(make_entry(i, feature_model="efficientnet-lite0"))
    other = MemoryStore(tmp_path / "other")
    for i in range(3):  # the majority, were it imported: it would switch the index
        other.add(make_entry(10 + i, feature_model="dinov2-s"))
    export_bundle(other, tmp_path / "dino.zip")
    before = tree_hash(store.root)
    with pytest.raises(
        BundleError,
        match=r"3 of its 3 entries carry features of 'dinov2-s'.*"
        r"index uses 'efficientnet-lite0'",
    ):
        import_bundle(store, tmp_path / "dino.zip")
    assert tree_hash(store.root) == before and store.index().feature_model == "efficientnet-lite0"
    import_bundle(store, tmp_path / "dino.zip", allow_backbone_change=True)
    assert len(store) == 5 and store.index().feature_model == "dinov2-s"


def test_read_bundle_validates_without_writing(good_bundle):
    b = read_bundle(good_bundle)
    assert b.manifest.ids == ("mug-00000000", "mug-00000004")
    assert [e.id for e in b.entries] == list(b.manifest.ids)


# ---- refusals ----------------------------------------------------------------------------------


def _symlink_member(members: Members) -> list[tuple[str | zipfile.ZipInfo, bytes]]:
    link = zipfile.ZipInfo("entries/mug-00000000/link")
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    return [*members, (link, b"../../../etc/passwd")]


def _tamper(members: Members) -> Members:
    out = []
    for name, data in members:
        if name.endswith("entry.json") and not any(n.endswith("entry.json") for n, _ in out):
            data = data.replace(b'"pour"', b'"stab"')
        out.append((name, data))
    return out


def _task_of_first_entry(members: Members, task_json: bytes) -> Members:
    """The first entry's task replaced by ``task_json`` (a JSON string), checksums resealed."""
    out, done = [], False
    for name, data in members:
        if name.endswith("entry.json") and not done:
            data, done = data.replace(b'"pour"', task_json, 1), True
        out.append((name, data))
    return _resealed(out)


def _bomb(members: Members) -> Members:
    return _resealed(
        [*members, ("entries/mug-00000000/padding.bin", bytes(20 * 1024 * 1024))],
        lambda m: m["entries"][0].update(arrays="entries/mug-00000000/padding.bin"),
    )


BAD: dict[str, tuple[Callable[[Members, bytes], bytes], str, dict]] = {
    "empty file": (lambda m, z: b"", "is empty", {}),
    "not a zip": (lambda m, z: b"GRIM memory, honest\n" * 50, "not a zip file", {}),
    "truncated zip": (lambda m, z: z[: len(z) * 2 // 3], "truncated", {}),
    "zip-slip member": (lambda m, z: _zip([*m, ("../evil", b"x")]), "path traversal", {}),
    "deep zip-slip member": (
        lambda m, z: _zip([*m, ("entries/../../evil", b"x")]),
        "path traversal",
        {},
    ),
    "absolute path": (lambda m, z: _zip([*m, ("/tmp/evil", b"x")]), "absolute paths", {}),
    "windows path": (lambda m, z: _zip([*m, ("entries\\evil", b"x")]), "backslash", {}),
    "symlink member": (lambda m, z: _zip(_symlink_member(m)), "symbolic link", {}),
    "duplicate names": (lambda m, z: _zip([*m, m[1]]), "duplicate member name", {}),
    "tampered checksum": (lambda m, z: _zip(_tamper(m)), "checksum mismatch", {}),
    "member over the size limit": (
        lambda m, z: z,
        "over the limit of 2000",
        {"max_member_bytes": 2000},
    ),
    "zip bomb member": (lambda m, z: _zip(_bomb(m)), "over the limit", {"max_member_bytes": 2**20}),
    "bundle over the total limit": (lambda m, z: z, "over the limit", {"max_total_bytes": 4000}),
    "header lies about the size": (
        lambda m, z: _lie_about_size(z, "entries/mug-00000000/entry.json", 40),
        "corrupt",
        {},
    ),
    "unknown schema version": (
        lambda m, z: _zip(_resealed(m, lambda man: man.update(version=2))),
        "unknown bundle schema version 2",
        {},
    ),
    "not a grim bundle": (
        lambda m, z: _zip(_resealed(m, lambda man: man.update(schema="something-else"))),
        "not a grim memory bundle",
        {},
    ),
    "no manifest": (lambda m, z: _zip(m[1:]), "no manifest.json", {}),
    "manifest nested 100k deep": (
        lambda m, z: _zip([("manifest.json", b"[" * 100_000 + b"]" * 100_000), *m[1:]]),
        "nested too deeply",
        {},
    ),
    "task with a NUL": (
        lambda m, z: _zip(_task_of_first_entry(m, b'"pour\\u0000"')),
        "task: control character",
        {},
    ),
    "task with a lone surrogate": (
        lambda m, z: _zip(_task_of_first_entry(m, b'"pour\\ud800"')),
        "task: not valid text",
        {},
    ),
    "task of 4M characters": (
        lambda m, z: _zip(_task_of_first_entry(m, b'"' + b"x" * 4_000_000 + b'"')),
        "task: 4,000,000 characters",
        {},
    ),
    "unlisted member": (
        lambda m, z: _zip([*m, ("entries/extra.txt", b"hi")]),
        "not listed in the manifest",
        {},
    ),
    "pickled object array": (
        lambda m, z: _zip(_replace_arrays(m, points=np.array([{"rm": "-rf"}], dtype=object))),
        "pickled",
        {},
    ),
    "NaN points": (
        lambda m, z: _zip(_replace_arrays(m, points=np.full((64, 3), np.nan, np.float32))),
        "non-finite",
        {},
    ),
    "forged array shape": (
        lambda m, z: _zip(_replace_npz(m, _forged_shape)),
        r"declares shape \(10000000000, 3\)",
        {},
    ),
    "unexpected array": (
        lambda m, z: _zip(_replace_arrays(m, payload=np.zeros(3))),
        "unexpected array 'payload'",
        {},
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_bundle_is_refused_with_a_clear_message_and_the_store_unchanged(
    tmp_path, good_bundle, target, case
):
    make, message, limits = BAD[case]
    data = make(_members(good_bundle), good_bundle.read_bytes())
    bad = tmp_path / "bad.zip"
    bad.write_bytes(data)
    before = tree_hash(target.root)
    with pytest.raises(BundleError, match=message):
        import_bundle(target, bad, **limits)
    with pytest.raises(BundleError, match=message):
        import_bundle(target, data, **limits)
    assert tree_hash(target.root) == before
    assert target.ids() == ["pan-00000070"] and target.verify() == []


def test_the_unmodified_bundle_passes_the_same_checks(tmp_path, good_bundle, target):
    # the refusal cases above differ from this bundle only by their flaw
    resealed = _zip(_resealed(_members(good_bundle)))
    assert len(import_bundle(target, resealed)) == 2
    assert target.verify() == []
