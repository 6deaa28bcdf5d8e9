"""The studio's memory tab on large memories (issue 15, item 2): does browsing a memory of 10k or
100k entries stay as fast as browsing the shipped one?

For the shipped memory (40 entries) and for each ``--sizes`` (the shipped memory grown by
synthetic entries of ``tests/fixtures/memory.py:grow_store``: 25 objects x 15 tasks, three
sources), in one run on this machine, with a real studio server and a real headless Chromium:

* **page interactive**: navigation until the tabs are clickable and the server built every
  panel (median of ``--loads`` fresh pages);
* the memory tab's operations, timed on the server through the panel's own callbacks (the
  browser receives their messages): **refresh** (what every write to the memory triggers in
  every tab), **search** (typing "pour"), **next page**, **select** (a click on a row:
  reads that entry's metadata) and **show** (loads that entry's arrays and draws it);
* the named baseline **old listing**: what the tab did at every refresh before it searched the
  catalog -- read every entry's metadata (``MemoryStore.summaries()``) and label each for the
  one dropdown -- measured on the same store in the same run.

Usage: ``python benchmarks/bench_memory_tab.py [--sizes 10000,100000] [--loads 3]
[--store-cache DIR] [--json] [--write-doc]``. ``--store-cache`` keeps the grown memories
between runs (building 100k entries takes minutes); ``--write-doc`` writes
``docs/benchmarks/memory_tab.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_studio import launch_chromium, open_page  # noqa: E402
from fixtures.memory import grow_store  # noqa: E402

from grim.memory import MemoryStore  # noqa: E402
from grim_studio.app import Models, create_app  # noqa: E402
from grim_studio.panels.base import entry_label, setv  # noqa: E402
from grim_studio.panels.memory import PAGE_SIZE, MemoryPanel  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "memory_tab.md"
SEARCH = "pour"
OPS = ("refresh", "search", "next page", "select", "show")


def memory_of(size: int, cache: Path) -> Path:
    """The shipped memory grown to ``size`` synthetic entries more (0: the shipped one)."""
    root = cache / f"memory-{size}"
    if (root / "store.json").is_file() and len(MemoryStore(root, create=False).ids()) == size + 40:
        return root
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(ROOT / "memory_store", root)
    if size:
        like = MemoryStore(root, create=False).get("mug-drink")
        grow_store(root, size, like=like, n_points=24)
    return root


def timed(fn: Any, repeat: int) -> float:
    """Median seconds of ``repeat`` calls."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def timed_after(reset: Any, fn: Any, repeat: int = 3) -> float:
    """Median seconds of ``fn`` over ``repeat`` calls, each after an untimed ``reset``."""
    out = []
    for _ in range(repeat):
        reset()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def old_listing(root: Path) -> float:
    """The old refresh: every entry's metadata read and labelled (a fresh store, as after a
    write by another tab or process)."""
    t0 = time.perf_counter()
    store = MemoryStore(root, create=False)
    labels = tuple(entry_label(s) for s in store.summaries())
    assert labels
    return time.perf_counter() - t0


