"""How fast is the memory store? Writes, and getting the retrieval index, beside baselines, in
one run.

Rows (same store, same run):

* ``add (one entry)`` -- :meth:`MemoryStore.add` per entry into a store of M entries: the full
  crash-safe path (generation bump, staging, fsyncs, rename, index patch);
* ``add_many (batch of 100)`` -- one all-or-nothing commit per 100 entries, per entry;
* ``index(): cached, new store object`` -- what a fresh process pays: ``store.json`` plus the one
  ``index.npz`` read;
* ``index(): rebuild from entries`` -- the index after it was made stale (reads every entry's
  metadata and arrays file, checks checksums);
* ``baseline: load every entry`` -- :meth:`MemoryStore.entries` and a mean over each feature
  matrix, i.e. retrieval without a cached index;
* ``retrieval product`` -- the cosine matrix product on the cached index, for scale.

Usage: ``python benchmarks/bench_memory_store.py [--entries 1000] [--points 32] [--dim 1280]
[--json]``. Synthetic entries (the timings depend on sizes, not on content); the store is written
to a temporary folder on the same disk as the checkout.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim.memory import MemoryStore  # noqa: E402
from grim.memory.store import atomic_write  # noqa: E402
from grim.types import FeatureCloud, Grasp, MemoryEntry  # noqa: E402


def make_entry(i: int, n: int, dim: int, rng: np.random.Generator) -> MemoryEntry:
    return MemoryEntry(
        id=f"obj{i % 37}-{i:06d}",
        object_name=f"obj{i % 37}",
        task=f"task {i % 23}",
        cloud=FeatureCloud(
            points=rng.normal(size=(n, 3)).astype(np.float32),
            features=rng.normal(size=(n, dim)).astype(np.float32),
            feature_model="bench-backbone",
        ),
        grasp=Grasp(np.eye(4), 0.05),
        source="expert_demo",
        task_embedding=rng.normal(size=384).astype(np.float32),
        text_model="bench-text",
    )


def timed(fn, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--entries", type=int, default=1000)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--dim", type=int, default=1280)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    m, n, d = args.entries, args.points, args.dim
    tmp = Path(tempfile.mkdtemp(prefix="grim-bench-", dir=ROOT.parent))
    rows: list[tuple[str, float, str]] = []
    try:
        store = MemoryStore(tmp / "mem")
        batch = 100
        entries = [make_entry(i, n, d, rng) for i in range(m)]
        t = 0.0
        for k in range(0, m, batch):
            t += timed(lambda k=k: store.add_many(entries[k : k + batch]))
        rows.append(("add_many (batch of 100)", t / m * 1e3, "ms / entry"))
        singles = [make_entry(m + i, n, d, rng) for i in range(20)]
        t = sum(timed(lambda e=e: store.add(e)) for e in singles)
        rows.append((f"add (one entry, store of {m})", t / len(singles) * 1e3, "ms / entry"))
        total = m + len(singles)

        fresh = timed(lambda: MemoryStore(tmp / "mem", create=False).index(), repeat=5)
        rows.append((f"index(): cached, new store object ({total} entries)", fresh * 1e3, "ms"))

        def rebuild() -> None:
            s = MemoryStore(tmp / "mem", create=False)
            meta = json.loads((tmp / "mem" / "store.json").read_text())
            meta["generation"] += 1  # as after an interrupted write: the cache is stale
            atomic_write(tmp / "mem" / "store.json", (json.dumps(meta) + "\n").encode())
            s.index()

        rows.append(("index(): rebuild from entries", timed(rebuild, repeat=3) * 1e3, "ms"))

        def load_all() -> None:
            for e in MemoryStore(tmp / "mem", create=False).entries():
                e.cloud.mean_feature()

        rows.append(("baseline: load every entry", timed(load_all) * 1e3, "ms"))
        idx = store.index()
        q = rng.normal(size=d).astype(np.float32)
        rows.append(
            ("retrieval product on the index", timed(lambda: idx.visual @ q, 20) * 1e3, "ms")
        )
        size = sum(p.stat().st_size for p in (tmp / "mem").rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps({"entries": total, "points": n, "dim": d, "rows": rows}, indent=2))
        return
    print(f"memory store: {total} entries x {n} points x {d}-d features ({size / 1e6:.0f} MB)")
    print(f"{'operation':<52} {'time':>10}")
    for name, val, unit in rows:
        print(f"{name:<52} {val:>8.2f} {unit}")


if __name__ == "__main__":
    main()
