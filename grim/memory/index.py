"""The retrieval index over memory entries, built by one rule for the store and for entries held
in memory (:func:`index_from_entries`).

One row per entry: its L2-normalised global visual descriptor (mean feature) and task
embedding. The most common ``(model, dim)`` among the rows that have a vector wins (ties broken
by name); rows with another model or none stay zero (cosine 0), so a half re-featurized memory
stays usable and the odd entries are visible (:meth:`grim.memory.MemoryStore.index_gaps`).
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from grim.errors import InputError
from grim.memory._codec import normalized
from grim.types import MemoryEntry, MemoryIndex

__all__ = [
    "IndexRow",
    "StoredIndex",
    "assemble_index",
    "check_finite_rows",
    "index_from_arrays",
    "index_from_entries",
]

ROW_OK, ROW_ABSENT, ROW_MISMATCH = 0, 1, 2
"""Per-row status of a vector in an assembled index: used, absent, or of another model."""


@dataclass(frozen=True)
class IndexRow:
    """What the index needs to know about one entry."""

    id: str
    object_name: str
    task: str
    source: str
    revision: int
    feature_model: str | None
    visual: np.ndarray | None  # (D,) L2-normalised mean feature
    text_model: str | None
    text: np.ndarray | None  # (E,) L2-normalised task embedding


_TRUST = threading.local()
"""Set only while :func:`index_from_arrays` builds a :class:`StoredIndex` (per thread)."""


class StoredIndex(MemoryIndex):
    """A :class:`~grim.types.MemoryIndex` whose vectors were checked when they were written.

    Every vector the store puts into an index file is checked finite and of the index's
    dimension when it is written (:func:`assemble_index` and the store's append path call
    :func:`check_finite_rows`), and a reader checks the files' shapes, dtypes and sizes, so the
    index of a store is built without the finiteness scan of the
    :class:`~grim.types.MemoryIndex` constructor: at 100k rows that scan reads the ~200 MB of
    memory-mapped vectors, several times the cost of everything else a fresh process does.

    The scan is skipped only for an index built by ``index_from_arrays(..., checked=True)``; any other
    construction (a caller's ``StoredIndex(...)`` or ``dataclasses.replace``) gets the full
    check of the base class, whatever arrays it is given.
    """

    def __post_init__(self) -> None:
        if not getattr(_TRUST, "on", False):
            super().__post_init__()
            return
        m = len(self.ids)
        for name in ("object_names", "tasks", "sources"):
            if len(getattr(self, name)) != m:
                raise InputError(f"MemoryIndex.{name}: expected {m} items")
        vis, emb = self.visual, self.task_embeddings
        for what, a in (("visual", vis), ("task_embeddings", emb)):
            if a.dtype != np.float32 or a.ndim != 2 or a.flags.writeable or a.shape[0] != m:
                raise InputError(f"MemoryIndex.{what}: needs a read-only float32 ({m}, D) matrix")


def check_finite_rows(mat: np.ndarray, what: str) -> None:
    """Raise :class:`~grim.errors.InputError` when a vector about to enter an index is not
    finite (the write-time half of :class:`StoredIndex`'s contract)."""
    if mat.size and not np.isfinite(mat).all():
        bad = int(np.count_nonzero(~np.isfinite(mat).all(axis=-1)))
        raise InputError(f"index: {bad} {what} vector(s) hold NaN or inf")


def row_from_entry(entry: MemoryEntry) -> IndexRow:
    """The index row of an entry held in memory."""
    has_vis = entry.cloud.features is not None
    emb = entry.task_embedding
    return IndexRow(
        id=entry.id,
        object_name=entry.object_name,
        task=entry.task,
        source=entry.source,
        revision=entry.revision,
        feature_model=str(entry.feature_model) if has_vis else None,
        visual=normalized(entry.cloud.mean_feature()) if has_vis else None,
        text_model=str(entry.text_model) if emb is not None else None,
        text=None if emb is None else normalized(emb),
    )


def pick_model(keys: Sequence[tuple[str, int] | None]) -> tuple[str, int] | None:
    """The most common ``(model, dim)`` of ``keys`` (ties: the smallest), ``None`` if none."""
    counts = Counter(k for k in keys if k is not None)
    if not counts:
        return None
    return min(counts, key=lambda k: (-counts[k], k))


def assemble_index(
    rows: Sequence[IndexRow], generation: int
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The index arrays of ``rows`` in their order (the store's ``index.npz`` layout), and the
    chosen models (``{"visual_model": ..., "text_model": ...}``)."""
    m = len(rows)
    out: dict[str, np.ndarray] = {"generation": np.array(generation, dtype=np.int64)}
    info: dict[str, Any] = {}
    for kind, model_attr, vec_attr in (
        ("visual", "feature_model", "visual"),
        ("text", "text_model", "text"),
    ):
        keys: list[tuple[str, int] | None] = []
        for r in rows:
            vec = getattr(r, vec_attr)
            keys.append(None if vec is None else (getattr(r, model_attr), int(vec.shape[0])))
        chosen = pick_model(keys)
        dim = 0 if chosen is None else chosen[1]
        mat = np.zeros((m, dim), dtype=np.float32)
        status = np.full(m, ROW_ABSENT, dtype=np.int8)
        for i, (r, k) in enumerate(zip(rows, keys, strict=True)):
            if k is not None and k == chosen:
                mat[i] = getattr(r, vec_attr)
                status[i] = ROW_OK
            elif k is not None:
                status[i] = ROW_MISMATCH
        check_finite_rows(mat, kind)
        out[kind] = mat
        out[f"{kind}_status"] = status
        out[f"{kind}_row_models"] = np.array([k[0] if k else "" for k in keys], dtype=str).reshape(
            m
        )
        out[f"{kind}_row_dims"] = np.array([k[1] if k else 0 for k in keys], dtype=np.int64)
        out[f"{kind}_model"] = np.array("" if chosen is None else chosen[0])
        info[f"{kind}_model"] = None if chosen is None else chosen[0]
    for name in ("id", "object_name", "task", "source"):
        out[name + "s"] = np.array([getattr(r, name) for r in rows], dtype=str).reshape(m)
    out["revisions"] = np.array([r.revision for r in rows], dtype=np.int64).reshape(m)
    return out, info


def _readonly32(arr: np.ndarray) -> np.ndarray:
    """``arr`` as a read-only float32 array: itself when it is one (a memory map), else a
    private read-only copy (never a view of a buffer someone else may write)."""
    if isinstance(arr, np.ndarray) and arr.dtype == np.float32 and not arr.flags.writeable:
        return arr
    out = np.array(arr, dtype=np.float32, copy=True)
    out.flags.writeable = False
    return out


def _strings(col: np.ndarray, checked: bool) -> tuple[str, ...]:
    if checked and col.dtype == object:  # the store's columns hold str already
        return tuple(col.tolist())
    return tuple(map(str, col.tolist()))  # tolist: one C loop (100k rows: ms)


def index_from_arrays(raw: dict[str, np.ndarray], *, checked: bool = False) -> MemoryIndex:
    """The :class:`StoredIndex` of assembled index arrays. ``checked=True`` says every vector
    in them was checked finite when it was written (:func:`check_finite_rows`: the store's own
    files, or :func:`assemble_index` just now), so the constructor's scan is skipped; by
    default the vectors are scanned like any :class:`~grim.types.MemoryIndex`'s."""

    def build() -> StoredIndex:
        return StoredIndex(
            ids=_strings(raw["ids"], checked),
            object_names=_strings(raw["object_names"], checked),
            tasks=_strings(raw["tasks"], checked),
            sources=_strings(raw["sources"], checked),
            visual=_readonly32(raw["visual"]),
            feature_model=str(raw["visual_model"]) or None,
            task_embeddings=_readonly32(raw["text"]),
            text_model=str(raw["text_model"]) or None,
        )

    if not checked:
        return build()
    _TRUST.on = True
    try:
        return build()
    finally:
        _TRUST.on = False


def index_from_entries(entries: Sequence[MemoryEntry]) -> MemoryIndex:
    """A :class:`~grim.types.MemoryIndex` over entries held in memory (no store), rows in the
    entries' order, by the same rule as the store's index (module docstring)."""
    ents = list(entries)
    for i, e in enumerate(ents):
        if not isinstance(e, MemoryEntry):
            raise InputError(f"entries[{i}]: expected a MemoryEntry, got {type(e).__name__}")
    ids = [e.id for e in ents]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise InputError(f"entries: duplicate ids {dup}")
    raw, _ = assemble_index([row_from_entry(e) for e in ents], 0)
    return index_from_arrays(raw, checked=True)  # assemble_index checked the vectors
