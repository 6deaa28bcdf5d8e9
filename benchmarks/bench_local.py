"""Local candidates around the transferred grasp: the paper's candidates alone vs the paper's
plus local ones (``GrimConfig.local_candidates``), on the example scenes and the real single
views, both modes in one run.

Every case is one object cloud and one task, answered by :class:`grim.pipeline.Grim` with the
shipped memory (``memory_store/``, EfficientNet-Lite0 features lifted from the case's own
RGB-D image, MiniLM task embeddings) and the camera centre as ``viewpoint`` -- twice: ``paper``
(``local_candidates=False``: the global sampler's candidates only) and ``local`` (the default:
the same candidates plus :func:`grim.candidates.local_candidates` around ``G_S``).

* ``scenes`` -- the target object of every example scene x task (``examples/scenes/``, read
  with :func:`grim.io.load_scene_folder`). The part under a grasp centre comes from
  ``examples/make_gallery.py``'s :func:`object_part` (the part labels of :mod:`grim.parts`,
  the object's pose from ``scene.json``); *right* means ``scene.json`` lists it for the task.
* ``gallery`` -- the same, asked as ``examples/make_gallery.py`` asks (no viewpoint: the
  sampler makes contact pairs only and nothing is held to seen space).
* ``real`` -- the real single views of ``benchmarks/real_views.py`` (TaskGrasp 018_mug views
  0-2, RealSense mug_1 / pan_1 / spat_1 with their cameras; the TaskGrasp demo pan, spatula
  and tongs are fused scans without a camera: no viewpoint, features from rendered views),
  two tasks each. No part labels there: the table says how far the chosen grasp lies from
  ``G_S`` and whether ``G_S`` itself is graspable.

* ``grids`` -- the perturbation grids that were tried, on the cases of ``scenes`` and
  ``real``: for each, ``G_S`` alone (``refine=False``, no sampling) and the local candidates
  of each grid around it; a grid *reaches* ``G_S`` when the local candidate the re-ranking
  puts first lies within 2 cm of it (what decides the local mode's answer whenever a local
  candidate exists, as the re-ranking's position and orientation terms favour them).

Per case: ``d`` = distance between the chosen grasp's centre and ``G_S``'s (mm); *G_S
graspable* = ``G_S`` fitted to the scene (:func:`grim.candidates.fit_grasps`) is collision-free
with at least ``min_points_between`` points between its pads
(:func:`grim.candidates.evaluate_grasps`). Times: the ``local`` stage of the prediction (wall),
the same step's process CPU time measured again by a direct call, and two baselines from the
same run -- the straightforward way to get the same grasps (``fit_grasps`` + ``evaluate_grasps``
of the same perturbations, each preparing the scene itself) and the prediction's global
``candidates`` stage. The machine's load average is printed with the tables: wall times on a
loaded machine are inflated.

Usage: ``python benchmarks/bench_local.py [--sections scenes,real] [--cases SUBSTRING]
[--json] [--write-doc docs/benchmarks/local_candidates.md]``. ``--write-doc`` writes each
section's tables between its markers in the page (``<!-- bench_local:scenes begin -->`` ...
``end -->``), leaving the hand-written text around them. The quickest run that makes a table:
``--sections scenes --cases hammer``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_views  # noqa: E402
from make_gallery import object_part  # noqa: E402

from grim.candidates import (  # noqa: E402
    DEFAULT_SAMPLER_CONFIG,
    GRASP_KINDS,
    LocalConfig,
    evaluate_grasps,
    fit_grasps,
    local_candidates,
)
from grim.candidates.local import perturbations  # noqa: E402
from grim.features import get_backbone, get_text_encoder  # noqa: E402
from grim.features.lifting import featurize_cloud  # noqa: E402
from grim.io import SceneFrame, load_scene_folder  # noqa: E402
from grim.memory import MemoryStore  # noqa: E402
from grim.pipeline import Grim, GrimConfig, Prediction  # noqa: E402
from grim.transfer import rerank  # noqa: E402
from grim.types import FeatureCloud, Grasp, GraspSet  # noqa: E402

SECTIONS = ("scenes", "gallery", "real", "grids")
MODES = {"paper": GrimConfig(local_candidates=False), "local": GrimConfig()}
NEAR = 0.02
"""A chosen grasp within this of ``G_S`` (centres, metres) is "at G_S"."""
ROLLS_WIDE = (-60.0, -30.0, 0.0, 30.0, 60.0, 90.0)
GRIDS = {
    "default": LocalConfig(),
    "+ closing shifts ±1 cm": LocalConfig(closing_shifts=(-0.01, 0.0, 0.01)),
    "3 depths, closing shifts ±1 cm": LocalConfig(
        depths=(-0.01, 0.0, 0.01), closing_shifts=(-0.01, 0.0, 0.01)
    ),
    "turns within ±30° (15° steps), closing shifts": LocalConfig(
        closing_shifts=(-0.01, 0.0, 0.01),
        rolls_deg=(-30.0, -15.0, 0.0, 15.0, 30.0),
        pitches_deg=(-30.0, -15.0, 0.0, 15.0, 30.0),
    ),
    "rolls in 15° steps": LocalConfig(rolls_deg=tuple(float(a) for a in range(-75, 91, 15))),
    "no pitch": LocalConfig(pitches_deg=(0.0,)),
}
"""The grids of the ``grids`` section (the first is the default)."""
REAL_TASKS = {
    "mug": ("drink from the mug", "hand the mug over to a person"),
    "pan": ("cook with the pan", "hand the pan over to a person"),
    "spatula": ("flip a pancake with the spatula", "hand the spatula over to a person"),
    "tongs": ("pick up food with the tongs", "hand the tongs over to a person"),
}


@dataclass(frozen=True, eq=False)
class Case:
    """One object cloud (featurized) and one task."""

    section: str
    name: str
    task: str
    cloud: FeatureCloud
    viewpoint: np.ndarray | None
    scene: SceneFrame | None = None
    correct_parts: tuple[str, ...] = ()


def scene_cases(backbone, only: str, *, camera: bool = True) -> list[Case]:
    """Every example scene x task whose name contains ``only`` (with the camera centre as the
    viewpoint, or none)."""
    out = []
    for folder in sorted((ROOT / "examples" / "scenes").iterdir()):
        if only not in folder.name or not (folder / "scene.json").is_file():
            continue
        scene = load_scene_folder(folder)
        cloud = featurize_cloud(scene.target, backbone, views=[scene.view])
        viewpoint = np.asarray(scene.view.T_world_from_camera)[:3, 3] if camera else None
        section = "scenes" if camera else "gallery"
        for task in scene.meta["tasks"]:
            parts = tuple(task["correct_parts"])
            out.append(Case(section, folder.name, task["task"], cloud, viewpoint, scene, parts))
    return out


def real_cases(backbone, only: str) -> list[Case]:
    """Every real single view of a mug, pan, spatula or tongs whose name contains ``only``,
    with its two tasks."""
    out = []
    for view in real_views.single_views(graspnet=False):
        if only not in view.name:
            continue
        views = None if view.view is None else [view.view]
        cloud = featurize_cloud(view.cloud, backbone, views=views)
        for task in REAL_TASKS[view.group]:
            out.append(Case("real", view.name, task, cloud, view.viewpoint))
    return out


def graspable(cloud: FeatureCloud, grasp: Grasp) -> bool:
    """``grasp`` fitted to ``cloud`` is collision-free and holds enough points."""
    f = evaluate_grasps(cloud, fit_grasps(cloud, grasp.as_set())).fields
    held = f["points_between"][0] >= DEFAULT_SAMPLER_CONFIG.min_points_between
    return bool(f["fitted"][0] == 1 and f["collision_free"][0] == 1 and held)


def _timed(fn, *args, **kwargs) -> tuple[Any, float, float]:
    """``(fn(*args, **kwargs), wall ms, process CPU ms)``."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, (time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3


