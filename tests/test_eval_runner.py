"""grim.eval.runner: every accepted test pair is scored once per object, results are cached per
object and reused only for the same scorer and request, and a misbehaving scorer is stopped
with a message naming the pair."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fixtures.taskgrasp_tree import OBJECTS, build_tree

from grim.errors import InputError, PipelineError
from grim.eval import runner
from grim.eval.taskgrasp import HeldOut, TaskGraspDataset


@pytest.fixture(scope="module")
def tree(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    return build_tree(shared_data, tmp_path_factory.mktemp("taskgrasp"), max_points=2000)


class OracleScorer:
    """Scores each grasp by its hand-made label (plus a version number in the fingerprint):
    a perfect ranking, so the metrics must come out at 1."""

    needs_scan = False

    def __init__(self, positives: dict[tuple[str, str], np.ndarray], version: int = 1) -> None:
        self.positives = positives
        self.version = version
        self.calls: list[tuple[str, str, HeldOut]] = []

    def fingerprint(self) -> dict[str, Any]:
        return {"method": "oracle", "version": self.version}

    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> runner.PairScore:
        self.calls.append((scan.object_id, task, held_out))
        labels = self.positives[(scan.object_id, task)][scan.grasp_ids]
        return runner.PairScore(labels.astype(float), {"note": "oracle"})


def test_a_perfect_scorer_scores_1_and_sees_the_held_out_setting(tree, tmp_path: Path) -> None:
    scorer = OracleScorer(tree.positives)
    res = runner.run_fold(
        tree.root, "o", 0, "grim", tmp_path, factory=lambda: scorer, progress=False
    )
    m = res.metrics
    assert m.per_pair_mAP == m.instance_mAP == m.class_mAP == m.task_mAP == 1.0
    assert m.n_pairs == sum(len(OBJECTS[o][1]) for o in ("018_mug", "081_tongs"))
    assert res.random.mean["per_pair_mAP"] < 0.8
    held = {(o, t): h for o, t, h in scorer.calls}
    assert held[("018_mug", "drink")].object_names == {"coffee mug", "mug"}
    assert "tongs" in held[("081_tongs", "handover")].object_names
    assert res.infos[("018_mug", "drink")]["note"] == "oracle"
    rec = json.loads((tmp_path / "cache" / "grim" / "o" / "0" / "018_mug.json").read_text())
    assert rec["fingerprint"] == {"method": "oracle", "version": 1}
    assert [p["task"] for p in rec["pairs"]] == list(OBJECTS["018_mug"][1])


def test_cache_is_reused_only_for_the_same_scorer(tree, tmp_path: Path) -> None:
    first = OracleScorer(tree.positives, version=1)
    runner.run_fold(tree.root, "t", 0, "grim", tmp_path, factory=lambda: first, progress=False)
    same = OracleScorer(tree.positives, version=1)
    res = runner.run_fold(tree.root, "t", 0, "grim", tmp_path, factory=lambda: same, progress=False)
    assert same.calls == [] and res.reused == len(OBJECTS)
    changed = OracleScorer(tree.positives, version=2)
    res = runner.run_fold(
        tree.root, "t", 0, "grim", tmp_path, factory=lambda: changed, progress=False
    )
    assert res.reused == 0 and len(changed.calls) == res.metrics.n_pairs


def test_random_method_is_seeded_per_pair_not_per_run_order(tree, tmp_path: Path) -> None:
    a = runner.run_fold(tree.root, "i", 0, "random", tmp_path / "a", progress=False)
    b = runner.run_fold(tree.root, "i", 0, "random", tmp_path / "b", progress=False)
    for pa, pb in zip(a.pairs, b.pairs, strict=True):
        np.testing.assert_array_equal(pa.scores, pb.scores)
    s = runner.RandomScorer(0)
    stub = runner.ScanStub("018_mug", np.arange(25))
    np.testing.assert_array_equal(
        s.score_pair(stub, "pour", HeldOut()).scores, s.score_pair(stub, "pour", HeldOut()).scores
    )
    assert not np.array_equal(
        s.score_pair(stub, "pour", HeldOut()).scores, s.score_pair(stub, "drink", HeldOut()).scores
    )


class BadScorer(OracleScorer):
    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> runner.PairScore:
        return runner.PairScore(np.full(len(scan.grasp_ids) - 1, 0.5))


def test_a_scorer_giving_the_wrong_number_of_scores_is_stopped(tree, tmp_path: Path) -> None:
    bad = BadScorer(tree.positives)
    with pytest.raises(PipelineError, match=r"/.*returned \(24,\) scores.*expected 25"):
        runner.run_fold(tree.root, "i", 0, "grim", tmp_path, factory=lambda: bad, progress=False)
    assert not list((tmp_path / "cache").rglob("*.json"))  # nothing half-written


def test_bad_arguments_list_the_choices(tree, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="grim, random, no-semantic, no-refine"):
        runner.ScorerSpec("best")
    with pytest.raises(InputError, match="--memory"):
        runner.ScorerSpec("grim")
    with pytest.raises(InputError, match="workers"):
        runner.run_fold(tree.root, "i", 0, "random", tmp_path, workers=0)
    ds = TaskGraspDataset.open(tree.root)
    assert runner.resolve_folds(ds, "o", "all") == (0,)
    with pytest.raises(InputError, match="or all"):
        runner.resolve_folds(ds, "o", "first")


class NearReferenceScorer:
    """Needs the real scan: scores each annotated grasp by how near its centre is to the pair's
    reference grasp (the rule the hand-made labels follow), so the ranking must be perfect if
    the runner hands over the right scan, grasps and grasp ids."""

    needs_scan = True

    def __init__(self, references: dict[tuple[str, str], int]) -> None:
        self.references = references

    def fingerprint(self) -> dict[str, Any]:
        return {"method": "near-reference"}

    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> np.ndarray:
        ref = scan.grasp_ids.index(self.references[(scan.object_id, task)])
        centres = scan.grasps.translations
        return -np.linalg.norm(centres - centres[ref], axis=1)


def test_worker_processes_load_real_scans_and_score_them(tree, tmp_path: Path) -> None:
    factory = functools.partial(NearReferenceScorer, tree.references)
    res = runner.run_fold(
        tree.root, "t", 0, "grim", tmp_path, factory=factory, workers=2, progress=False
    )
    assert res.metrics.per_pair_mAP == 1.0 and res.metrics.task_mAP < 1.0
    assert res.reused == 0
    assert len(list((tmp_path / "cache" / "grim" / "t" / "0").glob("*.json"))) == len(OBJECTS)
