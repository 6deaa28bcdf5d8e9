"""Adding a view to a partial memory entry: how well real views register, and where the refusal
threshold sits between views of the same object and views of other objects.

Every ordered pair ``(entry view, added view)`` of real single views with an image (features
lifted from their own frames by EfficientNet-Lite0) is registered by
:func:`grim.memory.register_view` with the refusal switched off (``min_fitness=0``), so that its
fitness can be read beside the threshold:

* **same object** -- TaskGrasp ``018_mug`` views 0, 1, 2 (each in its own frame; the mug was
  moved between captures). The README's ``{i}_to_fused.npy`` (registration-derived, ~2 mm) give
  the true ``T_entry_from_view``: the ``error`` column is the mean distance, over the fused scan
  mapped into both frames, between the registered and the true positions. ``coverage`` is the
  share of the fused scan's points within 1 cm of the entry alone / the added view alone / the
  merged cloud (:func:`grim.memory.merge_view`, default options).
* **other objects** -- each mug view as the entry, a RealSense capture of another object added:
  ``mug_1`` (another mug), ``pan_1``, ``spat_1``. All must be refused.

Usage: ``python benchmarks/bench_view_merge.py [--quick] [--write]``; ``--write`` regenerates
``docs/benchmarks/view_merge.md`` (the table and the run line; the prose is in this script).
Needs ``../shared/data`` (``GRIM_SHARED_DATA`` overrides it).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_views  # noqa: E402

from grim.errors import InputError  # noqa: E402
from grim.features import featurize_cloud, get_backbone  # noqa: E402
from grim.memory import ViewMergeConfig, merge_view, register_view, single_view  # noqa: E402
from grim.types import FeatureCloud, Grasp, MemoryEntry  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "view_merge.md"
COVER = 0.01
"""A fused-scan point is covered when a cloud point lies this close (metres)."""
MUG = ("taskgrasp/018_mug/0", "taskgrasp/018_mug/1", "taskgrasp/018_mug/2")
OTHERS = ("realsense/mug_1", "realsense/pan_1", "realsense/spat_1")


def _views(quick: bool) -> dict[str, tuple[Any, FeatureCloud]]:
    torch.set_num_threads(1)  # the 2-core machine: threads only slow the backbone down
    backbone = get_backbone("efficientnet-lite0")
    names = (MUG[:2] + OTHERS[1:2]) if quick else (MUG + OTHERS)
    out = {}
    for name in names:
        rv = (
            real_views.taskgrasp_mug(int(name[-1]))
            if name in MUG
            else real_views.realsense(name.split("/")[1])
        )
        out[name] = (rv, featurize_cloud(rv.cloud, backbone, views=[rv.view]))
    return out


def _coverage(points: np.ndarray, reference: np.ndarray) -> float:
    return float(np.mean(cKDTree(points).query(reference)[0] < COVER))


def _row(a: str, b: str, views: dict[str, tuple[Any, FeatureCloud]]) -> dict[str, Any]:
    (ra, ca), (rb, cb) = views[a], views[b]
    cfg = ViewMergeConfig(min_fitness=0.0)
    t0 = time.perf_counter()
    reg = register_view(ca, cb, cfg)
    seconds = time.perf_counter() - t0
    row: dict[str, Any] = {
        "entry": a,
        "view": b,
        "same": a in MUG and b in MUG,
        "fitness": reg.fitness,
        "rmse_mm": 1e3 * reg.rmse,
        "seconds": seconds,
        "accepted": reg.fitness >= ViewMergeConfig().min_fitness,
    }
    if row["same"]:
        T = reg.T_entry_from_view
        moved = rb.reference @ T[:3, :3].T + T[:3, 3]
        row["error_mm"] = 1e3 * float(np.linalg.norm(moved - ra.reference, axis=1).mean())
        entry = MemoryEntry(
            id="bench",
            object_name="mug",
            task="pour",
            cloud=ca,
            grasp=Grasp(np.eye(4), 0.05),
            provenance=single_view(ca.points, ra.viewpoint).line(),
        )
        try:
            merged = merge_view(entry, cb, camera_position=rb.viewpoint, registration=reg)
        except InputError:
            merged = None
        row["coverage"] = (
            _coverage(ca.points, ra.reference),
            _coverage(cb.points, rb.reference),
            None if merged is None else _coverage(merged.entry.cloud.points, ra.reference),
        )
        row["new_points"] = None if merged is None else merged.new_points
    return row


def run(quick: bool) -> list[dict[str, Any]]:
    views = _views(quick)
    mugs = [n for n in MUG if n in views]
    pairs = [(a, b) for a in mugs for b in mugs if a != b]
    pairs += [(a, b) for a in mugs for b in OTHERS if b in views]
    return [_row(a, b, views) for a, b in pairs]


def _short(name: str) -> str:
    return name.replace("taskgrasp/018_mug/", "mug view ").replace("realsense/", "")


def markdown(rows: list[dict[str, Any]]) -> str:
    thr = ViewMergeConfig().min_fitness
    dist = 1e3 * ViewMergeConfig().inlier_distance
    out = [
        f"| entry | added view | same object | fitness at {dist:.0f} mm | RMSE (mm) | "
        f"accepted (>= {thr:.2f}) | error vs truth (mm) | coverage: entry / view / merged | "
        "new points | time (s) |",
        "|---|---|---|---:|---:|---|---:|---|---:|---:|",
    ]
    for r in rows:
        cov = r.get("coverage")
        cov_s = "" if cov is None else " / ".join("-" if c is None else f"{c:.3f}" for c in cov)
        err = f"{r['error_mm']:.1f}" if "error_mm" in r else ""
        new = "" if r.get("new_points") is None else f"{r['new_points']:,}"
        out.append(
            f"| {_short(r['entry'])} | {_short(r['view'])} | {'yes' if r['same'] else 'no'} | "
            f"{r['fitness']:.3f} | {r['rmse_mm']:.2f} | {'yes' if r['accepted'] else 'no'} | "
            f"{err} | {cov_s} | {new} | {r['seconds']:.1f} |"
        )
    same = [r["fitness"] for r in rows if r["same"]]
    other = [r["fitness"] for r in rows if not r["same"]]
    if same and other:
        out.append("")
        out.append(
            f"Same object: fitness {min(same):.3f}..{max(same):.3f}; other objects: "
            f"{min(other):.3f}..{max(other):.3f}; threshold {thr:.2f}."
        )
    return "\n".join(out)


def _run_line(seconds: float) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    load = os.getloadavg()[0]
    return f"Run: commit {commit or '?'}, {seconds:.0f} s wall, load average {load:.1f}."


PROSE = """# Adding a view to a partial memory entry

