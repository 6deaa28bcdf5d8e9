"""Memory bundles: a selection of entries in one ``.zip`` to share, and a strict importer.

Bundle layout (schema ``grim-memory-bundle``, version 1)::

    manifest.json               schema, version, created, grim_version, counts, the entries
                                (id, object_name, task, source, revision, member names) and
                                every other member's sha256 and size
    entries/<id>/entry.json     the entry's current revision (same document as the store's
                                rev-<n>.json, arrays file "arrays.npz")
    entries/<id>/arrays.npz     its arrays (numbers only)

Import validates *everything* before it writes anything: the zip itself, every member name (no
``..``, no absolute path, no backslash, no duplicates), every member type (regular files only:
links and devices are refused by their mode bits), encryption and compression method, every
member size (the header against ``max_member_bytes`` and the sum against ``max_total_bytes``,
and again while reading, so a zip bomb cannot expand past the limit), the manifest schema and
version, that the members are exactly those the manifest lists, every sha256 and size, and that
each entry decodes (``allow_pickle=False``) into a valid :class:`~grim.types.MemoryEntry`. Only
then are the entries written, all-or-nothing, through :meth:`MemoryStore.add_many` (assembled in
the store's ``staging/`` and moved in under the lock). A refusal raises
:class:`~grim.errors.BundleError` and leaves the store byte-for-byte unchanged.

Imported entries keep their original ``source`` (it says how the data was made, which is what
users filter on) and ``created`` time; the import is recorded by a line appended to their
``provenance`` (bundle name, import time, original id and revision). They start at revision 1 in
the target store: a bundle carries current revisions only.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import secrets
import stat
import struct
import zipfile
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from grim._atomic import fsync_dir as _fsync_dir
from grim._atomic import write_synced as _write_synced
from grim._version import __version__
from grim.errors import BundleError, InputError, MemoryStoreError
from grim.memory._codec import decode_entry, dumps_meta, encode_entry, loads_json, sha256_hex
from grim.memory.store import ON_CONFLICT, MemoryStore, OnConflict
from grim.types import SOURCES, MemoryEntry, check_entry_id, utc_now

ON_DUPLICATE = ("refuse", "skip", "new-id")
"""What :func:`import_bundle` does with an entry identical to one the store holds (same object,
task, grasp and cloud): refuse the bundle (default), leave it out, or add it again."""

BUNDLE_SCHEMA = "grim-memory-bundle"
BUNDLE_VERSION = 1
MANIFEST = "manifest.json"
MiB = 1024 * 1024
DEFAULT_MAX_MEMBER_BYTES = 64 * MiB
DEFAULT_MAX_TOTAL_BYTES = 512 * MiB
_CHUNK = 1 << 20


@dataclass(frozen=True)
class BundleFile:
    """One member of a bundle as the manifest records it.

    Attributes:
        sha256: hex digest of the member's bytes.
        size: its size in bytes (uncompressed).
    """

    sha256: str
    size: int


@dataclass(frozen=True)
class BundleEntryInfo:
    """One entry of a bundle as the manifest lists it.

    Attributes:
        id: the entry id in the exporting store.
        object_name: object name.
        task: task text.
        source: one of :data:`grim.types.SOURCES`.
        revision: its revision in the exporting store.
        json: member name of the metadata document.
        arrays: member name of the arrays ``.npz``.
    """

    id: str
    object_name: str
    task: str
    source: str
    revision: int
    json: str
    arrays: str


@dataclass(frozen=True)
class BundleManifest:
    """The ``manifest.json`` of a bundle.

    Attributes:
        version: bundle schema version.
        created: ISO-8601 UTC time of the export.
        grim_version: version of grim that wrote it.
        entries: the entries, in member order.
        files: member name -> :class:`BundleFile`, for every member except the manifest.
        counts: ``entries``, ``files``, ``bytes`` (sum of member sizes), ``objects`` and
            ``tasks`` (distinct counts).
    """

    version: int
    created: str
    grim_version: str
    entries: tuple[BundleEntryInfo, ...]
    files: Mapping[str, BundleFile]
    counts: Mapping[str, int]

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(e.id for e in self.entries)

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": BUNDLE_SCHEMA,
            "version": self.version,
            "created": self.created,
            "grim_version": self.grim_version,
            "counts": dict(self.counts),
            "entries": [dataclasses.asdict(e) for e in self.entries],
            "files": {k: dataclasses.asdict(v) for k, v in self.files.items()},
        }

    @classmethod
    def from_json(cls, doc: Any) -> BundleManifest:
        """Parse and check a manifest document (raises :class:`BundleError`)."""
        w = MANIFEST
        if not isinstance(doc, dict):
            raise BundleError(f"{w}: expected a JSON object")
        if doc.get("schema") != BUNDLE_SCHEMA:
            raise BundleError(
                f"{w}: schema is {doc.get('schema')!r}, expected {BUNDLE_SCHEMA!r} "
                "(not a grim memory bundle)"
            )
        version = doc.get("version")
        if version != BUNDLE_VERSION or isinstance(version, bool):
            raise BundleError(
                f"{w}: unknown bundle schema version {version!r} "
                f"(this grim reads version {BUNDLE_VERSION})"
            )
        for key, typ in (("created", str), ("grim_version", str), ("counts", dict)):
            if not isinstance(doc.get(key), typ):
                raise BundleError(f"{w}: field {key!r} is missing or not a {typ.__name__}")
        files_doc = doc.get("files")
        if not isinstance(files_doc, dict):
            raise BundleError(f"{w}: field 'files' must be an object of name -> sha256/size")
        files: dict[str, BundleFile] = {}
        for name, rec in files_doc.items():
            if (
                not isinstance(rec, dict)
                or not isinstance(rec.get("sha256"), str)
                or len(rec["sha256"]) != 64
                or not isinstance(rec.get("size"), int)
                or isinstance(rec.get("size"), bool)
                or rec["size"] < 0
            ):
                raise BundleError(f"{w}: bad sha256/size record for {name!r}")
            files[name] = BundleFile(rec["sha256"], rec["size"])
        ents_doc = doc.get("entries")
        if not isinstance(ents_doc, list):
            raise BundleError(f"{w}: field 'entries' must be a list")
        entries = []
        for i, e in enumerate(ents_doc):
            fields = {f.name: f.type for f in dataclasses.fields(BundleEntryInfo)}
            if not isinstance(e, dict) or set(e) != set(fields):
                raise BundleError(f"{w}: entries[{i}] must have exactly {sorted(fields)}")
            if not isinstance(e["revision"], int) or isinstance(e["revision"], bool):
                raise BundleError(f"{w}: entries[{i}].revision must be an integer")
            for key in ("id", "object_name", "task", "source", "json", "arrays"):
                if not isinstance(e[key], str):
                    raise BundleError(f"{w}: entries[{i}].{key} must be a string")
            try:
                check_entry_id(e["id"])
            except InputError as exc:
                raise BundleError(f"{w}: entries[{i}]: {exc}") from exc
            if e["source"] not in SOURCES:
                raise BundleError(f"{w}: entries[{i}].source {e['source']!r} not in {SOURCES}")
            for key in ("json", "arrays"):
                if e[key] not in files:
                    raise BundleError(f"{w}: entries[{i}].{key} {e[key]!r} is not in 'files'")
            entries.append(BundleEntryInfo(**e))
        ids = Counter(e.id for e in entries)
        dup = sorted(k for k, n in ids.items() if n > 1)
        if dup:
            raise BundleError(f"{w}: entry ids listed twice: {', '.join(dup)}")
        members = Counter(m for e in entries for m in (e.json, e.arrays))
        shared = sorted(k for k, n in members.items() if n > 1)
        if shared:
            raise BundleError(f"{w}: members used by two entries: {', '.join(shared)}")
        unused = sorted(set(files) - set(members))
        if unused:
            raise BundleError(f"{w}: files listed but used by no entry: {', '.join(unused[:5])}")
        return cls(
            version=version,
            created=doc["created"],
            grim_version=doc["grim_version"],
            entries=tuple(entries),
            files=files,
            counts={str(k): v for k, v in doc["counts"].items()},
        )


@dataclass(frozen=True, eq=False)
class Bundle:
    """A bundle that passed every check, ready to import.

    Attributes:
        name: where it came from (a file name, or ``"<bytes>"``).
        manifest: its manifest.
        entries: the decoded entries, in manifest order.
    """

    name: str
    manifest: BundleManifest
    entries: tuple[MemoryEntry, ...]


# ---- export ------------------------------------------------------------------------------------


def export_bundle(
    store: MemoryStore,
    out_path: Path | str,
    *,
    ids: Sequence[str] | None = None,
    object_name: str | None = None,
    task: str | None = None,
    source: str | None = None,
) -> BundleManifest:
    """Write the current revisions of the selected live entries to one ``.zip`` (atomically).

    The selection is ``ids`` (all live entries when ``None``) narrowed by the exact
    ``object_name`` / ``task`` / ``source`` filters. Unknown ids or an empty selection raise
    :class:`BundleError`.
    """
    out = Path(out_path)
    if not out.parent.is_dir():
        raise BundleError(f"cannot write bundle {out}: folder {out.parent} does not exist")
    if ids is not None:  # only the chosen entries' metadata is read
        wanted = list(dict.fromkeys(ids))
        live = set(store.ids())
        unknown = [i for i in wanted if i not in live]
        if unknown:
            raise BundleError(f"no such entries in {store.root}: {', '.join(unknown)}")
        summaries = store.summaries(
            object_name=object_name, task=task, source=source, ids=sorted(wanted)
        )  # in id order, as a whole-store export lists them
    else:
        summaries = store.summaries(object_name=object_name, task=task, source=source)
    if not summaries:
        filters = ", ".join(
            f"{k}={v!r}"
            for k, v in (("ids", ids), ("object", object_name), ("task", task), ("source", source))
            if v is not None
        )
        raise BundleError(
            f"nothing to export: no entry of {store.root} matches ({filters or 'all'})"
        )
    members: list[tuple[str, bytes]] = []
    infos: list[BundleEntryInfo] = []
    for s in summaries:
        try:
            entry = store.get(s.id)
        except MemoryStoreError as exc:
            raise BundleError(f"cannot export {s.id}: {exc}") from exc
        meta, data = encode_entry(entry, "arrays.npz")
        jname, aname = f"entries/{entry.id}/entry.json", f"entries/{entry.id}/arrays.npz"
        members += [(jname, dumps_meta(meta)), (aname, data)]
        infos.append(
            BundleEntryInfo(
                entry.id,
                entry.object_name,
                entry.task,
                entry.source,
                entry.revision,
                jname,
                aname,
            )
        )
    files = {n: BundleFile(sha256_hex(b), len(b)) for n, b in members}
    manifest = BundleManifest(
        version=BUNDLE_VERSION,
        created=utc_now(),
        grim_version=__version__,
        entries=tuple(infos),
        files=files,
        counts={
            "entries": len(infos),
            "files": len(files),
            "bytes": sum(f.size for f in files.values()),
            "objects": len({i.object_name for i in infos}),
            "tasks": len({i.task for i in infos}),
        },
    )
    tmp = out.parent / f".tmp-{os.getpid()}-{secrets.token_hex(4)}-{out.name}"
    try:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr(MANIFEST, dumps_meta(manifest.to_json()), zipfile.ZIP_DEFLATED)
            for name, data in members:
                method = zipfile.ZIP_STORED if name.endswith(".npz") else zipfile.ZIP_DEFLATED
                zf.writestr(name, data, method)
        _write_synced(tmp, buf.getvalue())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(out.parent)
    return manifest


# ---- import ------------------------------------------------------------------------------------


def _check_member_name(name: str) -> None:
    if not name:
        raise BundleError("bundle has a member with an empty name")
    if "\x00" in name or "\\" in name:
        raise BundleError(f"unsafe member path {name!r}: backslashes and NUL are not allowed")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise BundleError(f"unsafe member path {name!r}: absolute paths are not allowed")
    parts = name.rstrip("/").split("/")
    if ".." in parts:
        raise BundleError(f"unsafe member path {name!r}: '..' (path traversal) is not allowed")
    if any(p in ("", ".") for p in parts):
        raise BundleError(f"unsafe member path {name!r}: empty or '.' path components")


def _check_member(info: zipfile.ZipInfo, max_member_bytes: int) -> None:
    name = info.filename
    _check_member_name(name)
    mode = info.external_attr >> 16
    if mode and stat.S_ISLNK(mode):
        raise BundleError(f"member {name!r} is a symbolic link; links are refused")
    if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
        raise BundleError(f"member {name!r} is not a regular file (mode {oct(mode)}); refused")
    if info.flag_bits & 0x1:
        raise BundleError(f"member {name!r} is encrypted; refused")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise BundleError(
            f"member {name!r} uses compression method {info.compress_type}; "
            "only stored and deflated are accepted"
        )
    if info.file_size > max_member_bytes:
        raise BundleError(
            f"member {name!r} is {info.file_size} bytes, over the limit of {max_member_bytes}"
        )


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, limit: int) -> bytes:
    """Read a member, counting bytes so that no more than ``limit`` (and no more than its
    header declares) is ever decompressed."""
    cap = min(limit, info.file_size)
    out = bytearray()
    try:
        with zf.open(info) as fh:
            while True:
                chunk = fh.read(min(_CHUNK, cap + 1 - len(out)))
                if not chunk:
                    break
                out += chunk
                if len(out) > cap:
                    raise BundleError(
                        f"member {info.filename!r} expands past "
                        f"{'its declared size' if cap == info.file_size else 'the size limit'} "
                        f"({cap} bytes); refused"
                    )
    except BundleError:
        raise
    except Exception as exc:  # zipfile/zlib raise many types on damaged data
        raise BundleError(f"member {info.filename!r} is corrupt or truncated ({exc})") from exc
    if len(out) != info.file_size:
        raise BundleError(
            f"member {info.filename!r} holds {len(out)} bytes, its header says {info.file_size}"
        )
    return bytes(out)


def _ends_with_end_record(data: bytes) -> bool:
    """True when a zip end-of-central-directory record (plus its comment) ends ``data``."""
    start = max(0, len(data) - (22 + 0xFFFF))
    pos = data.rfind(b"PK\x05\x06", start)
    while pos != -1:
        if pos + 22 <= len(data):
            (comment_len,) = struct.unpack_from("<H", data, pos + 20)
            if pos + 22 + comment_len == len(data):
                return True
        pos = data.rfind(b"PK\x05\x06", start, pos)
    return False


def read_bundle(
    source: Path | str | bytes,
    *,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
    name: str | None = None,
) -> Bundle:
    """Open and validate a bundle completely (nothing is written anywhere).

    ``source`` is a path or the bundle's bytes (e.g. a browser upload). Raises
    :class:`BundleError` with a message naming the first problem found.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
        label = name or "<bytes>"
    else:
        path = Path(source)
        label = name or str(path)
        try:
            size = path.stat().st_size
            if not path.is_file():
                raise BundleError(f"bundle {label}: not a regular file")
            if size > max_total_bytes:
                raise BundleError(
                    f"bundle {label} is {size} bytes, over the limit of {max_total_bytes}"
                )
            data = path.read_bytes()
        except FileNotFoundError as exc:
            raise BundleError(f"bundle {label}: no such file") from exc
        except OSError as exc:
            raise BundleError(f"bundle {label}: cannot read it ({exc})") from exc
    if not data:
        raise BundleError(f"bundle {label} is empty (0 bytes)")
    if len(data) > max_total_bytes:
        raise BundleError(
            f"bundle {label} is {len(data)} bytes, over the limit of {max_total_bytes}"
        )
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise BundleError(
            f"bundle {label} is not a zip file, or is truncated (no zip directory found)"
        )
    if not _ends_with_end_record(data):
        # zipfile would happily read the directory of an .npz stored inside a cut-off bundle
        raise BundleError(f"bundle {label} is truncated (its zip end record is not at the end)")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except Exception as exc:
        raise BundleError(f"bundle {label} is a corrupt or truncated zip ({exc})") from exc
    try:
        return _validate(zf, infos, label, max_member_bytes, max_total_bytes)
    except BundleError as exc:
        raise BundleError(f"bundle {label} refused: {exc}") from exc
    finally:
        zf.close()


