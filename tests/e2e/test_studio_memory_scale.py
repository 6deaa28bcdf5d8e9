"""The memory tab on a memory of 10,040 entries (issue 15, item 2), in Chromium: opening the
studio reads no entry but the one selected, a search and its pages come from the catalog, a
click on a row selects that entry, showing it loads that entry's arrays and nobody else's, and
a delete updates the counts. How fast this is beside the shipped memory is measured by
``benchmarks/bench_memory_tab.py``, not here."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from fixtures.memory import grow_store

from grim.memory import MemoryStore
from grim_studio.panels.memory import PAGE_SIZE, MemoryPanel, row_label

from .driver import idle, wait_until

GROWN = 10_000


@pytest.fixture(scope="module")
def big_memory(memory_template: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("big-memory") / "memory"
    shutil.copytree(memory_template, root)
    like = MemoryStore(root, create=False).get("mug-drink")
    grow_store(root, GROWN, like=like, n_points=24)
    return root


@pytest.fixture
def memory_dir(big_memory: Path) -> Path:
    """This module's studio serves the large memory (overrides the shipped copy)."""
    return big_memory


def test_the_memory_tab_browses_ten_thousand_entries_reading_only_what_it_shows(
    studio: Any, memory_dir: Path, metrics: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    meta_reads: list[str] = []
    loads: list[str] = []
    read_meta, load = MemoryStore._read_meta, MemoryStore._load

    def counting_read_meta(self: MemoryStore, d: Path, rev: int) -> Any:
        meta_reads.append(d.name)
        return read_meta(self, d, rev)

    def counting_load(self: MemoryStore, d: Path, rev: int) -> Any:
        loads.append(d.name)
        return load(self, d, rev)

    monkeypatch.setattr(MemoryStore, "_read_meta", counting_read_meta)
    monkeypatch.setattr(MemoryStore, "_load", counting_load)
    catalog = MemoryStore(memory_dir, create=False).catalog()
    n = len(catalog)
    assert n == GROWN + 40
    meta_reads.clear()

    [d] = studio("memory-10k")
    metrics["memory_10k_page_open_s"] = round(d.opened_s, 2)
    s = d.session
    panel = s.panel(MemoryPanel)
    d.tab("Memory")
    d.wait_text(f"{n:,} entries")
    # The old panel read every entry's metadata at every refresh (10,040 files); now only the
    # selected entry's (its details), once per panel that shows one.
    assert len(set(meta_reads)) <= 2 and len(meta_reads) <= 6, meta_reads[:20]
    assert loads == []

    # ---- a search: counted independently from the catalog's columns ---------------------
    expect = sorted(
        str(i)
        for i, o, t in zip(catalog.ids, catalog.object_names, catalog.tasks, strict=True)
        if "kettle" in (o + " " + t + " " + i).casefold()
        and "pour" in (o + " " + t + " " + i).casefold()
    )
    assert len(expect) > 2 * PAGE_SIZE
    d.fill("Search", "Kettle POUR")
    wait_until(
        lambda: panel.page is not None and panel.page.matches == len(expect) and idle(s),
        what="the search to find the kettles to pour from",
    )
    d.wait_text(f"Entries 1–{PAGE_SIZE} of {len(expect):,}")
    assert sorted(str(catalog.ids[i]) for i in panel.matches) == expect

    # ---- the next page, then a click on one of its rows ----------------------------------
    d.click("Next page")
    wait_until(lambda: panel.offset == PAGE_SIZE and idle(s), what="page 2")
    d.wait_text(f"Entries {PAGE_SIZE + 1}–{2 * PAGE_SIZE} of {len(expect):,}")
    second = panel.page.rows  # type: ignore[union-attr]
    assert len(second) == PAGE_SIZE and {r.id for r in second} <= set(expect)
    target = second[2]
    d.click(row_label(target))
    wait_until(
        lambda: panel.selected is not None and panel.selected.id == target.id and idle(s),
        what="the click to select the row's entry",
    )
    d.wait_text(f"rev 1 · {target.source.replace('_', ' ')} · 24 points")  # its details
    assert [b.color for b in panel.rows] == ["gray", "gray", "blue", *["gray"] * (PAGE_SIZE - 3)]
    assert loads == []  # selecting reads metadata, no arrays

    # ---- showing it loads that entry alone -----------------------------------------------
    d.click("Show beside the scene")
    wait_until(
        lambda: s.memory_view.entry is not None and s.memory_view.entry.id == target.id,
        what="the entry to show beside the scene",
    )
    assert loads == [target.id]
    d.sync()
    d.shot("memory-10k-shown")

    # ---- a delete: the counts and the search follow ---------------------------------------
    d.click("Delete (to the trash)")
    d.wait_text(f"{n - 1:,} entries")
    d.wait_text("1 in the trash")
    wait_until(
        lambda: panel.page is not None and panel.page.matches == len(expect) - 1 and idle(s),
        what="the search to drop the deleted entry",
    )
    assert target.id not in panel.catalog
    assert MemoryStore(memory_dir, create=False).deleted_ids() == [target.id]
    d.shot("memory-10k-deleted")