def bench_one(ctx: Any, models: Models, root: Path, loads: int) -> dict[str, Any]:
    app = create_app(root, port=0, models=models, task="pour")
    try:
        ui = []
        page = session = None
        for k in range(loads):
            page, session, t_ui, _ = open_page(ctx, app)
            ui.append(t_ui)
            if k < loads - 1:
                page.close()
        assert page is not None and session is not None
        panel = session.panel(MemoryPanel)
        cb = session.callback
        ms: dict[str, float] = {}

        def fresh_refresh() -> None:
            app.memory.read(lambda s: setattr(s, "_catalog_cache", None))  # as after a write
            cb(panel.refresh)()

        ms["refresh"] = timed(fresh_refresh, 3)
        ms["search"] = timed_after(
            lambda: cb(setv)(panel.search.text, ""), lambda: cb(setv)(panel.search.text, SEARCH)
        )
        matches = panel.page.matches if panel.page else 0
        ms["next page"] = timed_after(
            lambda: cb(panel.go_to)(0), lambda: cb(panel.go_to)(PAGE_SIZE)
        )
        rows = panel.page.rows if panel.page else ()
        target = rows[min(2, len(rows) - 1)].id
        ms["select"] = timed(lambda: cb(panel.select)(target), 3)

        def show() -> None:
            session.memory_view.hide()
            cb(panel.show_selected)()

        ms["show"] = timed(show, 3)
        if session.memory_view.entry is None or session.memory_view.entry.id != target:
            raise RuntimeError(f"show did not draw {target}: {session.notifications}")
        page.close()
    finally:
        app.stop()
    return {
        "entries": len(MemoryStore(root, create=False).ids()),
        "page_interactive_s": round(statistics.median(ui), 3),
        "ops_ms": {k: round(v * 1e3, 1) for k, v in ms.items()},
        "search_matches": matches,
        "old_listing_ms": round(statistics.median([old_listing(root) for _ in range(2)]) * 1e3, 1),
    }


def table(results: list[dict[str, Any]]) -> list[str]:
    head = ["entries", "page interactive (s)", *(f"{o} (ms)" for o in OPS), "old listing (ms)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [f"{r['entries']:,}", f"{r['page_interactive_s']:.2f}"]
        cells += [f"{r['ops_ms'][o]:.1f}" for o in OPS]
        cells.append(f"{r['old_listing_ms']:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_doc(results: list[dict[str, Any]], argv: list[str], wall: float) -> None:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    base = results[0]
    worst = {o: max(r["ops_ms"][o] for r in results) for o in OPS}
    text = [
        "# The studio's memory tab on large memories",
        "",
        "Written by `benchmarks/bench_memory_tab.py --write-doc` (its docstring has the protocol);",
        "do not edit by hand. Measured by `python benchmarks/bench_memory_tab.py "
        f"{' '.join(argv)}` at commit `{commit}` on {datetime.date.today()}, {wall:.0f} s wall,",
        f"load average {load} (2 shared cores, headless Chromium with software WebGL).",
        "",
        "Every row is one memory: the shipped one, then the shipped one grown by synthetic",
        "entries. Operations are server-side times of the memory tab's own callbacks (medians of",
        f"3); search is `{SEARCH}`; old listing is the named baseline (every entry's metadata",
        "read and labelled, what the tab did at every refresh before it searched the catalog).",
        "",
        *table(results),
        "",
        f"Against the shipped memory ({base['entries']} entries): the slowest operation on any",
        "memory here took "
        + ", ".join(f"{o} {worst[o]:.1f} ms (shipped {base['ops_ms'][o]:.1f})" for o in OPS)
        + "; the page became interactive in "
        + ", ".join(f"{r['page_interactive_s']:.2f} s" for r in results)
        + " respectively.",
        "",
    ]
    DOC.write_text("\n".join(text))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000", help="grown memories, comma-separated")
    ap.add_argument("--loads", type=int, default=3, help="fresh page loads to time per memory")
    ap.add_argument("--store-cache", type=Path, default=None, help="keep grown memories here")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--write-doc", action="store_true", help=f"write {DOC.relative_to(ROOT)}")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    t_start = time.perf_counter()
    sizes = [0, *(int(x) for x in args.sizes.split(",") if x.strip())]
    tmp = Path(tempfile.mkdtemp(prefix="grim-bench-memtab-"))
    cache = args.store_cache or tmp
    cache.mkdir(parents=True, exist_ok=True)
    models = Models(None, None)
    models.preload()
    results = []
    try:
        roots = [memory_of(n, cache) for n in sizes]
        with sync_playwright() as pw:
            ctx = launch_chromium(pw, tmp / "profile")
            for root in roots:
                results.append(bench_one(ctx, models, root, args.loads))
                print(f"measured {results[-1]['entries']:,} entries", file=sys.stderr)
            ctx.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - t_start
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print("\n".join(table(results)))
    if args.write_doc:
        write_doc(results, sys.argv[1:], wall)
        print(f"wrote {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