def fit_and_evaluate_ms(case: Case, transferred: Grasp) -> float:
    """Baseline: wall ms of the same perturbations fitted and scored by the public
    :func:`fit_grasps` and :func:`evaluate_grasps` (each preparing the scene itself)."""
    R, t = perturbations(transferred, LocalConfig())
    frames = GraspSet(R, t, np.full(len(R), transferred.width))
    fitted, wall_fit, _ = _timed(fit_grasps, case.cloud, frames)
    _, wall_evaluate, _ = _timed(evaluate_grasps, case.cloud, fitted, viewpoint=case.viewpoint)
    return wall_fit + wall_evaluate


def _mode_row(case: Case, pred: Prediction) -> dict:
    """What one mode chose on one case."""
    g_s = pred.transferred.pose[:3, 3]
    row: dict = {"d_mm": round(float(np.linalg.norm(pred.chosen.pose[:3, 3] - g_s)) * 1e3, 1)}
    kind = "G_S"
    if pred.chosen_index is not None and pred.candidates is not None:
        kind = GRASP_KINDS[int(pred.candidates.fields["kind"][pred.chosen_index])]
    row["kind"] = kind
    row["width_mm"] = round(pred.chosen.width * 1e3, 1)
    if case.scene is not None:
        row["part"] = object_part(case.scene, pred.chosen)
        row["right"] = row["part"] in case.correct_parts
    return row


