"""The memory store on disk: versioned, human-readable, crash-safe, safe for concurrent writers.

On-disk layout
--------------
::

    <root>/
      store.json                 {"schema": "grim-memory", "version": 1, "generation": G, ...}
      .lock                      the inter-process lock file (filelock); every write holds it exclusively
      entries/<id>/
        rev-<n>.json             metadata of revision n (schema "grim-memory-entry" v1): id,
                                 object_name, task, source, created, provenance, revision,
                                 feature_model, text_model, grasp {pose: 4x4 nested list, width},
                                 arrays {file, sha256, size, keys}
        rev-<n>.npz              the arrays of revision n (numbers only, read with
                                 allow_pickle=False); a revision that changes no array
                                 references the previous revision's .npz instead of copying it
        HEAD                     the current revision number ("3\\n")
      trash/<id>/                deleted entries, same layout (``restore`` moves them back)
      index.npz                  the base of the cached retrieval index (global descriptors of the
                                 live entries, a :class:`~grim.types.MemoryIndex`), stamped with
                                 the generation; texts packed as UTF-8 bytes + offsets. A base of
                                 APPEND_MIN_ROWS rows or more keeps its two vector blocks in
      index.d/<kind>-<gen>.npy   (visual, text), memory-mapped on read
      index-delta.npz            rows appended or replaced since the base, and ids removed, stamped
                                 with the generation and its base's; folded into a new base past
                                 COMPACT_FRACTION of it (only a large index has one)
      index.json                 a human-readable summary of the base (never read back)
      staging/<token>/           transient: where new entries are assembled before they move in

Consistency rules
-----------------
* Every write runs under the exclusive file lock (plus a :class:`threading.RLock`, so one store
  object is safe to use from a thread pool). A lock not obtained within ``lock_timeout`` seconds
  raises :class:`~grim.errors.MemoryStoreError`.
* Each write first bumps ``generation`` in ``store.json``, then changes entries, then refreshes the
  index stamped with the new generation. The index is fresh iff its stamp equals the store's
  generation, so an interrupted write can only leave it stale (it is rebuilt lazily), never wrong.
  With a delta, the index is fresh iff the delta's stamp equals the store's generation and its
  base stamp equals the base's.
  :meth:`MemoryStore.generation` lets a UI notice changes made by other processes.
* Files are written atomically: a temp file in the same folder, fsync, ``os.replace``, fsync of
  the folder. New entries are assembled completely in ``staging/`` (arrays, then metadata, then
  HEAD, all fsynced) and then renamed into ``entries/`` (for a batch, a ``COMMITTED`` marker
  written first makes the renames one commit). A correction writes arrays, then metadata, then
  HEAD (HEAD is the commit point). Readers therefore never see half-written entries. The index
  files are a cache validated by their generation stamp, so they are replaced atomically but not
  fsynced (a power cut can only cost a rebuild).
* Recovery runs at the start of every write (and in :meth:`MemoryStore.recover`): staging folders
  with a ``COMMITTED`` marker are rolled forward, those without are removed; temp files and
  revisions above HEAD left by a killed writer are removed. Entries that are corrupt anyway
  (bad checksum, unreadable metadata, a HEAD pointing nowhere) are never deleted: they are skipped
  by readers and reported by :meth:`MemoryStore.problems` and :meth:`MemoryStore.verify`.

Ids are one namespace across ``entries/`` and ``trash/``: an id in the trash cannot be reused
until it is restored or purged.

Mixed backbones
---------------
Entries featurized by different backbones may coexist, but a :class:`~grim.types.MemoryIndex`
holds one ``feature_model``: the **most common** ``(feature_model, feature_dim)`` among the
featurized live entries wins (ties broken by name). Rows of entries with other (or no) features are
zero -- their visual cosine is 0, they stay retrievable by task -- and are listed, with the reason,
by :meth:`MemoryStore.index_gaps`. Refusing instead would make a whole memory unusable while it is
being re-featurized; a zero row degrades one entry, visibly. Task embeddings follow the same rule.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import io
import logging
import os
import re
import secrets
import shutil
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import filelock
import numpy as np

from grim._atomic import TMP_PREFIX as _TMP_PREFIX
from grim._atomic import atomic_write
from grim._atomic import fsync_dir as _fsync_dir
from grim._atomic import write_synced as _write_synced
from grim.errors import InputError, MemoryStoreError
from grim.memory._codec import (
    EntrySummary,
    check_meta,
    decode_entry,
    dumps_meta,
    encode_entry,
    loads_json,
    normalized,
    sha256_hex,
    summary_from_meta,
)
from grim.memory.catalog import MemoryCatalog
from grim.memory.index import (
    ROW_ABSENT,
    ROW_MISMATCH,
    ROW_OK,
    IndexRow,
    assemble_index,
    check_finite_rows,
    index_from_arrays,
    pick_model,
    row_from_entry,
)
from grim.types import (
    SOURCES,
    FeatureCloud,
    Grasp,
    MemoryEntry,
    MemoryIndex,
    check_entry_id,
    utc_now,
)

if TYPE_CHECKING:
    from grim.memory.views import MergedView, ViewMergeConfig

log = logging.getLogger(__name__)

STORE_SCHEMA = "grim-memory"
STORE_VERSION = 1
INDEX_SCHEMA = "grim-memory-index"
INDEX_VERSION = 2

OnConflict = Literal["error", "new-id", "skip"]
ON_CONFLICT: tuple[str, ...] = ("error", "new-id", "skip")

_REV_JSON = re.compile(r"^rev-([1-9][0-9]*)\.json$")
_REV_ANY = re.compile(r"^rev-([1-9][0-9]*)\.(json|npz)$")
_COMMITTED = "COMMITTED"
_ALLOWED_IN_NEW_ROOT = re.compile(r"^(\..*|README.*)$")

PAUSE_ENV = "GRIM_MEMORY_TEST_PAUSE"
"""Crash-test hook: ``"<point>:<marker file>"`` makes a writer create the marker file and sleep
at ``<point>`` (``after-generation``, ``after-arrays``, ``after-metadata``, ``before-commit``,
``mid-commit``, ``after-commit``), so a test can SIGKILL it there; ``"<point>#<k>:<marker>"``
pauses the k-th time the point is reached (inside the k-th entry or batch). Inert when unset."""


_pause_counts: dict[str, int] = {}


def _pause_point(point: str) -> None:
    spec = os.environ.get(PAUSE_ENV)
    if not spec:
        return
    want, _, marker = spec.partition(":")
    want, _, nth = want.partition("#")  # "<point>#<k>": the k-th time the point is reached
    if want != point:
        return
    _pause_counts[point] = _pause_counts.get(point, 0) + 1
    if nth and _pause_counts[point] != int(nth):
        return
    tmp = Path(f"{marker}.{os.getpid()}.tmp")
    tmp.write_text(str(os.getpid()))
    os.replace(tmp, marker)  # the marker appears complete, holding this writer's pid
    time.sleep(600)


# ---- atomic file helpers ---------------------------------------------------------------------


def _write_staged(path: Path, data: bytes) -> None:
    """Write a file of a staged entry; it is fsynced later with its batch (:func:`_fsync_all`),
    before the batch commits."""
    with open(path, "wb") as fh:
        fh.write(data)


def _fsync_one(path: Path) -> None:
    if path.is_dir():
        _fsync_dir(path)
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_all(paths: Sequence[Path]) -> None:
    """fsync files and folders, several at once: concurrent fsyncs share the file system's
    journal commits, so a batch of a few hundred files costs a few commits, not one each
    (what capped a bulk add at ~60 entries/s)."""
    if len(paths) <= 4:
        for p in paths:
            _fsync_one(p)
        return
    with ThreadPoolExecutor(max_workers=16) as pool:
        list(pool.map(_fsync_one, paths))


def _encode_one(entry: MemoryEntry) -> tuple[dict[str, Any], bytes]:
    return encode_entry(entry, "rev-1.npz", compress=False)


def _encode_all(plan: Sequence[MemoryEntry]) -> list[tuple[dict[str, Any], bytes]]:
    """Encode new entries, on several threads for a batch (sha256, the zip CRCs and the copies
    release the GIL on large buffers)."""
    if len(plan) < 4:
        return [_encode_one(e) for e in plan]
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        return list(pool.map(_encode_one, plan))


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40].strip("-")
    return s or "entry"


# ---- index rows --------------------------------------------------------------------------------


def _assemble(
    rows: Sequence[IndexRow], generation: int
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """:func:`~grim.memory.index.assemble_index` with the rows sorted by id (``index.npz``
    keeps them so, which :func:`_patch_arrays` relies on), str columns as object arrays (like
    those read back: a fixed-width column would truncate a longer string joined to it)."""
    raw, info = assemble_index(sorted(rows, key=lambda r: r.id), generation)
    for key in _TEXT_KEYS:
        col = np.empty(len(raw[key]), dtype=object)
        col[:] = raw[key].tolist()
        raw[key] = col
    return raw, info


def _gaps(raw: dict[str, np.ndarray], kind: str) -> dict[str, str]:
    """``{id: why its row is zero}`` for one kind (``"visual"`` or ``"text"``) of an index."""
    model, dim = str(raw[f"{kind}_model"]) or None, raw[kind].shape[1]
    what = "features" if kind == "visual" else "embedding"
    out = {}
    for i in np.flatnonzero(raw[f"{kind}_status"] != ROW_OK):
        eid = str(raw["ids"][i])
        if raw[f"{kind}_status"][i] == ROW_ABSENT:
            out[eid] = "no features" if kind == "visual" else "no task embedding"
        else:
            out[eid] = (
                f"{what} from {raw[f'{kind}_row_models'][i]} "
                f"({raw[f'{kind}_row_dims'][i]}-d); the index uses {model} ({dim}-d)"
            )
    return out


def _index_summary(raw: dict[str, np.ndarray]) -> dict[str, Any]:
    return {
        "schema": INDEX_SCHEMA,
        "version": INDEX_VERSION,
        "generation": int(raw["generation"]),
        "entries": len(raw["ids"]),
        "feature_model": str(raw["visual_model"]) or None,
        "text_model": str(raw["text_model"]) or None,
        "visual_missing": _gaps(raw, "visual"),
        "text_missing": _gaps(raw, "text"),
        "ids": [str(i) for i in raw["ids"]],
        "note": "informational copy of index.npz; grim reads index.npz only",
    }


def _rows_from_arrays(raw: dict[str, np.ndarray]) -> list[IndexRow] | None:
    """Rows back from a stored index, or ``None`` when some row was excluded for a model
    mismatch (its vector is not stored, so only a full rebuild can re-decide the majority)."""
    if np.any(raw["visual_status"] == ROW_MISMATCH) or np.any(raw["text_status"] == ROW_MISMATCH):
        return None
    fm = str(raw["visual_model"]) or None
    tm = str(raw["text_model"]) or None
    rows = []
    for i, eid in enumerate(raw["ids"]):
        vis_ok = raw["visual_status"][i] == ROW_OK
        txt_ok = raw["text_status"][i] == ROW_OK
        rows.append(
            IndexRow(
                id=str(eid),
                object_name=str(raw["object_names"][i]),
                task=str(raw["tasks"][i]),
                source=str(raw["sources"][i]),
                revision=int(raw["revisions"][i]),
                feature_model=fm if vis_ok else None,
                visual=raw["visual"][i] if vis_ok else None,
                text_model=tm if txt_ok else None,
                text=raw["text"][i] if txt_ok else None,
            )
        )
    return rows


def _patch_arrays(
    raw: dict[str, np.ndarray], gone: set[str], new_rows: Sequence[IndexRow], generation: int
) -> dict[str, np.ndarray] | None:
    """Vectorised index update: drop rows ``gone``, add ``new_rows``, keep rows sorted by id.

    Only for the common case where every featurized row, old and new, shares the index's
    models; returns ``None`` otherwise (the caller then re-decides the majority from rows)."""
    if np.any(raw["visual_status"] == ROW_MISMATCH) or np.any(raw["text_status"] == ROW_MISMATCH):
        return None
    new = _new_row_columns(raw, new_rows)  # checks the new vectors finite
    if new is None:
        return None
    keep = _not_in(raw["ids"], gone) if gone else np.ones(len(raw["ids"]), dtype=bool)
    for kind in ("visual", "text"):
        if (
            str(raw[f"{kind}_model"])
            and not np.any(raw[f"{kind}_status"][keep] == ROW_OK)
            and not np.any(new[f"{kind}_status"] == ROW_OK)
        ):
            return None  # the last row of the index's model is gone
    out = _concat(_take(raw, keep), new)
    order = np.argsort(out["ids"], kind="stable")
    out = {k: (v if k in _SCALAR_KEYS else v[order]) for k, v in out.items()}
    out["generation"] = np.array(generation, dtype=np.int64)
    return out


_TEXT_KEYS = (
    "ids",
    "object_names",
    "tasks",
    "sources",
    "visual_row_models",
    "text_row_models",
)
"""The index's per-row text columns. On disk each is one UTF-8 byte string and the end offset
of every row in it (``<key>_utf8``, ``<key>_ends``), so ``index.npz`` grows with the total
text, not with the longest string times the rows (a fixed-width string array would)."""

_INDEX_ARRAY_KEYS = frozenset(
    {
        "generation",
        "revisions",
        "visual",
        "visual_status",
        "visual_model",
        "visual_row_dims",
        "text",
        "text_status",
        "text_model",
        "text_row_dims",
    }
)
_INDEX_KEYS = _INDEX_ARRAY_KEYS | {f"{k}_{part}" for k in _TEXT_KEYS for part in ("utf8", "ends")}


def _packed_index(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The on-disk form of index arrays: text columns packed (:data:`_TEXT_KEYS`)."""
    out = {k: v for k, v in raw.items() if k not in _TEXT_KEYS}
    for key in _TEXT_KEYS:
        enc = [str(s).encode("utf-8") for s in raw[key]]
        out[f"{key}_utf8"] = np.frombuffer(b"".join(enc), dtype=np.uint8)
        out[f"{key}_ends"] = np.cumsum([len(e) for e in enc], dtype=np.int64)
    return out


