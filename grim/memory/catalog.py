"""Search a memory by its names without reading an entry: the id, object, task and source
columns of the store's index, filtered and paged. The studio's memory and bundles tabs browse a
memory of any size through it (a page reads nothing but these columns)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from grim.errors import InputError
from grim.types import SOURCES

__all__ = ["CatalogPage", "CatalogQuery", "CatalogRow", "MemoryCatalog"]


@dataclass(frozen=True)
class CatalogQuery:
    """What to look for; every part is case-insensitive and an empty part matches all.

    Attributes:
        text: words that must each appear in the entry's id, object name or task.
        object_contains: text the object name must contain.
        task_contains: text the task must contain.
        source: the exact source (one of :data:`grim.types.SOURCES`), ``None`` for any.
    """

    text: str = ""
    object_contains: str = ""
    task_contains: str = ""
    source: str | None = None

    def __post_init__(self) -> None:
        if self.source is not None and self.source not in SOURCES:
            raise InputError(f"source: {self.source!r} is not one of {', '.join(SOURCES)}")

    @property
    def empty(self) -> bool:
        return not (self.text.strip() or self.object_contains or self.task_contains or self.source)


@dataclass(frozen=True)
class CatalogRow:
    """One entry as the catalog knows it (its current revision's names)."""

    id: str
    object_name: str
    task: str
    source: str


@dataclass(frozen=True)
class CatalogPage:
    """Rows ``offset .. offset + len(rows)`` of the ``matches`` entries a query found among the
    ``total`` live ones."""

    rows: tuple[CatalogRow, ...]
    offset: int
    matches: int
    total: int
    page_size: int

    @property
    def page(self) -> int:
        """0-based number of this page."""
        return self.offset // self.page_size

    @property
    def pages(self) -> int:
        """How many pages the matches fill (at least 1)."""
        return max(1, -(-self.matches // self.page_size))


def _contains(col: np.ndarray, needle: str) -> np.ndarray:
    """``needle in value.casefold()`` per row, tested once per distinct value."""
    hit = {v: needle in v.casefold() for v in set(col.tolist())}
    return np.fromiter(map(hit.__getitem__, col.tolist()), dtype=bool, count=len(col))


class MemoryCatalog:
    """The names of every live entry, sorted by object, task and id, ready to search.

    Built by :meth:`grim.memory.MemoryStore.catalog` from the index (cached per store
    generation); immutable."""

    def __init__(
        self,
        ids: Sequence[str],
        object_names: Sequence[str],
        tasks: Sequence[str],
        sources: Sequence[str],
    ) -> None:
        n = len(ids)
        if not (len(object_names) == len(tasks) == len(sources) == n):
            raise InputError("MemoryCatalog: the four columns must have one value per entry")
        cols = [np.asarray(list(c), dtype=object) for c in (ids, object_names, tasks, sources)]
        order = sorted(
            range(n),
            key=lambda i: (cols[1][i].casefold(), cols[2][i].casefold(), cols[0][i]),
        )
        idx = np.asarray(order, dtype=np.int64)
        self.ids, self.object_names, self.tasks, self.sources = (c[idx] if n else c for c in cols)
        self._position = {eid: i for i, eid in enumerate(self.ids.tolist())}

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, entry_id: object) -> bool:
        return entry_id in self._position

    def row(self, position: int) -> CatalogRow:
        i = int(position)
        return CatalogRow(
            str(self.ids[i]), str(self.object_names[i]), str(self.tasks[i]), str(self.sources[i])
        )

    def get(self, entry_id: str) -> CatalogRow | None:
        """The row of ``entry_id``, ``None`` when it is not a live entry."""
        i = self._position.get(entry_id)
        return None if i is None else self.row(i)

    def search(self, query: CatalogQuery) -> np.ndarray:
        """Positions (in the catalog's order) of the entries that match ``query``."""
        keep = np.ones(len(self), dtype=bool)
        if query.source:
            keep &= self.sources == query.source
        if query.object_contains.strip():
            keep &= _contains(self.object_names, query.object_contains.strip().casefold())
        if query.task_contains.strip():
            keep &= _contains(self.tasks, query.task_contains.strip().casefold())
        for word in query.text.casefold().split():
            any_col = _contains(self.object_names, word) | _contains(self.tasks, word)
            keep &= any_col | _contains(self.ids, word)
        return np.flatnonzero(keep)

    def page(self, matches: np.ndarray, offset: int = 0, page_size: int = 10) -> CatalogPage:
        """The rows of ``matches`` (from :meth:`search`) on the page holding ``offset``; an
        offset past the end gives the last page."""
        if page_size < 1:
            raise InputError(f"page_size must be at least 1, not {page_size}")
        n = len(matches)
        last = max(0, (n - 1) // page_size) * page_size
        start = min(max(0, int(offset)) // page_size * page_size, last)
        rows = tuple(self.row(i) for i in matches[start : start + page_size])
        return CatalogPage(rows, start, n, len(self), page_size)

    def stats(self) -> tuple[int, int, dict[str, int]]:
        """``(distinct objects, distinct tasks, entries per source)``."""
        sources, counts = np.unique(self.sources.astype(str), return_counts=True)
        by_source = {str(s): int(c) for s, c in zip(sources, counts, strict=True)}
        return len(set(self.object_names.tolist())), len(set(self.tasks.tolist())), by_source