def run_case(case: Case, grims: dict[str, Grim]) -> dict:
    """Both modes on one case, the local step's timings and the baselines."""
    preds = {
        m: g.predict(case.cloud, case.task, viewpoint=case.viewpoint) for m, g in grims.items()
    }
    local = preds["local"]
    same = np.array_equal(preds["paper"].transferred.pose, local.transferred.pose)
    found, _, cpu = _timed(
        local_candidates,
        local.scene,
        local.transferred,
        viewpoint=case.viewpoint,
        completion=local.aligned_memory_points,  # as the pipeline passes it
    )
    row = {
        "section": case.section,
        "case": case.name,
        "task": case.task,
        "retrieved": local.retrieved_id,
        "gs_graspable": graspable(local.scene, local.transferred),
        "gs_part": object_part(case.scene, local.transferred) if case.scene else None,
        "same_gs": bool(same),
        "n_local": len(found.grasps),
        "local_note": found.summary(),
        "local_ms": round(local.timings_ms["local"], 1),
        "local_cpu_ms": round(cpu, 1),
        "fit_evaluate_ms": round(fit_and_evaluate_ms(case, local.transferred), 1),
        "candidates_ms": round(local.timings_ms["candidates"], 1),
    }
    for mode, pred in preds.items():
        row[mode] = _mode_row(case, pred)
    return row


def grid_row(case: Case, grim: Grim) -> dict:
    """``G_S`` on one case and, for each grid, where its best local candidate lies."""
    pred = grim.predict(case.cloud, case.task, viewpoint=case.viewpoint)
    g_s = pred.transferred
    row: dict = {"case": case.name, "task": case.task, "gs_graspable": graspable(pred.scene, g_s)}
    for name, grid in GRIDS.items():
        found, _, cpu = _timed(
            local_candidates,
            pred.scene,
            g_s,
            viewpoint=case.viewpoint,
            config=grid,
            completion=pred.aligned_memory_points,
        )
        grasps = found.grasps
        d = None
        if len(grasps):
            best = rerank(g_s, grasps).best
            assert best is not None
            d = float(np.linalg.norm(best.pose[:3, 3] - g_s.pose[:3, 3]))
        row[name] = {"d_mm": None if d is None else round(d * 1e3, 1), "cpu_ms": round(cpu, 1)}
    return row


