"""The file form of one memory-entry revision, shared by the store and by bundles.

A revision is two files:

* a JSON metadata document (human-readable: ids, texts, model ids, the grasp pose as a nested
  list, the array file's name, sha256 and size), and
* an ``.npz`` holding only numeric arrays (``points``, ``colors``, ``normals``, ``features``,
  ``feature_filled``, ``task_embedding`` and ``global_visual``, the L2-normalised mean feature
  kept so the index can be rebuilt without reading whole feature matrices).

Arrays are always read with ``allow_pickle=False``; everything read is validated by building a
:class:`~grim.types.MemoryEntry`, so a file that decodes is a valid entry.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from grim.errors import GrimError, MemoryStoreError
from grim.types import FeatureCloud, Grasp, MemoryEntry

ENTRY_SCHEMA = "grim-memory-entry"
ENTRY_VERSION = 1
ARRAY_KEYS = (
    "points",
    "colors",
    "normals",
    "features",
    "feature_filled",
    "task_embedding",
    "global_visual",
)
"""The only arrays an entry's ``.npz`` may hold."""


@dataclass(frozen=True)
class EntrySummary:
    """The metadata of one entry revision, read without touching its arrays.

    Attributes:
        id: entry id.
        object_name: object name.
        task: task text.
        source: one of :data:`grim.types.SOURCES`.
        revision: revision number this summary describes.
        created: ISO-8601 UTC time the revision was made.
        n_points: number of points of the cloud.
        feature_model: backbone id of the features, or ``None`` when not featurized.
        text_model: text model id of the task embedding, or ``None``.
    """

    id: str
    object_name: str
    task: str
    source: str
    revision: int
    created: str
    n_points: int
    feature_model: str | None
    text_model: str | None


