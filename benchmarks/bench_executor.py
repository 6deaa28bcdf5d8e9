"""Batch throughput of the executors: ``memory add --from-folder`` on the local executor and on
Ray, with 1 and 2 workers, in one run.

The folder is tests/fixtures/example_folder.py's, built from real files (the TaskGrasp mug scan,
the demo pan / spatula / tongs, the rendered mug_and_bowl scene): ``--rows`` entries, each
cloud subsampled to 1500 points and featurized by EfficientNet-Lite0 from ``--views`` rendered
views (the scene from its own image), its task embedded by MiniLM. Every run adds the whole
folder into a new store through :func:`grim.batch.add_from_folder` -- the driver checks the
rows, the workers featurize, the driver commits each entry -- and the wall time counts all of
it, worker start-up and model loading included (what a user waits for). The models are built
once in this process before any run (so no run pays the first, cold read of torch and the
weights; the in-process local run then pays no interpreter start either). Ray is started once,
before its runs (a local instance of 2 CPUs, no dashboard); that start is reported apart.

Columns: ``entries/s`` (rows / wall), ``speed-up`` against local with 1 worker, ``first
entry`` (seconds to the first commit: start-up plus one entry), ``entries/s after it`` (the
commits after the first, over the time they took: throughput once the workers run), and ``max
|dfeature|`` / ``same bytes`` against the local 2-worker store: a worker of the 2-worker runs
has one torch thread, like a Ray actor, while local 1 worker runs in this process with the
machine's threads.

Usage: ``python benchmarks/bench_executor.py [--rows 6] [--views 3] [--quick] [--write]``;
``--write`` regenerates ``docs/benchmarks/executor.md`` (table and run line; the prose is here).
Needs ``../shared/data`` (``GRIM_SHARED_DATA`` overrides it) and Ray (the dev or ray extra).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim.batch import ModelSpec, add_from_folder, read_folder  # noqa: E402
from grim.executor import LocalExecutor, RayExecutor  # noqa: E402
from grim.memory import MemoryStore  # noqa: E402
from tests.fixtures.example_folder import build_example_folder  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "executor.md"
DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
RUNS = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))


def _features(store: Path) -> dict[str, np.ndarray]:
    s = MemoryStore(store, create=False)
    return {eid: np.asarray(s.get(eid).cloud.features) for eid in s.ids()}


def run(rows: int, views: int) -> tuple[list[dict[str, object]], float]:
    """The table rows, and the seconds Ray took to start."""
    import ray

    out: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory(prefix="grim-bench-executor-") as tmp:
        folder = build_example_folder(DATA, Path(tmp) / "folder", rows=rows)
        checked = read_folder(folder)
        spec = ModelSpec(n_virtual_views=views)
        spec.build()  # warm: torch imported and the weights read once, before any timing
        ray_start = 0.0
        stores: dict[tuple[str, int], Path] = {}
        for name, workers in RUNS:
            if name == "ray" and not ray.is_initialized():
                t = time.perf_counter()
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                ray_start = time.perf_counter() - t
            ex = LocalExecutor(workers) if name == "local" else RayExecutor(workers)
            store = Path(tmp) / f"{name}-{workers}"
            commits: list[float] = []
            t = time.perf_counter()
            report = add_from_folder(
                store,
                checked,
                executor=ex,
                models=spec,
                on_entry=lambda _e, c=commits: c.append(time.perf_counter()),
            )
            wall = time.perf_counter() - t
            assert len(report.added) == rows, report
            stores[(name, workers)] = store
            first = commits[0] - t
            steady = (rows - 1) / (commits[-1] - commits[0]) if rows > 1 else float("nan")
            out.append(
                {
                    "executor": name,
                    "workers": workers,
                    "wall": wall,
                    "first": first,
                    "steady": steady,
                }  # fmt: skip
            )
        ray.shutdown()
        ref = _features(stores[("local", 2)])
        for row in out:
            got = _features(stores[(str(row["executor"]), int(str(row["workers"])))])
            row["max_diff"] = max(float(np.abs(got[k] - ref[k]).max()) for k in ref)
            row["same"] = all(got[k].tobytes() == ref[k].tobytes() for k in ref)
    return out, ray_start


def markdown(rows: list[dict[str, object]], n: int) -> str:
    base = float(str(rows[0]["wall"]))
    lines = [
        "| executor | workers | wall (s) | entries/s | speed-up | first entry (s) "
        "| entries/s after it | max \\|dfeature\\| | same bytes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        wall = float(str(r["wall"]))
        lines.append(
            f"| {r['executor']} | {r['workers']} | {wall:.1f} | {n / wall:.2f} | "
            f"{base / wall:.2f}x | {float(str(r['first'])):.1f} | "
            f"{float(str(r['steady'])):.2f} | {float(str(r['max_diff'])):.1e} | "
            f"{'yes' if r['same'] else 'no'} |"
        )
    return "\n".join(lines)


def _run_line(seconds: float, ray_start: float, rows: int, views: int) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    return (
        f"Run: commit {commit or '?'}, {rows} entries, {views} rendered views per cloud, "
        f"{os.cpu_count()} cores, Ray start {ray_start:.1f} s (not in the table), "
        f"{seconds:.0f} s wall in all, load average {os.getloadavg()[0]:.1f}."
    )


PROSE = """# Batch executors: local processes and Ray

