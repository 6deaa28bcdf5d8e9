"""grim.eval.scorers: GRIM and its ablations score the real annotated grasps of a real TaskGrasp
scan, under the held-out filters, with configurations that match the paper's protocol."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures.taskgrasp_tree import eval_world

from grim.errors import InputError, LoadError, MemoryStoreError
from grim.eval.scorers import GrimScorer, memory_fingerprint, method_config
from grim.eval.taskgrasp import HeldOut, load_misc
from grim.io import load_taskgrasp_scan
from grim.memory import MemoryStore


def test_method_configs_are_the_paper_protocol_and_its_ablations() -> None:
    full = method_config("grim")
    assert full.w_geo == 0.0 and full.refine and full.align.use_features
    assert not method_config("no-semantic").align.use_features
    assert method_config("no-semantic").refine
    assert not method_config("no-refine").refine
    with pytest.raises(InputError, match="grim, no-semantic, no-refine"):
        method_config("random")


@pytest.mark.parametrize("method", ["grim", "no-semantic", "no-refine"])
def test_real_mug_scan_gets_25_finite_scores_from_another_class(
    shared_data: Path, mug_scan: Path, method: str
) -> None:
    world = eval_world(shared_data)
    scan = load_taskgrasp_scan(mug_scan)  # the real 52k-point cloud and its 25 real grasps
    assert len(scan.grasps) == 25
    misc = load_misc(shared_data / "taskgrasp" / "misc.pkl")
    held = HeldOut(object_names=misc.class_aliases("018_mug"))
    scorer = GrimScorer(
        world.memory, method, n_virtual_views=world.views, image_size=world.image_size
    )
    res = scorer.score_pair(scan, "pour", held)
    assert res.scores.shape == (25,) and np.all(np.isfinite(res.scores))
    assert np.ptp(res.scores) > 0  # the grasps are told apart
    assert res.info["retrieved_object"] != "coffee mug"  # the mug class is held out
    assert res.info["excluded_entries"] == 3


def test_fingerprint_follows_the_memory(shared_data: Path, tmp_path: Path) -> None:
    world = eval_world(shared_data)
    copy = tmp_path / "memory"
    shutil.copytree(world.memory, copy)
    before = memory_fingerprint(copy)
    assert before == memory_fingerprint(world.memory)
    store = MemoryStore(copy, create=False)
    store.delete(store.ids()[0])
    assert memory_fingerprint(copy) != before
    a = GrimScorer(world.memory, "grim").fingerprint()
    assert a != GrimScorer(world.memory, "no-refine").fingerprint()
    assert a["memory"] == before


def test_an_empty_or_missing_memory_is_refused(tmp_path: Path) -> None:
    MemoryStore(tmp_path / "empty", create=True)
    with pytest.raises(LoadError, match="memory is empty"):
        GrimScorer(tmp_path / "empty", "grim")
    with pytest.raises(MemoryStoreError, match="not a memory store"):
        GrimScorer(tmp_path / "nothing", "grim")
