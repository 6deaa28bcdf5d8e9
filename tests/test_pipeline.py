"""The GRIM pipeline: one query end to end, ablations, in-memory and on-disk memories, bad
input, and the real-data claim of issue 4 (transfer within 2 cm / 20 deg on the real mug)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fixtures.core import grasp_error, mug_data, off_grid_pose, pose, synthetic_object
from scipy.spatial.transform import Rotation

from grim.align import AlignConfig
from grim.errors import FeatureMismatchError, InputError, PipelineError
from grim.memory import MemoryStore
from grim.pipeline import Grim, GrimConfig, index_from_entries
from grim.transfer import rerank, transfer_grasp
from grim.types import FeatureCloud, Grasp, GraspSet, MemoryEntry

ROOT = Path(__file__).resolve().parents[1]

# Model ids that name no real model: a test passing with them proves nothing was loaded.
CFG = GrimConfig(backbone="no-such-backbone", text_model="test-text")


def _emb(seed: int, dim: int = 8) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=dim)
    return v / np.linalg.norm(v)


POUR, CUT = _emb(1), _emb(2)

G_MEMORY = pose(Rotation.from_euler("xyz", [0.0, 0.3, 0.5]).as_matrix(), [0.04, 0.02, 0.0])


def _entry(eid: str, cloud: FeatureCloud, task: str, emb: np.ndarray, obj: str = "thing"):
    return MemoryEntry(
        id=eid,
        object_name=obj,
        task=task,
        cloud=cloud,
        grasp=Grasp(G_MEMORY, 0.05),
        task_embedding=emb,
        text_model="test-text",
    )


def _memory() -> list[MemoryEntry]:
    return [
        _entry("thing-pour", synthetic_object(seed=0), "pour", POUR),
        _entry("blob-cut", synthetic_object(seed=3), "cut", CUT, obj="blob"),
    ]


def _candidates_around(T: np.ndarray, n: int = 40, seed: int = 0) -> GraspSet:
    """Grasps scattered around the true scene grasp ``T @ G_MEMORY``, the first one ON it."""
    rng = np.random.default_rng(seed)
    truth = T @ G_MEMORY
    poses = [truth]
    for _ in range(n - 1):
        R = Rotation.from_rotvec(rng.normal(scale=0.6, size=3)).as_matrix()
        poses.append(pose(truth[:3, :3] @ R, truth[:3, 3] + rng.normal(scale=0.03, size=3)))
    q = rng.uniform(0, 1, n)
    return GraspSet.from_poses(np.stack(poses), 0.05, {"s_geo": q})


T_SCENE = pose(Rotation.from_euler("xyz", [0.7, -0.4, 2.0]).as_matrix(), [0.3, -0.2, 0.5])


def _scene() -> FeatureCloud:
    return synthetic_object(seed=1).transformed(T_SCENE)


# ---- one query -------------------------------------------------------------------------------


def test_a_query_with_precomputed_features_and_embedding_loads_no_model():
    grim = Grim(_memory(), config=CFG)
    cands = _candidates_around(T_SCENE)
    pred = grim.predict(_scene(), "pour water", task_embedding=POUR, candidates=cands)
    assert pred.retrieved_id == "thing-pour"
    assert pred.retrieval.hits[0].task_score == pytest.approx(1.0)
    # the transferred grasp is the memory grasp carried by the alignment, near the truth
    assert np.allclose(pred.transferred.pose, pred.T_scene_from_memory @ G_MEMORY)
    dt, da = grasp_error(pred.transferred.pose, T_SCENE @ G_MEMORY)
    assert dt < 0.003 and da < 3.0
    # the candidate lying on the truth wins, every candidate is ranked
    assert pred.chosen_from == "candidate" and pred.chosen_index == 0
    assert np.allclose(pred.chosen.pose, cands.poses()[0])
    assert pred.ranked is not None and len(pred.ranked) == len(cands)
    assert set(pred.timings_ms) >= {"retrieval", "entry", "pca", "coarse", "icp", "align"}
    assert {"transfer", "rerank", "total"} <= set(pred.timings_ms)
    assert "featurize" not in pred.timings_ms and "embed" not in pred.timings_ms
    assert pred.notes == ()


def test_scores_come_back_in_the_candidates_input_order():
    cands = _candidates_around(T_SCENE)
    pred = Grim(_memory(), config=CFG).predict(
        _scene(), "pour", task_embedding=POUR, candidates=cands
    )
    assert pred.ranked is not None
    scores = pred.scores
    assert scores.shape == (len(cands),)
    assert np.allclose(scores[pred.ranked.order], pred.ranked.s_final)
    assert int(np.argmax(scores)) == pred.chosen_index


def test_the_prediction_does_not_depend_on_the_order_of_the_candidates():
    cands = _candidates_around(T_SCENE, n=30)
    grim = Grim(_memory(), config=CFG)
    a = grim.predict(_scene(), "pour", task_embedding=POUR, candidates=cands)
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(len(cands))
        b = grim.predict(_scene(), "pour", task_embedding=POUR, candidates=cands.take(perm))
        assert np.array_equal(b.scores, a.scores[perm])
        assert np.array_equal(b.chosen.pose, a.chosen.pose)
        assert perm[b.chosen_index] == a.chosen_index


def test_a_scene_that_is_the_memory_object_itself_gets_the_memory_grasp_back():
    memory = _memory()
    pred = Grim(memory, config=CFG).predict(
        memory[0].cloud, "pour", task_embedding=POUR, candidates=GraspSet.empty()
    )
    assert np.allclose(pred.T_scene_from_memory, np.eye(4), atol=1e-6)
    assert np.allclose(pred.transferred.pose, G_MEMORY, atol=1e-6)
    assert pred.transferred.width == pytest.approx(0.05)


def test_zero_candidates_is_a_valid_answer_that_says_so():
    pred = Grim(_memory(), config=CFG).predict(
        _scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty()
    )
    assert pred.ranked is not None and pred.ranked.is_empty
    assert pred.chosen_from == "transferred" and pred.chosen_index is None
    assert pred.chosen is pred.transferred
    assert any("no grasp candidates" in n for n in pred.notes)
    assert pred.scores.shape == (0,)


def test_without_refinement_the_transferred_grasp_is_the_answer():
    cfg = dataclasses.replace(CFG, refine=False)
    cands = _candidates_around(T_SCENE)
    pred = Grim(_memory(), config=cfg).predict(
        _scene(), "pour", task_embedding=POUR, candidates=cands
    )
    assert pred.chosen is pred.transferred and pred.chosen_from == "transferred"
    assert pred.ranked is not None
    assert np.allclose(pred.scores[pred.ranked.order], pred.ranked.s_position)
    # and without given candidates none are sampled
    pred = Grim(_memory(), config=cfg).predict(_scene(), "pour", task_embedding=POUR)
    assert pred.candidates is None and pred.ranked is None
    assert "candidates" not in pred.timings_ms


def test_geometry_only_alignment_is_the_no_semantics_ablation():
    cfg = dataclasses.replace(CFG, align=AlignConfig(use_features=False))
    pred = Grim(_memory(), config=cfg).predict(
        _scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty()
    )
    assert np.all(pred.alignment.trace.feature_costs == 0.0)
    dt, da = grasp_error(pred.transferred.pose, T_SCENE @ G_MEMORY)
    assert dt < 0.005 and da < 5.0


def test_held_out_filters_reach_the_retrieval():
    grim = Grim(_memory(), config=CFG)
    pred = grim.predict(
        _scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty(), exclude_tasks=["pour"]
    )
    assert pred.retrieved_id == "blob-cut" and pred.retrieval.excluded == 1
    pred = grim.predict(
        _scene(),
        "pour",
        task_embedding=POUR,
        candidates=GraspSet.empty(),
        exclude_objects=["Thing"],
    )
    assert pred.retrieved_id == "blob-cut"
    with pytest.raises(PipelineError, match="nothing left"):
        grim.predict(_scene(), "pour", task_embedding=POUR, exclude_objects=["thing", "blob"])


def test_another_entry_than_the_top_hit_can_be_chosen():
    grim = Grim(_memory(), config=CFG)
    pred = grim.predict(
        _scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty(), entry_id="blob-cut"
    )
    assert pred.retrieved_id == "blob-cut" and pred.retrieval.best.entry_id == "thing-pour"
    with pytest.raises(InputError, match="not among"):
        grim.predict(_scene(), "pour", task_embedding=POUR, entry_id="nope")


def test_a_store_on_disk_is_read_live(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    grim = Grim(store, config=CFG)
    with pytest.raises(PipelineError, match="memory is empty"):
        grim.predict(_scene(), "pour", task_embedding=POUR)
    for e in _memory():
        store.add(e)  # added after the pipeline was built: it sees them
    pred = grim.predict(_scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty())
    assert pred.retrieved_id == "thing-pour"
    assert pred.entry.revision == 1


# ---- the in-memory index ---------------------------------------------------------------------


def test_an_index_over_entries_holds_unit_descriptors_of_the_common_model():
    a = synthetic_object(seed=0)
    other = synthetic_object(seed=1, model="other-model")
    bare = FeatureCloud(a.points)
    entries = [
        _entry("a", a, "pour", POUR),
        _entry("b", synthetic_object(seed=2), "cut", CUT),
        _entry("c", other, "pour", POUR),
        _entry("d", bare, "cut", CUT),
    ]
    idx = index_from_entries(entries)
    assert idx.ids == ("a", "b", "c", "d") and idx.feature_model == "synthetic"
    assert np.allclose(np.linalg.norm(idx.visual[:2], axis=1), 1.0)
    assert np.all(idx.visual[2:] == 0.0)  # other model / no features: zero rows
    m = a.mean_feature()
    assert np.allclose(idx.visual[0], m / np.linalg.norm(m), atol=1e-6)
    assert idx.text_model == "test-text" and np.allclose(idx.task_embeddings[0], POUR, atol=1e-6)
    with pytest.raises(InputError, match="duplicate ids"):
        index_from_entries([entries[0], entries[0]])


# ---- refusals --------------------------------------------------------------------------------


def test_an_empty_memory_is_refused():
    with pytest.raises(PipelineError, match="memory is empty"):
        Grim([], config=CFG).predict(_scene(), "pour", task_embedding=POUR)


def test_scene_features_of_another_model_are_refused():
    scene = synthetic_object(seed=1, model="dinov2").transformed(T_SCENE)
    with pytest.raises(FeatureMismatchError, match="'dinov2'.*'synthetic'"):
        Grim(_memory(), config=CFG).predict(scene, "pour", task_embedding=POUR)


def test_an_embedding_of_another_dimension_is_refused():
    with pytest.raises(FeatureMismatchError, match="dimension 5"):
        Grim(_memory(), config=CFG).predict(_scene(), "pour", task_embedding=np.ones(5))


def test_a_retrieved_entry_without_features_is_a_pipeline_error():
    bare = _entry("bare", FeatureCloud(synthetic_object().points), "pour", POUR)
    with pytest.raises(PipelineError, match="'bare' has no features"):
        Grim([bare], config=CFG).predict(_scene(), "pour", task_embedding=POUR)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"task": "  "}, "task: must be a non-empty string"),
        ({"scene_cloud": np.zeros((10, 3))}, "scene_cloud: expected a FeatureCloud"),
        ({"candidates": np.eye(4)}, "candidates: expected a GraspSet"),
        ({"task_embedding": np.array([np.nan] * 8)}, "non-finite"),
    ],
)
def test_bad_queries_are_refused(kwargs, match):
    args = {"scene_cloud": _scene(), "task": "pour", "task_embedding": POUR} | kwargs
    with pytest.raises(InputError, match=match):
        Grim(_memory(), config=CFG).predict(**args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha": 2.0}, "alpha"),
        ({"sigma": 0.0}, "sigma"),
        ({"w_geo": -1.0}, "w_geo"),
        ({"n_candidates": -1}, "n_candidates"),
        ({"align": {"top_k": 3}}, "AlignConfig"),
        ({"backbone": ""}, "backbone"),
    ],
)
def test_bad_configs_are_refused(kwargs, match):
    with pytest.raises(InputError, match=match):
        GrimConfig(**kwargs)


def test_a_bare_index_needs_an_entry_getter():
    idx = index_from_entries(_memory())
    with pytest.raises(InputError, match="get_entry"):
        Grim(idx)
    with pytest.raises(InputError, match="MemoryStore"):
        Grim("memory_store")  # type: ignore[arg-type]
    by_id = {e.id: e for e in _memory()}
    pred = Grim(idx, config=CFG, get_entry=by_id.__getitem__).predict(
        _scene(), "pour", task_embedding=POUR, candidates=GraspSet.empty()
    )
    assert pred.retrieved_id == "thing-pour"


# ---- the transferred grasp among the candidates ----------------------------------------------


def _graspable_memory() -> list[MemoryEntry]:
    """One entry whose grasp is a real grasp on its cloud (the sampler's best there)."""
    cloud = synthetic_object(seed=0)
    from grim.candidates import sample_candidates

    best = sample_candidates(cloud, n_candidates=20, seed=5).take(0)
    return [
        MemoryEntry(
            id="thing-pour",
            object_name="thing",
            task="pour",
            cloud=cloud,
            grasp=Grasp(best.poses()[0], float(best.widths[0])),
            task_embedding=POUR,
            text_model="test-text",
        )
    ]


def test_include_transferred_adds_the_fitted_transferred_grasp_to_sampled_candidates():
    from grim.candidates import GRASP_KINDS, evaluate_grasps

    memory = _graspable_memory()
    scene = memory[0].cloud.transformed(T_SCENE)
    cfg = dataclasses.replace(CFG, n_candidates=60, local_candidates=False)
    plain = Grim(memory, config=cfg).predict(scene, "pour", task_embedding=POUR)
    withg = Grim(memory, config=dataclasses.replace(cfg, include_transferred=True)).predict(
        scene, "pour", task_embedding=POUR
    )
    transferred = GRASP_KINDS.index("transferred")
    assert plain.candidates is not None and withg.candidates is not None
    assert not np.any(plain.candidates.fields["kind"] == transferred)
    # the same sampled candidates, plus G_S at the end
    assert len(withg.candidates) == len(plain.candidates) + 1
    np.testing.assert_array_equal(withg.candidates.translations[:-1], plain.candidates.translations)
    last = withg.candidates.take(len(withg.candidates) - 1)
    assert last.fields["kind"][0] == transferred
    # G_S's orientation, centre moved only along its closing axis
    g_s = withg.transferred.pose
    np.testing.assert_allclose(last.rotations[0], g_s[:3, :3], atol=1e-12)
    offset = last.translations[0] - g_s[:3, 3]
    assert np.linalg.norm(np.cross(offset, g_s[:3, 1])) < 1e-9
    # scored like any candidate, and it is the answer (it IS G_S, fitted)
    again = evaluate_grasps(scene, last)
    assert again.fields["collision_free"][0] == 1
    np.testing.assert_allclose(again.fields["s_geo"], last.fields["s_geo"], atol=1e-12)
    assert withg.chosen_index == len(withg.candidates) - 1
    assert any("transferred grasp" in n for n in withg.notes)


def test_include_transferred_leaves_given_candidates_alone_and_skips_a_colliding_grasp():
    from grim.candidates import GRASP_KINDS

    cfg = dataclasses.replace(
        CFG, include_transferred=True, n_candidates=40, local_candidates=False
    )
    cands = _candidates_around(T_SCENE)
    given = Grim(_memory(), config=cfg).predict(
        _scene(), "pour", task_embedding=POUR, candidates=cands
    )
    assert given.candidates is cands
    # G_MEMORY is no grasp on the synthetic object: its transfer collides and is not added
    sampled = Grim(_memory(), config=cfg).predict(_scene(), "pour", task_embedding=POUR)
    assert sampled.candidates is not None
    assert not np.any(sampled.candidates.fields["kind"] == GRASP_KINDS.index("transferred"))
    assert any("not added" in n for n in sampled.notes)


@pytest.mark.parametrize("name", ["include_transferred", "local_candidates"])
def test_the_switches_must_be_bools(name):
    with pytest.raises(InputError, match=f"GrimConfig.{name}: must be True or False"):
        GrimConfig(**{name: 1})


# ---- local candidates around G_S -------------------------------------------------------------


def test_local_candidates_off_is_the_paper_exactly_and_on_only_adds_local_ones_after():
    from grim.candidates import GRASP_KINDS, SAMPLER_FIELDS, local_candidates, sample_candidates

    memory = _graspable_memory()
    scene = memory[0].cloud.transformed(T_SCENE)
    cfg = dataclasses.replace(CFG, n_candidates=60)
    paper = Grim(memory, config=dataclasses.replace(cfg, local_candidates=False)).predict(
        scene, "pour", task_embedding=POUR
    )
    local = Grim(memory, config=cfg).predict(scene, "pour", task_embedding=POUR)
    assert paper.candidates is not None and local.candidates is not None
    # off: the sampler's candidates and the re-ranking of them, nothing else
    sampled = sample_candidates(scene, n_candidates=60, seed=cfg.seed)
    n = len(sampled)
    for got in (paper.candidates, local.candidates.take(np.arange(n))):
        np.testing.assert_array_equal(got.rotations, sampled.rotations)
        np.testing.assert_array_equal(got.translations, sampled.translations)
        for name in SAMPLER_FIELDS:
            np.testing.assert_array_equal(got.fields[name], sampled.fields[name])
    ranked = rerank(paper.transferred, sampled)
    assert paper.ranked is not None
    np.testing.assert_array_equal(paper.ranked.order, ranked.order)
    np.testing.assert_array_equal(paper.chosen.pose, ranked.candidates.poses()[0])
    assert "local" not in paper.timings_ms and not any("local" in n for n in paper.notes)
    # on: the same G_S, the local candidates after the sampled ones, timed and noted
    np.testing.assert_array_equal(local.transferred.pose, paper.transferred.pose)
    extra = local.candidates.take(np.arange(n, len(local.candidates)))
    direct = local_candidates(scene, local.transferred).grasps
    assert len(extra) == len(direct) > 0
    np.testing.assert_array_equal(extra.translations, direct.translations)
    assert np.all(extra.fields["kind"] == GRASP_KINDS.index("local"))
    assert local.timings_ms["local"] > 0
    assert any(f"{len(direct)} local candidates" in n for n in local.notes)
    assert local.chosen_index is not None
    kind = GRASP_KINDS[int(local.candidates.fields["kind"][local.chosen_index])]
    assert (kind == "local") == any("is a local candidate" in n for n in local.notes)


def test_a_viewpoint_reaches_the_sampler_and_a_bad_one_is_refused():
    cfg = dataclasses.replace(CFG, n_candidates=30, local_candidates=False)
    grim = Grim(_memory(), config=cfg)
    camera = _scene().points.mean(axis=0) + [0.0, 0.0, 0.6]
    pred = grim.predict(_scene(), "pour", task_embedding=POUR, viewpoint=camera)
    assert pred.candidates is not None
    from grim.candidates import sample_candidates

    direct = sample_candidates(_scene(), n_candidates=30, seed=cfg.seed, viewpoint=camera)
    np.testing.assert_array_equal(pred.candidates.translations, direct.translations)
    with pytest.raises(InputError, match="viewpoint"):
        grim.predict(_scene(), "pour", task_embedding=POUR, viewpoint=[0.0, 1.0])


def _seen_part(cloud: FeatureCloud, camera: np.ndarray) -> FeatureCloud:
    """The points of ``cloud`` a camera at ``camera`` sees (hidden-point removal), features
    kept."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    _, seen = pc.hidden_point_removal(camera, 100.0)
    return cloud.subset(np.sort(np.asarray(seen)))


def test_without_a_viewpoint_the_estimated_camera_serves_the_sampler_not_the_local_step():
    from grim.candidates import local_candidates, sample_candidates, sample_candidates_with_view

    cfg = dataclasses.replace(CFG, n_candidates=30, local_candidates=True)
    grim = Grim(_memory(), config=cfg)
    full = _scene()
    view = _seen_part(full, full.points.mean(axis=0) + [0.0, 0.0, 0.5])
    pred = grim.predict(view, "pour", task_embedding=POUR)
    _, est = sample_candidates_with_view(view, n_candidates=30, seed=cfg.seed)
    assert est is not None  # a single view: its camera is estimated
    assert pred.viewpoint_estimate is not None
    np.testing.assert_array_equal(pred.viewpoint, est.centre)
    assert any("sampler estimated the camera" in n for n in pred.notes)
    # the sampled candidates were made with that camera, the local ones without any (an
    # estimate on the wrong side would reject every local candidate)
    assert pred.candidates is not None
    sampled = sample_candidates(view, n_candidates=30, seed=cfg.seed, viewpoint=est.centre)
    n = len(sampled)
    np.testing.assert_array_equal(pred.candidates.translations[:n], sampled.translations)
    local = local_candidates(pred.scene, pred.transferred, viewpoint=None).grasps
    np.testing.assert_array_equal(pred.candidates.translations[n:], local.translations)
    # a complete cloud gets no camera, and a given one is used as given
    whole = grim.predict(full, "pour", task_embedding=POUR)
    assert whole.viewpoint is None and whole.viewpoint_estimate is None
    given = grim.predict(view, "pour", task_embedding=POUR, viewpoint=est.centre + 0.01)
    assert given.viewpoint_estimate is None
    np.testing.assert_array_equal(given.viewpoint, est.centre + 0.01)


# ---- real data -------------------------------------------------------------------------------

N_SEEDS = 20
GRASP_ID = 0


def _real_memory(mug) -> list[MemoryEntry]:
    g = mug.grasps.take(mug.grasp_ids.index(GRASP_ID))
    return [
        MemoryEntry(
            id="mug-0",
            object_name="mug",
            task="pour",
            cloud=mug.memory,
            grasp=Grasp(g.poses()[0], float(g.widths[0])),
            task_embedding=POUR,
            text_model="test-text",
            provenance="TaskGrasp 018_mug fused_pc_clean, annotated grasp 0",
        )
    ]


def _transfer_successes(memory, scene_local, mug, cfg) -> tuple[int, list]:
    grim = Grim(memory, config=cfg)
    g_local = memory[0].grasp.pose
    ok, errs = 0, []
    for seed in range(N_SEEDS):
        T = off_grid_pose(seed)
        pred = grim.predict(scene_local.transformed(T), "pour", task_embedding=POUR)
        assert pred.chosen is pred.transferred  # refine=False: no candidates sampled
        dt, da = grasp_error(pred.transferred.pose, transfer_grasp(Grasp(g_local), T).pose)
        errs.append((round(dt * 100, 1), round(da, 1)))
        ok += dt < 0.02 and da < 20.0
    return ok, errs


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("view", [0, 2])
def test_on_the_real_mug_the_grasp_transfers_from_the_fused_scan_to_a_single_view(mug_scan, view):
    """Issue 4's claim: memory = the fused cloud with annotated grasp 0; scene = the real
    partial cloud of one view, in the same object frame, moved by a seeded random rotation off
    the grid and a translation. The transferred grasp lands within 2 cm and 20 deg of the
    annotated grasp moved the same way in >= 18 of 20 seeds (measured: 20/20 for both views,
    median error 0.3 cm / 2.4 deg for view 0, 0.08 cm / 0.6 deg for view 2; the geometry-only
    ablation and the partial-to-partial case are measured in benchmarks/bench_pipeline.py)."""
    mug = mug_data(mug_scan)
    cfg = dataclasses.replace(CFG, backbone="efficientnet-lite0", refine=False)
    ok, errs = _transfer_successes(_real_memory(mug), mug.views[view], mug, cfg)
    assert ok >= 18, f"view {view}: {ok}/{N_SEEDS} within 2 cm / 20 deg; (cm, deg) = {errs}"


@pytest.mark.slow
@pytest.mark.realdata
def test_on_the_real_mug_a_full_query_with_real_models_picks_a_sampled_candidate(mug_scan):
    """Real models end to end: MiniLM embeds the task text, the scene arrives without
    features and is featurized with EfficientNet-Lite0 (rendered views), candidates are
    sampled on it, re-ranked against the transferred grasp, and the best one is chosen."""
    from fixtures.features import efficientnet, minilm

    from grim.features import featurize_cloud

    mug = mug_data(mug_scan)
    text = minilm()
    mem = _real_memory(mug)[0]
    # as `memory add` does: the memory cloud featurized from rendered views of itself
    bare = FeatureCloud(mem.cloud.points, colors=mem.cloud.colors)
    entry = dataclasses.replace(
        mem,
        cloud=featurize_cloud(bare, efficientnet()),
        task_embedding=text.encode(["pour"])[0],
        text_model=text.id,
    )
    T = off_grid_pose(123)
    view = mug.views[2]
    scene = FeatureCloud(view.points, colors=view.colors).transformed(T)
    grim = Grim([entry], backbone=efficientnet(), text_encoder=text)
    pred = grim.predict(scene, "pour water into the sink")
    assert pred.scene.feature_model == "efficientnet-lite0"
    assert {"featurize", "embed", "candidates"} <= set(pred.timings_ms)
    assert pred.ranked is not None and len(pred.ranked) > 0
    assert pred.chosen_from == "candidate"
    assert np.all(np.isfinite(pred.scores))
    assert pred.ranked.w_geo == pytest.approx(0.05)
    dt, da = grasp_error(pred.transferred.pose, T @ entry.grasp.pose)
    assert dt < 0.02 and da < 20.0


def test_asking_for_zero_candidates_adds_no_local_ones_either():
    memory = _graspable_memory()
    scene = memory[0].cloud.transformed(T_SCENE)
    pred = Grim(memory, config=dataclasses.replace(CFG, n_candidates=0)).predict(
        scene, "pour", task_embedding=POUR
    )
    assert pred.candidates is not None and len(pred.candidates) == 0
    assert pred.chosen is pred.transferred and "local" not in pred.timings_ms


@pytest.mark.slow
def test_on_the_hammer_scene_the_chosen_grasp_follows_g_s_onto_the_handle():
    """The example scene's hammer, task "hammer" (shipped memory, real models, features from
    the scene's own image, no viewpoint): G_S lands on the handle, and so does the chosen
    grasp, within 2 cm of it, with and without the local candidates. (While the estimated
    camera sat behind the hammer, 166 degrees off, the paper's candidates near G_S were few
    and its re-ranking picked one on the head, 25 cm away.)"""
    from fixtures.features import efficientnet, minilm

    from grim.features import featurize_cloud
    from grim.io import load_scene_folder
    from grim.parts import part_of_point

    scene = load_scene_folder(ROOT / "examples" / "scenes" / "hammer_and_wrench")
    cloud = featurize_cloud(scene.target, efficientnet(), views=[scene.view])
    T_object_from_world = np.linalg.inv(np.asarray(scene.target_object["T_world_from_object"]))

    def part(grasp: Grasp) -> str:
        centre = T_object_from_world[:3, :3] @ grasp.pose[:3, 3] + T_object_from_world[:3, 3]
        return str(part_of_point("048_hammer", centre)[0])

    store = MemoryStore(ROOT / "memory_store", create=False)
    preds = {}
    for on in (False, True):
        grim = Grim(store, efficientnet(), minilm(), GrimConfig(local_candidates=on))
        preds[on] = grim.predict(cloud, "hammer")
    paper, local = preds[False], preds[True]
    np.testing.assert_array_equal(paper.transferred.pose, local.transferred.pose)
    assert part(local.transferred) == "handle"
    assert all("estimated the camera" in " ".join(p.notes) for p in preds.values())
    for on, pred in preds.items():
        assert grasp_error(pred.chosen.pose, pred.transferred.pose)[0] < 0.02, on
        assert part(pred.chosen) == "handle", on


@pytest.mark.slow
@pytest.mark.realdata
def test_on_a_real_mug_view_the_aligned_memory_fills_the_unseen_side_behind_the_handle(
    shared_data,
):
    """TaskGrasp 018_mug view 0, "drink from the mug", shipped memory and real models, the
    camera given -- as bench_real.py runs it. G_S lands on the handle from above; every
    grasp around it puts a finger in the handle's shadow, so with the view alone no local
    candidate is allowed and the re-ranking chose the rim. The aligned memory mug says that
    space is free: local candidates exist, none cuts into the memory mug's surface, and the
    chosen grasp is one of them, within 2 cm of G_S, on the handle."""
    from fixtures import load_script
    from fixtures.core import penetration_depths
    from fixtures.features import efficientnet, minilm

    from grim.candidates import LocalConfig, local_candidates

    br = load_script("benchmarks/bench_real.py")
    view = next(v for v in br.real_scenes(quick=False) if v.name == "taskgrasp/018_mug/0")
    scene = br.prepare(view, efficientnet(), 10000)
    store = MemoryStore(ROOT / "memory_store", create=False)
    pred = Grim(store, efficientnet(), minilm()).predict(
        scene.cloud, "drink from the mug", viewpoint=view.viewpoint
    )
    assert pred.entry.id == "mug-drink"
    assert br.part_of(scene, pred.transferred)[0] == "handle"
    T = pred.alignment.T_scene_from_memory
    memory_points = pred.entry.cloud.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(pred.aligned_memory_points, memory_points, atol=1e-9)
    bare = local_candidates(scene.cloud, pred.transferred, viewpoint=view.viewpoint)
    assert len(bare.grasps) == 0 and "space the camera did not see" in bare.summary()
    filled = local_candidates(
        scene.cloud, pred.transferred, viewpoint=view.viewpoint, completion=memory_points
    )
    assert len(filled.grasps) >= 5
    # no deeper than the clearance the completion keeps (its test samples the gripper)
    clearance = LocalConfig().completion_clearance
    assert penetration_depths(memory_points, filled.grasps).max() < clearance
    assert any("is a local candidate" in n for n in pred.notes)
    assert grasp_error(pred.chosen.pose, pred.transferred.pose)[0] < 0.02
    assert br.part_of(scene, pred.chosen)[0] == "handle"
