"""``grim-studio predict``: one GRIM query from the command line, written as JSON.

``predict --scene PATH --task TEXT [--memory DIR] [--candidates PATH]
[--grasp-format internal|taskgrasp|graspnet|acronym] [--out result.json]``

The scene cloud (``.ply``/``.pcd``/``.npy``/``.npz``; an ``.npz`` from ``grim-studio featurize``
carries its features) is featurized with the memory's backbone when it has no features. Without
``--candidates`` grasp candidates are sampled on the scene. The JSON holds:

* ``retrieved_id`` and the ``retrieval`` ranking (top hits with joint / visual / task scores);
* ``T_scene_from_memory`` (4x4) and the alignment's ``fitness`` / ``rmse``;
* ``transferred_grasp`` and ``chosen_grasp``: 4x4 nested lists in the convention
  ``--grasp-format`` names (graspnet's pose is the internal frame; its 17-float rows are added as
  ``*_graspnet_row``), with their widths and where the chosen grasp came from;
* ``candidates``: the ranked candidates with every score (``s_final``, ``s_task``,
  ``s_orientation``, ``s_position``, ``s_geo``), best first, each with its input ``index``;
* ``timings_ms`` per stage, and ``notes`` (e.g. "no grasp candidates ...").

``--candidates`` is read in ``--candidates-format`` (default: the ``--grasp-format``). With
``--out`` the JSON is written atomically and one summary line is printed; otherwise the JSON
goes to stdout.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click
import numpy as np

from grim.errors import InputError
from grim.io import GRASP_FORMATS
from grim.types import Grasp, GraspSet
from grim_studio.commands._common import GrimCommand, memory_option


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _poses_in(grasps: GraspSet, fmt: str) -> np.ndarray:
    """``(N, 4, 4)`` poses in ``fmt`` (graspnet: its pose is the internal frame)."""
    from grim.io import grasps_to_format

    return np.asarray(grasps_to_format(grasps, "internal" if fmt == "graspnet" else fmt))  # type: ignore[arg-type]


def _grasp_json(grasp: Grasp, fmt: str, prefix: str) -> dict[str, Any]:
    from grim.io import grasps_to_format

    gs = grasp.as_set()
    out: dict[str, Any] = {
        prefix: _poses_in(gs, fmt)[0].tolist(),
        f"{prefix}_width": float(grasp.width),
    }
    if fmt == "graspnet":
        out[f"{prefix}_graspnet_row"] = np.asarray(grasps_to_format(gs, "graspnet"))[0].tolist()
    return out


def prediction_to_json(pred: Any, grasp_format: str = "internal", top: int | None = None) -> dict:
    """The JSON document of a :class:`grim.pipeline.Prediction` (see the module docstring)."""
    if grasp_format not in GRASP_FORMATS:
        raise InputError(f"grasp format {grasp_format!r}: use one of {', '.join(GRASP_FORMATS)}")
    al = pred.alignment
    doc: dict[str, Any] = {
        "task": pred.task,
        "retrieved_id": pred.retrieved_id,
        "retrieved_object": pred.entry.object_name,
        "retrieved_task": pred.entry.task,
        "retrieval": [
            {
                "rank": h.rank,
                "entry_id": h.entry_id,
                "object_name": h.object_name,
                "task": h.task,
                "joint": h.joint,
                "visual": h.visual,
                "task_score": h.task_score,
            }
            for h in (pred.retrieval.hit(k) for k in range(min(10, len(pred.retrieval))))
        ],
        "excluded_entries": pred.retrieval.excluded,
        "grasp_format": grasp_format,
        "T_scene_from_memory": np.asarray(al.T_scene_from_memory).tolist(),
        "alignment": {
            "fitness": _finite(al.fitness),
            "rmse_m": _finite(al.rmse),
            "distinct_rotations": al.trace.n_distinct,
            "refined_starts": len(al.trace.icp_runs),
        },
    }
    doc.update(_grasp_json(pred.transferred, grasp_format, "transferred_grasp"))
    doc.update(_grasp_json(pred.chosen, grasp_format, "chosen_grasp"))
    doc["chosen_from"] = pred.chosen_from
    doc["chosen_index"] = pred.chosen_index
    ranked = pred.ranked
    cands: list[dict[str, Any]] = []
    if ranked is not None and not ranked.is_empty:
        n = len(ranked) if top is None else min(top, len(ranked))
        poses = _poses_in(ranked.candidates.take(np.arange(n)), grasp_format)
        for k in range(n):
            row: dict[str, Any] = {
                "rank": k,
                "index": int(ranked.order[k]),
                "pose": poses[k].tolist(),
                "width": float(ranked.candidates.widths[k]),
                "s_final": float(ranked.s_final[k]),
                "s_task": float(ranked.s_task[k]),
                "s_orientation": float(ranked.s_orientation[k]),
                "s_position": float(ranked.s_position[k]),
                "s_geo": None if ranked.s_geo is None else float(ranked.s_geo[k]),
            }
            cands.append(row)
    doc["n_candidates"] = 0 if ranked is None else len(ranked)
    doc["candidates"] = cands
    doc["weights"] = (
        None
        if ranked is None
        else {"w_task": ranked.w_task, "w_geo": ranked.w_geo, "sigma": ranked.sigma}
    )
    doc["refine"] = bool(pred.config.refine)
    doc["notes"] = list(pred.notes)
    doc["timings_ms"] = {k: round(float(v), 3) for k, v in pred.timings_ms.items()}
    return doc


def _write_json_atomic(path: Path, doc: dict) -> None:
    from grim import atomic_write

    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise InputError(f"--out {path}: folder {folder} does not exist")
    atomic_write(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode())


@click.command("predict", cls=GrimCommand)
@click.option(
    "--scene",
    "scene_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Scene object cloud: .ply, .pcd, .npy ((N,3)/(N,6)) or .npz (may carry features).",
)
@click.option("--task", required=True, help='The task, e.g. "pour water".')
@memory_option
@click.option(
    "--candidates",
    "candidates_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Grasp candidates on the scene (.npy 4x4 stack or graspnet rows, .npz); "
    "sampled on the scene when absent.",
)
@click.option(
    "--grasp-format",
    type=click.Choice(GRASP_FORMATS),
    default="internal",
    show_default=True,
    help="Convention of the grasps written (and of --candidates unless --candidates-format).",
)
@click.option(
    "--candidates-format",
    type=click.Choice(GRASP_FORMATS),
    default=None,
    help="Convention of the --candidates file [default: --grasp-format].",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the JSON here (atomically) instead of printing it.",
)
@click.option("--backbone", default=None, help="Image backbone id [default: efficientnet-lite0].")
@click.option("--text-model", default=None, help="Text encoder id [default: minilm].")
@click.option(
    "--alpha",
    type=click.FloatRange(0.0, 1.0),
    default=0.5,
    show_default=True,
    help="Retrieval weight of the visual similarity.",
)
@click.option(
    "--n-candidates",
    type=click.IntRange(min=0),
    default=500,
    show_default=True,
    help="Candidates to sample when --candidates is absent.",
)
@click.option("--exclude-object", multiple=True, help="Leave out memory entries of this object.")
@click.option("--exclude-task", multiple=True, help="Leave out memory entries of this task.")
@click.option("--no-refine", is_flag=True, help="Ablation: answer with the transferred grasp.")
@click.option(
    "--geometry-only", is_flag=True, help="Ablation: align by geometry only (no features)."
)
@click.option(
    "--top",
    type=click.IntRange(min=1),
    default=None,
    help="Write only the TOP best candidates [default: all].",
)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
def predict(
    scene_path: Path,
    task: str,
    memory_dir: Path,
    candidates_path: Path | None,
    grasp_format: str,
    candidates_format: str | None,
    out_path: Path | None,
    backbone: str | None,
    text_model: str | None,
    alpha: float,
    n_candidates: int,
    exclude_object: tuple[str, ...],
    exclude_task: tuple[str, ...],
    no_refine: bool,
    geometry_only: bool,
    top: int | None,
    seed: int,
) -> None:
    """Predict a task-oriented grasp on a scene object and write it as JSON."""
    import dataclasses

    from grim.align import AlignConfig
    from grim.io import load_cloud, load_grasps
    from grim.memory import MemoryStore
    from grim.pipeline import Grim, GrimConfig

    if not task.strip():
        raise InputError("--task: must not be empty")
    scene = load_cloud(scene_path)
    candidates = None
    if candidates_path is not None:
        candidates = load_grasps(candidates_path, candidates_format or grasp_format)  # type: ignore[arg-type]
    if not Path(memory_dir).is_dir():
        raise InputError(f"--memory {memory_dir}: no memory store folder there")
    store = MemoryStore(memory_dir, create=False)
    index = store.index()
    cfg = GrimConfig(
        alpha=alpha,
        n_candidates=n_candidates,
        refine=not no_refine,
        seed=seed,
        align=AlignConfig(use_features=not geometry_only),
    )
    if backbone is not None:
        cfg = dataclasses.replace(cfg, backbone=backbone)
    elif index.feature_model:
        cfg = dataclasses.replace(cfg, backbone=index.feature_model)
    if text_model is not None:
        cfg = dataclasses.replace(cfg, text_model=text_model)
    elif index.text_model:
        cfg = dataclasses.replace(cfg, text_model=index.text_model)
    grim = Grim(store, config=cfg)
    pred = grim.predict(
        scene,
        task,
        candidates=candidates,
        exclude_objects=exclude_object,
        exclude_tasks=exclude_task,
    )
    doc = prediction_to_json(pred, grasp_format, top)
    if out_path is None:
        click.echo(json.dumps(doc, indent=2, allow_nan=False))
        return
    _write_json_atomic(out_path, doc)
    chosen = (
        f"candidate #{pred.chosen_index}"
        if pred.chosen_from == "candidate"
        else "the transferred grasp"
    )
    click.echo(
        f"wrote {out_path}: retrieved {pred.retrieved_id!r}, chose {chosen} "
        f"({doc['n_candidates']} candidates, {pred.timings_ms['total']:.0f} ms)"
    )