def _validate(
    zf: zipfile.ZipFile,
    infos: list[zipfile.ZipInfo],
    label: str,
    max_member_bytes: int,
    max_total_bytes: int,
) -> Bundle:
    seen: set[str] = set()
    total = 0
    files: dict[str, zipfile.ZipInfo] = {}
    for info in infos:
        if info.filename in seen:
            raise BundleError(f"duplicate member name {info.filename!r}")
        seen.add(info.filename)
        _check_member(info, max_member_bytes)
        total += info.file_size
        if total > max_total_bytes:
            raise BundleError(f"members expand to more than the limit of {max_total_bytes} bytes")
        if not info.is_dir():
            files[info.filename] = info
    if MANIFEST not in files:
        raise BundleError(f"no {MANIFEST} (not a grim memory bundle)")
    manifest = BundleManifest.from_json(
        loads_json_bundle(_read_member(zf, files[MANIFEST], max_member_bytes))
    )
    listed = set(manifest.files)
    present = set(files) - {MANIFEST}
    extra, missing = sorted(present - listed), sorted(listed - present)
    if extra:
        raise BundleError(f"members not listed in the manifest: {', '.join(extra[:5])}")
    if missing:
        raise BundleError(f"members listed in the manifest are missing: {', '.join(missing[:5])}")
    blobs: dict[str, bytes] = {}
    read_total = 0
    for member, rec in manifest.files.items():
        info = files[member]
        blob = _read_member(zf, info, max_member_bytes)
        read_total += len(blob)
        if read_total > max_total_bytes:
            raise BundleError(f"members expand to more than the limit of {max_total_bytes} bytes")
        if len(blob) != rec.size or sha256_hex(blob) != rec.sha256:
            raise BundleError(
                f"checksum mismatch for {member!r}: the manifest records sha256 "
                f"{rec.sha256[:12]}... ({rec.size} bytes), the member has "
                f"{sha256_hex(blob)[:12]}... ({len(blob)} bytes); tampered or corrupt"
            )
        blobs[member] = blob
    entries = []
    for info_e in manifest.entries:
        try:
            meta = loads_json(blobs[info_e.json], info_e.json)
            if isinstance(meta, dict) and isinstance(meta.get("arrays"), dict):
                if meta["arrays"].get("file") != info_e.arrays.rsplit("/", 1)[-1]:
                    raise BundleError(
                        f"{info_e.json}: arrays file {meta['arrays'].get('file')!r} does not "
                        f"match the manifest's {info_e.arrays!r}"
                    )
            entry = decode_entry(
                meta, blobs[info_e.arrays], info_e.json, max_array_bytes=max_member_bytes
            )
        except MemoryStoreError as exc:
            raise BundleError(str(exc)) from exc
        for key in ("id", "object_name", "task", "source", "revision"):
            if getattr(entry, key) != getattr(info_e, key):
                raise BundleError(
                    f"{info_e.json}: {key} {getattr(entry, key)!r} differs from the manifest's "
                    f"{getattr(info_e, key)!r}"
                )
        entries.append(entry)
    return Bundle(name=label, manifest=manifest, entries=tuple(entries))


