"""Do lifted features find the same place on a real object from another view, and what does
featurizing a cloud cost? Baselines in the same run.

(a) Cross-view share, on the real TaskGrasp 018_mug scan (three views; the object was moved
between captures). Each view's cloud (``{i}_pc.npy``, its own frame) gets features from that
view's own image only, through the camera pose recovered by registering the depth to the cloud.
The clouds are mapped into the fused frame with ``{i}_to_fused.npy``. Queries: view-0 points
that view j also saw (a view-j point within 3 mm); a hit when the nearest neighbour in feature
space (cosine) among all view-j points lies within 1 cm of the query. Rows: the backbones (and
lifting from the whole frame instead of an object crop), raw RGB colour, random features.

(b) Featurization time per cloud: rendering virtual views, the backbone, and lifting, for
``fused_pc_clean`` (52k points) with 3 and 6 virtual views at 448 px, and from the scan's
3 real views (pose recovery timed separately).

Usage: ``python benchmarks/bench_features.py [--threads N] [--queries 3000] [--json]``.
Needs ``../shared/data``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim.features.backbones import get_backbone  # noqa: E402
from grim.features.lifting import (  # noqa: E402
    correspondence_share,
    lift_features,
    render_views,
)
from grim.features.scan_views import load_scan_views  # noqa: E402

DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
MUG = DATA / "taskgrasp" / "scans" / "018_mug"
PAIRS = ((0, 1), (0, 2), (1, 2))


def _timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def cross_view(scan, queries: int) -> list[dict]:
    fused = []
    for sv in scan:
        T = np.asarray(sv.T_fused_from_view)
        p = sv.cloud.points.astype(np.float64)
        fused.append(p @ T[:3, :3].T + T[:3, 3])
    rows: list[dict] = []

    def add(label: str, feats: list[np.ndarray], seconds: float | None = None) -> None:
        shares = {}
        for a, b in PAIRS:
            s, n = correspondence_share(fused[a], feats[a], fused[b], feats[b], max_queries=queries)
            shares[f"{a}->{b}"] = (s, n)
        rows.append({"features": label, "shares": shares, "lift_s_per_view": seconds})

    for name, crop in (
        ("efficientnet-lite0", 448),
        ("efficientnet-lite0", None),
        ("efficientnet-lite0-head", 448),
    ):
        bb = get_backbone(name)
        t = time.perf_counter()
        feats = [
            lift_features(
                sv.cloud.points.astype(np.float64), [sv.view], bb, crop_size=crop
            ).features
            for sv in scan
        ]
        per_view = (time.perf_counter() - t) / len(scan)
        label = f"{name} ({'crop 448' if crop else 'whole frame'})"
        add(label, feats, per_view)
    add("raw RGB colour", [sv.cloud.colors.astype(np.float32) for sv in scan])
    rng = np.random.default_rng(0)
    add("random (112-d)", [rng.normal(size=(len(sv.cloud), 112)) for sv in scan])
    return rows


def timing(fused_views: list, pose_seconds: list[float]) -> list[dict]:
    pc = np.load(MUG / "fused_pc_clean.npy", allow_pickle=False)
    pts, cols = pc[:, :3], pc[:, 3:].astype(np.uint8)
    rows = []
    for name in ("efficientnet-lite0", "efficientnet-lite0-head"):
        bb = get_backbone(name)
        bb.extract(np.zeros((448, 448, 3), np.uint8))  # warm-up
        for n_views in (3, 6):
            views, t_render = _timed(render_views, pts, cols, n_views=n_views, image_size=448)
            _, t_lift = _timed(lift_features, pts, views, bb, depth_tolerance=0.004)
            rows.append(
                {
                    "cloud": f"fused_pc_clean ({len(pts)} pts)",
                    "views": f"{n_views} virtual",
                    "backbone": name,
                    "render_s": t_render,
                    "backbone_and_lift_s": t_lift,
                    "total_s": t_render + t_lift,
                }
            )
        _, t_lift = _timed(lift_features, pts, fused_views, bb)
        rows.append(
            {
                "cloud": f"fused_pc_clean ({len(pts)} pts)",
                "views": "3 real",
                "backbone": name,
                "render_s": sum(pose_seconds),
                "backbone_and_lift_s": t_lift,
                "total_s": sum(pose_seconds) + t_lift,
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--queries", type=int, default=3000, help="query points per view pair")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    if not MUG.is_dir():
        sys.exit(f"{MUG} is absent: this benchmark needs ../shared/data")

    pose_seconds = []
    scan = []
    for i in (0, 1, 2):
        (sv,), dt = _timed(load_scan_views, MUG, frame="view", indices=[i])
        scan.append(sv)
        pose_seconds.append(dt)
    fused_views = [
        dataclasses.replace(
            sv.view,
            T_world_from_camera=np.asarray(sv.T_fused_from_view) @ sv.T_view_from_camera,
        )
        for sv in scan
    ]
    xv = cross_view(scan, args.queries)
    tm = timing(fused_views, pose_seconds)
    if args.json:
        print(
            json.dumps(
                {
                    "poses": [
                        {"view": sv.index, "fitness": sv.fitness, "rmse_m": sv.rmse, "seconds": s}
                        for sv, s in zip(scan, pose_seconds, strict=True)
                    ],
                    "cross_view": xv,
                    "timing": tm,
                },
                indent=2,
            )
        )
        return

    print(
        f"machine: {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    print("\nRecovered camera poses (018_mug; registration of each view's cloud to its depth)")
    for sv, s in zip(scan, pose_seconds, strict=True):
        print(
            f"  view {sv.index}: fitness {sv.fitness:.4f} (3 mm), RMSE {1000 * sv.rmse:.2f} mm, "
            f"{s:.1f} s (incl. reading the files)"
        )
    print("\n(a) Cross-view share: feature-space NN of a view-0 point within 1 cm of it")
    head = f"{'features':42s}" + "".join(f"{p:>10s}" for p in (f"{a}->{b}" for a, b in PAIRS))
    print(head + f"{'lift s/view':>13s}")
    for r in xv:
        cells = "".join(f"{r['shares'][k][0]:>10.3f}" for k in r["shares"])
        sec = "" if r["lift_s_per_view"] is None else f"{r['lift_s_per_view']:>13.2f}"
        print(f"{r['features']:42s}{cells}{sec}")
    nq = {k: v[1] for k, v in xv[0]["shares"].items()}
    print(f"  queries per pair: {nq}")
    print("\n(b) Featurization time per cloud (seconds)")
    print(
        f"{'cloud':28s}{'views':>12s}{'backbone':>26s}{'render/pose':>13s}{'net+lift':>10s}"
        f"{'total':>8s}"
    )
    for r in tm:
        print(
            f"{r['cloud']:28s}{r['views']:>12s}{r['backbone']:>26s}{r['render_s']:>13.2f}"
            f"{r['backbone_and_lift_s']:>10.2f}{r['total_s']:>8.2f}"
        )
    print("  '3 real' rows: render/pose = pose recovery of the three views (done once per scan)")


if __name__ == "__main__":
    main()
