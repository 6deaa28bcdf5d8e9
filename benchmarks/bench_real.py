"""Does GRIM choose a grasp on the right part of REAL single views? The shipped memory, every
real mug, pan and spatula view of ``benchmarks/real_views.py``, tasks whose right part follows
from geometry, and the part of each grasp read from ``benchmarks/real_parts.py``.

Cases (view x task -> right parts):

* mugs (TaskGrasp ``018_mug`` views 0-2, RealSense ``mug_1``): "drink from the mug" -> handle;
  "hand the mug over to a person" -> body or rim (the handle left free);
* pans (RealSense ``pan_1``, TaskGrasp demo pan): "cook with the pan" -> handle; "hand over the
  pan" -> body;
* spatulas (RealSense ``spat_1`` -- a whisk, the only RealSense utensil --, TaskGrasp demo
  spatula): "flip the pancake with the spatula" -> handle; "hand over the spatula" -> blade.

Each view's cloud is first subsampled to ``--points`` (10,000) points (seeded, so every run sees
the same points), then featurized as the product does it: lifted from the view's real image with
EfficientNet-Lite0 and queried with the camera centre as ``viewpoint``; the demo objects have no
image or camera, so their features come from rendered views and there is no viewpoint. The parts
are labelled on the same points (:mod:`real_parts`); a grasp's part is the majority label of the
points between its pads.

Methods, side by side on the same scenes: ``default`` (``GrimConfig()``), ``paper`` (the paper's
re-ranking of globally sampled candidates, ``GrimConfig(local_candidates=False)``, run only when
the field exists -- the output says which) and ``G_S alone`` (``GrimConfig(refine=False)``).
Targets: the chosen grasp right at least as often as ``G_S`` on every group, and right on at
least 90 % of all cases.

The alignment's coarse search draws its points at random (``AlignConfig.seed``), and on these
cross-instance pairs a different draw often picks another of several near-equal poses, so one run
of 16 cases moves by one or two either way. ``--seeds 0,1,2,3`` therefore also runs the default
method with each alignment seed, for the shipped ``coarse_points`` and for the 128 points it had
before (the section "Alignment seeds" of the page).

Usage: ``python benchmarks/bench_real.py [--quick] [--memory DIR] [--points N] [--seeds LIST]
[--json] [--write-doc]``. ``--quick``: one view per group. ``--write-doc`` also writes
``docs/benchmarks/real.md`` and a picture of each labelled view in ``docs/benchmarks/real/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_parts  # noqa: E402
import real_views  # noqa: E402

from grim.errors import GrimError  # noqa: E402
from grim.pipeline import Grim, GrimConfig, Prediction  # noqa: E402
from grim.types import FeatureCloud, Grasp, GraspSet  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "real.md"
PICTURES = ROOT / "docs" / "benchmarks" / "real"
STAGES = ("embed", "retrieval", "align", "candidates", "rerank", "total")


@dataclass(frozen=True)
class Task:
    """A task text and the parts a grasp for it must hold."""

    text: str
    right: tuple[str, ...]


TASKS: dict[str, tuple[Task, ...]] = {
    "mug": (
        Task("drink from the mug", ("handle",)),
        Task("hand the mug over to a person", ("body", "rim")),
    ),
    "pan": (Task("cook with the pan", ("handle",)), Task("hand over the pan", ("body",))),
    "spatula": (
        Task("flip the pancake with the spatula", ("handle",)),
        Task("hand over the spatula", ("blade",)),
    ),
}


@dataclass(frozen=True)
class Method:
    name: str
    config: GrimConfig


def methods() -> tuple[list[Method], str]:
    """The methods to compare and a line saying whether the paper's re-ranking is among them."""
    out = [Method("default", GrimConfig())]
    if "local_candidates" in {f.name for f in dataclasses.fields(GrimConfig)}:
        out.append(Method("paper", GrimConfig(local_candidates=False)))  # type: ignore[call-arg]
        note = "paper = GrimConfig(local_candidates=False): the paper's re-ranking"
    else:
        note = (
            "GrimConfig has no local_candidates field at this commit: the paper's re-ranking "
            "is not run separately (the default samples global candidates, as the paper does)"
        )
    out.append(Method("G_S alone", GrimConfig(refine=False)))
    return out, note


