"""How good are the sampler's candidates? Precision and coverage against ACRONYM's simulated
labels, beside uniformly random surface grasps, in one run.

Data: the ACRONYM mug in ``../shared/data/acronym`` (mesh scaled by the h5's ``object/scale``;
2000 labelled Franka grasps, ``grasps/qualities/flex/object_in_gripper`` = 1 for a success in
simulation). A cloud is sampled on the mesh surface; normals are estimated (as on a real scan)
unless ``--mesh-normals``.

A candidate is **good** when a labelled grasp within 1 cm (centres) and 15° (rotation, with the
jaw's 180° symmetry) succeeded, **bad** when labelled grasps are that close but all failed, and
**unlabelled** otherwise. Precision@K = good / K over the top K (in each method's own order);
coverage = share of the successful labels with a candidate within 1 cm and 15°.

Methods, on the same cloud in the same run:

* ``grim sampler`` -- :func:`grim.candidates.sample_candidates`, ranked by ``s_geo``;
* ``sampler, unranked`` -- the same candidates in a seeded random order (what ``s_geo`` adds);
* ``random surface`` -- centres at random points of the cloud, uniformly random rotations.

Usage: ``python benchmarks/bench_sampler.py [--points 4096] [--candidates 500] [--seeds 3]
[--mesh-normals] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim.candidates import sample_candidates, symmetric_rotation_angle  # noqa: E402
from grim.gripper import acronym_to_internal  # noqa: E402
from grim.types import FeatureCloud, GraspSet  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "acronym"
MATCH_DISTANCE = 0.01
MATCH_ANGLE = np.radians(15.0)


@dataclass(frozen=True)
class Labels:
    """ACRONYM labels in the internal convention."""

    rotations: np.ndarray  # (L, 3, 3)
    centres: np.ndarray  # (L, 3)
    success: np.ndarray  # (L,) bool


def load_acronym(folder: Path = DATA) -> tuple[trimesh.Trimesh, Labels]:
    """The ACRONYM mug mesh (metres) and its labels."""
    h5_path = next(folder.glob("Mug_*.h5"))
    obj_path = next(folder.glob("Mug_*.obj"))
    with h5py.File(h5_path, "r") as f:
        scale = float(f["object/scale"][()])
        transforms = f["grasps/transforms"][:]
        success = f["grasps/qualities/flex/object_in_gripper"][:].astype(bool)
    mesh = trimesh.load(obj_path, force="mesh")
    mesh.apply_scale(scale)
    internal = acronym_to_internal(transforms)
    return mesh, Labels(internal[:, :3, :3], internal[:, :3, 3], success)


def surface_cloud(
    mesh: trimesh.Trimesh, n_points: int, seed: int, mesh_normals: bool
) -> FeatureCloud:
    pts, faces = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    normals = mesh.face_normals[faces] if mesh_normals else None
    return FeatureCloud(points=pts, normals=normals)


def classify(grasps: GraspSet, labels: Labels) -> np.ndarray:
    """Per grasp: 1 good, 0 bad, -1 unlabelled (see the module docstring)."""
    out = np.full(len(grasps), -1, dtype=np.int64)
    if len(grasps) == 0:
        return out
    tree = cKDTree(labels.centres)
    for k, near in enumerate(tree.query_ball_point(grasps.translations, MATCH_DISTANCE)):
        if not near:
            continue
        near_arr = np.asarray(near)
        ang = symmetric_rotation_angle(grasps.rotations[k][None], labels.rotations[near_arr])
        close = near_arr[ang < MATCH_ANGLE]
        if len(close):
            out[k] = 1 if labels.success[close].any() else 0
    return out


def coverage(grasps: GraspSet, labels: Labels) -> float:
    """Share of successful labels with a grasp within 1 cm and 15°."""
    good = np.flatnonzero(labels.success)
    if len(grasps) == 0 or len(good) == 0:
        return 0.0
    tree = cKDTree(grasps.translations)
    hit = 0
    for k, near in zip(
        good, tree.query_ball_point(labels.centres[good], MATCH_DISTANCE), strict=True
    ):
        if near:
            ang = symmetric_rotation_angle(labels.rotations[k][None], grasps.rotations[near])
            hit += bool(np.any(ang < MATCH_ANGLE))
    return hit / len(good)


def random_surface_grasps(cloud: FeatureCloud, n: int, seed: int) -> GraspSet:
    rng = np.random.default_rng(seed)
    centres = cloud.points[rng.integers(0, len(cloud), size=n)].astype(np.float64)
    rot = Rotation.random(n, random_state=rng).as_matrix()
    return GraspSet(rot, centres, np.full(n, 0.08))


def evaluate(grasps: GraspSet, labels: Labels, ks: tuple[int, ...]) -> dict[str, float]:
    cls = classify(grasps, labels)
    row: dict[str, float] = {"n": float(len(grasps))}
    for k in ks:
        top = cls[:k]
        row[f"p@{k}"] = float(np.mean(top == 1)) if len(top) else 0.0
        lab = top[top >= 0]
        row[f"labelled_p@{k}"] = float(np.mean(lab == 1)) if len(lab) else float("nan")
    row["coverage"] = coverage(grasps, labels)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--candidates", type=int, default=500)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--mesh-normals", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"ACRONYM data not found at {DATA}", file=sys.stderr)
        return 2
    mesh, labels = load_acronym()
    ks = (50, 200)
    methods = ("grim sampler", "sampler, unranked", "random surface")
    rows: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
    times: list[float] = []
    cpu_times: list[float] = []
    for seed in range(args.seeds):
        cloud = surface_cloud(mesh, args.points, seed, args.mesh_normals)
        t0, c0 = time.perf_counter(), time.process_time()
        ours = sample_candidates(cloud, n_candidates=args.candidates, seed=seed)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        shuffled = ours.take(np.random.default_rng(seed).permutation(len(ours)))
        rnd = random_surface_grasps(cloud, args.candidates, seed)
        for name, gs in zip(methods, (ours, shuffled, rnd), strict=True):
            rows[name].append(evaluate(gs, labels, ks))
    summary = {
        name: {key: statistics.fmean(r[key] for r in rs) for key in rs[0]}
        for name, rs in rows.items()
    }
    result = {
        "points": args.points,
        "candidates": args.candidates,
        "seeds": args.seeds,
        "normals": "mesh" if args.mesh_normals else "estimated",
        "labels": {"total": int(len(labels.success)), "successful": int(labels.success.sum())},
        "sampler_ms_median": 1000 * statistics.median(times),
        "sampler_cpu_ms_median": 1000 * statistics.median(cpu_times),
        "methods": summary,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"ACRONYM mug, {args.points}-point cloud ({result['normals']} normals), "
        f"{args.candidates} candidates, mean of {args.seeds} seeds; "
        f"{result['labels']['successful']}/{result['labels']['total']} labels successful; "
        f"match = 1 cm & 15°"
    )
    head = f"{'method':<20}{'n':>6}{'P@50':>8}{'P@200':>8}{'lab.P@50':>10}{'lab.P@200':>11}{'cover':>8}"
    print(head)
    print("-" * len(head))
    for name, s in summary.items():
        print(
            f"{name:<20}{s['n']:>6.0f}{s['p@50']:>8.3f}{s['p@200']:>8.3f}"
            f"{s['labelled_p@50']:>10.3f}{s['labelled_p@200']:>11.3f}{s['coverage']:>8.3f}"
        )
    print(
        f"sampler time: median {result['sampler_ms_median']:.0f} ms wall, "
        f"{result['sampler_cpu_ms_median']:.0f} ms CPU (single-threaded; wall > CPU when the "
        "machine is shared)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