def _unpack_text(npz: Any, key: str, n_rows: int | None) -> np.ndarray:
    """One packed text column as an object array of str; ValueError when it does not decode
    to one valid UTF-8 string per row (``n_rows``: the expected count, ``None``: any)."""
    blob, ends = npz[f"{key}_utf8"], npz[f"{key}_ends"]
    if blob.dtype != np.uint8 or blob.ndim != 1 or ends.dtype.kind != "i" or ends.ndim != 1:
        raise ValueError(f"{key}: not a packed text column")
    n = len(ends) if n_rows is None else n_rows
    starts = np.r_[0, ends[:-1]] if len(ends) else ends
    if len(ends) != n or np.any(ends < starts) or (len(ends) and ends[-1] != len(blob)):
        raise ValueError(f"{key}: offsets do not match its {n} rows")
    col = np.empty(n, dtype=object)
    if not n:
        return col
    width = int(ends[0])
    if width * n == len(blob) and (blob.reshape(n, width) == blob[:width]).all():
        col[:] = blob[:width].tobytes().decode("utf-8")  # one value in every row (a source, a
        return col  # model id): one str shared, no split
    if not np.any(blob == _SEP):
        # one separator byte between the rows, then one decode and one split, both in C (a
        # Python loop over 100k rows costs ~40 ms a column). Text fields cannot hold control
        # characters; were one there anyway, the loop below splits by the offsets instead.
        # An offset inside a multi-byte character fails the decode, as a per-row decode would.
        joined = np.insert(blob, ends[:-1], _SEP)
        col[:] = joined.tobytes().decode("utf-8").split(chr(_SEP))
    else:
        data = blob.tobytes()
        col[:] = [
            data[a:b].decode("utf-8") for a, b in zip(starts.tolist(), ends.tolist(), strict=True)
        ]
    return col


_SEP = 0x1F
"""The byte put between the rows of a packed text column to split it (ASCII unit separator)."""


def _unpacked_index(npz: Any, *, external: bool = False) -> dict[str, np.ndarray]:
    """Index arrays from their on-disk form (without the vector blocks when ``external``);
    ValueError when a text column does not decode to one valid UTF-8 string per row."""
    raw = {k: npz[k] for k in _INDEX_ARRAY_KEYS - (_VECTOR_KEYS if external else set())}
    n_rows = len(raw["revisions"])
    for key in _TEXT_KEYS:
        raw[key] = _unpack_text(npz, key, n_rows)
    return raw


_BASE = "index.npz"
_VECTOR_DIR = "index.d"
_VECTOR_KEYS = frozenset({"visual", "text"})
_DELTA = "index-delta.npz"
_DELTA_FILE_EXTRA = frozenset({"base_generation", "removed_utf8", "removed_ends"})

APPEND_MIN_ROWS = 2048
"""An index of at least this many rows takes writes as appends to ``index-delta.npz``; a
smaller one is rewritten whole (cheap at that size, and one file is simpler to read)."""

COMPACT_FRACTION = 0.125
"""The delta is folded into the base (one rewrite) once its rows plus its removed ids exceed
this fraction of the base's rows: reads then merge at most ~1/8 extra rows, and the base is
rewritten once every ~N/8 changed entries, so appending stays O(batch) amortised."""

_SCALAR_KEYS = ("generation", "visual_model", "text_model")


