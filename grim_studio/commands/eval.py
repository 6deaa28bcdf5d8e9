"""``grim-studio eval``: TaskGrasp metrics of saved predictions, and the TaskGrasp protocol run.

* ``eval metrics --pairs FILE.json --misc misc.pkl`` computes GRIM's mAP over object-task pairs
  and TaskGrasp/GraspGPT's pooled instance / class / task mAP (plus a 5-seed uniform-random
  baseline) for a file shaped like GraspGPT's saved output::

      {"pairs": {"<object>": {"<task>": {"labels": [25 x 0/1], "<scores key>": [25 floats]}}}}

* ``eval taskgrasp --root DIR`` scores every test pair of the shipped TaskGrasp splits with a
  method, resumably, and writes JSON, Markdown and precision-recall plots under ``--out``;
  ``--executor ray`` (``--ray-address ADDR``) scores the objects on Ray actors instead of
  local processes (each worker reads the dataset and the memory at the same paths).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from grim.errors import InputError, LoadError
from grim.eval.records import METHODS
from grim.eval.taskgrasp import SPLIT_MODES
from grim_studio.commands._common import (
    echo_json,
    input_file_option,
    memory_option_with,
    progress_enabled,
)
from grim_studio.commands._executor import chosen_executor, executor_options


@click.group("eval")
def eval_group() -> None:
    """Evaluate on the TaskGrasp protocol (metrics of saved scores, or a full run)."""


# ---- eval metrics ----------------------------------------------------------------------------


def _load_class_map(path: Path) -> dict[str, str]:
    """object -> WordNet class, from TaskGrasp's ``misc.pkl`` or a JSON object."""
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise LoadError(f"{path}: not readable JSON ({exc})") from exc
        if not isinstance(data, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in data.items()
        ):
            raise LoadError(f"{path}: expected a JSON object mapping object ids to class names")
        return data
    from grim.eval.taskgrasp import load_misc

    return dict(load_misc(path).object_to_wordnet)


def _load_pairs(path: Path, scores_key: str | None) -> tuple[list[Any], str]:
    from grim.eval.metrics import PairResult

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise LoadError(f"{path}: not readable JSON ({exc})") from exc
    pairs_obj = data.get("pairs") if isinstance(data, dict) else None
    if not isinstance(pairs_obj, dict) or not pairs_obj:
        raise LoadError(
            f"{path}: expected {{'pairs': {{object: {{task: {{'labels': [...], "
            "<scores key>: [...]}}}}}}}} with at least one pair"
        )
    keys: set[str] = set()
    for tasks in pairs_obj.values():
        if not isinstance(tasks, dict):
            raise LoadError(f"{path}: pairs[object] must map task names to records")
        for rec in tasks.values():
            if not isinstance(rec, dict) or "labels" not in rec:
                raise LoadError(f"{path}: every pair record needs 'labels'")
            keys |= set(rec) - {"labels"}
    if scores_key is None:
        if len(keys) != 1:
            raise InputError(
                f"{path}: choose the scores with --scores-key, one of: {', '.join(sorted(keys))}"
                if keys
                else f"{path}: the pair records hold no scores next to 'labels'"
            )
        scores_key = next(iter(keys))
    pairs = []
    for obj, tasks in pairs_obj.items():
        for task, rec in tasks.items():
            if scores_key not in rec:
                raise LoadError(
                    f"{path}: pair {obj}/{task} has no {scores_key!r} "
                    f"(it has {', '.join(sorted(rec))})"
                )
            try:
                pairs.append(PairResult(obj, task, rec["labels"], rec[scores_key]))
            except InputError as exc:
                raise LoadError(f"{path}: pair {obj}/{task}: {exc}") from exc
    return pairs, scores_key