Issue 11. Script: `benchmarks/bench_view_merge.py` (its docstring has the protocol); this page is
written by `python benchmarks/bench_view_merge.py --write`.

An entry taught on one RGB-D view holds only the side its camera saw. `grim.memory.merge_view`
registers another view of the same object to it (GRIM's alignment, then point-to-plane ICP on
2 mm voxels at 10 / 5 / 3 mm), refuses it when fewer than `min_fitness` of its points then lie
within `inlier_distance` of the entry, and merges the new surface. The table is every ordered
pair of real views with an image, registered with the refusal off so that the fitness can be
read beside the threshold.

Reading it:

* The threshold separates the two groups (the line under the table gives both ranges): every
  pair of views of the same mug is accepted, every other object refused. The margins are thin
  on both sides: another mug (`mug_1`, a different instance) comes closest from below, the
  view 2 -> view 1 pair from above.
* Pairs with view 2 register ~20 mm away from the README's ground truth in every direction but
  view 1 -> view 2, at a high fitness: a rotation about the mug's axis that fits the body as
  well. The features lifted from view 2 agree better with that pose than with the true one
  (mean cosine of matched points 0.79 against 0.47, view 1 -> view 2, measured while writing
  this), so the coarse search (features weigh 10:1 over geometry) picks it; whether view 2's
  recovered camera pose (`grim.features.load_scan_views`) is itself off was not checked here.
  The fitness cannot see such a symmetric slip, so those merges are accepted: their coverage
  shows it (view 2 + view 1 covers less than view 1 alone).
* Registered near the truth (views 0 and 1 either way, view 1 + view 2), a merge covers more of
  the fused 3-view scan than either view alone (1 cm; view 1 alone already covers most of it:
  the fused frame is view 1's).
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="views 0 and 1 and pan_1 only")
    ap.add_argument("--write", action="store_true", help=f"regenerate {DOC.relative_to(ROOT)}")
    args = ap.parse_args(argv)
    if not real_views.available():
        print(f"real data folder {real_views.DATA} is absent", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = run(args.quick)
    table = markdown(rows)
    print(table)
    if args.write:
        if args.quick:
            ap.error("--write needs the full run (no --quick)")
        text = f"{PROSE}\n{table}\n\n{_run_line(time.perf_counter() - t0)}\n"
        DOC.write_text(text)
        print(f"wrote {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