# ---- the scenes ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scene:
    """One real view ready for the queries: subsampled, featurized, its parts labelled."""

    view: real_views.RealView
    cloud: FeatureCloud
    parts: real_parts.PartLabels
    featurize_ms: float
    label_ms: float

    @property
    def case(self) -> str:
        return self.view.name.replace("/", "_")


def subsample(cloud: FeatureCloud, n: int, seed: int = 0) -> FeatureCloud:
    """A seeded random ``n`` of the cloud's points in their original order (all if fewer)."""
    if len(cloud) <= n:
        return cloud
    return cloud.subset(np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False)))


def prepare(view: real_views.RealView, backbone: Any, n_points: int) -> Scene:
    from grim.features import featurize_cloud

    cloud = subsample(view.cloud, n_points)
    t0 = time.perf_counter()
    views = None if view.view is None else [view.view]
    featurized = featurize_cloud(cloud, backbone, views=views)
    t1 = time.perf_counter()
    parts = real_parts.LABELLERS[view.group](np.asarray(cloud.points))
    t2 = time.perf_counter()
    return Scene(view, featurized, parts, (t1 - t0) * 1e3, (t2 - t1) * 1e3)


def real_scenes(quick: bool) -> list[real_views.RealView]:
    """The catalog's views of the groups :data:`TASKS` covers (the first of each with
    ``quick``)."""
    views = [v for v in real_views.single_views(graspnet=False) if v.group in TASKS]
    if quick:
        views = [next(v for v in views if v.group == g) for g in TASKS]
    return views


# ---- the queries -----------------------------------------------------------------------------


def part_of(scene: Scene, grasp: Grasp) -> tuple[str, int]:
    """The part ``grasp`` holds and how many points lie between its pads."""
    points = np.asarray(scene.cloud.points)
    between = int(real_parts.between_pads(points, grasp).sum())
    return real_parts.grasp_part(grasp, points, scene.parts), between


def run_case(
    grim: Grim, scene: Scene, task: Task, method: str, candidates: GraspSet | None
) -> dict[str, Any]:
    """One query; its record (an error is recorded, and counts as wrong)."""
    rec: dict[str, Any] = {
        "view": scene.view.name,
        "group": scene.view.group,
        "task": task.text,
        "right": list(task.right),
        "method": method,
        "featurize_ms": scene.featurize_ms,
    }
    try:
        pred = grim.predict(
            scene.cloud, task.text, viewpoint=scene.view.viewpoint, candidates=candidates
        )
    except GrimError as exc:
        return {**rec, "error": f"{type(exc).__name__}: {exc}", "gs_ok": False, "ok": False}
    return {**rec, **describe(scene, task, pred)}


def describe(scene: Scene, task: Task, pred: Prediction) -> dict[str, Any]:
    gs_part, gs_between = part_of(scene, pred.transferred)
    part, between = part_of(scene, pred.chosen)
    return {
        "entry": pred.entry.id,
        "gs_part": gs_part,
        "gs_between": gs_between,
        "gs_ok": gs_part in task.right,
        "part": part,
        "between": between,
        "ok": part in task.right,
        "chosen_from": pred.chosen_from,
        "n_candidates": 0 if pred.candidates is None else len(pred.candidates),
        "timings_ms": dict(pred.timings_ms),
        "poses": {
            "transferred": [np.asarray(pred.transferred.pose).tolist(), pred.transferred.width],
            "chosen": [np.asarray(pred.chosen.pose).tolist(), pred.chosen.width],
        },
    }


def shared_candidates(scene: Scene, config: GrimConfig) -> tuple[GraspSet, float]:
    """The candidates the pipeline samples itself for ``config`` without local candidates
    (the same sampler, seed and viewpoint; they do not depend on the task, so the paper's
    re-ranking samples them once per view), and the milliseconds that took."""
    from grim.candidates import sample_candidates

    t0 = time.perf_counter()
    cands = sample_candidates(
        scene.cloud,
        n_candidates=config.n_candidates,
        seed=config.seed,
        viewpoint=scene.view.viewpoint,
    )
    return cands, (time.perf_counter() - t0) * 1e3


