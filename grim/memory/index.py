"""The retrieval index over memory entries, built by one rule for the store and for entries held
in memory (:func:`index_from_entries`).

One row per entry: its L2-normalised global visual descriptor (mean feature) and task
embedding. The most common ``(model, dim)`` among the rows that have a vector wins (ties broken
by name); rows with another model or none stay zero (cosine 0), so a half re-featurized memory
stays usable and the odd entries are visible (:meth:`grim.memory.MemoryStore.index_gaps`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from grim.errors import InputError
from grim.memory._codec import normalized
from grim.types import MemoryEntry, MemoryIndex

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


def index_from_arrays(raw: dict[str, np.ndarray]) -> MemoryIndex:
    """The :class:`~grim.types.MemoryIndex` of assembled index arrays."""
    return MemoryIndex(
        ids=tuple(map(str, raw["ids"].tolist())),  # tolist: one C loop (100k rows: ms)
        object_names=tuple(map(str, raw["object_names"].tolist())),
        tasks=tuple(map(str, raw["tasks"].tolist())),
        sources=tuple(map(str, raw["sources"].tolist())),
        visual=raw["visual"],
        feature_model=str(raw["visual_model"]) or None,
        task_embeddings=raw["text"],
        text_model=str(raw["text_model"]) or None,
    )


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
    return index_from_arrays(raw)