def grids_table(rows: list[dict]) -> str:
    n_g = sum(r["gs_graspable"] for r in rows)
    lines = [
        "| grid | frames | cases with a local candidate | best local within 2 cm of G_S | "
        f"... where G_S is graspable ({n_g}) | median CPU ms |",
        "|---|---|---|---|---|---|",
    ]
    for name, grid in GRIDS.items():
        got = [r for r in rows if r[name]["d_mm"] is not None]
        near = [r for r in got if r[name]["d_mm"] < NEAR * 1e3]
        cpu = statistics.median(r[name]["cpu_ms"] for r in rows)
        lines.append(
            f"| {name} | {grid.n_frames} | {len(got)}/{len(rows)} | {len(near)}/{len(rows)} | "
            f"{sum(r['gs_graspable'] for r in near)}/{n_g} | {cpu:.0f} |"
        )
    return "\n".join(lines)


# ---- tables ---------------------------------------------------------------------------------


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def case_table(rows: list[dict]) -> str:
    scenes = rows[0]["section"] != "real"
    head = "| case | task | G_S graspable | paper: d (mm) | local: d (mm) | local kept | chosen |"
    sep = "|---|---|---|---|---|---|---|"
    if scenes:
        head += " right (paper → local) |"
        sep += "---|"
    head += " local ms (CPU) |"
    sep += "---|"
    lines = [head, sep]
    for r in rows:
        p, q = r["paper"], r["local"]
        gs = _yes(r["gs_graspable"]) + (f" ({r['gs_part']})" if r["gs_part"] else "")
        line = (
            f"| `{r['case']}` | {r['task']} | {gs} | {p['d_mm']:.0f} | {q['d_mm']:.0f} | "
            f"{r['n_local']} | {p['kind']} → {q['kind']} |"
        )
        if scenes:
            line += f" {p['part']} {_yes(p['right'])} → {q['part']} {_yes(q['right'])} |"
        line += f" {r['local_ms']:.0f} ({r['local_cpu_ms']:.0f}) |"
        lines.append(line)
    return "\n".join(lines)


def totals_table(rows: list[dict]) -> str:
    scenes = rows[0]["section"] != "real"
    graspable_rows = [r for r in rows if r["gs_graspable"]]
    head = "| mode | chosen within 2 cm of G_S | ... where G_S is graspable | median d (mm) |"
    sep = "|---|---|---|---|"
    if scenes:
        head += " chosen on a right part |"
        sep += "---|"
    lines = [head, sep]
    for mode in MODES:
        near = sum(r[mode]["d_mm"] < NEAR * 1e3 for r in rows)
        near_g = sum(r[mode]["d_mm"] < NEAR * 1e3 for r in graspable_rows)
        med = statistics.median(r[mode]["d_mm"] for r in rows)
        line = f"| {mode} | {near}/{len(rows)} | {near_g}/{len(graspable_rows)} | {med:.0f} |"
        if scenes:
            line += f" {sum(r[mode]['right'] for r in rows)}/{len(rows)} |"
        lines.append(line)
    return "\n".join(lines)


def timing_table(rows: list[dict]) -> str:
    cols = (
        ("local step (wall, in the prediction)", "local_ms"),
        ("local step (process CPU, direct call)", "local_cpu_ms"),
        (
            "baseline: fit_grasps + evaluate_grasps of the same perturbations (wall)",
            "fit_evaluate_ms",
        ),
        ("baseline: the global candidates stage (wall)", "candidates_ms"),
    )
    lines = ["| step | median ms | max ms |", "|---|---|---|"]
    for label, key in cols:
        vals = [r[key] for r in rows]
        lines.append(f"| {label} | {statistics.median(vals):.0f} | {max(vals):.0f} |")
    return "\n".join(lines)


def section_markdown(rows: list[dict]) -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return "\n\n".join(
        [
            totals_table(rows),
            case_table(rows),
            timing_table(rows),
            f"Load average when the run ended: {load} (on {os.cpu_count()} CPUs).",
        ]
    )