def sha256_hex(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def normalized(vec: np.ndarray) -> np.ndarray:
    """``vec / ‖vec‖`` as float32 (a zero vector stays zero)."""
    v = np.asarray(vec, dtype=np.float64)
    n = float(np.linalg.norm(v))
    return (v / n if n > 0 else v).astype(np.float32)


def global_visual(cloud: FeatureCloud) -> np.ndarray | None:
    """GRIM's global visual descriptor of a cloud: its L2-normalised mean feature."""
    if cloud.features is None:
        return None
    return normalized(cloud.mean_feature())


def npz_bytes(arrays: Mapping[str, np.ndarray], *, compress: bool = True) -> bytes:
    """A ``.npz`` of ``arrays`` (never pickled) whose bytes depend only on the arrays (fixed
    member times), so equal entries have equal checksums. Deflated unless ``compress=False``
    (the store's choice: deflate costs ~60 ms per 2,048 x 112 entry and saves ~10 % on float
    features, which caps a bulk add far below 200 entries/s)."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for key in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compress_type=method)
    return buf.getvalue()


def encode_entry(
    entry: MemoryEntry, arrays_file: str, *, compress: bool = True
) -> tuple[dict[str, Any], bytes]:
    """The metadata dict and the ``.npz`` bytes of ``entry`` (arrays referenced as
    ``arrays_file``; deflated unless ``compress=False``, see :func:`npz_bytes`)."""
    cloud = entry.cloud
    arrays: dict[str, np.ndarray] = {"points": cloud.points}
    for key in ("colors", "normals", "features", "feature_filled"):
        val = getattr(cloud, key)
        if val is not None:
            arrays[key] = val
    gv = global_visual(cloud)
    if gv is not None:
        arrays["global_visual"] = gv
    if entry.task_embedding is not None:
        arrays["task_embedding"] = entry.task_embedding
    data = npz_bytes(arrays, compress=compress)
    meta: dict[str, Any] = {
        "schema": ENTRY_SCHEMA,
        "version": ENTRY_VERSION,
        "id": entry.id,
        "object_name": entry.object_name,
        "task": entry.task,
        "source": entry.source,
        "created": entry.created,
        "provenance": entry.provenance,
        "revision": entry.revision,
        "n_points": len(cloud),
        "feature_model": cloud.feature_model if cloud.features is not None else None,
        "feature_dim": cloud.feature_dim,
        "text_model": entry.text_model if entry.task_embedding is not None else None,
        "grasp": {"pose": entry.grasp.pose.tolist(), "width": entry.grasp.width},
        "arrays": {
            "file": arrays_file,
            "sha256": sha256_hex(data),
            "size": len(data),
            "keys": sorted(arrays),
        },
    }
    return meta, data


_NUMBER_LIST = re.compile(r"\[\n\s*([-0-9.eE+,\s]+?)\n\s*\]")


def _one_line(m: re.Match[str]) -> str:
    return "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]"


def dumps_meta(meta: Mapping[str, Any]) -> bytes:
    """Metadata as indented UTF-8 JSON with each list of numbers on one line (so a 4x4 pose
    reads as four rows), one trailing newline."""
    text = json.dumps(meta, indent=2, ensure_ascii=False)
    return (_NUMBER_LIST.sub(_one_line, text) + "\n").encode("utf-8")


def loads_json(data: bytes, where: str) -> Any:
    """Parse JSON bytes, raising :class:`MemoryStoreError` naming ``where``."""
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MemoryStoreError(f"{where}: not valid UTF-8 JSON ({exc})") from exc
    except RecursionError:
        raise MemoryStoreError(f"{where}: JSON nested too deeply to be a grim document") from None


def _get(meta: Mapping[str, Any], key: str, types: tuple[type, ...], where: str) -> Any:
    if key not in meta:
        raise MemoryStoreError(f"{where}: missing field {key!r}")
    val = meta[key]
    if isinstance(val, bool) and bool not in types:
        ok = False
    else:
        ok = isinstance(val, types)
    if not ok:
        names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
        raise MemoryStoreError(f"{where}: field {key!r} must be {names}, got {val!r:.80}")
    return val


def check_meta(meta: Any, where: str) -> dict[str, Any]:
    """Check the schema and field types of an entry metadata document; return it."""
    if not isinstance(meta, dict):
        raise MemoryStoreError(f"{where}: expected a JSON object")
    schema = meta.get("schema")
    if schema != ENTRY_SCHEMA:
        raise MemoryStoreError(f"{where}: schema is {schema!r}, expected {ENTRY_SCHEMA!r}")
    version = _get(meta, "version", (int,), where)
    if version != ENTRY_VERSION:
        raise MemoryStoreError(
            f"{where}: unknown entry schema version {version} (this grim reads {ENTRY_VERSION})"
        )
    for key in ("id", "object_name", "task", "source", "created", "provenance"):
        _get(meta, key, (str,), where)
    for key in ("revision", "n_points", "feature_dim"):
        _get(meta, key, (int,), where)
    for key in ("feature_model", "text_model"):
        _get(meta, key, (str, type(None)), where)
    grasp = _get(meta, "grasp", (dict,), where)
    _get(grasp, "pose", (list,), where + " grasp")
    _get(grasp, "width", (int, float), where + " grasp")
    arrays = _get(meta, "arrays", (dict,), where)
    _get(arrays, "file", (str,), where + " arrays")
    _get(arrays, "sha256", (str,), where + " arrays")
    _get(arrays, "size", (int,), where + " arrays")
    return meta


def summary_from_meta(meta: Any, where: str) -> EntrySummary:
    """An :class:`EntrySummary` from a metadata document (checked)."""
    m = check_meta(meta, where)
    return EntrySummary(
        id=m["id"],
        object_name=m["object_name"],
        task=m["task"],
        source=m["source"],
        revision=m["revision"],
        created=m["created"],
        n_points=m["n_points"],
        feature_model=m["feature_model"],
        text_model=m["text_model"],
    )


def _check_npy_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> None:
    """Refuse a member before loading it when its ``.npy`` header declares Python objects or
    more data than the member holds (so a forged shape cannot make numpy allocate it)."""
    key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise MemoryStoreError(f"{where}: array {key!r} uses .npy format {version}")
        header_len = fh.tell()
    if dtype.hasobject:
        raise MemoryStoreError(
            f"{where}: array {key!r} holds pickled Python objects; pickled data is never loaded"
        )
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if header_len + nbytes != info.file_size:
        raise MemoryStoreError(
            f"{where}: array {key!r} declares shape {shape} ({nbytes} bytes) but its member "
            f"holds {info.file_size - header_len} bytes of data"
        )


def decode_arrays(
    data: bytes, where: str, *, max_bytes: int | None = None
) -> dict[str, np.ndarray]:
    """Read the arrays of an entry ``.npz`` (never unpickling), checking names and sizes.

    ``max_bytes`` caps the total uncompressed size the archive declares (zip-bomb guard).
    """
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            declared = sum(i.file_size for i in infos)
            if max_bytes is not None and declared > max_bytes:
                raise MemoryStoreError(
                    f"{where}: arrays expand to {declared} bytes, over the limit of {max_bytes}"
                )
            for info in infos:
                _check_npy_header(zf, info, where)
    except MemoryStoreError:
        raise
    except Exception as exc:  # zipfile/numpy raise many types on malformed input
        raise MemoryStoreError(f"{where}: not a valid .npz archive ({exc})") from exc
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            for key in npz.files:
                if key not in ARRAY_KEYS:
                    raise MemoryStoreError(
                        f"{where}: unexpected array {key!r} (allowed: {', '.join(ARRAY_KEYS)})"
                    )
                try:
                    arr = npz[key]
                except ValueError as exc:
                    if "allow_pickle" in str(exc) or "object" in str(exc).lower():
                        raise MemoryStoreError(
                            f"{where}: array {key!r} holds pickled Python objects; "
                            "pickled data is never loaded"
                        ) from exc
                    raise
                if arr.dtype.hasobject or arr.dtype.kind not in "biuf":
                    raise MemoryStoreError(
                        f"{where}: array {key!r} has dtype {arr.dtype}; only numbers are allowed"
                    )
                out[key] = arr
    except MemoryStoreError:
        raise
    except Exception as exc:  # numpy/zipfile raise many types on malformed input
        raise MemoryStoreError(f"{where}: cannot read the arrays ({exc})") from exc
    if "points" not in out:
        raise MemoryStoreError(f"{where}: the arrays lack 'points'")
    return out


def decode_entry(
    meta: Any, data: bytes, where: str, *, max_array_bytes: int | None = None
) -> MemoryEntry:
    """Rebuild a :class:`MemoryEntry` from its metadata and ``.npz`` bytes, checking everything:
    the checksum and size recorded in the metadata, the schema, array names and dtypes, shapes,
    finiteness, model ids, and the stored global descriptor."""
    m = check_meta(meta, where)
    rec = m["arrays"]
    if len(data) != rec["size"] or sha256_hex(data) != rec["sha256"]:
        raise MemoryStoreError(
            f"{where}: arrays file {rec['file']!r} does not match its recorded sha256/size "
            "(corrupt or edited)"
        )
    arrays = decode_arrays(data, f"{where} arrays", max_bytes=max_array_bytes)
    feats = arrays.get("features")
    if (feats is None) != (m["feature_model"] is None):
        raise MemoryStoreError(
            f"{where}: feature_model is {m['feature_model']!r} but the arrays "
            f"{'lack' if feats is None else 'hold'} features"
        )
    if (arrays.get("task_embedding") is None) != (m["text_model"] is None):
        raise MemoryStoreError(f"{where}: text_model and task_embedding must come together")
    filled = arrays.get("feature_filled")
    if filled is not None and filled.dtype != np.bool_:
        raise MemoryStoreError(f"{where}: feature_filled must be bool, got {filled.dtype}")
    try:
        cloud = FeatureCloud(
            points=arrays["points"],
            colors=arrays.get("colors"),
            normals=arrays.get("normals"),
            features=feats,
            feature_model=m["feature_model"],
            feature_filled=filled,
        )
        grasp = Grasp(np.asarray(m["grasp"]["pose"], dtype=np.float64), float(m["grasp"]["width"]))
        entry = MemoryEntry(
            id=m["id"],
            object_name=m["object_name"],
            task=m["task"],
            cloud=cloud,
            grasp=grasp,
            source=m["source"],
            created=m["created"],
            provenance=m["provenance"],
            revision=m["revision"],
            task_embedding=arrays.get("task_embedding"),
            text_model=m["text_model"],
        )
    except GrimError as exc:
        raise MemoryStoreError(f"{where}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise MemoryStoreError(f"{where}: malformed values ({exc})") from exc
    if m["n_points"] != len(cloud) or m["feature_dim"] != cloud.feature_dim:
        raise MemoryStoreError(
            f"{where}: metadata says {m['n_points']} points x {m['feature_dim']} features, "
            f"arrays hold {len(cloud)} x {cloud.feature_dim}"
        )
    gv = arrays.get("global_visual")
    expect = global_visual(cloud)
    if (gv is None) != (expect is None) or (
        gv is not None
        and expect is not None
        and (gv.shape != expect.shape or not np.allclose(gv, expect, atol=1e-5))
    ):
        raise MemoryStoreError(f"{where}: stored global_visual does not match the features")
    return entry
