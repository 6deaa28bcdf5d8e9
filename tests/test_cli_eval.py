"""grim-studio eval: `eval metrics` reproduces the published protocol values on GraspGPT's real
saved output, and `eval taskgrasp` runs end to end on an official-layout tree built from real
clouds, resuming from its cache."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixtures.taskgrasp_tree import OBJECTS, build_tree, eval_world

from grim.eval.metrics import METRIC_NAMES
from grim.eval.taskgrasp import TaskGraspDataset
from grim_studio.commands.eval import eval_group


def _invoke(args: list[str]):
    return CliRunner().invoke(eval_group, args, catch_exceptions=False)


@pytest.fixture(scope="module")
def tree(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    return build_tree(shared_data, tmp_path_factory.mktemp("taskgrasp"), max_points=3000)


def test_eval_metrics_prints_the_expected_values(shared_data: Path) -> None:
    res = shared_data / "graspgpt_results"
    expected = json.loads((res / "expected.json").read_text())["expected_t_split_0"]
    misc = shared_data / "taskgrasp" / "misc.pkl"
    result = _invoke(["metrics", "--pairs", str(res / "t_split_0.json"), "--misc", str(misc)])
    assert result.exit_code == 0, result.output
    assert f"{expected['n_pairs']} object-task pairs" in result.output
    for name in METRIC_NAMES:
        m = re.search(rf"^{name}\s+([0-9.]+)", result.output, re.MULTILINE)
        assert m is not None, result.output
        assert m.group(1) == f"{expected[name]:.3f}", name


def test_eval_metrics_json_and_scores_key(shared_data: Path) -> None:
    res = shared_data / "graspgpt_results"
    expected = json.loads((res / "expected.json").read_text())["expected_t_split_0"]
    misc = shared_data / "taskgrasp" / "misc.pkl"
    result = _invoke(
        [
            "metrics",
            "--pairs",
            str(res / "t_split_0.json"),
            "--misc",
            str(misc),
            "--scores-key",
            "graspgpt_probs",
            "--json",
        ]
    )
    assert result.exit_code == 0, result.output
    got = json.loads(result.output)
    assert got["n_pairs"] == expected["n_pairs"]
    for name in METRIC_NAMES:
        assert round(got[name], 3) == expected[name]
    assert got["random"]["seeds"] == [0, 1, 2, 3, 4]


def test_eval_metrics_refuses_bad_files_with_a_clear_message(tmp_path: Path, shared_data) -> None:
    misc = shared_data / "taskgrasp" / "misc.pkl"
    f = tmp_path / "pairs.json"
    f.write_text(
        json.dumps({"pairs": {"018_mug": {"pour": {"labels": [1, 0], "a": [1, 2], "b": [2, 1]}}}})
    )
    result = CliRunner().invoke(eval_group, ["metrics", "--pairs", str(f), "--misc", str(misc)])
    assert result.exit_code != 0
    assert "--scores-key" in str(result.exception) and "a, b" in str(result.exception)
    f.write_text("{not json")
    result = CliRunner().invoke(eval_group, ["metrics", "--pairs", str(f), "--misc", str(misc)])
    assert result.exit_code != 0 and "not readable JSON" in str(result.exception)
    # A JSON class map works in place of misc.pkl (no unpickling needed).
    f.write_text(json.dumps({"pairs": {"018_mug": {"pour": {"labels": [1, 0], "s": [0.9, 0.1]}}}}))
    cmap = tmp_path / "classes.json"
    cmap.write_text(json.dumps({"018_mug": "coffee_mug.n.01"}))
    result = _invoke(["metrics", "--pairs", str(f), "--misc", str(cmap), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["per_pair_mAP"] == 1.0


@pytest.mark.parametrize("split", ["o", "t", "i"])
def test_eval_taskgrasp_random_end_to_end_writes_reports_and_resumes(
    tree, tmp_path: Path, split: str
) -> None:
    out = tmp_path / "out"
    args = ["taskgrasp", "--root", str(tree.root), "--split", split, "--fold", "all"]
    args += ["--method", "random", "--out", str(out), "--json"]
    first = _invoke(args)
    assert first.exit_code == 0, first.output
    rep = json.loads(first.output)
    assert rep["folds"] == [0] and rep["method"] == "random" and rep["split"] == split
    assert rep["per_fold"][0]["reused_objects"] == 0
    for key in ("json", "md", "png", "summary_md", "summary_json"):
        assert Path(rep["files"][key]).is_file(), key
    assert Path(rep["files"]["png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = Path(rep["files"]["summary_md"]).read_text()
    assert "GRIM (paper) | 0.670 | 0.650 | 0.640" in summary
    assert "| random |" in summary
    cached = sorted((out / "cache" / "random" / split / "0").glob("*.json"))
    assert cached, "per-object results are cached"
    # A second run reuses every cached object and gives the same numbers.
    second = json.loads(_invoke(args).output)
    assert second["per_fold"][0]["reused_objects"] == len(cached)
    assert second["mean"] == rep["mean"]


def test_eval_taskgrasp_interrupted_run_recomputes_only_what_is_missing(
    tree, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    args = ["taskgrasp", "--root", str(tree.root), "--split", "o", "--fold", "0"]
    args += ["--method", "random", "--out", str(out), "--json"]
    full = json.loads(_invoke(args).output)
    cached = sorted((out / "cache" / "random" / "o" / "0").glob("*.json"))
    cached[0].unlink()  # as if the run had stopped before this object
    cached[1].write_text("{half-written")  # or died while writing it
    again = json.loads(_invoke(args).output)
    assert again["per_fold"][0]["reused_objects"] == len(cached) - 2
    assert again["mean"] == full["mean"]


def test_eval_taskgrasp_bad_root_and_fold_are_one_line_errors(tree, tmp_path: Path) -> None:
    result = CliRunner().invoke(
        eval_group, ["taskgrasp", "--root", str(tmp_path), "--method", "random"]
    )
    assert result.exit_code != 0 and "not a TaskGrasp dataset folder" in str(result.exception)
    result = CliRunner().invoke(
        eval_group,
        ["taskgrasp", "--root", str(tree.root), "--fold", "9", "--method", "random"],
    )
    assert result.exit_code != 0 and "use one of 0, 1, 2, 3" in str(result.exception)
    result = CliRunner().invoke(
        eval_group,
        ["taskgrasp", "--root", str(tree.root), "--fold", "2", "--method", "random"],
    )
    assert result.exit_code != 0 and "test_split.txt" in str(result.exception)


METHODS = ("grim", "no-semantic", "no-refine", "random")


@pytest.mark.slow
def test_eval_taskgrasp_every_method_and_held_out_setting_end_to_end(
    shared_data: Path, tmp_path: Path
) -> None:
    """The real pipeline on the official-layout tree with a real memory store: every method
    under held-out objects and held-out tasks, plus the all-memory setting as a frame check
    (with the test object itself in memory, ranking by nearness to the transferred grasp --
    the rule the hand-made labels follow -- must be close to perfect)."""
    world = eval_world(shared_data)
    out = tmp_path / "out"
    base = ["taskgrasp", "--root", str(world.tree.root), "--fold", "0", "--out", str(out)]
    base += ["--memory", str(world.memory), "--workers", "1", "--json"]
    base += ["--views", str(world.views), "--image-size", str(world.image_size)]
    ds = TaskGraspDataset.open(world.tree.root)
    reports = {}
    for split in ("o", "t", "i"):
        for method in METHODS if split != "i" else ("grim", "no-refine"):
            result = _invoke([*base, "--split", split, "--method", method])
            assert result.exit_code == 0, result.output
            rep = json.loads(result.output)
            reports[(method, split)] = rep
            assert rep["n_pairs"] == len(ds.test_pairs(split, 0))
            for rec_file in (out / "cache" / method / split / "0").glob("*.json"):
                rec = json.loads(rec_file.read_text())
                for p in rec["pairs"]:
                    assert len(p["scores"]) == 25 and np.all(np.isfinite(p["scores"]))
                    if method == "random":
                        continue
                    held = ds.held_out(split, (rec["object_id"], p["task"]))
                    # The memory never answered from the held-out class or task.
                    assert not held.excludes_object(p["info"]["retrieved_object"])
                    assert not held.excludes_task(p["info"]["retrieved_task"])
                    if split == "o":
                        assert p["info"]["excluded_entries"] > 0
    summary = (out / "report.md").read_text()
    for method in METHODS:
        assert f"| {method} |" in summary
    i_refine = reports[("no-refine", "i")]
    assert i_refine["mean"]["per_pair_mAP"] > 0.95
    assert (
        reports[("grim", "i")]["mean"]["per_pair_mAP"]
        > i_refine["random"]["mean"]["per_pair_mAP"] + 0.2
    )
    # Features were computed once per object and reused by the other methods and splits.
    n_objects = len(OBJECTS)
    assert len(list((out / "features_cache" / "scene_features").glob("*.npz"))) == n_objects


def test_eval_is_wired_into_grim_studio(shared_data: Path) -> None:
    from grim_studio.cli import main

    res = shared_data / "graspgpt_results"
    misc = shared_data / "taskgrasp" / "misc.pkl"
    result = CliRunner().invoke(
        main, ["eval", "metrics", "--pairs", str(res / "t_split_0.json"), "--misc", str(misc)]
    )
    assert result.exit_code == 0, result.output
    assert "per_pair_mAP  0.828" in result.output
    # GRIM's own errors become one line and exit code 1, not a traceback.
    bad = CliRunner().invoke(main, ["eval", "taskgrasp", "--root", str(res)])
    assert bad.exit_code == 1
    assert "not a TaskGrasp dataset folder" in bad.output and "Traceback" not in bad.output