def run(scenes: Sequence[Scene], memory: Path, backbone: Any) -> list[dict[str, Any]]:
    from grim.features import get_text_encoder
    from grim.memory import MemoryStore

    store = MemoryStore(memory, create=False)
    text = get_text_encoder("minilm")
    grims = [
        (m, Grim(store, backbone=backbone, text_encoder=text, config=m.config))
        for m in methods()[0]
    ]
    records = []
    for scene in scenes:
        for method, grim in grims:
            cands, sampled_ms = None, None
            if method.name == "paper":
                cands, sampled_ms = shared_candidates(scene, method.config)
            for task in TASKS[scene.view.group]:
                rec = run_case(grim, scene, task, method.name, cands)
                if sampled_ms is not None and "timings_ms" in rec:
                    rec["timings_ms"]["candidates"] = sampled_ms  # once per view, shared
                records.append(rec)
                print(f"  {method.name:9s} {scene.view.name:22s} {task.text:36s} {_verdict(rec)}")
    return records


def _verdict(rec: dict[str, Any]) -> str:
    if "error" in rec:
        return f"ERROR {rec['error']}"
    gs = "ok" if rec["gs_ok"] else "WRONG"
    chosen = "ok" if rec["ok"] else "WRONG"
    return f"G_S {rec['gs_part']} {gs}, chosen {rec['part']} {chosen}"


# ---- totals and targets ----------------------------------------------------------------------


