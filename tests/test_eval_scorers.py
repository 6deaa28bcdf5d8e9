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
from grim.gripper import APPROACH_AXIS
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


def _score(shared_data: Path, mug_scan: Path, method: str):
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
    assert res.info["retrieved_object"] != "coffee mug"  # the mug class is held out
    assert res.info["excluded_entries"] == 3
    return scan, res


def test_real_mug_scan_scores_are_the_papers_scores_of_one_transferred_grasp(
    shared_data: Path, mug_scan: Path
) -> None:
    """Scores that merely look plausible (random ones) fail here: without refinement a score
    is ``S_position = exp(-|p_i - t|^2 / 2 sigma^2)`` for ONE grasp centre ``t``, and with it
    ``0.95 * (S_orientation + S_position)`` with ``S_orientation = a_i . v`` for ONE unit
    approach ``v`` (the same transferred grasp: both methods retrieve and align alike). Both
    are solved for by least squares over the 25 real grasps and must fit exactly."""
    scan, plain = _score(shared_data, mug_scan, "no-refine")
    _, full = _score(shared_data, mug_scan, "grim")
    assert full.info["retrieved_id"] == plain.info["retrieved_id"]
    p = scan.grasps.translations
    s_pos = plain.scores
    assert np.all((s_pos > 1e-300) & (s_pos <= 1.0)) and np.ptp(s_pos) > 0.01
    # -2 sigma^2 ln s = |p|^2 - 2 p.t + |t|^2: linear in (t, |t|^2)
    A = np.column_stack([-2.0 * p, np.ones(len(p))])
    rhs = -2.0 * 0.02**2 * np.log(s_pos) - (p**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    t = sol[:3]
    np.testing.assert_allclose(sol[3], t @ t, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(np.exp(-((p - t) ** 2).sum(1) / (2 * 0.02**2)), s_pos, rtol=1e-6)
    s_orient = full.scores / 0.95 - s_pos
    approach = scan.grasps.rotations[:, :, APPROACH_AXIS]
    v, *_ = np.linalg.lstsq(approach, s_orient, rcond=None)
    np.testing.assert_allclose(approach @ v, s_orient, atol=1e-6)
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-6)
    assert np.ptp(s_orient) > 0.1  # the grasps are told apart by their approach too


def test_the_geometry_only_ablation_scores_the_real_mug_scan(shared_data: Path, mug_scan: Path):
    _, res = _score(shared_data, mug_scan, "no-semantic")
    assert np.all(np.abs(res.scores) <= 0.95 * 2.0) and np.ptp(res.scores) > 0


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
