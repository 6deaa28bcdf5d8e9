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


class _Column:
    """A text column as codes into its distinct values, casefolded once: a substring test
    costs one ``in`` per distinct value (names repeat; ids do not, and cost one per row)."""

    def __init__(self, values: np.ndarray) -> None:
        codes: dict[str, int] = {}
        self.codes = np.fromiter(
            (codes.setdefault(v, len(codes)) for v in values.tolist()),
            dtype=np.int64,
            count=len(values),
        )
        self.values = list(codes)
        self.folded = [v.casefold() for v in codes]

    def contains(self, needle: str) -> np.ndarray:
        """``needle in value.casefold()`` per row (``needle`` already casefolded)."""
        hit = np.fromiter((needle in v for v in self.folded), dtype=bool, count=len(self.folded))
        return hit[self.codes]

    def equals(self, needle: str) -> np.ndarray:
        """``value.casefold() == needle`` per row (``needle`` already casefolded)."""
        hit = np.fromiter((needle == v for v in self.folded), dtype=bool, count=len(self.folded))
        return hit[self.codes]

    def distinct(self) -> int:
        return len(self.folded)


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
        self._cols = {
            name: _Column(col)
            for name, col in (("id", self.ids), ("object", self.object_names), ("task", self.tasks))
        }
        self._stats: tuple[int, int, dict[str, int]] | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, entry_id: object) -> bool:
        return entry_id in self._position

    def row(self, position: int) -> CatalogRow:
        i = int(position)
        return CatalogRow(
            str(self.ids[i]), str(self.object_names[i]), str(self.tasks[i]), str(self.sources[i])
        )

    def position(self, entry_id: str) -> int | None:
        """Where ``entry_id`` is in the catalog's order (what :meth:`search` returns), or
        ``None`` when it is not a live entry."""
        return self._position.get(entry_id)

    def get(self, entry_id: str) -> CatalogRow | None:
        """The row of ``entry_id``, ``None`` when it is not a live entry."""
        i = self._position.get(entry_id)
        return None if i is None else self.row(i)

    def search(self, query: CatalogQuery) -> np.ndarray:
        """Positions (in the catalog's order) of the entries that match ``query``."""
        keep = np.ones(len(self), dtype=bool)
        if query.source:
            keep &= self.sources == query.source
        cols = self._cols
        if query.object_contains.strip():
            keep &= cols["object"].contains(query.object_contains.strip().casefold())
        if query.task_contains.strip():
            keep &= cols["task"].contains(query.task_contains.strip().casefold())
        for word in query.text.casefold().split():
            keep &= (
                cols["object"].contains(word)
                | cols["task"].contains(word)
                | cols["id"].contains(word)
            )
        return np.flatnonzero(keep)

    def named(self, object_name: str) -> np.ndarray:
        """Positions of the entries whose object name is ``object_name`` (case-insensitive)."""
        return np.flatnonzero(self._cols["object"].equals(object_name.strip().casefold()))

    def task_names(self) -> tuple[str, ...]:
        """The distinct task names of the live entries, as first spelled (the catalog's task
        column: no entry is read)."""
        seen: dict[str, str] = {}
        for value, folded in zip(self._cols["task"].values, self._cols["task"].folded, strict=True):
            seen.setdefault(folded, value)
        return tuple(seen.values())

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
        """``(distinct objects, distinct tasks, entries per source)`` (computed once)."""
        if self._stats is None:
            by_source: dict[str, int] = {}
            for src in self.sources.tolist():
                by_source[src] = by_source.get(src, 0) + 1
            self._stats = (
                self._cols["object"].distinct(),
                self._cols["task"].distinct(),
                dict(sorted(by_source.items())),
            )
        return self._stats