def totals(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, int]]]:
    """``{method: {group or "all": {"n", "gs", "chosen"}}}`` counts of right grasps."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for rec in records:
        for key in (rec["group"], "all"):
            t = out.setdefault(rec["method"], {}).setdefault(key, {"n": 0, "gs": 0, "chosen": 0})
            t["n"] += 1
            t["gs"] += int(rec["gs_ok"])
            t["chosen"] += int(rec["ok"])
    return out


def targets(counts: dict[str, dict[str, int]]) -> tuple[bool, bool]:
    """(chosen right at least as often as G_S on every group, chosen right on >= 90 %)."""
    groups = [g for g in counts if g != "all"]
    as_good = all(counts[g]["chosen"] >= counts[g]["gs"] for g in groups)
    return as_good, counts["all"]["chosen"] >= 0.9 * counts["all"]["n"]


# ---- tables ----------------------------------------------------------------------------------


def case_table(records: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    head = ["view", "task", "method", "entry", "G_S part (pts)", "chosen part (pts)", "from"]
    head += ["cands"]
    head += ["featurize", *STAGES]
    rows = []
    for r in records:
        if "error" in r:
            rows.append([r["view"], r["task"], r["method"], r["error"], *[""] * (len(head) - 4)])
            continue
        t = r["timings_ms"]
        rows.append(
            [
                r["view"],
                r["task"],
                r["method"],
                r["entry"],
                f"{r['gs_part']} ({r['gs_between']}) {'ok' if r['gs_ok'] else 'WRONG'}",
                f"{r['part']} ({r['between']}) {'ok' if r['ok'] else 'WRONG'}",
                r["chosen_from"],
                str(r["n_candidates"]),
                f"{r['featurize_ms']:.0f}",
                *[f"{t[s]:.0f}" if s in t else "-" for s in STAGES],
            ]
        )
    return head, rows


def totals_table(records: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    counts = totals(records)
    groups = [g for g in TASKS if any(r["group"] == g for r in records)] + ["all"]
    head = ["method", *[f"{g}: G_S / chosen" for g in groups], "chosen >= G_S", "chosen >= 90 %"]
    rows = []
    for method, c in counts.items():
        as_good, ninety = targets(c)
        cells = [f"{c[g]['gs']}/{c[g]['n']} / {c[g]['chosen']}/{c[g]['n']}" for g in groups]
        rows.append([method, *cells, "yes" if as_good else "NO", "yes" if ninety else "NO"])
    return head, rows


def labels_table(scenes: Sequence[Scene]) -> tuple[list[str], list[list[str]]]:
    head = ["view", "points", "parts (share of points)", "label ms"]
    rows = [
        [
            s.view.name,
            str(len(s.cloud)),
            ", ".join(f"{n} {s.parts.fraction(n):.0%}" for n in s.parts.names),
            f"{s.label_ms:.0f}",
        ]
        for s in scenes
    ]
    return head, rows


def text_table(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)) for line in [head, *rows]
    ]
    return "\n".join(lines)


def md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in rows]
    return "\n".join(lines)


# ---- pictures --------------------------------------------------------------------------------

COLOURS = {
    "body": "#1f77b4",
    "rim": "#2ca02c",
    "handle": "#d62728",
    "blade": "#ff7f0e",
    real_parts.OTHER: "#c7c7c7",
}
MARKERS = ("X", "P")
"""One marker per task of a view (in :data:`TASKS` order)."""
GRASP_COLOURS = {"transferred": "#e377c2", "chosen": "black"}


def render(
    scene: Scene, grasps: dict[tuple[str, str], Grasp], path: Path, max_points: int = 2500
) -> None:
    """The labelled cloud from two directions (600 x 300 px), with ``grasps`` keyed by
    ``(task, "transferred" or "chosen")`` drawn as a centre marker (one shape per task) and
    the line between the pads."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(scene.cloud.points, dtype=np.float64)
    sub = np.random.default_rng(0).choice(len(pts), min(max_points, len(pts)), replace=False)
    mean = pts.mean(axis=0)
    names = np.asarray(scene.parts.names, dtype=object)[scene.parts.labels[sub]]
    tasks = [t.text for t in TASKS[scene.view.group]]
    fig = plt.figure(figsize=(6, 3), dpi=100)
    for k, (elev, azim) in enumerate(((25, -60), (75, -90))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        for name in scene.parts.names:
            q = pts[sub][names == name] - mean
            ax.scatter(*q.T, s=0.4, c=COLOURS[name], label=name, depthshade=False)
        for (task, kind), grasp in grasps.items():
            marker = MARKERS[tasks.index(task)]
            _draw_grasp(ax, grasp, mean, marker, GRASP_COLOURS[kind], f"{kind}: {task}")
        ax.view_init(elev, azim)
        ax.set_box_aspect(tuple(np.ptp(pts - mean, axis=0) + 1e-3))
        ax.set_axis_off()
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=6, frameon=False)
    fig.subplots_adjust(0, 0.14, 1, 1, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _draw_grasp(
    ax: Any, grasp: Grasp, mean: np.ndarray, marker: str, colour: str, label: str
) -> None:
    R, t = grasp.pose[:3, :3], grasp.pose[:3, 3] - mean
    pads = np.stack([t - R[:, 1] * grasp.width / 2, t + R[:, 1] * grasp.width / 2])
    ax.plot(*pads.T, c=colour, lw=1.2)
    ax.scatter(*t, c=colour, s=30, marker=marker, label=label, depthshade=False)


def write_pictures(scenes: Sequence[Scene], records: Sequence[dict[str, Any]]) -> None:
    """``docs/benchmarks/real/<case>.png`` per view: its parts, and the default method's
    ``G_S`` and chosen grasp for each task."""
    for scene in scenes:
        grasps = {
            (r["task"], kind): Grasp(np.asarray(pose), width)
            for r in records
            if r["view"] == scene.view.name and r["method"] == "default" and "error" not in r
            for kind, (pose, width) in r["poses"].items()
        }
        render(scene, grasps, PICTURES / f"{scene.case}.png")


# ---- the page --------------------------------------------------------------------------------


def provenance(argv: Sequence[str]) -> str:
    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
        return out.stdout.strip() if out.returncode == 0 else "unknown"

    dirty = git("status", "--porcelain", "--", "grim", "benchmarks", "memory_store")
    command = shlex.join(["python", "benchmarks/bench_real.py", *argv])
    day = datetime.date.today().isoformat()
    return (
        f"Measured by `{command}` at commit `{git('rev-parse', '--short', 'HEAD')}`"
        + (" (with uncommitted changes)" if dirty else "")
        + f" on {day}."
    )


PAGE = """# GRIM on real single views: the part of the chosen grasp

Written by `benchmarks/bench_real.py --write-doc` (its docstring has the protocol); do not edit by
hand. {provenance}

Memory: `{memory}` ({n_entries} entries; of the categories measured here: {in_memory}). Every
cloud was subsampled to {points} points (seeded) before anything else. {method_note}. The run
took {wall:.0f} s wall, {cpu:.0f} s CPU (load average {load}).

A grasp is right when the part between its pads is one the task needs (handle to drink, cook or
flip; body or rim to hand a mug over; body to hand a pan over; blade to hand a spatula over). The
parts come from the cloud's geometry alone (`benchmarks/real_parts.py`): a cylinder fitted to a
mug's wall (handle = what sticks out of it in one sector, rim = its top band), a circle fitted
to a pan body's outline (handle = what lies outside it), the width profile along a spatula's
line (blade = the wide end). `other` is what is not the object (the table seen through or
beside it).

## Totals

G_S / chosen: how many cases had the transferred grasp `G_S` / the chosen grasp on a right
part. Targets: chosen >= G_S on every group; chosen right on >= 90 % of all cases.

{totals}

## Every case

Times in milliseconds (`featurize`: lifting the scene's features, once per view; the rest are
`Prediction.timings_ms`; the paper's re-ranking samples its candidates once per view, so its
`candidates` time is that one sampling); `cands`: candidates the re-ranking saw; `(pts)`: cloud
points between the grasp's pads (with none, the part is that of the point nearest its centre).

{cases}

{sweep}

## The labelled views

Parts as labelled; the default method's grasps for each task (one marker shape per task, the
line joins the pads): pink `G_S`, black the chosen grasp.

{labels}

{pictures}
"""


def in_memory(memory: Path) -> str:
    """The memory's entries of each category :data:`TASKS` covers, as one line."""
    from grim.memory import MemoryStore

    index = MemoryStore(memory, create=False).index()
    found = {
        group: [i for i, name in zip(index.ids, index.object_names, strict=True) if group in name]
        for group in TASKS
    }
    return "; ".join(f"{g}: {', '.join(ids) if ids else 'none'}" for g, ids in found.items())


def write_doc(
    scenes: Sequence[Scene],
    records: Sequence[dict[str, Any]],
    args: argparse.Namespace,
    argv: Sequence[str],
    times: tuple[float, float],
    sweep: Sequence[dict[str, Any]] = (),
) -> None:
    """Write the page and the pictures (stale pictures of other views go)."""
    from grim.memory import MemoryStore

    for stale in PICTURES.glob("*.png"):
        stale.unlink()
    write_pictures(scenes, records)
    pictures = "\n".join(
        f"**{s.view.name}**\n\n![{s.view.name}](real/{s.case}.png)\n" for s in scenes
    )
    page = PAGE.format(
        provenance=provenance(argv),
        memory=_shown(args.memory),
        n_entries=len(MemoryStore(args.memory, create=False).index()),
        in_memory=in_memory(args.memory),
        points=args.points,
        method_note=methods()[1],
        wall=times[0],
        cpu=times[1],
        load=_load(),
        totals=md_table(*totals_table(records)),
        cases=md_table(*case_table(records)),
        labels=md_table(*labels_table(scenes)),
        pictures=pictures,
        sweep=sweep_section(sweep),
    )
    DOC.write_text(page, encoding="utf-8")


# ---- alignment seeds -------------------------------------------------------------------------

OLD_COARSE_POINTS = 128
"""``AlignConfig.coarse_points`` before it was raised (the sweep's baseline)."""


def seed_sweep(
    scenes: Sequence[Scene], memory: Path, backbone: Any, seeds: Sequence[int]
) -> list[dict[str, Any]]:
    """The default method's counts of right ``G_S`` and chosen grasps for each alignment seed,
    with the shipped ``coarse_points`` and with :data:`OLD_COARSE_POINTS`."""
    from grim.align import AlignConfig
    from grim.features import get_text_encoder
    from grim.memory import MemoryStore

    store = MemoryStore(memory, create=False)
    text = get_text_encoder("minilm")
    out = []
    for points in dict.fromkeys((AlignConfig().coarse_points, OLD_COARSE_POINTS)):
        for seed in seeds:
            cfg = GrimConfig(align=AlignConfig(coarse_points=points, seed=seed))
            grim = Grim(store, backbone=backbone, text_encoder=text, config=cfg)
            recs = [
                run_case(grim, scene, task, "default", None)
                for scene in scenes
                for task in TASKS[scene.view.group]
            ]
            row = {
                "coarse_points": points,
                "seed": seed,
                "n": len(recs),
                "gs": sum(bool(r["gs_ok"]) for r in recs),
                "chosen": sum(bool(r["ok"]) for r in recs),
            }
            print(f"  coarse_points {points:4d} seed {seed}: G_S {row['gs']}/{row['n']}, "
                  f"chosen {row['chosen']}/{row['n']}")  # fmt: skip
            out.append(row)
    return out


def sweep_table(sweep: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """One row per ``coarse_points``: G_S / chosen right per seed and their mean."""
    head = ["coarse_points"]
    seeds = list(dict.fromkeys(r["seed"] for r in sweep))
    head += [f"seed {s}: G_S / chosen" for s in seeds] + ["mean G_S / chosen"]
    rows = []
    for points in dict.fromkeys(r["coarse_points"] for r in sweep):
        mine = [r for r in sweep if r["coarse_points"] == points]
        cells = [f"{r['gs']}/{r['n']} / {r['chosen']}/{r['n']}" for r in mine]
        gs = np.mean([r["gs"] for r in mine])
        ch = np.mean([r["chosen"] for r in mine])
        rows.append([str(points), *cells, f"{gs:.2f} / {ch:.2f} of {mine[0]['n']}"])
    return head, rows


def sweep_section(sweep: Sequence[dict[str, Any]]) -> str:
    if not sweep:
        return ""
    return (
        "## Alignment seeds\n\n"
        "The default method again with each alignment seed (`AlignConfig.seed`), for the "
        "shipped `coarse_points` and the 128 it had before: one run moves by a case or two "
        "with the seed, the means say which setting is better.\n\n" + md_table(*sweep_table(sweep))
    )


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _load() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


# ---- main ------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one view per group")
    ap.add_argument("--memory", type=Path, default=ROOT / "memory_store", help="memory folder")
    ap.add_argument("--points", type=int, default=10_000, help="points per view (subsampled)")
    ap.add_argument(
        "--seeds",
        default="",
        help="comma-separated alignment seeds for the seed sweep (e.g. 0,1,2,3; none: no sweep)",
    )
    ap.add_argument("--json", action="store_true", help="print every record as JSON")
    ap.add_argument("--write-doc", action="store_true", help=f"write {DOC.relative_to(ROOT)}")
    given = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(given)
    if not real_views.available():
        print(f"real data not found at {real_views.DATA}", file=sys.stderr)
        return 2
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        print(f"--seeds {args.seeds!r}: need comma-separated integers", file=sys.stderr)
        return 2
    if args.points < 1000:
        print(f"--points {args.points}: use at least 1000 points per view", file=sys.stderr)
        return 2
    if not (args.memory / "store.json").is_file():
        print(f"--memory {args.memory}: not a memory folder (no store.json)", file=sys.stderr)
        return 2
    from grim.features import get_backbone

    t0, cpu0 = time.perf_counter(), time.process_time()
    backbone = get_backbone("efficientnet-lite0")
    print("loading and labelling the views ...")
    scenes = [prepare(v, backbone, args.points) for v in real_scenes(args.quick)]
    print(text_table(*labels_table(scenes)))
    note = methods()[1]
    print(f"\nmemory {_shown(args.memory)}: {in_memory(args.memory)}\n{note}\nqueries:")
    records = run(scenes, args.memory, backbone)
    if args.json:
        print(json.dumps(records, indent=1))
    print("\n" + text_table(*case_table(records)))
    print("\n" + text_table(*totals_table(records)))
    sweep = []
    if seeds:
        print("\nalignment seeds:")
        sweep = seed_sweep(scenes, args.memory, backbone, seeds)
        print(text_table(*sweep_table(sweep)))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    print(f"\nwall time {wall:.0f} s, CPU time {cpu:.0f} s (load average {_load()}); {note}")
    if args.write_doc:
        write_doc(scenes, records, args, given, (wall, cpu), sweep)
        print(f"wrote {DOC.relative_to(ROOT)} and {len(scenes)} pictures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
