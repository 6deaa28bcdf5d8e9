"""How fast are GRIM's geometric stages, against a literal implementation of the paper, in one run?

Data (real): the TaskGrasp ``018_mug`` fused cloud, seeded-subsampled to N = 2048 and 4096
points, with EfficientNet-Lite0 features lifted from the scan's three real RGB-D views. The
memory cloud is one subsample (object-centred frame), the scene another subsample of the same
scan moved by a seeded random rigid transform off the rotation grid. The memory index has 1000
rows (row 0 the real entry; the other 999 random unit descriptors -- retrieval cost depends on
the size, not the values); the query's task embedding is real MiniLM. Candidates: 1000 grasps
(those :func:`grim.candidates.sample_candidates` finds on the scene, topped up with copies
jittered by 1 cm / 10 deg when it finds fewer; re-ranking cost depends on the count).

Rows, stage by stage (median of the repeats, milliseconds):

* **grim** -- :func:`grim.retrieve.retrieve` (one matrix product), :func:`grim.align.align`
  (joint PCA on the used subsamples; the 208 distinct grid rotations scored with ONE batched
  KD-tree query of 128 scene points each; batched NumPy ICP of 128 points from the 10 best), and
  :func:`grim.transfer.rerank`;
* **literal** -- the paper written down directly: a Python loop over the 1000 entries for the
  cosines; joint PCA of the full feature sets; a Python loop over all 512 Euler triples with one
  ``cKDTree.query`` (K=3) of all N memory points each; open3d point-to-point ICP (30 iterations)
  from each of the 10 cheapest (duplicates included, as the loop finds them), best by fitness; a
  Python loop over the 1000 candidates for ``S_task``, then a sort (run with one BLAS thread,
  like ours);
* ``icp(open3d backend)`` -- our ICP stage with ``icp_backend="open3d"`` (same starts, one open3d
  call per iteration so that every iteration is recorded), to compare the two ICP backends.

``grim_ms`` / ``literal_ms`` are the sums of retrieval, PCA, coarse search, ICP and re-ranking
(wall time); ``cpu_ms`` is the process CPU time of the same work (both threads of the KD-tree
queries counted), less sensitive to the other users of the shared machine.
Targets (issue 4): ``grim_ms`` <= 150 ms median at 2048 points and >= 15x faster than literal.

``--accuracy`` also measures the real-data claims over 20 off-grid seeds: memory = fused scan
with annotated grasp 0, scene = view 0 / view 2 (each lifted from its own image, partial), the
default pipeline and its geometry-only ablation, and the partial-to-partial case (memory =
view 0, scene = view 2): share of seeds whose transferred grasp lands within 2 cm / 20 deg.

Usage: ``python benchmarks/bench_pipeline.py [--json] [--repeat 7] [--accuracy]``. The machine is
shared: the load average is printed beside the numbers; rerun when it is quiet.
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

from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from threadpoolctl import ThreadpoolController  # noqa: E402

from grim.align import AlignConfig, align, distinct_grid_rotations  # noqa: E402
from grim.features import get_backbone, get_text_encoder, lift_features  # noqa: E402
from grim.features.pca import joint_pca  # noqa: E402
from grim.features.scan_views import load_scan_views  # noqa: E402
from grim.io import load_taskgrasp_scan  # noqa: E402
from grim.retrieve import retrieve  # noqa: E402
from grim.transfer import rerank, transfer_grasp  # noqa: E402
from grim.types import FeatureCloud, Grasp, GraspSet, MemoryIndex  # noqa: E402

BLAS = ThreadpoolController()
SHARED = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
SCAN = SHARED / "taskgrasp" / "scans" / "018_mug"
STAGES = ("retrieval", "pca", "coarse", "icp", "rerank")


# ---- data ------------------------------------------------------------------------------------


def subsample(cloud: FeatureCloud, n: int, seed: int) -> FeatureCloud:
    if len(cloud) <= n:
        return cloud
    return cloud.subset(np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False)))


def off_grid_pose(seed: int, min_deg: float = 5.0) -> np.ndarray:
    _, grid, _, _ = distinct_grid_rotations(8)
    rng = np.random.default_rng(seed)
    while True:
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        cos = (np.einsum("kij,ij->k", grid, R) - 1.0) / 2.0
        if np.degrees(np.arccos(np.clip(cos, -1, 1))).min() >= min_deg:
            break
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


@dataclasses.dataclass
class Scan:
    fused: FeatureCloud  # fused frame
    T_object_from_fused: np.ndarray
    fused_views: list  # RGBDView posed in the fused frame
    own: list  # ScanView posed in its own frame
    grasp0: np.ndarray  # object frame


def load_scan() -> Scan:
    tg = load_taskgrasp_scan(SCAN)
    T = np.eye(4)
    T[:3, 3] = -tg.object_centre
    own = load_scan_views(SCAN, frame="view")
    fused_views = [
        dataclasses.replace(
            sv.view, T_world_from_camera=sv.T_fused_from_view @ sv.view.T_world_from_camera
        )
        for sv in own
    ]
    g0 = tg.grasps.take(tg.grasp_ids.index(0)).poses()[0]
    return Scan(tg.cloud, T, fused_views, own, g0)


def lifted_fused(scan: Scan, n: int, seed: int, bb) -> FeatureCloud:
    c = subsample(scan.fused, n, seed)
    r = lift_features(c.points, scan.fused_views, bb)
    return c.with_features(r.features, r.feature_model, r.filled).transformed(
        scan.T_object_from_fused
    )


def lifted_view(scan: Scan, i: int, n: int, bb) -> FeatureCloud:
    sv = next(s for s in scan.own if s.index == i)
    c = subsample(sv.cloud, n, 0)
    r = lift_features(c.points, [sv.view], bb)
    c = c.with_features(r.features, r.feature_model, r.filled)
    return c.transformed(scan.T_object_from_fused @ sv.T_fused_from_view)


def memory_index(desc: np.ndarray, emb: np.ndarray, m: int, rng) -> MemoryIndex:
    vis = rng.normal(size=(m, len(desc)))
    txt = rng.normal(size=(m, len(emb)))
    vis[0], txt[0] = desc, emb
    vis /= np.linalg.norm(vis, axis=1, keepdims=True)
    txt /= np.linalg.norm(txt, axis=1, keepdims=True)
    return MemoryIndex(
        ids=tuple(f"e{i:04d}" for i in range(m)),
        object_names=("mug",) * m,
        tasks=("pour",) * m,
        sources=("import",) * m,
        visual=vis.astype(np.float32),
        feature_model="efficientnet-lite0",
        task_embeddings=txt.astype(np.float32),
        text_model="minilm",
    )


def thousand_candidates(scene: FeatureCloud, rng) -> tuple[GraspSet, int]:
    from grim.candidates import sample_candidates

    got = sample_candidates(scene, n_candidates=1000, seed=0)
    n_sampled = len(got)
    if n_sampled >= 1000:
        return got.take(np.arange(1000)), n_sampled
    base = got if n_sampled else GraspSet.from_poses(np.eye(4)[None])
    k = 1000 - n_sampled
    pick = rng.integers(0, len(base), k)
    jitter = Rotation.from_rotvec(rng.normal(scale=np.radians(10), size=(k, 3))).as_matrix()
    extra = GraspSet(
        base.rotations[pick] @ jitter,
        base.translations[pick] + rng.normal(scale=0.01, size=(k, 3)),
        base.widths[pick],
        {"s_geo": rng.uniform(0, 1, k)},
    )
    if not n_sampled:
        return extra, 0
    merged = GraspSet(
        np.concatenate([got.rotations, extra.rotations]),
        np.concatenate([got.translations, extra.translations]),
        np.concatenate([got.widths, extra.widths]),
        {"s_geo": np.concatenate([got.fields["s_geo"], extra.fields["s_geo"]])},
    )
    return merged, n_sampled


# ---- the two implementations -----------------------------------------------------------------


def ours(index, desc, emb, memory, scene, grasp, cands, cfg) -> dict[str, float]:
    t0 = time.perf_counter()
    hit = retrieve(index, desc, emb).best
    t_ret = (time.perf_counter() - t0) * 1e3
    assert hit.entry_id == "e0000"
    res = align(memory, scene, cfg)
    t0 = time.perf_counter()
    g_s = transfer_grasp(Grasp(grasp), res.T_scene_from_memory)
    rerank(g_s, cands)
    t_rr = (time.perf_counter() - t0) * 1e3
    tm = res.trace.timings_ms
    return {
        "retrieval": t_ret,
        "pca": tm["pca"],
        "coarse": tm["coarse"],
        "icp": tm["icp"],
        "rerank": t_rr,
        "_T": res.T_scene_from_memory,  # type: ignore[dict-item]
    }


def literal(index, desc, emb, memory, scene, grasp, cands, icp_dist) -> dict[str, float]:
    import open3d as o3d

    out: dict[str, float] = {}
    # retrieval: one entry at a time
    t0 = time.perf_counter()
    dn, en = desc / np.linalg.norm(desc), emb / np.linalg.norm(emb)
    best, best_s = None, -np.inf
    for i in range(len(index)):
        s = 0.5 * float(np.dot(index.visual[i], dn)) + 0.5 * float(
            np.dot(index.task_embeddings[i], en)
        )
        if s > best_s:
            best, best_s = i, s
    out["retrieval"] = (time.perf_counter() - t0) * 1e3
    assert best == 0
    # joint PCA of the full feature sets
    t0 = time.perf_counter()
    fa, fb, _ = joint_pca(memory.features, scene.features, 4)
    fa = fa / np.linalg.norm(fa, axis=1, keepdims=True)
    fb = fb / np.linalg.norm(fb, axis=1, keepdims=True)
    out["pca"] = (time.perf_counter() - t0) * 1e3
    # coarse: every Euler triple, one KD-tree query each, metres (the paper literally)
    t0 = time.perf_counter()
    src = memory.points.astype(np.float64)
    tgt = scene.points.astype(np.float64)
    c_s, c_t = src.mean(0), tgt.mean(0)
    tree = cKDTree(tgt)
    ang = np.arange(8) * (2 * np.pi / 8)
    costs, inits = [], []
    for r in ang:
        for p in ang:
            for y in ang:
                R = Rotation.from_euler("xyz", [r, p, y]).as_matrix()
                moved = (src - c_s) @ R.T + c_t
                d, idx = tree.query(moved, k=3)
                geo = float(np.mean(d**2))
                feat = float(np.mean(1.0 - np.einsum("nd,nkd->nk", fa, fb[idx])))
                costs.append(10.0 * geo + 100.0 * feat)
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = c_t - R @ c_s
                inits.append(T)
    top = np.argsort(costs)[:10]
    out["coarse"] = (time.perf_counter() - t0) * 1e3
    # ICP from each of the 10 (open3d), best by fitness
    t0 = time.perf_counter()
    reg = o3d.pipelines.registration
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    results = [
        reg.registration_icp(
            ps,
            pt,
            icp_dist,
            inits[i],
            reg.TransformationEstimationPointToPoint(),
            reg.ICPConvergenceCriteria(max_iteration=30),
        )
        for i in top
    ]
    best_icp = max(results, key=lambda r: (r.fitness, -r.inlier_rmse))
    T_final = np.asarray(best_icp.transformation)
    out["icp"] = (time.perf_counter() - t0) * 1e3
    # re-ranking: one candidate at a time
    t0 = time.perf_counter()
    Gs = T_final @ grasp
    v, ts = Gs[:3, 0], Gs[:3, 3]
    scores = []
    for k in range(len(cands)):
        a = cands.rotations[k][:, 0]
        dt = cands.translations[k] - ts
        s_task = float(np.dot(v, a)) + float(np.exp(-np.dot(dt, dt) / (2 * 0.02**2)))
        scores.append(0.95 * s_task + 0.05 * float(cands.fields["s_geo"][k]))
    sorted(range(len(scores)), key=lambda k: -scores[k])
    out["rerank"] = (time.perf_counter() - t0) * 1e3
    out["_T"] = T_final  # type: ignore[assignment]
    return out


def grasp_err(Ta: np.ndarray, Tb: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    a, b = Ta @ G, Tb @ G
    R = a[:3, :3].T @ b[:3, :3]
    return (
        float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
        float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))),
    )


# ---- runs ------------------------------------------------------------------------------------


def run_speed(scan: Scan, bb, text, repeat: int) -> list[dict]:
    rng = np.random.default_rng(0)
    emb = text.encode(["pour"])[0]
    rows = []
    for n in (2048, 4096):
        memory = lifted_fused(scan, n, 0, bb)
        T = off_grid_pose(7)
        scene = lifted_fused(scan, n, 1, bb).transformed(T)
        index = memory_index(memory.mean_feature(), emb, 1000, rng)
        cands, n_sampled = thousand_candidates(scene, rng)
        cfg = AlignConfig()
        rms = float(np.sqrt(((scene.points - scene.points.mean(0)) ** 2).sum(1).mean()))
        icp_dist = cfg.icp_max_distance * rms
        desc = scene.mean_feature()
        g_ours, g_lit, g_o3d = [], [], []
        ours(index, desc, emb, memory, scene, scan.grasp0, cands, cfg)  # warm-up
        cpu_ours, cpu_lit = [], []
        for r in range(repeat):
            c0 = time.process_time()
            g_ours.append(ours(index, desc, emb, memory, scene, scan.grasp0, cands, cfg))
            cpu_ours.append((time.process_time() - c0) * 1e3)
            if r < max(1, repeat // 2):
                # one BLAS thread for the literal code too, as align uses (fair to it: a threaded
                # BLAS made its joint PCA 5x slower on the loaded machine)
                with BLAS.limit(limits=1, user_api="blas"):
                    c0 = time.process_time()
                    g_lit.append(
                        literal(index, desc, emb, memory, scene, scan.grasp0, cands, icp_dist)
                    )
                    cpu_lit.append((time.process_time() - c0) * 1e3)
            res = align(memory, scene, dataclasses.replace(cfg, icp_backend="open3d"))
            g_o3d.append(res.trace.timings_ms["icp"])
        med = {s: float(np.median([g[s] for g in g_ours])) for s in STAGES}
        lmed = {s: float(np.median([g[s] for g in g_lit])) for s in STAGES}
        e_ours = grasp_err(g_ours[0]["_T"], T, scan.grasp0)  # type: ignore[arg-type]
        e_lit = grasp_err(g_lit[0]["_T"], T, scan.grasp0)  # type: ignore[arg-type]
        total = [sum(g[s] for s in STAGES) for g in g_ours]
        rows.append(
            {
                "n_points": n,
                "literal_ms": round(sum(lmed.values()), 1),
                "grim_ms": round(float(np.median(total)), 1),
                "speedup": round(sum(lmed.values()) / float(np.median(total)), 1),
                "stages_ms": {
                    s: {"grim": round(med[s], 2), "literal": round(lmed[s], 2)} for s in STAGES
                },
                "icp_open3d_backend_ms": round(float(np.median(g_o3d)), 1),
                "cpu_ms": {
                    "grim": round(float(np.median(cpu_ours)), 1),
                    "literal": round(float(np.median(cpu_lit)), 1),
                },
                "grasp_error": {
                    "grim": [round(e_ours[0] * 100, 2), round(e_ours[1], 2)],
                    "literal": [round(e_lit[0] * 100, 2), round(e_lit[1], 2)],
                    "units": ["cm", "deg"],
                },
                "candidates_sampled": n_sampled,
                "repeats": {"grim": len(g_ours), "literal": len(g_lit)},
            }
        )
    return rows


def run_accuracy(scan: Scan, bb, seeds: int = 20) -> list[dict]:
    fused = lifted_fused(scan, 2500, 0, bb)
    v0, v2 = lifted_view(scan, 0, 2000, bb), lifted_view(scan, 2, 2000, bb)
    cases = [
        ("fused -> view 0", fused, v0, AlignConfig()),
        ("fused -> view 0, geometry only", fused, v0, AlignConfig(use_features=False)),
        ("fused -> view 2", fused, v2, AlignConfig()),
        ("fused -> view 2, geometry only", fused, v2, AlignConfig(use_features=False)),
        ("view 0 -> view 2 (partial-partial)", v0, v2, AlignConfig()),
        ("view 0 -> view 2, geometry only", v0, v2, AlignConfig(use_features=False)),
    ]
    out = []
    for name, mem, scene_local, cfg in cases:
        errs = []
        for s in range(seeds):
            T = off_grid_pose(s)
            res = align(mem, scene_local.transformed(T), cfg)
            errs.append(grasp_err(res.T_scene_from_memory, T, scan.grasp0))
        e = np.array(errs)
        ok = int(np.sum((e[:, 0] < 0.02) & (e[:, 1] < 20.0)))
        out.append(
            {
                "case": name,
                "success": ok,
                "seeds": seeds,
                "median_cm": round(float(np.median(e[:, 0])) * 100, 2),
                "median_deg": round(float(np.median(e[:, 1])), 2),
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--repeat", type=int, default=7, help="repeats of ours (literal: half)")
    ap.add_argument("--accuracy", action="store_true", help="also run the 20-seed accuracy cases")
    args = ap.parse_args()
    if not SCAN.is_dir():
        sys.exit(f"real data folder {SCAN} is absent (set GRIM_SHARED_DATA)")
    import torch

    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    bb, text = get_backbone("efficientnet-lite0"), get_text_encoder("minilm")
    scan = load_scan()
    rows = run_speed(scan, bb, text, args.repeat)
    acc = run_accuracy(scan, bb) if args.accuracy else None
    load1 = os.getloadavg()[0]
    if args.json:
        doc: dict = {"sizes": rows, "load_average": [round(load0, 2), round(load1, 2)]}
        if acc is not None:
            doc["accuracy"] = acc
        print(json.dumps(doc, indent=2))
        return
    print(f"bench_pipeline on {SCAN.name} (load average {load0:.1f} -> {load1:.1f}, 2 cores)")
    print()
    hdr = "| stage (ms, median) | " + " | ".join(
        f"grim N={r['n_points']} | literal N={r['n_points']}" for r in rows
    )
    print(hdr + " |")
    print("|" + "---|" * (1 + 2 * len(rows)))
    for s in STAGES:
        cells = " | ".join(
            f"{r['stages_ms'][s]['grim']:.1f} | {r['stages_ms'][s]['literal']:.1f}" for r in rows
        )
        print(f"| {s} | {cells} |")
    cells = " | ".join(f"**{r['grim_ms']:.1f}** | **{r['literal_ms']:.1f}**" for r in rows)
    print(f"| **total** | {cells} |")
    cells = " | ".join(f"{r['speedup']:.1f}x | " for r in rows)
    print(f"| speed-up | {cells} |")
    cells = " | ".join(f"{r['icp_open3d_backend_ms']:.1f} | " for r in rows)
    print(f"| icp, open3d backend | {cells} |")
    cells = " | ".join(f"{r['cpu_ms']['grim']:.1f} | {r['cpu_ms']['literal']:.1f}" for r in rows)
    print(f"| process CPU time, all stages | {cells} |")
    for r in rows:
        ge = r["grasp_error"]
        print(
            f"N={r['n_points']}: grasp error grim {ge['grim'][0]} cm / {ge['grim'][1]} deg, "
            f"literal {ge['literal'][0]} cm / {ge['literal'][1]} deg; "
            f"{r['candidates_sampled']} of the 1000 candidates sampled"
        )
    if acc is not None:
        print()
        print("| case (20 off-grid seeds) | within 2 cm / 20 deg | median error |")
        print("|---|---|---|")
        for a in acc:
            print(
                f"| {a['case']} | {a['success']}/{a['seeds']} | "
                f"{a['median_cm']} cm / {a['median_deg']} deg |"
            )


if __name__ == "__main__":
    main()