@eval_group.command("metrics")
@input_file_option(
    "--pairs",
    "pairs_path",
    "JSON of scored pairs: {'pairs': {object: {task: {'labels': [...], KEY: [...]}}}}.",
    required=True,
)
@input_file_option(
    "--misc",
    "misc_path",
    "TaskGrasp's misc.pkl (the dataset's own file; it is unpickled) or a JSON object "
    "mapping object ids to WordNet classes.",
    required=True,
)
@click.option(
    "--scores-key",
    default=None,
    help="Which list of each pair record holds the scores [default: the only one there].",
)
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
def metrics_cmd(pairs_path: Path, misc_path: Path, scores_key: str | None, as_json: bool) -> None:
    """Per-pair mAP and pooled instance / class / task mAP of saved scores."""
    from grim.eval.metrics import METRIC_NAMES, evaluate_pairs, random_baseline

    pairs, key = _load_pairs(pairs_path, scores_key)
    o2c = _load_class_map(misc_path)
    got = evaluate_pairs(pairs, o2c)
    rnd = random_baseline(pairs, o2c)
    if as_json:
        echo_json({"scores_key": key, **got.as_dict(), "random": rnd.as_dict()})
        return
    counts = {
        "per_pair_mAP": f"{got.n_pairs_with_positive} of {got.n_pairs} pairs have a positive",
        "instance_mAP": f"{got.n_instances} instances",
        "class_mAP": f"{got.n_classes} classes",
        "task_mAP": f"{got.n_tasks} tasks",
    }
    click.echo(f"scores: {key!r}, {got.n_pairs} object-task pairs")
    width = max(len(m) for m in METRIC_NAMES)
    for m in METRIC_NAMES:
        click.echo(
            f"{m:<{width}}  {getattr(got, m):.3f}   random {rnd.mean[m]:.3f} ± {rnd.std[m]:.3f}"
            f"   ({counts[m]})"
        )


# ---- eval taskgrasp --------------------------------------------------------------------------


@eval_group.command("taskgrasp")
@click.option(
    "--root",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="The TaskGrasp dataset folder (task1_results.txt, misc.pkl, scans/, splits_final/).",
)
@click.option(
    "--split",
    type=click.Choice(SPLIT_MODES),
    default="o",
    show_default=True,
    help="o: held-out object classes, t: held-out tasks, i: held-out instances (all memory).",
)
@click.option(
    "--fold",
    default="all",
    show_default=True,
    help="Fold 0..3, or 'all' for every shipped fold.",
)
@click.option(
    "--method",
    type=click.Choice(METHODS),
    default="grim",
    show_default=True,
    help="grim; random (uniform scores); no-semantic (geometry-only alignment); no-refine.",
)
@memory_option_with("Memory store folder (not used by --method random).")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("eval_results") / "taskgrasp",
    show_default=True,
    help="Output folder: reports, plots and the per-object cache (a rerun resumes).",
)
@click.option(
    "--workers",
    type=click.IntRange(1, 64),
    default=2,
    show_default=True,
    help="Workers: processes (local) or Ray actors (ray); objects are scored in parallel.",
)
@executor_options(workers=False)
@click.option(
    "--backbone",
    default=None,
    help="Image backbone for the scenes [default: the one the memory was featurized with].",
)
@click.option(
    "--views",
    type=click.IntRange(1, 64),
    default=6,
    show_default=True,
    help="Rendered views per scene when featurizing it (TaskGrasp stores no camera poses).",
)
@click.option(
    "--image-size",
    type=click.IntRange(64, 2048),
    default=448,
    show_default=True,
    help="Side in pixels of the rendered views the backbone sees.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the run report as JSON.")
def taskgrasp_cmd(
    root: Path,
    split: str,
    fold: str,
    method: str,
    memory_dir: Path,
    out_dir: Path,
    workers: int,
    executor: str,
    ray_address: str | None,
    backbone: str | None,
    views: int,
    image_size: int,
    as_json: bool,
) -> None:
    """Score the test pairs of TaskGrasp's shipped splits and report both metric families."""
    from grim.eval.report import run_markdown, run_report, write_run
    from grim.eval.runner import ScorerSpec, resolve_folds, run_fold
    from grim.eval.taskgrasp import TaskGraspDataset

    ds = TaskGraspDataset.open(root)
    folds = resolve_folds(ds, split, fold)
    if method == "random":
        spec = ScorerSpec(method)
    else:
        # Scene features and task embeddings are cached beside the results, so the other
        # methods and splits featurize each object only once.
        options = {
            "backbone": backbone,
            "n_virtual_views": views,
            "image_size": image_size,
            "cache_dir": str(out_dir / "features_cache"),
        }
        spec = ScorerSpec(method, str(memory_dir), options=options)
    with chosen_executor(executor, ray_address, workers) as ex:
        results = [
            run_fold(
                root,
                split,
                k,
                method,
                out_dir,
                factory=spec.build,
                workers=workers,
                progress=progress_enabled(),
                dataset=ds,
                executor=ex,
            )
            for k in folds
        ]
    paths = write_run(results, out_dir, dataset=str(root))
    report = run_report(results, dataset=str(root))
    if as_json:
        echo_json({**report, "files": {k: str(v) for k, v in paths.items()}})
        return
    click.echo(run_markdown(report))
    click.echo("wrote " + ", ".join(str(p) for p in paths.values()))