def loads_json_bundle(data: bytes) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{MANIFEST} is not valid UTF-8 JSON ({exc})") from exc
    except RecursionError:
        raise BundleError(f"{MANIFEST} is nested too deeply to be a bundle manifest") from None


def import_bundle(
    store: MemoryStore,
    source: Bundle | Path | str | bytes,
    *,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
    on_conflict: OnConflict = "new-id",
    on_duplicate: str = "refuse",
    allow_backbone_change: bool = False,
    name: str | None = None,
) -> list[str]:
    """Validate a bundle completely, then add its entries to ``store`` all-or-nothing.

    ``source`` is a path, the bundle's bytes, or a :class:`Bundle` from :func:`read_bundle`.
    ``on_conflict`` handles ids the store already uses (live or trash): ``"new-id"`` (default)
    gives the entry a fresh id, ``"skip"`` leaves it out, ``"error"`` refuses the whole bundle.
    ``on_duplicate`` (:data:`ON_DUPLICATE`) handles entries identical to live ones (importing a
    bundle twice). Entries whose features or task embeddings come from another model than the
    store's index are refused unless ``allow_backbone_change``: they could not be retrieved,
    or, as the majority, would switch the index so that the existing entries could not.
    Returns the ids the entries got in ``store``, in bundle order.
    """
    if on_conflict not in ON_CONFLICT:
        raise InputError(f"on_conflict: {on_conflict!r} is not one of {', '.join(ON_CONFLICT)}")
    if on_duplicate not in ON_DUPLICATE:
        raise InputError(f"on_duplicate: {on_duplicate!r} is not one of {', '.join(ON_DUPLICATE)}")
    bundle = (
        source
        if isinstance(source, Bundle)
        else read_bundle(
            source,
            max_member_bytes=max_member_bytes,
            max_total_bytes=max_total_bytes,
            name=name,
        )
    )
    bundle_name = Path(bundle.name).name if bundle.name != "<bytes>" else "an uploaded bundle"
    entries = list(bundle.entries)
    if not allow_backbone_change:
        _check_models(store, entries, bundle.name)
    duplicates = _duplicates(store, entries)
    if duplicates and on_duplicate == "refuse":
        pairs = ", ".join(f"{b} = {s}" for b, s in list(duplicates.items())[:5])
        more = f" and {len(duplicates) - 5} more" if len(duplicates) > 5 else ""
        raise BundleError(
            f"bundle {bundle.name} not imported: {len(duplicates)} of its {len(entries)} "
            f"entries are already in the memory ({pairs}{more}; bundle id = memory id); "
            "import with on_duplicate 'skip' to leave them out, or 'new-id' to add them again"
        )
    if on_duplicate == "skip":
        entries = [e for e in entries if e.id not in duplicates]
    now = utc_now()
    staged = []
    for e in entries:
        note = (
            f"[imported from {bundle_name} on {now}: bundle created {bundle.manifest.created}, "
            f"original id {e.id}, revision {e.revision}]"
        )
        prov = f"{e.provenance}\n{note}" if e.provenance else note
        staged.append(dataclasses.replace(e, provenance=prov, revision=1))
    try:
        added = store.add_many(staged, on_conflict=on_conflict)
    except MemoryStoreError as exc:
        raise BundleError(f"bundle {bundle.name} not imported: {exc}") from exc
    return [e.id for e in added]


