"""grim.eval.report: a run's JSON carries every fold and the random baseline, the Markdown
summary puts ours beside the paper's numbers (method x setting), and the PR plot is a PNG."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from grim.errors import InputError
from grim.eval import report
from grim.eval.metrics import PairResult, evaluate_pairs, random_baseline
from grim.eval.runner import FoldResult

CLASSES = {"001_a": "a.n.01", "002_b": "b.n.01"}


def _fold(method: str, split: str, fold: int, seed: int) -> FoldResult:
    rng = np.random.default_rng(seed)
    pairs = []
    for obj in CLASSES:
        for task in ("pour", "cut"):
            labels = rng.random(25) < 0.3
            labels[0] = True
            scores = labels + rng.normal(0, 0.8, 25)  # better than chance, not perfect
            pairs.append(PairResult(obj, task, labels, scores, np.arange(25)))
    return FoldResult(
        method=method,
        split=split,
        fold=fold,
        pairs=tuple(pairs),
        metrics=evaluate_pairs(pairs, CLASSES),
        random=random_baseline(pairs, CLASSES),
        infos={},
        seconds=1.5,
        reused=0,
    )


def test_run_report_averages_folds_and_keeps_each(tmp_path: Path) -> None:
    folds = [_fold("grim", "o", k, seed=k) for k in range(2)]
    rep = report.run_report(folds, dataset="somewhere")
    assert rep["folds"] == [0, 1] and rep["setting"] == "Held-out objects"
    per = [f["metrics"]["per_pair_mAP"] for f in rep["per_fold"]]
    assert rep["mean"]["per_pair_mAP"] == pytest.approx(np.mean(per))
    assert rep["std_over_folds"]["per_pair_mAP"] == pytest.approx(np.std(per, ddof=1))
    assert rep["random"]["seeds"] == [0, 1, 2, 3, 4]
    assert rep["random"]["mean"]["per_pair_mAP"] < rep["mean"]["per_pair_mAP"]
    assert rep["paper"] == {"row": "GRIM (paper)", "per_pair_mAP": 0.65}
    json.dumps(rep)  # JSON-able as it is


def test_write_run_writes_json_markdown_png_and_the_summary(tmp_path: Path) -> None:
    for method, split in (("grim", "o"), ("grim", "t"), ("no-refine", "i")):
        paths = report.write_run([_fold(method, split, 0, seed=3)], tmp_path)
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = paths["summary_md"].read_text()
    ours = json.loads((tmp_path / "report_grim_o.json").read_text())["mean"]["per_pair_mAP"]
    assert f"| grim | – | {ours:.3f} (1 fold) |" in summary
    assert "| GRIM (paper) | 0.670 | 0.650 | 0.640 |" in summary
    assert "| GraspMolmo (paper) | 0.620 | 0.570 | 0.550 |" in summary
    assert "| RTAGrasp (paper) | 0.580 | 0.520 | 0.510 |" in summary
    assert "| Random (paper) | 0.490 | 0.410 | 0.430 |" in summary
    assert "| GRIM w/o grasp refinement (paper) | 0.590 | – | – |" in summary
    runs = json.loads(paths["summary_json"].read_text())["runs"]
    assert {(r["method"], r["split"]) for r in runs} == {
        ("grim", "o"),
        ("grim", "t"),
        ("no-refine", "i"),
    }


def test_one_run_is_one_method_and_one_split() -> None:
    with pytest.raises(InputError, match="one method and one split"):
        report.run_report([_fold("grim", "o", 0, 1), _fold("grim", "t", 0, 1)])
    with pytest.raises(InputError, match="no fold results"):
        report.run_report([])


def test_without_matplotlib_the_numbers_are_still_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # matplotlib is the optional `eval` extra: simulate an install without it.
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    paths = report.write_run([_fold("grim", "t", 0, seed=1)], tmp_path)
    assert "png" not in paths and not list(tmp_path.glob("*.png"))
    assert paths["json"].is_file() and paths["summary_md"].is_file()