def _new_row_columns(
    like: dict[str, np.ndarray], new_rows: Sequence[IndexRow]
) -> dict[str, np.ndarray] | None:
    """The index columns of ``new_rows`` in the models and dimensions of ``like``, or
    ``None`` when a row has a vector of another model or size (only a rebuild decides then)."""
    add: dict[str, list[Any]] = {k: [] for k in like if k not in _SCALAR_KEYS}
    for kind, model_attr in (("visual", "feature_model"), ("text", "text_model")):
        model, dim = str(like[f"{kind}_model"]), like[kind].shape[1]
        for r in new_rows:
            vec = getattr(r, kind)
            if vec is None:
                add[kind].append(np.zeros(dim, dtype=np.float32))
                add[f"{kind}_status"].append(ROW_ABSENT)
                add[f"{kind}_row_models"].append("")
                add[f"{kind}_row_dims"].append(0)
            elif model and getattr(r, model_attr) == model and len(vec) == dim:
                add[kind].append(vec.astype(np.float32))
                add[f"{kind}_status"].append(ROW_OK)
                add[f"{kind}_row_models"].append(model)
                add[f"{kind}_row_dims"].append(dim)
            else:
                return None
    for r in new_rows:
        add["ids"].append(r.id)
        add["object_names"].append(r.object_name)
        add["tasks"].append(r.task)
        add["sources"].append(r.source)
        add["revisions"].append(r.revision)
    out: dict[str, np.ndarray] = {}
    for k, vals in add.items():
        old = like[k]
        if old.dtype.kind in "OU":  # str columns: objects (a fixed width would truncate)
            col = np.empty(len(vals), dtype=object)
            col[:] = vals
        else:
            col = np.array(vals, dtype=old.dtype)
        out[k] = col.reshape(len(new_rows), *old.shape[1:])
    for kind in ("visual", "text"):
        check_finite_rows(out[kind], kind)  # the write-time half of StoredIndex's contract
    return out


def _take(raw: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: (v if k in _SCALAR_KEYS else v[keep]) for k, v in raw.items()}