def _check_models(store: MemoryStore, entries: Sequence[MemoryEntry], name: str) -> None:
    """Refuse entries of another backbone or text model than the store's index uses."""
    if not store.ids():
        return
    idx = store.index()
    for what, index_model, of in (
        ("features", idx.feature_model, lambda e: e.feature_model),
        ("task embeddings", idx.text_model, lambda e: e.text_model),
    ):
        other = Counter(of(e) for e in entries if of(e) and of(e) != index_model)
        if index_model and other:
            model, n = other.most_common(1)[0]
            raise BundleError(
                f"bundle {name} not imported: {n} of its {len(entries)} entries carry {what} "
                f"of {model!r}, this memory's index uses {index_model!r}; imported, they could "
                "not be retrieved (or, as the majority, the index would switch and the existing "
                "entries could not). Re-featurize the bundle's entries for this memory first, or "
                "allow the backbone change"
            )


def _content_key(e: MemoryEntry) -> str:
    """A digest of what makes two entries the same demonstration."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    h.update(f"{e.object_name}\0{e.task}\0".encode())
    h.update(np.round(np.asarray(e.grasp.pose, np.float64), 6).tobytes())
    h.update(f"{e.grasp.width:.6f}".encode())
    h.update(np.asarray(e.cloud.points, np.float32).tobytes())
    return h.hexdigest()


def _duplicates(store: MemoryStore, entries: Sequence[MemoryEntry]) -> dict[str, str]:
    """Bundle id -> the id of an identical live entry. Only entries with the same object and
    task (from the index) are read."""
    idx = store.index() if store.ids() else None
    if idx is None:
        return {}
    wanted = {(e.object_name, e.task) for e in entries}
    keys: dict[str, str] = {}
    for eid, obj, task in zip(idx.ids, idx.object_names, idx.tasks, strict=True):
        if (obj, task) in wanted:
            keys.setdefault(_content_key(store.get(eid)), eid)
    return {e.id: keys[k] for e in entries if (k := _content_key(e)) in keys}