Issue 15, items 3-4. Script: `benchmarks/bench_executor.py` (its docstring has the protocol);
this page is written by `python benchmarks/bench_executor.py --write`. The design (one
committer, results in input order, what a cluster worker needs) is in
[docs/architecture.md](../architecture.md#batch-work-on-a-cluster).

`grim-studio memory add --from-folder`, `memory refeaturize` and `eval taskgrasp` take
`--executor local|ray` and `--workers N`. The table times the first on a folder of real
examples, from the rows' check to the last commit, worker start-up and model loading included.

Reading it:

* This machine has 2 cores and was shared with other jobs while it was measured (the load
  average on the run line is far above 2), so no run had two free cores: the table shows the
  executors' overheads more than their parallel speed-up. Rerun it on an idle machine (or a
  cluster) before reading scale from it.
* `first entry` is the start-up: the in-process local run only featurizes (its models were
  built before), while each spawned process or Ray actor first imports torch and loads both
  models, two of them at once competing for the cores. On a batch this small, start-up is most
  of the wall time, which is why 2 workers do not win here.
* Once running, the 2-worker runs commit faster (`entries/s after it`); the number flatters
  them a little, since both workers' first entries finish close together and the second is
  committed right after the first.
* Ray adds its own start (the run line) and object-store transfers, and on one machine is no
  faster than local processes. It is for a cluster: `--ray-address` joins one, and the workers
  can be as many as its CPUs, each with its own models.
* Features and task embeddings are bit-identical between runs whose workers have the same
  number of torch threads (`same bytes`: the 2-worker runs and Ray with 1 worker all run one
  thread per worker; `tests/test_executor_ray.py` checks local against Ray byte for byte); the
  local 1-worker run uses this process's threads, and both differ there in the last float32
  bits. Everything else is identical in every run: the same ids (derived from the rows), in
  the same order, with the same points, grasps and texts.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--rows", type=int, default=6, help="entries to add, 1..6 (default 6)")
    ap.add_argument("--views", type=int, default=3, help="rendered views per cloud (default 3)")
    ap.add_argument("--quick", action="store_true", help="2 entries, 1 view")
    ap.add_argument("--write", action="store_true", help=f"regenerate {DOC.relative_to(ROOT)}")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"real data folder {DATA} is absent", file=sys.stderr)
        return 2
    rows, views = (2, 1) if args.quick else (args.rows, args.views)
    t0 = time.perf_counter()
    table_rows, ray_start = run(rows, views)
    table = markdown(table_rows, rows)
    line = _run_line(time.perf_counter() - t0, ray_start, rows, views)
    print(table)
    print(line)
    if args.write:
        if args.quick:
            ap.error("--write needs the full run (no --quick)")
        DOC.write_text(f"{PROSE}\n{table}\n\n{line}\n")
        print(f"wrote {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
