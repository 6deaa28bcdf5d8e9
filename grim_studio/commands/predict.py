"""``grim-studio predict``: one GRIM query from the command line, written as JSON.

``predict --scene PATH --task TEXT [--memory DIR] [--candidates PATH]
[--grasp-format internal|taskgrasp|graspnet|acronym] [--out result.json]
[--view I] [--intrinsics PATH] [--pick X,Y,Z] [--viewpoint X,Y,Z] [--device cpu|cuda|cuda:N]
[-v] [--json]``

``--scene`` is one of two things:

* an RGB-D frame folder (:func:`grim.io.load_scene_folder`: an example scene, a TaskGrasp scan
  folder -- ``--view I`` picks the view, default the lowest -- or a RealSense-style capture,
  which stores no intrinsics: ``--intrinsics`` gives them, a 3x3 K ``.npy`` or a JSON with
  ``fx, fy, cx, cy`` or ``K``). The target object is the folder's mask, else found by plane
  removal + clustering (:func:`grim.segmentation.select_target`): the cluster nearest
  ``--pick`` (world frame), else the largest. Its features are lifted from the frame's image
  and the camera centre is the sampler's viewpoint (:meth:`grim.pipeline.Grim.predict_frame`);
* the object's cloud (``.ply``/``.pcd``/``.npy``/``.npz``; an ``.npz`` from ``grim-studio
  featurize`` carries its features), featurized from rendered views when it has none;
  ``--viewpoint`` gives the camera centre in its frame when it came from one depth camera.

Without ``--candidates`` grasp candidates are sampled on the scene. The JSON holds:

* ``retrieved_id`` and the ``retrieval`` ranking (top hits with joint / visual / task scores);
* ``T_scene_from_memory`` (4x4; it maps the memory frame scaled by ``alignment.memory_scale``,
  1.0 unless the memory object was aligned scaled to the scene's size) and the alignment's
  ``fitness`` / ``rmse``;
* ``transferred_grasp`` and ``chosen_grasp``: 4x4 nested lists in the convention
  ``--grasp-format`` names (graspnet's pose is the internal frame; its 17-float rows are added as
  ``*_graspnet_row``), with their widths and where the chosen grasp came from;
* ``candidates``: the ranked candidates with every score (``s_final``, ``s_task``,
  ``s_orientation``, ``s_position``, ``s_geo``), best first, each with its input ``index``;
* ``refine`` and ``local_candidates`` (off with ``--paper-rerank``: the paper's re-ranking of the
  sampled candidates only);
* ``timings_ms`` per stage, and ``notes`` (e.g. "no grasp candidates ...");
* ``scene_input``: what ``--scene`` was (``kind`` ``"rgbd_folder"`` with its ``layout`` and
  ``view``, or ``"cloud"``), ``viewpoint`` (or ``null``) and where it came from
  (``viewpoint_from``: ``"camera"``, ``"--viewpoint"`` or ``null``), and ``target``: how the
  object was found (``source`` mask / segmentation / cloud, ``rule``, ``description``,
  ``n_points``, the ``pick`` and its distance).

Bad input (a folder without intrinsics, a mask that selects nothing, a depth image of another
size than the colour, a pick far from every object, an option that does not fit the kind of
``--scene``) is one ``Error:`` line and exit 1, before anything is written.

``--candidates`` is read in ``--candidates-format`` (default: the ``--grasp-format``). With
``--out`` the JSON is written atomically and one summary line is printed (``--json``: the summary
as JSON); otherwise the JSON goes to stdout.

``--device`` is the torch device of the image backbone and the text encoder (CPU by default);
one this machine lacks (``cuda`` without a GPU) is an ``Error:`` line before anything is read or
written. ``-v`` (here or on ``grim-studio``) logs each stage's time to stderr, one line each.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from grim.errors import InputError
from grim.features import DEFAULT_BACKBONE, DEFAULT_TEXT_ENCODER
from grim.io import GRASP_FORMATS
from grim.types import Grasp, GraspSet, MemoryIndex
from grim_studio.commands._common import (
    GrimCommand,
    echo_json,
    grasp_format_option,
    memory_option,
)

if TYPE_CHECKING:  # pragma: no cover
    from grim.io import SceneFrame
    from grim.pipeline import GrimConfig, Prediction


log = logging.getLogger(__name__)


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
            "memory_scale": float(al.memory_scale),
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
    doc["local_candidates"] = bool(pred.config.local_candidates)
    doc["notes"] = list(pred.notes)
    doc["timings_ms"] = {k: round(float(v), 3) for k, v in pred.timings_ms.items()}
    return doc


def _write_json_atomic(path: Path, doc: dict) -> None:
    from grim import atomic_write

    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise InputError(f"--out {path}: folder {folder} does not exist")
    atomic_write(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode())


def parse_point(text: str | None, flag: str) -> np.ndarray | None:
    """``"x,y,z"`` (metres) as a ``(3,)`` array, ``None`` for ``None``; an InputError naming
    ``flag`` otherwise."""
    if text is None:
        return None
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (3,) or not np.all(np.isfinite(vals)):
        raise InputError(f"{flag} {text!r}: expected three numbers x,y,z (metres)")
    return vals


def _target_json(pred: Prediction, n_points: int) -> dict[str, Any]:
    """How the target object was found (``pred.target``), or the given cloud as it is."""
    t = pred.target
    if t is None:
        return {
            "source": "cloud",
            "rule": "whole",
            "description": "the cloud given",
            "n_points": n_points,
        }
    return {
        "source": t.source,
        "rule": t.rule,
        "description": t.description,
        "n_points": len(t.indices),
        "n_objects": t.n_objects,
        "object_id": t.object_id,
        "pick": None if t.pick is None else np.asarray(t.pick).tolist(),
        "pick_distance_m": None if t.pick_distance is None else float(t.pick_distance),
    }


def _scene_input_json(
    scene_path: Path, frame: SceneFrame | None, pred: Prediction
) -> dict[str, Any]:
    vp = pred.viewpoint
    doc: dict[str, Any] = {"path": str(scene_path)}
    if frame is not None:
        doc.update(kind="rgbd_folder", layout=frame.layout, view=frame.view_index)
    else:
        doc.update(kind="cloud")
    doc["viewpoint"] = None if vp is None else np.asarray(vp).tolist()
    doc["viewpoint_from"] = (
        None if vp is None else ("camera" if frame is not None else "--viewpoint")
    )
    doc["target"] = _target_json(pred, len(pred.scene))
    return doc


def _check_scene_options(
    is_folder: bool,
    view: int | None,
    intrinsics: Path | None,
    pick: str | None,
    viewpoint: str | None,
) -> None:
    """Refuse options that do not fit the kind of ``--scene``."""
    if is_folder and viewpoint is not None:
        raise InputError(
            "--viewpoint: an RGB-D frame folder's camera is the viewpoint; --viewpoint is for "
            "a cloud file"
        )
    if not is_folder:
        given = [
            f
            for f, v in (("--view", view), ("--intrinsics", intrinsics), ("--pick", pick))
            if v is not None
        ]
        if given:
            raise InputError(
                f"{', '.join(given)}: only for an RGB-D frame folder; --scene is a cloud file "
                "(the object as it is)"
            )


def _log_stages(timings_ms: Any) -> None:
    """One INFO line per stage the pipeline timed (in the order they ran), then the total."""
    for name, ms in timings_ms.items():
        if name != "total":
            log.info("%s %.0f ms", name, ms)
    if "total" in timings_ms:
        log.info("total %.0f ms", timings_ms["total"])


def _config(
    index: MemoryIndex, backbone: str | None, text_model: str | None, **options: Any
) -> GrimConfig:
    """The pipeline's configuration: the options, the memory's models unless others are named."""
    import dataclasses

    from grim.pipeline import GrimConfig

    cfg = GrimConfig(**options)
    image_model = backbone or index.feature_model
    if image_model:
        cfg = dataclasses.replace(cfg, backbone=image_model)
    task_model = text_model or index.text_model
    if task_model:
        cfg = dataclasses.replace(cfg, text_model=task_model)
    return cfg


@click.command("predict", cls=GrimCommand)
@click.option(
    "--scene",
    "scene_path",
    required=True,
    type=click.Path(path_type=Path),
    help="An RGB-D frame folder (example scene, TaskGrasp scan, RealSense capture) or the "
    "object's cloud: .ply, .pcd, .npy ((N,3)/(N,6)) or .npz (may carry features).",
)
@click.option("--task", required=True, help='The task, e.g. "pour water".')
@memory_option
@click.option(
    "--view",
    type=click.IntRange(min=0),
    default=None,
    help="Folder with {i}_color.png views: use view I [default: the lowest].",
)
@click.option(
    "--intrinsics",
    "intrinsics_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Camera intrinsics for a folder without them: 3x3 K .npy, or JSON (fx, fy, cx, cy or K).",
)
@click.option(
    "--pick",
    default=None,
    metavar="X,Y,Z",
    help="Folder without a mask: the object nearest this point (world frame, metres) "
    "[default: the largest object].",
)
@click.option(
    "--viewpoint",
    default=None,
    metavar="X,Y,Z",
    help="Cloud file: the camera centre in its frame (a folder's camera is used by itself).",
)
@click.option(
    "--candidates",
    "candidates_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Grasp candidates on the scene (.npy 4x4 stack or graspnet rows, .npz); "
    "sampled on the scene when absent.",
)
@grasp_format_option(
    "--grasp-format",
    "Convention of the grasps written (and of --candidates unless --candidates-format).",
)
@grasp_format_option(
    "--candidates-format",
    "Convention of the --candidates file [default: --grasp-format].",
    default=None,
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the JSON here (atomically) instead of printing it.",
)
@click.option(
    "--backbone",
    default=None,
    help=f"Image backbone id [default: the memory's, else {DEFAULT_BACKBONE}].",
)
@click.option(
    "--text-model",
    default=None,
    help=f"Text encoder id [default: the memory's, else {DEFAULT_TEXT_ENCODER}].",
)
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
    default=200,  # GrimConfig.n_candidates (not imported here: --help stays light)
    show_default=True,
    help="Candidates to sample when --candidates is absent.",
)
@click.option("--exclude-object", multiple=True, help="Leave out memory entries of this object.")
@click.option("--exclude-task", multiple=True, help="Leave out memory entries of this task.")
@click.option("--no-refine", is_flag=True, help="Ablation: answer with the transferred grasp.")
@click.option(
    "--paper-rerank",
    is_flag=True,
    help="The paper's re-ranking: no local candidates around the transferred grasp.",
)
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
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Torch device of the image backbone and text encoder, e.g. cuda or cuda:0.",
)
@click.option(
    "--json", "as_json", is_flag=True, help="With --out: print the summary as JSON, not a line."
)
@click.option("-v", "--verbose", is_flag=True, help="Log each stage's time to stderr.")
def predict(
    scene_path: Path,
    task: str,
    memory_dir: Path,
    view: int | None,
    intrinsics_path: Path | None,
    pick: str | None,
    viewpoint: str | None,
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
    paper_rerank: bool,
    geometry_only: bool,
    top: int | None,
    seed: int,
    device: str,
    as_json: bool,
    verbose: bool,
) -> None:
    """Predict a task-oriented grasp on a scene object and write it as JSON."""
    from grim.align import AlignConfig
    from grim.features import check_device
    from grim.io import load_cloud, load_grasps, load_scene_folder
    from grim.memory import MemoryStore
    from grim.pipeline import Grim
    from grim_studio.cli import configure_logging

    if verbose:
        configure_logging(verbose=True)
    if not task.strip():
        raise InputError("--task: must not be empty")
    device = check_device(device, "--device")
    is_folder = scene_path.is_dir()
    _check_scene_options(is_folder, view, intrinsics_path, pick, viewpoint)
    pick_point, viewpoint_point = parse_point(pick, "--pick"), parse_point(viewpoint, "--viewpoint")
    frame = (
        load_scene_folder(scene_path, view=view, intrinsics=intrinsics_path) if is_folder else None
    )
    scene = None if is_folder else load_cloud(scene_path)
    candidates = None
    if candidates_path is not None:
        candidates = load_grasps(candidates_path, candidates_format or grasp_format)  # type: ignore[arg-type]
    if not Path(memory_dir).is_dir():
        raise InputError(f"--memory {memory_dir}: no memory store folder there")
    store = MemoryStore(memory_dir, create=False)
    cfg = _config(
        store.index(),
        backbone,
        text_model,
        alpha=alpha,
        n_candidates=n_candidates,
        refine=not no_refine,
        local_candidates=not paper_rerank,
        seed=seed,
        align=AlignConfig(use_features=not geometry_only),
        device=device,
    )
    grim = Grim(store, config=cfg)
    query: dict[str, Any] = {
        "candidates": candidates,
        "exclude_objects": exclude_object,
        "exclude_tasks": exclude_task,
    }
    if frame is not None:
        pred = grim.predict_frame(frame, task, pick=pick_point, **query)
    else:
        assert scene is not None
        pred = grim.predict(scene, task, viewpoint=viewpoint_point, **query)
    _log_stages(pred.timings_ms)
    doc = prediction_to_json(pred, grasp_format, top)
    doc["scene_input"] = _scene_input_json(scene_path, frame, pred)
    if out_path is None:
        click.echo(json.dumps(doc, indent=2, allow_nan=False))
        return
    _write_json_atomic(out_path, doc)
    if as_json:
        echo_json(
            {
                "out": str(out_path),
                "retrieved_id": pred.retrieved_id,
                "chosen_from": pred.chosen_from,
                "chosen_index": pred.chosen_index,
                "n_candidates": doc["n_candidates"],
                "total_ms": doc["timings_ms"]["total"],
            }
        )
        return
    chosen = (
        f"candidate #{pred.chosen_index}"
        if pred.chosen_from == "candidate"
        else "the transferred grasp"
    )
    click.echo(
        f"wrote {out_path}: retrieved {pred.retrieved_id!r}, chose {chosen} "
        f"({doc['n_candidates']} candidates, {pred.timings_ms['total']:.0f} ms)"
    )
