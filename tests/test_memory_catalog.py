"""grim.memory.catalog (issue 15, item 2): searching and paging a memory by its names, answered
from the index's name columns without opening an entry, on a small store and on one large
enough to hold its changes in an index delta."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.memory import make_entry

from grim.errors import InputError
from grim.memory import CatalogQuery, MemoryCatalog, MemoryStore, export_bundle, read_bundle
from grim.memory.store import APPEND_MIN_ROWS


def _store(root: Path) -> MemoryStore:
    store = MemoryStore(root)
    store.add_many(
        [
            make_entry(1, entry_id="mug-a", object_name="Mug", task="pour the tea"),
            make_entry(2, entry_id="mug-b", object_name="mug", task="hand the mug over"),
            make_entry(3, entry_id="knife-a", object_name="knife", task="cut the bread"),
            make_entry(
                4, entry_id="pan-a", object_name="pan", task="pour the sauce", source="web_image"
            ),
            make_entry(5, entry_id="cup-z", object_name="cup", task="drink"),
        ]
    )
    return store


def _ids(cat: MemoryCatalog, query: CatalogQuery) -> list[str]:
    return [str(cat.ids[i]) for i in cat.search(query)]


def test_search_matches_words_substrings_and_source_case_insensitively(tmp_path):
    cat = _store(tmp_path / "m").catalog()
    assert len(cat) == 5
    # sorted by object (case-insensitive), then task, then id
    assert list(cat.ids) == ["cup-z", "knife-a", "mug-b", "mug-a", "pan-a"]
    assert _ids(cat, CatalogQuery()) == list(cat.ids)
    assert _ids(cat, CatalogQuery(text="POUR")) == ["mug-a", "pan-a"]
    assert _ids(cat, CatalogQuery(text="pour mug")) == ["mug-a"]  # every word must match
    assert _ids(cat, CatalogQuery(text="z")) == ["cup-z"]  # ids are searched too
    assert _ids(cat, CatalogQuery(object_contains="MU")) == ["mug-b", "mug-a"]
    assert _ids(cat, CatalogQuery(object_contains="mug", task_contains="over")) == ["mug-b"]
    assert _ids(cat, CatalogQuery(source="web_image")) == ["pan-a"]
    assert _ids(cat, CatalogQuery(text="pour", source="expert_demo")) == ["mug-a"]
    assert _ids(cat, CatalogQuery(text="kettle")) == []
    assert [str(cat.ids[i]) for i in cat.named(" MUG ")] == ["mug-b", "mug-a"]  # exact name
    assert len(cat.named("mu")) == 0
    row = cat.get("pan-a")
    assert row is not None and (row.object_name, row.task, row.source) == (
        "pan",
        "pour the sauce",
        "web_image",
    )
    assert cat.get("nope") is None and "mug-a" in cat and "nope" not in cat
    assert cat.position("pan-a") == 4 and cat.position("nope") is None
    objects, tasks, by_source = cat.stats()
    assert (objects, tasks, by_source) == (5, 5, {"expert_demo": 4, "web_image": 1})


def test_pages_cover_the_matches_once_and_clamp_past_the_end(tmp_path):
    cat = _store(tmp_path / "m").catalog()
    everything = cat.search(CatalogQuery())
    pages = [cat.page(everything, off, page_size=2) for off in (0, 2, 4)]
    assert [p.page for p in pages] == [0, 1, 2] and pages[0].pages == 3
    assert [r.id for p in pages for r in p.rows] == list(cat.ids)
    assert all(p.matches == 5 and p.total == 5 for p in pages)
    last = cat.page(everything, 99, page_size=2)
    assert last.offset == 4 and [r.id for r in last.rows] == ["pan-a"]
    assert cat.page(everything, 3, page_size=2).offset == 2  # the page that holds offset 3
    none = cat.page(cat.search(CatalogQuery(text="kettle")), 7, page_size=2)
    assert none.rows == () and none.offset == 0 and none.pages == 1
    with pytest.raises(InputError, match="page_size"):
        cat.page(everything, 0, page_size=0)
    with pytest.raises(InputError, match="source"):
        CatalogQuery(source="pickle")


def test_the_catalog_follows_writes_and_reads_no_entry(tmp_path, monkeypatch):
    store = _store(tmp_path / "m")
    first = store.catalog()
    assert store.catalog() is first  # cached while nothing changes
    store.correct("mug-a", object_name="teapot")
    store.delete("knife-a")
    store.add(make_entry(9, entry_id="bowl-q", object_name="bowl", task="stir"))
    reads: list[str] = []
    real = MemoryStore._read_meta
    monkeypatch.setattr(
        MemoryStore, "_read_meta", lambda self, d, rev: reads.append(d.name) or real(self, d, rev)
    )
    fresh = MemoryStore(tmp_path / "m", create=False).catalog()
    assert reads == []  # the names come from the index, not from the entries' metadata
    assert list(fresh.ids) == ["bowl-q", "cup-z", "mug-b", "pan-a", "mug-a"]
    assert fresh.get("mug-a").object_name == "teapot"  # type: ignore[union-attr]
    assert "knife-a" not in fresh


def test_a_large_store_with_an_index_delta_is_searched_like_its_full_index(tmp_path):
    root = tmp_path / "big"
    n = APPEND_MIN_ROWS + 50
    MemoryStore(root).add_batches((make_entry(i, n_points=8) for i in range(n)), batch_size=1000)
    store = MemoryStore(root, create=False)
    store.add_many([make_entry(i, n_points=8, object_name="ladle") for i in range(n, n + 20)])
    store.delete(make_entry(3, n_points=8).id)
    assert (root / "index-delta.npz").is_file()
    cat = MemoryStore(root, create=False).catalog()
    idx = MemoryStore(root, create=False).index()
    assert sorted(cat.ids.tolist()) == sorted(idx.ids) == store.ids()
    ladles = _ids(cat, CatalogQuery(object_contains="ladle"))
    by_task = sorted(ladles, key=lambda i: (cat.get(i).task, i))  # type: ignore[union-attr]
    assert len(ladles) == 20 and ladles == by_task
    want = {i for i, t in zip(idx.ids, idx.tasks, strict=True) if "stir" in t}
    assert set(_ids(cat, CatalogQuery(task_contains="stir"))) == want
    page = cat.page(cat.search(CatalogQuery()), len(cat) - 1, page_size=10)
    assert page.total == len(idx.ids) and page.offset + len(page.rows) == len(cat)


def test_exporting_chosen_ids_reads_only_those_entries(tmp_path, caplog):
    store = _store(tmp_path / "m")
    (tmp_path / "m" / "entries" / "cup-z" / "rev-1.json").write_text("{ damaged")
    # cup-z's metadata is now unreadable: an export of other ids must not touch it
    out = tmp_path / "b.zip"
    manifest = export_bundle(store, out, ids=["pan-a", "mug-b"])
    assert [e.id for e in manifest.entries] == ["mug-b", "pan-a"]  # in id order
    bundle = read_bundle(out)
    assert [e.id for e in bundle.entries] == ["mug-b", "pan-a"]
    assert np.array_equal(bundle.entries[1].cloud.points, store.get("pan-a").cloud.points)
    assert "cup-z" not in caplog.text
    export_bundle(store, tmp_path / "all.zip")  # every entry: the damaged one is read, skipped
    assert "skipping entry cup-z" in caplog.text


def test_task_names_are_the_distinct_tasks_as_first_spelled(tmp_path):
    store = MemoryStore(tmp_path / "m")
    for seed, task in enumerate(["pour", "Pour", "pick up", "drink"]):
        store.add(make_entry(seed, entry_id=f"e{seed}", task=task))
    names = store.catalog().task_names()
    assert sorted(n.casefold() for n in names) == ["drink", "pick up", "pour"]
    assert len(MemoryCatalog([], [], [], []).task_names()) == 0
