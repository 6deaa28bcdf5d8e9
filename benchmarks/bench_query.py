"""How long does one GRIM query take on a real RGB-D view, and where does the time go?

Data (real, ``benchmarks/real_views.py``): every real single view with an image -- TaskGrasp
018_mug views 0-2 and the RealSense mug_1 / pan_1 / spat_1 captures -- the object's cloud
seeded-subsampled to ``--points`` (default 10,000), the shipped memory (``memory_store/``).

Methods, each with the models loaded once before timing (the studio, or ``Grim`` reused in
Python), every repeat with its own task text so that no cache answers for it:

* **real image** (the product): features lifted from the view's own colour image
  (:func:`grim.features.featurize_cloud` with ``views=[view]``), the camera passed as the
  viewpoint, default :class:`grim.pipeline.GrimConfig`;
* **virtual views** (before this round): features from six views rendered of the coloured cloud
  (``featurize_cloud`` without views), no viewpoint.

Printed per view and method: the median over ``--repeat`` of each stage (featurize, embed,
retrieval, align, candidates, local, rerank) and of the whole query, milliseconds. Target
(issue 11): real image <= 1500 ms per query on this 2-core machine.

``--cold`` also times whole cold CLI runs (a new process: imports, model loads, the query):
``grim-studio predict`` on a saved cloud of the view, and -- when the CLI takes RGB-D folders --
on the RealSense folder itself. Target: <= 6 s.

Usage: ``python benchmarks/bench_query.py [--points 10000] [--repeat 3] [--cold] [--json]
[--write-doc docs/benchmarks/query.md]``. The machine is shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_views  # noqa: E402

from grim.features import featurize_cloud, get_backbone, get_text_encoder  # noqa: E402
from grim.io import save_cloud  # noqa: E402
from grim.memory import MemoryStore  # noqa: E402
from grim.pipeline import Grim  # noqa: E402
from grim.types import FeatureCloud  # noqa: E402

STAGES = ("featurize", "embed", "retrieval", "align", "candidates", "local", "rerank")
TASKS = {
    "mug": "drink from the mug",
    "pan": "cook with the pan",
    "spatula": "flip the pancake with the spatula",
}


def subsample(cloud: FeatureCloud, n: int, seed: int = 0) -> FeatureCloud:
    if len(cloud) <= n:
        return cloud
    idx = np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False))
    return cloud.subset(idx)


_TAKES = iter(range(1 << 30))


def one_query(grim: Grim, rv: real_views.RealView, cloud: FeatureCloud, task: str, real: bool):
    """Featurize + predict; returns the stage timings (ms) with ``featurize`` and ``query``."""
    t0 = time.perf_counter()
    if real:
        scene = featurize_cloud(cloud, grim.backbone, views=[rv.view])
    else:
        scene = featurize_cloud(cloud, grim.backbone)
    t1 = time.perf_counter()
    pred = grim.predict(scene, task, viewpoint=rv.viewpoint if real else None)
    t2 = time.perf_counter()
    out = {k: float(v) for k, v in pred.timings_ms.items()}
    out["featurize"] = (t1 - t0) * 1e3
    out["query"] = (t2 - t0) * 1e3
    out["candidates_n"] = 0 if pred.candidates is None else len(pred.candidates)
    return out


def run_warm(points: int, repeat: int) -> list[dict]:
    backbone = get_backbone("efficientnet-lite0")
    text = get_text_encoder("minilm")
    grim = Grim(MemoryStore(ROOT / "memory_store", create=False), backbone, text)
    views = [real_views.taskgrasp_mug(i) for i in (0, 1, 2)]
    views += [real_views.realsense(n) for n in ("mug_1", "pan_1", "spat_1")]
    rows = []
    for rv in views:
        cloud = subsample(rv.cloud, points)
        grim.predict(featurize_cloud(cloud, backbone, views=[rv.view]), "warm up")
        for method, real in (("real image", True), ("virtual views", False)):
            runs = [
                one_query(grim, rv, cloud, f"{TASKS[rv.group]} (take {next(_TAKES)})", real)
                for _ in range(repeat)
            ]
            med = {k: statistics.median(r.get(k, 0.0) for r in runs) for k in (*STAGES, "query")}
            rows.append(
                {
                    "view": rv.name,
                    "points": len(cloud),
                    "method": method,
                    **med,
                    "candidates_n": runs[0]["candidates_n"],
                }
            )
            print(_row_text(rows[-1]), flush=True)
    return rows


def _row_text(r: dict) -> str:
    stages = " ".join(f"{k} {r[k]:6.0f}" for k in STAGES)
    return f"{r['view']:22s} {r['method']:13s} {stages}  query {r['query']:6.0f} ms  ({r['candidates_n']} cands)"


def _cli(args: list[str]) -> tuple[float, int, str]:
    cmd = [sys.executable, "-m", "grim_studio.cli", "predict", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    return time.perf_counter() - t0, proc.returncode, proc.stderr.strip()[-300:]


def run_cold() -> list[dict]:
    rows = []
    rv = real_views.realsense("mug_1")
    help_text = subprocess.run(
        [sys.executable, "-m", "grim_studio.cli", "predict", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    ).stdout
    with tempfile.TemporaryDirectory() as tmp:
        cloud_path = Path(tmp) / "mug_1.ply"
        save_cloud(cloud_path, subsample(rv.cloud, 10000))
        out = Path(tmp) / "out.json"
        base = ["--memory", "memory_store", "--task", "drink from the mug", "--out", str(out)]
        secs, rc, err = _cli(["--scene", str(cloud_path), *base])
        rows.append({"case": "cloud file (virtual views)", "seconds": secs, "rc": rc, "err": err})
        if "--intrinsics" in help_text:
            K = Path(tmp) / "K.npy"
            np.save(K, np.asarray(rv.view.K))
            folder = real_views.DATA / "realsense" / "mug_1"
            secs, rc, err = _cli(["--scene", str(folder), "--intrinsics", str(K), *base])
            rows.append(
                {"case": "RGB-D folder (real image)", "seconds": secs, "rc": rc, "err": err}
            )
    for r in rows:
        print(
            f"cold CLI predict, {r['case']:28s} {r['seconds']:6.2f} s  rc={r['rc']} {r['err'] if r['rc'] else ''}"
        )
    return rows


def markdown(warm: list[dict], cold: list[dict], argv: list[str]) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    lines = [
        "# One query on a real RGB-D view: time per stage",
        "",
        f"Measured by `python benchmarks/bench_query.py {' '.join(argv)}` on commit `{commit}`, "
        f"{datetime.date.today().isoformat()}, load average {os.getloadavg()[0]:.1f} "
        "(2-core machine); medians in milliseconds, models loaded once before timing. "
        "The script's docstring has the protocol.",
        "",
        "| view | points | method | " + " | ".join(STAGES) + " | query | candidates |",
        "|---" * (len(STAGES) + 5) + "|",
    ]
    for r in warm:
        cells = " | ".join(f"{r[k]:.0f}" for k in STAGES)
        lines.append(
            f"| {r['view']} | {r['points']} | {r['method']} | {cells} | **{r['query']:.0f}** "
            f"| {r['candidates_n']} |"
        )
    if cold:
        lines += [
            "",
            "Cold CLI `grim-studio predict` (a new process each):",
            "",
            "| input | seconds | exit |",
            "|---|---|---|",
        ]
        lines += [f"| {r['case']} | {r['seconds']:.2f} | {r['rc']} |" for r in cold]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cold", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write-doc", type=Path)
    args = ap.parse_args(argv)
    if not real_views.available():
        print(f"real data {real_views.DATA} is absent", file=sys.stderr)
        return 1
    print(f"load average {os.getloadavg()[0]:.1f}")
    warm = run_warm(args.points, args.repeat)
    cold = run_cold() if args.cold else []
    if args.json:
        print(json.dumps({"warm": warm, "cold": cold}, indent=1))
    if args.write_doc:
        args.write_doc.write_text(markdown(warm, cold, argv), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
