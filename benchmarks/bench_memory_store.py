"""How fast is the memory store at scale? Writes, the retrieval index, retrieval, ``memory list``
and ``memory verify``, each beside a named baseline measured in the same run.

Two stores are built in a temporary folder on the checkout's disk:

* a **write store** of ``--write-entries`` entries of realistic size (``--points`` points x
  ``--dim``-d float32 features, ~0.9 MB each at 2,048 x 112), for the write rows;
* a **scale store** of ``--entries`` entries whose index rows are realistic (``--dim``-d visual,
  ``--text-dim``-d task embedding) but whose clouds hold 8 points, so 100,000 of them fit on
  the disk (at full size they would take ~90 GB; the index, ``list`` and retrieval depend on
  the number of entries, not on their points).

Rows (``baseline:`` rows are the previous ways, same machine, same run):

* ``add_many`` in batches of 200, entries/s; ``baseline: add`` one entry per call, and
  ``baseline: deflate`` -- encoding an entry with the deflated codec the store used before;
* ``index() in a fresh process`` -- a child process opens the store and gets its index
  (interpreter start not counted); once compacted, once with a delta of appended rows;
* ``retrieve top-10`` (0.5 cos visual + 0.5 cos task, exact); ``baseline: full ranking`` --
  the float64 ranking of every row;
* ``memory list --object X`` (the command, in-process, a fresh store object);
  ``baseline: filter summaries`` -- reading every entry's metadata to filter, as it did;
* ``memory verify`` on the write store, entries/s (it streams: one entry in memory at a time).

Usage: ``python benchmarks/bench_memory_store.py [--entries 100000] [--write-entries 2000]
[--points 2048] [--dim 112] [--text-dim 384] [--json] [--write-doc]``. ``--write-doc`` writes
``docs/benchmarks/memory_store.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from click.testing import CliRunner  # noqa: E402

from grim.memory import MemoryStore  # noqa: E402
from grim.memory._codec import encode_entry  # noqa: E402
from grim.retrieve import retrieve  # noqa: E402
from grim.types import FeatureCloud, Grasp, MemoryEntry  # noqa: E402
from grim_studio.commands.memory import memory as memory_cli  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "memory_store.md"
TARGETS = {
    "add_many": "≥ 200 entries/s",
    "fresh": "≤ 0.3 s",
    "retrieve": "≤ 20 ms",
    "list": "≤ 0.5 s",
}


def make_entry(i: int, n: int, dim: int, text_dim: int, rng: np.random.Generator) -> MemoryEntry:
    """A synthetic entry (timings depend on sizes, not on content): 37 objects x 23 tasks."""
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
        task_embedding=rng.normal(size=text_dim).astype(np.float32),
        text_model="bench-text",
    )


def stream(start: int, count: int, n: int, dim: int, text_dim: int) -> Iterator[MemoryEntry]:
    rng = np.random.default_rng(start)
    for i in range(start, start + count):
        yield make_entry(i, n, dim, text_dim, rng)


def best(fn: Callable[[], object], repeat: int) -> float:
    out = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


_CHILD = (
    "import sys, time; sys.path.insert(0, sys.argv[2]); from grim.memory import MemoryStore; "
    "t = time.perf_counter(); idx = MemoryStore(sys.argv[1], create=False).index(); "
    "print(time.perf_counter() - t, len(idx))"
)


def fresh_process_index(root: Path, repeat: int = 3) -> float:
    """Seconds a new process needs from opening the store to holding its index (best of)."""
    times = []
    for _ in range(repeat):
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, str(root), str(ROOT)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        times.append(float(out[0]))
    return min(times)


def run(args: argparse.Namespace) -> dict[str, object]:
    n, d, e = args.points, args.dim, args.text_dim
    tmp = Path(tempfile.mkdtemp(prefix="grim-bench-", dir=ROOT.parent))
    rows: list[tuple[str, str, float, str, str]] = []  # section, operation, value, unit, target

    def row(section: str, name: str, value: float, unit: str, target: str = "") -> None:
        rows.append((section, name, value, unit, target))
        print(f"  {section:<7} {name:<58} {value:>10.2f} {unit} {target}", flush=True)

    try:
        # ---- writes, realistic entries ----
        w = tmp / "write"
        store = MemoryStore(w)
        m = args.write_entries
        source = stream(0, m, n, d, e)
        spent = 0.0
        for k in range(0, m, 200):
            batch = [next(source) for _ in range(min(200, m - k))]  # made outside the timing
            t0 = time.perf_counter()
            store.add_many(batch)
            spent += time.perf_counter() - t0
        rate = m / spent
        row(
            "write",
            f"add_many, batches of 200 ({n} x {d}-d entries)",
            rate,
            "entries/s",
            TARGETS["add_many"],
        )
        singles = list(stream(m, 20, n, d, e))
        t = sum(best(lambda x=x: store.add(x), 1) for x in singles)
        row("write", "baseline: add, one entry per call", len(singles) / t, "entries/s")
        t = best(lambda: [encode_entry(x, "rev-1.npz") for x in singles[:10]], 1)
        row("write", "baseline: deflate (the codec before), encode only", 10 / t, "entries/s")
        t = best(lambda: store.verify(), 1)
        row("write", f"memory verify, streaming ({m + 20} entries)", (m + 20) / t, "entries/s")
        size = sum(p.stat().st_size for p in w.rglob("*") if p.is_file())
        shutil.rmtree(w)

        # ---- scale: index, retrieval, list ----
        s_root = tmp / "scale"
        big = MemoryStore(s_root)
        t0 = time.perf_counter()
        big.add_batches(stream(0, args.entries, 8, d, e), batch_size=1000)
        row(
            "scale",
            f"building the scale store ({args.entries} entries)",
            time.perf_counter() - t0,
            "s",
        )
        big.migrate()  # compacted: one base
        total = len(big.index())
        row(
            "scale",
            f"index() in a fresh process, compacted ({total})",
            fresh_process_index(s_root),
            "s",
            TARGETS["fresh"],
        )
        big.add_batches(stream(args.entries, 2000, 8, d, e), batch_size=200)
        delta = (s_root / "index-delta.npz").is_file()
        row(
            "scale",
            f"index() in a fresh process, after 10 appended batches ({'delta' if delta else 'compacted'})",
            fresh_process_index(s_root),
            "s",
            TARGETS["fresh"],
        )
        idx = MemoryStore(s_root, create=False).index()
        rng = np.random.default_rng(1)
        q_vis, q_txt = rng.normal(size=d), rng.normal(size=e)
        retrieve(idx, q_vis, q_txt, top_k=10)  # page the mapped vectors in
        row(
            "scale",
            f"retrieve top-10, exact ({len(idx)} rows)",
            best(lambda: retrieve(idx, q_vis, q_txt, top_k=10), 20) * 1e3,
            "ms",
            TARGETS["retrieve"],
        )
        row(
            "scale",
            "baseline: full float64 ranking",
            best(lambda: retrieve(idx, q_vis, q_txt), 5) * 1e3,
            "ms",
        )
        runner = CliRunner()

        def list_cmd() -> None:
            res = runner.invoke(
                memory_cli,
                ["list", "--memory", str(s_root), "--object", "obj3", "--task", "task 4"],
            )
            assert res.exit_code == 0, res.output

        row(
            "scale",
            "memory list --object obj3 --task 'task 4' (in-process)",
            best(list_cmd, 3),
            "s",
            TARGETS["list"],
        )

        def old_filter() -> None:
            fresh = MemoryStore(s_root, create=False)
            [x for x in fresh.summaries() if "obj3" in x.object_name and "task 4" in x.task]

        row("scale", "baseline: filter summaries of every entry", best(old_filter, 1), "s")
        scale_size = sum(p.stat().st_size for p in s_root.rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "entries": args.entries,
        "write_entries": args.write_entries,
        "points": n,
        "dim": d,
        "text_dim": e,
        "write_store_mb": size / 1e6,
        "scale_store_mb": scale_size / 1e6,
        "rows": rows,
        "load_average": list(os.getloadavg()),
    }


def _verdict(value: float, target: str) -> str:
    """``met`` or ``missed`` for a target written ``≥ N unit`` or ``≤ N unit``."""
    op, number = target.split()[:2]
    ok = value >= float(number) if op == "≥" else value <= float(number)
    return "met" if ok else "missed"


def write_doc(res: dict[str, object], cmd: str) -> None:
    lines = [
        "# Memory store at scale",
        "",
        f"Measured by `{cmd}` on {platform.machine()} with {os.cpu_count()} CPU cores "
        f"(shared), Python {platform.python_version()}; one run, best of a few repeats where a "
        "row is cheap. Baselines are the previous ways, measured in the same run.",
        "",
        f"* write store: {res['write_entries']} entries of {res['points']} points x "
        f"{res['dim']}-d features ({float(res['write_store_mb']):.0f} MB on disk);",
        f"* scale store: {res['entries']} entries (+2,000 appended) with {res['dim']}-d visual "
        f"and {res['text_dim']}-d task rows, 8-point clouds ({float(res['scale_store_mb']):.0f} MB; "
        "full-size clouds would not fit on the disk, and these rows do not depend on them).",
        "",
        "| | operation | value | unit | target |",
        "|---|---|---:|---|---|",
    ]
    verdicts = []
    for section, name, value, unit, target in res["rows"]:  # type: ignore[attr-defined]
        lines.append(f"| {section} | {name} | {value:.2f} | {unit} | {target} |")
        if target:
            verdicts.append(f"{name}: {value:.2f} {unit} ({_verdict(value, target)} {target})")
    load = ", ".join(f"{x:.1f}" for x in res.get("load_average", ()))  # type: ignore[attr-defined]
    lines += [
        "",
        f"Load average when the run ended: {load or 'unknown'}. Against the targets: "
        + "; ".join(verdicts)
        + ".",
        "",
        "What the rows show, and what they do not:",
        "",
        "* A batch is staged, fsynced concurrently (the journal commits are shared) and committed "
        "with one marker; arrays are stored undeflated (deflate cost ~60 ms an entry for ~10 % "
        "on float features); the index takes a batch as an append to `index-delta.npz` once it "
        "has 2,048 rows, folded into the base at 1/8 of it.",
        "* `index()` in a fresh process reads the small columns of `index.npz` and "
        "memory-maps the vector blocks in `index.d/`; with a delta it also merges (a copy).",
        "* Retrieval is bound by reading the two blocks once per query (rows x (visual + task) "
        "x 4 bytes: ~200 MB at 100k x (112 + 384)); the baseline converts them to float64 first.",
        "* A writer killed between its commit and its index update leaves the index stale; the "
        "next reader then rebuilds it from every entry, which at 100k full-size entries reads "
        "~90 GB. Not measured here; see docs/architecture.md.",
        "",
    ]
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text("\n".join(lines), encoding="utf-8")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--entries", type=int, default=10_000, help="entries of the scale store")
    ap.add_argument("--write-entries", type=int, default=1000, help="realistic entries written")
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--dim", type=int, default=112)
    ap.add_argument("--text-dim", type=int, default=384)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write-doc", action="store_true", help=f"write {DOC.relative_to(ROOT)}")
    args = ap.parse_args()
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    if args.write_doc:
        write_doc(res, "python benchmarks/bench_memory_store.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