def _concat(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for k, v in a.items():
        if k in _SCALAR_KEYS:
            out[k] = v
        elif k in b:
            both = [v, b[k]]
            text = any(x.dtype.kind in "OU" for x in both)  # str columns stay objects
            out[k] = np.concatenate(both, dtype=object if text else v.dtype)
    return out


def _not_in(ids: np.ndarray, drop: set[str]) -> np.ndarray:
    return np.fromiter((i not in drop for i in ids), dtype=bool, count=len(ids))


def _merge(
    base: dict[str, np.ndarray], delta: dict[str, np.ndarray], generation: int
) -> dict[str, np.ndarray]:
    """The index a base and its delta describe: base rows not removed or superseded by a delta
    row, in base order (sorted by id), then the delta's rows (sorted by id)."""
    drop = set(delta["ids"]) | set(delta["removed"])
    keep = _not_in(base["ids"], drop) if drop else None
    kept = base if keep is None or keep.all() else _take(base, keep)  # appends: no copy
    out = _concat(kept, {k: v for k, v in delta.items() if k not in _SCALAR_KEYS})
    out["generation"] = np.array(generation, dtype=np.int64)
    return out


def _extend_delta(
    base: dict[str, np.ndarray],
    delta: dict[str, np.ndarray] | None,
    changed: set[str],
    removed: set[str],
    new_rows: Sequence[IndexRow],
    generation: int,
) -> dict[str, np.ndarray] | None:
    """The delta after a write (rows of ``changed`` replaced by ``new_rows``, ``removed``
    dropped), or ``None`` when only a compaction can decide (a row of another model, or the
    last row of the index's model possibly gone)."""
    for kind in ("visual", "text"):
        if np.any(base[f"{kind}_status"] == ROW_MISMATCH):
            return None
    new = _new_row_columns(base, new_rows)
    if new is None:
        return None
    if delta is not None:
        start = {k: v for k, v in delta.items() if k not in ("removed", "base_generation")}
    else:
        start = _take(base, np.zeros(len(base["ids"]), dtype=bool))
    gone = changed | removed
    kept = _take(start, _not_in(start["ids"], gone)) if gone else start
    out = _concat(kept, new)
    order = np.argsort(out["ids"].astype(str), kind="stable")
    out = {k: (v if k in _SCALAR_KEYS else v[order]) for k, v in out.items()}
    out["generation"] = np.array(generation, dtype=np.int64)
    out["base_generation"] = np.array(int(base["generation"]), dtype=np.int64)
    prior = set() if delta is None else set(delta["removed"])
    rem = np.empty(len(prior | removed), dtype=object)
    rem[:] = sorted(prior | removed)
    out["removed"] = rem
    for kind in ("visual", "text"):
        if not str(base[f"{kind}_model"]):
            continue
        left = int(np.count_nonzero(base[f"{kind}_status"] == ROW_OK)) - len(rem) - len(out["ids"])
        if left <= 0 and not np.any(out[f"{kind}_status"] == ROW_OK):
            return None  # the index's model might lose its last row: re-decide by compacting
    return out


@dataclass(frozen=True)
class BulkAddReport:
    """What :meth:`MemoryStore.add_batches` did.

    Attributes:
        added: ids stored, in order (fresh ids where ``on_conflict="new-id"`` renamed one).
        skipped: ids left out because they were already used (``on_conflict="skip"``).
        batches: commits made.
    """

    added: tuple[str, ...]
    skipped: tuple[str, ...]
    batches: int


def content_id(entry: MemoryEntry) -> str:
    """A stable id from an entry's content: ``"<object slug>-<12 hex>"``, the hex a sha256 of
    its object, task, grasp and arrays. The same entry always gets the same id, so a bulk add
    of entries keyed so is resumable without the caller keeping ids
    (:meth:`MemoryStore.add_batches`)."""
    e = dataclasses.replace(entry, revision=1)
    meta, data = encode_entry(e, "rev-1.npz", compress=False)
    key = [meta["object_name"], meta["task"], meta["source"], meta["grasp"], meta["text_model"]]
    digest = sha256_hex(dumps_meta({"k": key}) + data)
    return f"{_slug(entry.object_name)}-{digest[:12]}"


class _IndexCheck:
    """Compares an index with the live entries streamed one by one (:meth:`MemoryStore.verify`),
    keeping only each entry's model key, not the entry."""

    def __init__(self, idx: MemoryIndex | None) -> None:
        self.idx = idx
        self.pos = {} if idx is None else {eid: i for i, eid in enumerate(idx.ids)}
        self.seen: set[str] = set()
        self.visual_keys: list[tuple[str, int] | None] = []
        self.out: list[str] = []

    def add(self, e: MemoryEntry) -> None:
        self.seen.add(e.id)
        has = e.cloud.features is not None
        self.visual_keys.append((str(e.feature_model), e.cloud.feature_dim) if has else None)
        idx = self.idx
        i = self.pos.get(e.id)
        if idx is None or i is None:
            return
        eid = e.id
        if (idx.object_names[i], idx.tasks[i], idx.sources[i]) != (
            e.object_name,
            e.task,
            e.source,
        ):
            self.out.append(f"index: object/task/source of {eid} differ from the entry")
        for kind, vec, model, mat, idx_model in (
            (
                "visual",
                e.cloud.mean_feature() if has else None,
                e.feature_model,
                idx.visual,
                idx.feature_model,
            ),
            ("task", e.task_embedding, e.text_model, idx.task_embeddings, idx.text_model),
        ):
            fits = vec is not None and model == idx_model and len(vec) == mat.shape[1]
            expect = normalized(vec) if fits and vec is not None else np.zeros(mat.shape[1])
            if not np.allclose(mat[i], expect, atol=1e-5):
                self.out.append(f"index: {kind} descriptor of {eid} differs from its entry")

    def finish(self, present: set[str]) -> list[str]:
        """The problems found, after every live entry was added (``present``: the folder
        names in ``entries/``; damaged entries are reported by the caller)."""
        assert self.idx is not None
        out = []
        extra = sorted(set(self.idx.ids) - present)
        lacking = sorted(self.seen - set(self.idx.ids))
        if extra or lacking:
            out.append(f"index: lists non-entries {extra[:5]} and lacks entries {lacking[:5]}")
        out.extend(self.out)
        chosen = pick_model(self.visual_keys)
        if self.seen and (None if chosen is None else chosen[0]) != self.idx.feature_model:
            out.append("index: feature_model is not the most common backbone of the entries")
        return out


# ---- the store ---------------------------------------------------------------------------------


class MemoryStore:
    """A folder of memory entries with revisions, a trash, and a cached retrieval index.

    Args:
        root: the store folder (``memory_store/`` by default in the CLI).
        create: make a new, empty store when ``root`` holds none (``root`` may be missing or an
            empty folder). With ``create=False`` a missing store raises MemoryStoreError.
        lock_timeout: seconds to wait for the inter-process write lock.

    See the module docstring for the layout and the consistency rules.
    """

    def __init__(
        self, root: Path | str, *, create: bool = True, lock_timeout: float = 30.0
    ) -> None:
        self.root = Path(root)
        self._store_json = self.root / "store.json"
        self._entries = self.root / "entries"
        self._trash = self.root / "trash"
        self._staging = self.root / "staging"
        self.lock_timeout = float(lock_timeout)
        self._rlock = threading.RLock()
        self._lock_file: filelock.BaseFileLock | None = None
        self._lock_depth = 0
        self._index_cache: tuple[int, MemoryIndex, dict[str, np.ndarray]] | None = None
        self._catalog_cache: tuple[int, MemoryCatalog] | None = None
        # (generation, base arrays, delta arrays or None): the index files as last read/written
        self._parts: tuple[int, dict[str, np.ndarray], dict[str, np.ndarray] | None] | None = None
        self._open(create)

    def __repr__(self) -> str:
        return f"MemoryStore({str(self.root)!r})"

    # -- opening and store.json ------------------------------------------------------------------

    def _open(self, create: bool) -> None:
        if self._store_json.exists():
            self._read_store_json()
            return
        if not create:
            raise MemoryStoreError(
                f"{self.root} is not a memory store (no store.json); "
                "create one with `grim-studio memory add` or `memory import`"
            )
        if self.root.exists():
            if not self.root.is_dir():
                raise MemoryStoreError(f"{self.root} exists and is not a folder")
            stray = [p.name for p in self.root.iterdir() if not _ALLOWED_IN_NEW_ROOT.match(p.name)]
            if stray:
                raise MemoryStoreError(
                    f"refusing to create a memory store in {self.root}: the folder is not empty "
                    f"and holds no store.json (found {', '.join(sorted(stray)[:5])})"
                )
        self.root.mkdir(parents=True, exist_ok=True)
        with self._write_lock(recover=False):
            if not self._store_json.exists():
                for d in (self._entries, self._trash, self._staging):
                    d.mkdir(exist_ok=True)
                meta = {
                    "schema": STORE_SCHEMA,
                    "version": STORE_VERSION,
                    "generation": 0,
                    "created": utc_now(),
                    "updated": utc_now(),
                }
                atomic_write(self._store_json, dumps_meta(meta))
                self._write_index([], 0)

    def _read_store_json(self) -> dict[str, Any]:
        try:
            data = self._store_json.read_bytes()
        except FileNotFoundError as exc:
            raise MemoryStoreError(f"{self.root}: store.json is missing") from exc
        meta = loads_json(data, f"{self._store_json}")
        if not isinstance(meta, dict) or meta.get("schema") != STORE_SCHEMA:
            raise MemoryStoreError(f"{self._store_json}: not a grim memory store (schema)")
        version = meta.get("version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise MemoryStoreError(f"{self._store_json}: version must be an integer")
        if version > STORE_VERSION:
            raise MemoryStoreError(
                f"{self._store_json}: store version {version} is newer than this grim "
                f"understands ({STORE_VERSION}); upgrade grim"
            )
        if version < 1:
            raise MemoryStoreError(f"{self._store_json}: unknown store version {version}")
        gen = meta.get("generation")
        if not isinstance(gen, int) or isinstance(gen, bool) or gen < 0:
            raise MemoryStoreError(f"{self._store_json}: generation must be an integer >= 0")
        return meta

    def generation(self) -> int:
        """A counter bumped by every write (by any process); compare to notice changes."""
        return int(self._read_store_json()["generation"])

    def _bump_generation(self) -> int:
        meta = self._read_store_json()
        meta["generation"] = int(meta["generation"]) + 1
        meta["updated"] = utc_now()
        atomic_write(self._store_json, dumps_meta(meta))
        return int(meta["generation"])

    # -- locking -------------------------------------------------------------------------------

    @contextlib.contextmanager
    def _write_lock(self, *, recover: bool = True) -> Iterator[None]:
        """Hold the thread lock and the exclusive inter-process lock (re-entrant)."""
        with self._rlock:
            if self._lock_depth == 0:
                # filelock: flock on POSIX (as before, so older writers still exclude us),
                # msvcrt on Windows; thread_local=False because _rlock already orders threads.
                lock = filelock.FileLock(self.root / ".lock", thread_local=False)
                try:
                    lock.acquire(timeout=self.lock_timeout, poll_interval=0.005)
                except filelock.Timeout:
                    raise MemoryStoreError(
                        f"memory store {self.root} is locked by another writer "
                        f"(waited {self.lock_timeout:g} s)"
                    ) from None
                self._lock_file = lock
            self._lock_depth += 1
            try:
                if recover and self._lock_depth == 1:
                    self._quick_recover()
                yield
            finally:
                self._lock_depth -= 1
                if self._lock_depth == 0 and self._lock_file is not None:
                    self._lock_file.release()
                    self._lock_file = None

    # -- recovery ------------------------------------------------------------------------------

    def _quick_recover(self) -> list[str]:
        """Finish or undo what a killed writer left in staging/ and at the root (under lock)."""
        notes: list[str] = []
        for tmp in self.root.glob(_TMP_PREFIX + "*"):
            tmp.unlink(missing_ok=True)
            notes.append(f"removed temp file {tmp.name} of an interrupted write")
        if not self._staging.is_dir():
            return notes
        moved = False
        for stage in sorted(self._staging.iterdir()):
            if stage.is_dir() and (stage / _COMMITTED).is_file():
                self._entries.mkdir(exist_ok=True)
                for child in sorted(stage.iterdir()):
                    if child.is_dir() and not (self._entries / child.name).exists():
                        os.rename(child, self._entries / child.name)
                        moved = True
                        notes.append(f"completed an interrupted write: entries/{child.name}")
                _fsync_dir(self._entries)
            else:
                notes.append(f"removed uncommitted staging/{stage.name} of an interrupted write")
            if stage.is_dir():
                shutil.rmtree(stage)
            else:
                stage.unlink(missing_ok=True)
        if moved:
            self._bump_generation()
        for note in notes:
            log.info("%s: %s", self.root, note)
        return notes

    def _clean_entry_dir(self, d: Path) -> list[str]:
        """Remove temp files and revisions above HEAD left in one entry folder (under lock)."""
        notes = []
        head = self._head_or_none(d)
        for f in d.iterdir():
            m = _REV_ANY.match(f.name)
            if f.name.startswith(_TMP_PREFIX) or (
                head is not None and m is not None and int(m.group(1)) > head
            ):
                f.unlink(missing_ok=True)
                notes.append(f"removed {d.parent.name}/{d.name}/{f.name} of an interrupted write")
        return notes

    def recover(self) -> list[str]:
        """Clean up after killed writers (rolls committed imports forward, removes uncommitted
        leftovers) and return what was done. Never deletes committed data."""
        with self._write_lock(recover=False):
            notes = self._quick_recover()
            for base in (self._entries, self._trash):
                if base.is_dir():
                    for d in sorted(base.iterdir()):
                        if d.is_dir():
                            notes.extend(self._clean_entry_dir(d))
        return notes

    # -- reading -------------------------------------------------------------------------------

    def _head_or_none(self, d: Path) -> int | None:
        try:
            text = (d / "HEAD").read_text(encoding="utf-8")
        except (FileNotFoundError, NotADirectoryError, UnicodeDecodeError):
            return None
        if not re.fullmatch(r"[1-9][0-9]*\n?", text):
            return None
        return int(text)

    def _head(self, d: Path) -> int:
        label = f"{d.parent.name}/{d.name}"
        if not (d / "HEAD").is_file():
            raise MemoryStoreError(f"{label}: HEAD is missing (partial or damaged entry)")
        head = self._head_or_none(d)
        if head is None:
            raise MemoryStoreError(f"{label}: HEAD does not hold a revision number")
        if not (d / f"rev-{head}.json").is_file():
            raise MemoryStoreError(f"{label}: HEAD points to revision {head}, which is missing")
        return head

    def _read_meta(self, d: Path, rev: int) -> dict[str, Any]:
        where = f"{d.parent.name}/{d.name}/rev-{rev}.json"
        meta = check_meta(loads_json((d / f"rev-{rev}.json").read_bytes(), where), where)
        if meta["id"] != d.name or meta["revision"] != rev:
            raise MemoryStoreError(
                f"{where}: holds id {meta['id']!r} revision {meta['revision']}, expected "
                f"{d.name!r} revision {rev}"
            )
        if not _REV_ANY.match(meta["arrays"]["file"]) or not meta["arrays"]["file"].endswith(
            ".npz"
        ):
            raise MemoryStoreError(f"{where}: bad arrays file name {meta['arrays']['file']!r}")
        return meta

    def _load(self, d: Path, rev: int) -> MemoryEntry:
        where = f"{d.parent.name}/{d.name}/rev-{rev}"
        try:
            meta = self._read_meta(d, rev)
            data = (d / meta["arrays"]["file"]).read_bytes()
        except FileNotFoundError as exc:
            raise MemoryStoreError(f"{where}: file missing ({exc.filename})") from exc
        return decode_entry(meta, data, where)

    def _committed_stages(self) -> list[Path]:
        """Batches committed (marker written) whose renames into ``entries/`` are not all done:
        a writer is finishing them, or was killed and the next writer will."""
        if not self._staging.is_dir():
            return []
        return [st for st in sorted(self._staging.iterdir()) if (st / _COMMITTED).is_file()]

    def _live_dir(self, entry_id: str) -> Path:
        check_entry_id(entry_id)
        d = self._entries / entry_id
        if not d.is_dir():  # a committed batch not yet (or never, if killed) moved in
            pending = [st / entry_id for st in self._committed_stages()]
            d = next((p for p in pending if (p / "HEAD").is_file()), d)
        if not d.is_dir():
            d = self._entries / entry_id  # it was moved in between the two looks
            hint = (
                " (it is in the trash; restore it first)"
                if (self._trash / entry_id).is_dir()
                else ""
            )
            raise MemoryStoreError(f"no entry {entry_id!r} in {self.root}{hint}")
        return d

    def get(self, entry_id: str, revision: int | None = None) -> MemoryEntry:
        """The entry at its current revision (or at ``revision``)."""
        d = self._live_dir(entry_id)
        head = self._head(d)
        rev = head if revision is None else revision
        if not isinstance(rev, int) or not 1 <= rev <= head:
            raise MemoryStoreError(f"entry {entry_id!r} has revisions 1..{head}, not {revision!r}")
        return self._load(d, rev)

    def _list(self, base: Path) -> list[str]:
        if not base.is_dir():
            return []
        out = []
        for d in base.iterdir():
            try:
                check_entry_id(d.name)
            except InputError:
                continue
            if d.is_dir() and (d / "HEAD").is_file():
                out.append(d.name)
        return sorted(out)

    def ids(self) -> list[str]:
        """Ids of the live (committed, not deleted) entries, sorted. A batch is all-or-nothing
        for readers too: the entries of a committed batch count from its commit marker on, also
        while (or after a killed writer left) some are still in staging. The staging is listed
        first: entries only ever move from it into ``entries/``, so none is missed."""
        pending = [name for st in self._committed_stages() for name in self._list(st)]
        return sorted(set(self._list(self._entries)) | set(pending))

    def deleted_ids(self) -> list[str]:
        """Ids of the entries in the trash, sorted."""
        return self._list(self._trash)

    def __len__(self) -> int:
        return len(self.ids())

    def __contains__(self, entry_id: object) -> bool:
        return isinstance(entry_id, str) and entry_id in self.ids()

    def _summary(self, d: Path, rev: int | None = None) -> EntrySummary:
        if rev is None:  # HEAD and the metadata are read, not looked up first (list: ~1k a call)
            head = self._head_or_none(d)
            if head is None:
                raise MemoryStoreError(f"{d.parent.name}/{d.name}: no readable HEAD")
        else:
            head = rev
        return summary_from_meta(self._read_meta(d, head), f"{d.parent.name}/{d.name}")

    def summaries(
        self,
        *,
        object_name: str | None = None,
        task: str | None = None,
        source: str | None = None,
        ids: Iterable[str] | None = None,
    ) -> list[EntrySummary]:
        """Metadata of the live entries (no arrays read), filtered by exact object/task/source
        and, with ``ids``, of those entries only (read in that order: no listing of the whole
        store). Unreadable or missing entries are skipped (see :meth:`problems`)."""
        if source is not None and source not in SOURCES:
            raise InputError(f"source: {source!r} is not one of {', '.join(SOURCES)}")
        out = []
        for eid in self.ids() if ids is None else ids:
            try:
                s = self._summary(self._live_dir(eid))
            except (MemoryStoreError, OSError) as exc:
                log.warning("skipping entry %s: %s", eid, exc)
                continue
            if (
                (object_name is None or s.object_name == object_name)
                and (task is None or s.task == task)
                and (source is None or s.source == source)
            ):
                out.append(s)
        return out

    def find(self, *, object_contains: str = "", task_contains: str = "") -> list[str]:
        """Ids of the live entries whose object name and task contain the given texts (case-
        insensitive; empty matches all), sorted, answered from the index (no entry is read)."""
        ids, objects, tasks, _ = self._name_columns()
        tests = []
        for needle, col in (
            (object_contains.casefold(), objects),
            (task_contains.casefold(), tasks),
        ):
            if needle:  # one casefold per distinct name (a memory has few), then a lookup a row
                hit = {v: needle in v.casefold() for v in set(col)}
                tests.append(np.fromiter(map(hit.__getitem__, col), dtype=bool, count=len(col)))
        keep = np.logical_and.reduce(tests) if tests else np.ones(len(ids), dtype=bool)
        return sorted(ids[i] for i in np.flatnonzero(keep).tolist())

    def _name_columns(
        self,
    ) -> tuple[Sequence[str], Sequence[str], Sequence[str], Sequence[str]]:
        """Ids, object names, tasks and sources of the index rows, without its vectors when the
        index is not in memory yet (a delta is then merged for these columns only)."""
        with self._rlock:
            gen = self.generation()
            cached = self._index_cache
            if cached is None or cached[0] != gen:
                parts = self._index_parts(gen)
                if parts is not None:
                    keys = ("ids", "object_names", "tasks", "sources")
                    raw = {k: parts[0][k] for k in (*keys, "generation")}
                    if parts[1] is not None:
                        delta = {k: parts[1][k] for k in (*keys, "removed")}
                        raw = _merge(raw, delta, gen)
                    return tuple(raw[k].tolist() for k in keys)  # type: ignore[return-value]
        idx = self.index()
        return idx.ids, idx.object_names, idx.tasks, idx.sources

    def catalog(self) -> MemoryCatalog:
        """The names of every live entry, to search and page through without reading an entry
        (:class:`~grim.memory.catalog.MemoryCatalog`; cached until the next write)."""
        with self._rlock:
            gen = self.generation()
            if self._catalog_cache is not None and self._catalog_cache[0] == gen:
                return self._catalog_cache[1]
            cat = MemoryCatalog(*self._name_columns())
            self._catalog_cache = (gen, cat)
            return cat

    def entries(
        self,
        *,
        object_name: str | None = None,
        task: str | None = None,
        source: str | None = None,
    ) -> list[MemoryEntry]:
        """The live entries (current revisions) matching the filters; corrupt ones are skipped
        with a warning (see :meth:`problems`)."""
        out = []
        for s in self.summaries(object_name=object_name, task=task, source=source):
            try:
                out.append(self.get(s.id))
            except (MemoryStoreError, OSError) as exc:
                log.warning("skipping entry %s: %s", s.id, exc)
        return out

    def provenance(self, entry_id: str, revision: int | None = None) -> str:
        """The provenance notes of an entry (current revision unless ``revision``), read from
        its metadata only (no arrays)."""
        d = self._live_dir(entry_id)
        head = self._head(d)
        rev = head if revision is None else revision
        if not isinstance(rev, int) or not 1 <= rev <= head:
            raise MemoryStoreError(f"entry {entry_id!r} has revisions 1..{head}, not {revision!r}")
        return str(self._read_meta(d, rev)["provenance"])

    def revisions(self, entry_id: str) -> list[EntrySummary]:
        """Summaries of every revision of an entry, oldest first."""
        d = self._live_dir(entry_id)
        head = self._head(d)
        return [self._summary(d, k) for k in range(1, head + 1)]

    def new_id(self, object_name: str, task: str | None = None) -> str:
        """A fresh id (unused in entries and trash): with a ``task``, one that reads like the
        shipped ids, ``"mug-drink"``, then ``"mug-drink-2"``, ...; without, ``"mug-3f2a9c1b"``."""
        if task is None or not task.strip():
            return self._fresh_id(object_name, set())
        base = f"{_slug(object_name)}-{_slug(task)}"[:70].strip("-")
        for k in range(1, 1000):
            candidate = base if k == 1 else f"{base}-{k}"
            if not self._id_used(candidate):
                return candidate
        return self._fresh_id(object_name, set())

    def _id_used(self, entry_id: str) -> bool:
        return (self._entries / entry_id).exists() or (self._trash / entry_id).exists()

    def _fresh_id(self, object_name: str, taken: set[str]) -> str:
        while True:
            candidate = f"{_slug(object_name)}-{secrets.token_hex(4)}"
            if candidate not in taken and not self._id_used(candidate):
                return candidate

    # -- writing -------------------------------------------------------------------------------

    def add(self, entry: MemoryEntry) -> MemoryEntry:
        """Store a new entry (as revision 1). Raises MemoryStoreError if its id is taken."""
        return self.add_many([entry], on_conflict="error")[0]

    def add_many(
        self, entries: Iterable[MemoryEntry], *, on_conflict: OnConflict = "error"
    ) -> list[MemoryEntry]:
        """Store several new entries all-or-nothing; returns them as stored (revision 1).

        ``on_conflict`` says what to do with an id already used in the store (live or trash) or
        earlier in ``entries``: ``"error"`` refuses the whole batch (nothing is written),
        ``"new-id"`` stores it under a fresh id, ``"skip"`` leaves it out.
        """
        if on_conflict not in ON_CONFLICT:
            raise InputError(f"on_conflict: {on_conflict!r} is not one of {', '.join(ON_CONFLICT)}")
        batch = list(entries)
        for e in batch:
            if not isinstance(e, MemoryEntry):
                raise InputError(f"add: expected MemoryEntry objects, got {type(e).__name__}")
        with self._write_lock():
            taken: set[str] = set()  # ids of this batch; the folders are checked one by one
            plan: list[MemoryEntry] = []
            conflicts: list[str] = []
            for e in batch:
                if e.id in taken or self._id_used(e.id):
                    if on_conflict == "error":
                        conflicts.append(e.id)
                        continue
                    if on_conflict == "skip":
                        continue
                    e = dataclasses.replace(e, id=self._fresh_id(e.object_name, taken))
                if e.revision != 1:
                    e = dataclasses.replace(e, revision=1)
                taken.add(e.id)
                plan.append(e)
            if conflicts:
                raise MemoryStoreError(
                    f"entry id(s) already in {self.root}: {', '.join(conflicts)} "
                    "(pick new ids, or correct the existing entries)"
                )
            if not plan:
                return []
            encoded = _encode_all(plan)  # fails before any change
            old_gen = self.generation()
            new_gen = self._bump_generation()
            _pause_point("after-generation")
            self._staging.mkdir(exist_ok=True)
            self._entries.mkdir(exist_ok=True)
            stage = self._staging / f"{time.time_ns()}-{os.getpid()}-{secrets.token_hex(4)}"
            stage.mkdir()
            committed = False
            try:
                written: list[Path] = []
                for e, (meta, data) in zip(plan, encoded, strict=True):
                    d = stage / e.id
                    d.mkdir()
                    _write_staged(d / "rev-1.npz", data)
                    _pause_point("after-arrays")
                    _write_staged(d / "rev-1.json", dumps_meta(meta))
                    _pause_point("after-metadata")
                    _write_staged(d / "HEAD", b"1\n")
                    written += [d / "rev-1.npz", d / "rev-1.json", d / "HEAD", d]
                _fsync_all(written)  # all durable before the commit below
                _pause_point("before-commit")
                if len(plan) > 1:  # several renames: a marker makes them one commit
                    _fsync_dir(stage)
                    _write_synced(stage / _COMMITTED, b"")
                    _fsync_dir(stage)
                committed = True
                for i, e in enumerate(plan):
                    os.rename(stage / e.id, self._entries / e.id)
                    if i == 0:
                        _pause_point("mid-commit")
                _fsync_dir(self._entries)
                shutil.rmtree(stage)
            except BaseException:
                if not committed:  # an error (disk full, ...) before the commit: leave nothing
                    shutil.rmtree(stage, ignore_errors=True)
                raise
            _pause_point("after-commit")
            self._refresh_index(
                old_gen,
                new_gen,
                changed=[e.id for e in plan],
                removed=[],
                rows=[row_from_entry(e) for e in plan],  # as written: no need to read back
            )
        return plan

    def add_batches(
        self,
        entries: Iterable[MemoryEntry],
        *,
        batch_size: int = 256,
        on_conflict: OnConflict = "skip",
        progress: Callable[[int], None] | None = None,
    ) -> BulkAddReport:
        """Store a stream of entries in all-or-nothing batches of ``batch_size``, holding one
        batch in memory at a time; returns what was added and skipped.

        Resumable: with ``on_conflict="skip"`` (the default) an id already in the store is left
        out, so a bulk add that was interrupted (killed, out of disk) and is run again with the
        same ids stores only the entries whose batch had not committed -- nothing is encoded or
        written twice. Give entries stable ids for that (a client-given id, or
        :func:`content_id`). ``progress`` is called with the number of entries handled so far
        after each batch.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise InputError(f"batch_size: must be a positive integer, got {batch_size!r}")
        added: list[str] = []
        skipped: list[str] = []
        batches = 0
        seen = 0
        batch: list[MemoryEntry] = []

        def flush() -> None:
            nonlocal batches
            stored = self.add_many(batch, on_conflict=on_conflict)
            renamed = {e.id for e in stored}
            added.extend(e.id for e in stored)
            if on_conflict == "skip":
                skipped.extend(e.id for e in batch if e.id not in renamed)
            batches += 1
            batch.clear()
            if progress is not None:
                progress(seen)

        for e in entries:
            batch.append(e)
            seen += 1
            if len(batch) >= batch_size:
                flush()
        if batch:
            flush()
        return BulkAddReport(added=tuple(added), skipped=tuple(skipped), batches=batches)

    def correct(
        self,
        entry_id: str,
        *,
        task: str | None = None,
        object_name: str | None = None,
        grasp: Grasp | None = None,
        cloud: FeatureCloud | None = None,
        provenance: str | None = None,
        task_embedding: np.ndarray | None = None,
        text_model: str | None = None,
        source: str | None = None,
        expected_revision: int | None = None,
    ) -> MemoryEntry:
        """Make a new revision of an entry with the given fields changed; earlier revisions stay
        readable (:meth:`revisions`, ``get(id, revision=k)``).

        ``provenance`` replaces the notes (pass the old text plus yours to append). Changing
        ``task`` without a new ``task_embedding`` drops the embedding (it would describe the old
        text). A revision that changes no array reuses the previous revision's ``.npz``.
        ``expected_revision`` makes the write conditional: it is refused, and nothing written,
        unless the entry is still at that revision (a change computed from revision k must not
        overwrite a revision k + 1 another writer made meanwhile).
        """
        with self._write_lock():
            d = self._live_dir(entry_id)
            self._clean_entry_dir(d)
            head = self._head(d)
            if expected_revision is not None and expected_revision != head:
                raise MemoryStoreError(
                    f"entry {entry_id!r} is at revision {head}, not {expected_revision}: it was "
                    "changed meanwhile; read it again and redo the change"
                )
            cur = self._load(d, head)
            changes: dict[str, Any] = {}
            for name, val in (
                ("task", task),
                ("object_name", object_name),
                ("grasp", grasp),
                ("cloud", cloud),
                ("provenance", provenance),
                ("source", source),
            ):
                if val is not None:
                    changes[name] = val
            if task_embedding is not None:
                changes["task_embedding"] = task_embedding
                changes["text_model"] = text_model or cur.text_model
            elif text_model is not None:
                raise InputError("correct: text_model given without task_embedding")
            elif task is not None and task.strip() != cur.task:
                changes["task_embedding"] = None
                changes["text_model"] = None
            if not changes:
                raise InputError("correct: nothing to change (give at least one field)")
            new = dataclasses.replace(cur, **changes, revision=head + 1, created=utc_now())
            rev = head + 1
            meta, data = encode_entry(new, f"rev-{rev}.npz", compress=False)
            prev = self._read_meta(d, head)
            arrays_same = meta["arrays"]["sha256"] == prev["arrays"]["sha256"] or (
                "cloud" not in changes and "task_embedding" not in changes
            )
            if arrays_same:
                meta["arrays"] = dict(prev["arrays"])
            meta["corrects_revision"] = head
            meta["changed"] = sorted(changes)
            old_gen = self.generation()
            new_gen = self._bump_generation()
            if not arrays_same:
                atomic_write(d / f"rev-{rev}.npz", data)
            _pause_point("after-arrays")
            atomic_write(d / f"rev-{rev}.json", dumps_meta(meta))
            _pause_point("after-metadata")
            atomic_write(d / "HEAD", f"{rev}\n".encode())
            _pause_point("after-commit")
            self._refresh_index(old_gen, new_gen, changed=[entry_id], removed=[])
            return self._load(d, rev)

    def add_view(
        self,
        entry_id: str,
        view: FeatureCloud,
        *,
        camera_position: np.ndarray | None = None,
        note: str = "",
        config: ViewMergeConfig | None = None,
    ) -> MergedView:
        """Register another view of an entry's object to it, merge it into its cloud and store
        the result as a new revision (:func:`grim.memory.views.merge_view`; the grasp is kept).

        The registration runs without the write lock (it takes seconds); the write is then
        conditional on the entry still being at the revision that was merged
        (``correct(expected_revision=...)``). A view that does not register raises
        :class:`~grim.errors.RegistrationError` and nothing is written. Returns the merge with
        ``entry`` as stored.
        """
        from grim.memory.views import merge_view

        entry = self.get(entry_id)
        merged = merge_view(entry, view, camera_position=camera_position, note=note, config=config)
        stored = self.correct(
            entry_id,
            cloud=merged.entry.cloud,
            provenance=merged.entry.provenance,
            expected_revision=entry.revision,
        )
        return dataclasses.replace(merged, entry=stored)

    def delete(self, entry_id: str) -> None:
        """Move an entry (all its revisions) to the trash; :meth:`restore` brings it back."""
        with self._write_lock():
            d = self._live_dir(entry_id)
            if (self._trash / entry_id).exists():
                raise MemoryStoreError(f"trash/{entry_id} already exists; purge it first")
            self._trash.mkdir(exist_ok=True)
            old_gen = self.generation()
            new_gen = self._bump_generation()
            _pause_point("after-generation")
            os.rename(d, self._trash / entry_id)
            _fsync_dir(self._entries)
            _fsync_dir(self._trash)
            self._refresh_index(old_gen, new_gen, changed=[], removed=[entry_id])

    def restore(self, entry_id: str) -> MemoryEntry:
        """Bring a deleted entry back from the trash; returns its current revision."""
        check_entry_id(entry_id)
        with self._write_lock():
            src = self._trash / entry_id
            if not src.is_dir():
                raise MemoryStoreError(f"no entry {entry_id!r} in the trash of {self.root}")
            if (self._entries / entry_id).exists():
                raise MemoryStoreError(f"entry {entry_id!r} is already live in {self.root}")
            self._head(src)
            old_gen = self.generation()
            new_gen = self._bump_generation()
            self._entries.mkdir(exist_ok=True)
            os.rename(src, self._entries / entry_id)
            _fsync_dir(self._trash)
            _fsync_dir(self._entries)
            self._refresh_index(old_gen, new_gen, changed=[entry_id], removed=[])
            return self.get(entry_id)

    def purge(self, entry_id: str) -> None:
        """Delete an entry from the trash for good."""
        check_entry_id(entry_id)
        with self._write_lock():
            src = self._trash / entry_id
            if not src.is_dir():
                raise MemoryStoreError(f"no entry {entry_id!r} in the trash of {self.root}")
            old_gen = self.generation()
            new_gen = self._bump_generation()
            self._staging.mkdir(exist_ok=True)
            doomed = self._staging / f"purge-{secrets.token_hex(4)}"
            os.rename(src, doomed)
            _fsync_dir(self._trash)
            shutil.rmtree(doomed)
            # the trash is not indexed: only the stamp moves (else a purge made the next
            # index() rebuild from every entry)
            self._refresh_index(old_gen, new_gen, changed=[], removed=[])

    # -- the index -----------------------------------------------------------------------------

    def _row(self, entry_id: str) -> IndexRow:
        """The index row of a live entry, reading only its metadata and two small arrays."""
        d = self._entries / entry_id
        head = self._head(d)
        meta = self._read_meta(d, head)
        where = f"entries/{entry_id}/rev-{head}"
        data = (d / meta["arrays"]["file"]).read_bytes()
        if sha256_hex(data) != meta["arrays"]["sha256"]:
            raise MemoryStoreError(f"{where}: arrays do not match their recorded sha256")
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            vis = npz["global_visual"] if "global_visual" in npz.files else None
            emb = npz["task_embedding"] if "task_embedding" in npz.files else None
        for name, arr in (("global_visual", vis), ("task_embedding", emb)):
            if arr is not None and (arr.ndim != 1 or arr.dtype.kind != "f" or not arr.size):
                raise MemoryStoreError(f"{where}: {name} must be a non-empty float vector")
            if arr is not None and not np.isfinite(arr).all():  # skipped, not indexed
                raise MemoryStoreError(f"{where}: {name} holds NaN or inf")
        return IndexRow(
            id=entry_id,
            object_name=meta["object_name"],
            task=meta["task"],
            source=meta["source"],
            revision=head,
            feature_model=meta["feature_model"] if vis is not None else None,
            visual=None if vis is None else normalized(vis),
            text_model=meta["text_model"] if emb is not None else None,
            text=None if emb is None else normalized(emb),
        )

    def _rows(self) -> list[IndexRow]:
        rows = []
        for eid in self.ids():
            try:
                rows.append(self._row(eid))
            except (MemoryStoreError, OSError, ValueError) as exc:
                log.warning("index: skipping entry %s: %s", eid, exc)
        return rows

    def _load_packed(self, name: str, *, delta: bool = False) -> dict[str, np.ndarray] | None:
        """One index file (base or delta) unpacked, or ``None`` when missing or unreadable
        (a damaged cache is rebuilt, never fatal)."""
        path = self.root / name
        try:
            with np.load(path, allow_pickle=False) as npz:
                extra = _DELTA_FILE_EXTRA if delta else frozenset()
                files = set(npz.files)
                external = not delta and files == _INDEX_KEYS - _VECTOR_KEYS
                if files != _INDEX_KEYS | extra and not external:
                    return None  # another layout (an older version): rebuilt
                raw = _unpacked_index(npz, external=external)
                if external:
                    raw.update(self._mapped_vectors(int(raw["generation"]), raw))
                if delta:
                    raw["base_generation"] = npz["base_generation"]
                    raw["removed"] = _unpack_text(npz, "removed", None)
        except FileNotFoundError:
            return None
        except Exception as exc:
            log.warning("%s: unreadable %s (%s); rebuilding", self.root, name, exc)
            return None
        return raw

    def _vector_path(self, generation: int, kind: str) -> Path:
        return self.root / _VECTOR_DIR / f"{kind}-{generation}.npy"

    def _mapped_vectors(self, generation: int, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The vector blocks of a large base, memory-mapped read-only (ValueError when they do
        not fit the base's rows and dimensions; FileNotFoundError when gone)."""
        out = {}
        for kind in _VECTOR_KEYS:
            arr = np.load(self._vector_path(generation, kind), mmap_mode="r", allow_pickle=False)
            dims = raw[f"{kind}_row_dims"]
            ok = raw[f"{kind}_status"] == ROW_OK
            want = int(dims[ok][0]) if ok.any() else arr.shape[-1]
            if arr.dtype != np.float32 or arr.shape != (len(raw["revisions"]), want):
                raise ValueError(f"{_VECTOR_DIR}/{kind}-{generation}.npy: wrong shape or dtype")
            out[kind] = arr
        return out

    def _file_generation(self, name: str) -> int | None:
        """The generation stamp of an index file, reading only that member."""
        try:
            with np.load(self.root / name, allow_pickle=False) as npz:
                return int(npz["generation"])
        except Exception:
            return None

    def _index_parts(
        self, generation: int
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None] | None:
        """The base index and its delta (``None`` when the base alone is current) as of
        ``generation``, or ``None`` when the files on disk are not fresh for it."""
        if self._parts is not None and self._parts[0] == generation:
            return self._parts[1], self._parts[2]
        base_gen = self._file_generation(_BASE)
        if base_gen is None:
            return None
        if self._parts is not None and int(self._parts[1]["generation"]) == base_gen:
            base: dict[str, np.ndarray] | None = self._parts[1]  # unchanged since last read
        else:
            base = self._load_packed(_BASE)
        if base is None or int(base["generation"]) != base_gen:
            return None
        delta = None
        if base_gen != generation:
            delta = self._load_packed(_DELTA, delta=True)
            if (
                delta is None
                or int(delta["generation"]) != generation
                or int(delta["base_generation"]) != base_gen
            ):
                return None
        self._parts = (generation, base, delta)
        return base, delta

    def _read_index_arrays(self, generation: int) -> dict[str, np.ndarray] | None:
        parts = self._index_parts(generation)
        if parts is None:
            return None
        raw = parts[0] if parts[1] is None else _merge(parts[0], parts[1], generation)
        for kind in _VECTOR_KEYS:  # ours alone: the index can share them (no read-only copy)
            raw[kind].flags.writeable = False
        n = len(raw["ids"])
        if any(len(v) != n for k, v in raw.items() if k not in _SCALAR_KEYS):
            log.warning("%s: inconsistent index (column lengths); rebuilding", self.root)
            self._parts = None
            return None
        return raw

    def _write_index(self, rows: Sequence[IndexRow], generation: int) -> dict[str, np.ndarray]:
        raw, _ = _assemble(rows, generation)
        self._save_index(raw)
        return raw

    def _save_index(self, raw: dict[str, np.ndarray]) -> None:
        """Write a compacted index: the base alone (any delta is dropped)."""
        packed = _packed_index(raw)
        gen = int(raw["generation"])
        vec_dir = self.root / _VECTOR_DIR
        if len(raw["ids"]) >= APPEND_MIN_ROWS:  # vectors beside, memory-mapped on read
            vec_dir.mkdir(exist_ok=True)
            for kind in _VECTOR_KEYS:
                path = self._vector_path(gen, kind)
                tmp = path.with_name(f"{_TMP_PREFIX}{os.getpid()}-{path.name}")
                np.save(tmp, np.ascontiguousarray(packed.pop(kind), dtype=np.float32))
                os.replace(tmp, path)
        buf = io.BytesIO()
        np.savez(buf, **packed)  # type: ignore[arg-type]
        atomic_write(self.root / _BASE, buf.getvalue(), durable=False)
        if vec_dir.is_dir():  # vectors of older bases (a reader still mapping one keeps it)
            keep = {self._vector_path(gen, k).name for k in _VECTOR_KEYS}
            for f in vec_dir.iterdir():
                if f.name not in keep:
                    f.unlink(missing_ok=True)
        atomic_write(self.root / "index.json", dumps_meta(_index_summary(raw)), durable=False)
        (self.root / _DELTA).unlink(missing_ok=True)  # stale now: its base stamp is gone
        self._parts = (int(raw["generation"]), raw, None)

    def _refresh_index(
        self,
        old_gen: int,
        new_gen: int,
        *,
        changed: Sequence[str],
        removed: Sequence[str],
        rows: Sequence[IndexRow] | None = None,
    ) -> None:
        """After a write (under lock): bring the index to ``new_gen`` when it was fresh at
        ``old_gen``, else leave it stale. A large index appends to its delta (a batch costs its
        own rows, not a rewrite of the whole index); a small one, or a delta past
        :data:`COMPACT_FRACTION` of the base, is compacted into one base file. ``rows`` are the
        new rows of ``changed`` when the caller has them (else they are read back)."""
        parts = self._index_parts(old_gen)
        if parts is None:
            return
        base, delta = parts
        try:
            new_rows = list(rows) if rows is not None else [self._row(eid) for eid in changed]
        except (MemoryStoreError, OSError, ValueError):
            return
        self._index_cache = None
        n_base = len(base["ids"])
        if n_base >= APPEND_MIN_ROWS:
            grown = _extend_delta(base, delta, set(changed), set(removed), new_rows, new_gen)
            if grown is not None:
                size = len(grown["ids"]) + len(grown["removed"])
                if size <= max(APPEND_MIN_ROWS // 4, int(n_base * COMPACT_FRACTION)):
                    self._save_delta(grown)
                    self._parts = (new_gen, base, grown)
                    return
        raw = base if delta is None else _merge(base, delta, old_gen)
        gone = set(changed) | set(removed)
        patched = _patch_arrays(raw, gone, new_rows, new_gen)
        if patched is None:
            old_rows = _rows_from_arrays(raw)
            if old_rows is None:
                self._parts = None
                (self.root / _DELTA).unlink(missing_ok=True)
                return  # stale: the next index() rebuilds from the entries
            patched = _assemble([*(r for r in old_rows if r.id not in gone), *new_rows], new_gen)[0]
        self._save_index(patched)

    def _save_delta(self, delta: dict[str, np.ndarray]) -> None:
        packed = _packed_index(
            {k: v for k, v in delta.items() if k not in ("removed", "base_generation")}
        )
        enc = [str(s).encode("utf-8") for s in delta["removed"]]
        packed["removed_utf8"] = np.frombuffer(b"".join(enc), dtype=np.uint8)
        packed["removed_ends"] = np.cumsum([len(e) for e in enc], dtype=np.int64)
        packed["base_generation"] = delta["base_generation"]
        buf = io.BytesIO()
        np.savez(buf, **packed)  # type: ignore[arg-type]
        atomic_write(self.root / _DELTA, buf.getvalue(), durable=False)

    def index(self) -> MemoryIndex:
        """Global descriptors of all live entries (cached on disk, rebuilt only when stale)."""
        with self._rlock:
            gen = self.generation()
            if self._index_cache is not None and self._index_cache[0] == gen:
                return self._index_cache[1]
            raw = self._read_index_arrays(gen)
            idx = self._checked_index(raw)
            if raw is None or idx is None:
                try:
                    with self._write_lock():
                        gen = self.generation()
                        raw = self._read_index_arrays(gen)
                        idx = self._checked_index(raw)
                        if raw is None or idx is None:
                            raw = self._write_index(self._rows(), gen)
                            idx = index_from_arrays(raw, checked=True)
                except OSError as exc:  # a read-only store: build in memory only
                    if exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                        raise
                    gen = self.generation()
                    raw, _ = _assemble(self._rows(), gen)
                    idx = index_from_arrays(raw, checked=True)
            self._index_cache = (gen, idx, raw)
            return idx

    def migrate(self) -> list[str]:
        """Bring a store written by an older grim to the current layout; returns what was done
        (empty: it was current already, nothing was written). Idempotent.

        The entries' layout has not changed; what has is the retrieval index (packed text
        columns, vectors beside a large base, the append delta). An old store keeps working
        without this -- its index is only a cache and is rebuilt when it does not read -- but
        the rebuild reads every entry, which a store of 100k entries should pay once, here,
        not in the first retrieval of every read-only process.
        """
        with self._write_lock(recover=False):
            notes = self.recover()
            gen = self.generation()
            self._parts = None
            self._index_cache = None
            if self._index_parts(gen) is None:
                rows = self._rows()
                self._write_index(rows, gen)
                notes.append(
                    f"rebuilt the retrieval index ({len(rows)} entries) in the current format"
                )
            return notes

    def _checked_index(self, raw: dict[str, np.ndarray] | None) -> MemoryIndex | None:
        """The index of arrays read from disk, or ``None`` when they do not make a valid one
        (non-finite vectors, ...): then it is rebuilt from the entries."""
        if raw is None:
            return None
        try:  # every vector in the index files was checked finite when it was written
            return index_from_arrays(raw, checked=True)
        except Exception as exc:
            log.warning("%s: inconsistent index (%s); rebuilding", self.root, exc)
            self._parts = None
            return None

    def index_gaps(self) -> dict[str, dict[str, str]]:
        """Entries whose index row is zero, with the reason:
        ``{"visual": {id: reason}, "text": {id: reason}}`` (see "Mixed backbones" above)."""
        self.index()
        with self._rlock:
            assert self._index_cache is not None
            raw = self._index_cache[2]
        return {"visual": _gaps(raw, "visual"), "text": _gaps(raw, "text")}

    # -- checking ------------------------------------------------------------------------------

    def _check_dir(self, d: Path, *, all_revisions: bool) -> tuple[list[str], MemoryEntry | None]:
        label = f"{d.parent.name}/{d.name}"
        try:
            check_entry_id(d.name)
        except InputError:
            return [f"{label}: not a valid entry id (stray file or folder)"], None
        if not d.is_dir():
            return [f"{label}: a file where an entry folder should be"], None
        try:
            head = self._head(d)
        except MemoryStoreError as exc:
            return [str(exc)], None
        problems: list[str] = []
        current: MemoryEntry | None = None
        revs = range(1, head + 1) if all_revisions else range(head, head + 1)
        for k in revs:
            try:
                e = self._load(d, k)
            except (MemoryStoreError, OSError) as exc:
                problems.append(str(exc))
                continue
            if k == head:
                current = e
        return problems, current

    def problems(self) -> list[str]:
        """What readers skip or ignore right now: corrupt or partial live entries (current
        revision checked fully, with checksums) and leftovers of interrupted writes."""
        out: list[str] = []
        if self._entries.is_dir():
            for d in sorted(self._entries.iterdir()):
                out.extend(self._check_dir(d, all_revisions=False)[0])
        out.extend(self._leftovers())
        return out

    def _leftovers(self) -> list[str]:
        out = []
        for tmp in sorted(self.root.glob(_TMP_PREFIX + "*")):
            out.append(f"{tmp.name}: temp file of an interrupted write (removed by the next write)")
        if self._staging.is_dir():
            for stage in sorted(self._staging.iterdir()):
                state = (
                    "committed, completed by the next write"
                    if (stage / _COMMITTED).is_file()
                    else "uncommitted, removed by the next write"
                )
                out.append(f"staging/{stage.name}: interrupted write ({state})")
        for base in (self._entries, self._trash):
            if not base.is_dir():
                continue
            for d in sorted(base.iterdir()):
                head = self._head_or_none(d) if d.is_dir() else None
                if head is None:
                    continue
                for f in sorted(d.iterdir()):
                    m = _REV_ANY.match(f.name)
                    if f.name.startswith(_TMP_PREFIX) or (m and int(m.group(1)) > head):
                        out.append(
                            f"{base.name}/{d.name}/{f.name}: left by an interrupted write "
                            "(removed by the next write to this entry)"
                        )
        return out

    def verify(
        self, *, recover: bool = True, progress: Callable[[int, int], None] | None = None
    ) -> list[str]:
        """Check everything; an empty list means the store is consistent.

        Checks ``store.json``; every revision of every live and trashed entry (metadata schema,
        ids, HEAD, checksums, arrays, a valid :class:`MemoryEntry`); that no id is both live and
        in the trash; and that the index equals a recomputation from the entries' features.
        With ``recover`` (default) leftovers of killed writers are cleaned first (see
        :meth:`recover`); without it, a committed but unfinished write is reported. Entries are
        read one at a time (memory stays flat however large the store); ``progress`` is called
        with ``(folders checked, folders in all)`` before the first and after each.
        """
        try:
            self._read_store_json()
        except MemoryStoreError as exc:
            return [str(exc)]
        with self._lock_unless_read_only():  # a writer mid-commit is not a problem
            return self._verify(recover, progress)

    @contextlib.contextmanager
    def _lock_unless_read_only(self) -> Iterator[None]:
        """The write lock, or nothing where the store cannot be written (no writer either)."""
        cm = self._write_lock(recover=False)
        try:
            cm.__enter__()
        except OSError as exc:
            if exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise
            yield
            return
        try:
            yield
        finally:
            cm.__exit__(None, None, None)

    def _verify(
        self, recover: bool, progress: Callable[[int, int], None] | None = None
    ) -> list[str]:
        problems: list[str] = []
        if recover:
            try:
                self.recover()
            except OSError as exc:
                if exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                    raise
                log.warning("cannot recover a read-only store: %s", exc)
        elif self._staging.is_dir():
            for stage in sorted(self._staging.iterdir()):
                if (stage / _COMMITTED).is_file():
                    problems.append(f"staging/{stage.name}: a committed write is unfinished")
        try:
            idx: MemoryIndex | None = self.index()
        except (MemoryStoreError, OSError) as exc:
            problems.append(f"index: cannot be built ({exc})")
            idx = None
        check = _IndexCheck(idx)
        dirs = [d for base in (self._entries, self._trash) if base.is_dir() for d in base.iterdir()]
        dirs.sort(key=lambda d: (d.parent.name != "entries", d.name))
        # one entry in memory at a time: a 100k-entry store does not fit in RAM as entries
        if progress is not None:
            progress(0, len(dirs))
        for k, d in enumerate(dirs):
            probs, cur = self._check_dir(d, all_revisions=True)
            problems.extend(probs)
            if cur is not None and d.parent == self._entries:
                check.add(cur)
            if progress is not None:
                progress(k + 1, len(dirs))
        both = set(self.ids()) & set(self.deleted_ids())
        for eid in sorted(both):
            problems.append(f"{eid}: is both live and in the trash")
        if idx is not None:
            present = {p.name for p in self._entries.iterdir()} if self._entries.is_dir() else set()
            problems.extend(check.finish(present))
        return problems