# ---- the page ------------------------------------------------------------------------------


def _provenance(argv: list[str]) -> str:
    try:
        commit = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    shown, skip = [], False
    for a in argv:
        if skip or a.startswith("--write-doc"):
            skip = a == "--write-doc"
            continue
        shown.append(a)
    command = shlex.join(["python", "benchmarks/bench_local.py", *shown])
    return f"Measured by `{command}` at commit `{commit}` on {datetime.date.today().isoformat()}."


def write_doc(path: Path, sections: dict[str, str], argv: list[str]) -> None:
    """Replace each section's block between its markers in ``path`` (the text around them is
    hand-written and stays)."""
    page = path.read_text(encoding="utf-8")
    note = _provenance(argv)
    for name, body in sections.items():
        begin, end = f"<!-- bench_local:{name} begin -->", f"<!-- bench_local:{name} end -->"
        pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), flags=re.DOTALL)
        if not pattern.search(page):
            raise SystemExit(f"{path}: no markers for section {name!r} ({begin} ... {end})")
        block = f"{begin}\n{note}\n\n{body}\n{end}"
        page = pattern.sub(lambda _m, block=block: block, page, count=1)
    path.write_text(page, encoding="utf-8")


def run_grids(backbone, store: MemoryStore, text, only: str) -> str:
    """The ``grids`` section's table, over the cases of ``scenes`` and ``real``."""
    grim = Grim(store, backbone=backbone, text_encoder=text, config=GrimConfig(refine=False))
    cases = scene_cases(backbone, only) + (
        real_cases(backbone, only) if real_views.available() else []
    )
    rows = [grid_row(case, grim) for case in cases]
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"{grids_table(rows)}\n\nLoad average when the run ended: {load} (on {os.cpu_count()} CPUs)."


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sections", default=",".join(SECTIONS))
    ap.add_argument("--cases", default="", help="only cases whose name contains this")
    ap.add_argument("--json", action="store_true", help="print every row as JSON too")
    ap.add_argument("--write-doc", type=Path, metavar="PATH")
    args = ap.parse_args(argv)
    chosen = [s.strip() for s in args.sections.split(",") if s.strip()]
    if bad := [s for s in chosen if s not in SECTIONS]:
        raise SystemExit(f"unknown sections {bad}; choose from {', '.join(SECTIONS)}")
    if chosen and "real" in chosen and not real_views.available():
        raise SystemExit(f"the real views need {real_views.DATA}")
    backbone, text = get_backbone("efficientnet-lite0"), get_text_encoder("minilm")
    store = MemoryStore(ROOT / "memory_store", create=False)
    grims = {
        m: Grim(store, backbone=backbone, text_encoder=text, config=c) for m, c in MODES.items()
    }
    makers = {
        "scenes": scene_cases,
        "gallery": lambda bb, only: scene_cases(bb, only, camera=False),
        "real": real_cases,
    }
    results: dict[str, str] = {}
    if "grids" in chosen:
        chosen.remove("grids")
        results["grids"] = run_grids(backbone, store, text, args.cases)
        print(f"\n## grids\n\n{results['grids']}\n", flush=True)
    for section in chosen:
        rows = []
        for case in makers[section](backbone, args.cases):
            rows.append(run_case(case, grims))
            r = rows[-1]
            print(
                f"{case.name:26s} {case.task[:30]:30s} paper {r['paper']['d_mm']:6.0f} mm  "
                f"local {r['local']['d_mm']:6.0f} mm  kept {r['n_local']:3d}  "
                f"local {r['local_ms']:5.0f} ms",
                flush=True,
            )
            if args.json:
                print(json.dumps(r))
        if not rows:
            continue
        results[section] = section_markdown(rows)
        print(f"\n## {section}\n\n{results[section]}\n", flush=True)
    if args.write_doc is not None:
        write_doc(args.write_doc, results, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
