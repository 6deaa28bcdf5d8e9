"""Semantic 3D alignment: the rotation grid, the coarse cost, ICP and its trace, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fixtures.core import grasp_error, off_grid_pose, pose, synthetic_object
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from grim.align import (
    AlignConfig,
    align,
    distinct_grid_rotations,
    euler_grid,
)
from grim.errors import FeatureMismatchError, InputError
from grim.types import FeatureCloud

_object = synthetic_object
_pose = pose


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ---- the grid --------------------------------------------------------------------------------


def test_the_512_euler_triples_hold_208_distinct_rotations():
    euler, rots, grid_to_distinct, first = distinct_grid_rotations(8)
    assert euler.shape == (512, 3) and rots.shape == (208, 3, 3)
    assert grid_to_distinct.shape == (512,) and set(grid_to_distinct) == set(range(208))
    # every grid triple maps to the rotation it really is
    mats = Rotation.from_euler("xyz", euler).as_matrix()
    assert np.allclose(rots[grid_to_distinct], mats, atol=1e-9)
    # the distinct rotations really differ (the closest two are 33.7 degrees apart)
    rel = np.einsum("aji,bjk->abik", rots, rots)
    cos = (np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0
    np.fill_diagonal(cos, -1.0)
    assert np.degrees(np.arccos(np.clip(cos.max(), -1, 1))) > 30.0
    # numbered by first appearance in the grid
    assert np.all(np.diff(first) > 0) and np.array_equal(grid_to_distinct[first], np.arange(208))


def test_gimbal_lock_folds_the_pitch_90_triples_into_16_rotations():
    euler, _, grid_to_distinct, _ = distinct_grid_rotations(8)
    locked = np.isclose(np.cos(euler[:, 1]), 0.0)
    assert locked.sum() == 128
    assert len(set(grid_to_distinct[locked])) == 16
    # and the other 384 triples pair up into 192 rotations, (r, p, y) = (r+pi, pi-p, y+pi)
    assert len(set(grid_to_distinct[~locked])) == 192


def test_euler_grid_steps_are_even_fractions_of_a_turn():
    g = euler_grid(4)
    assert g.shape == (64, 3)
    assert np.allclose(np.unique(g), [0, np.pi / 2, np.pi, 3 * np.pi / 2])


# ---- the stage on synthetic data -------------------------------------------------------------


@settings(max_examples=12, deadline=None)
@given(
    q=st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(4)]).filter(
        lambda v: np.linalg.norm(v) > 0.2
    ),
    t=st.tuples(*[st.floats(-0.5, 0.5, allow_nan=False) for _ in range(3)]),
)
def test_a_cloud_aligned_to_a_rotated_copy_of_itself_recovers_the_rotation(q, t):
    memory = _object()
    R = Rotation.from_quat(np.asarray(q) / np.linalg.norm(q)).as_matrix()
    T_true = _pose(R, np.asarray(t))
    res = align(memory, memory.transformed(T_true))
    T = res.T_scene_from_memory
    assert _rot_err_deg(T[:3, :3], R) < 2.0
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.002


def test_a_different_sampling_of_the_same_object_is_aligned_too():
    memory = _object(seed=0)
    scene_local = _object(seed=1)  # other points on the same surface, features from the same map
    T_true = _pose(Rotation.from_euler("xyz", [0.4, -1.1, 2.5]).as_matrix(), [0.2, -0.1, 0.3])
    res = align(memory, scene_local.transformed(T_true))
    assert _rot_err_deg(res.T_scene_from_memory[:3, :3], T_true[:3, :3]) < 3.0
    assert np.linalg.norm(res.T_scene_from_memory[:3, 3] - T_true[:3, 3]) < 0.003


def test_the_trace_holds_every_distinct_rotation_with_its_cost_parts():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.3, 0.2, 0.1]).as_matrix(), [0.1, 0, 0])
    cfg = AlignConfig(top_k=10)  # the paper's top 10
    tr = align(memory, memory.transformed(T_true), cfg).trace
    assert tr.n_distinct == 208 and tr.costs.shape == (208,)
    assert np.allclose(tr.costs, cfg.w_geo * tr.geo_costs + cfg.w_feat * tr.feature_costs)
    # the top 10 are ten DISTINCT rotations, the cheapest ones, cheapest first
    assert len(set(tr.top_indices.tolist())) == 10
    assert np.array_equal(tr.top_indices, np.argsort(tr.costs, kind="stable")[:10])
    # every grid triple is reachable from its distinct rotation
    all_grid = np.concatenate([tr.grid_indices(i) for i in range(tr.n_distinct)])
    assert np.array_equal(np.sort(all_grid), np.arange(512))
    # coarse poses rotate about the memory centroid and land on the scene centroid
    T = tr.coarse_transforms(tr.top_indices)
    assert T.shape == (10, 4, 4)
    moved = T[:, :3, :3] @ tr.centroid_memory + T[:, :3, 3]
    assert np.allclose(moved, tr.centroid_scene)
    assert not tr.costs.flags.writeable


def test_every_icp_iteration_is_recorded_from_its_coarse_start():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.3, -0.4, 1.0]).as_matrix(), [0.0, 0.1, 0.0])
    res = align(memory, memory.transformed(T_true))
    tr = res.trace
    assert len(tr.icp_runs) == AlignConfig().top_k
    for run in tr.icp_runs:
        n = run.n_iterations
        assert run.transforms.shape == (n + 1, 4, 4)
        assert run.fitness.shape == (n + 1,) and run.rmse.shape == (n + 1,)
        start = tr.coarse_transforms(tr.top_indices[run.start : run.start + 1])[0]
        assert np.allclose(run.transforms[0], start, atol=1e-9)
        assert np.all((run.fitness >= 0) & (run.fitness <= 1)) and np.all(run.rmse >= 0)
        assert 0.0 <= run.truncated_error <= 1.0
    chosen = tr.icp_runs[tr.chosen]
    assert chosen.in_gate
    assert np.allclose(res.T_scene_from_memory, chosen.transforms[-1])
    assert res.fitness == pytest.approx(chosen.fitness[-1])
    assert res.rmse == pytest.approx(chosen.rmse[-1])
    assert set(tr.timings_ms) == {"pca", "coarse", "icp"}


def test_the_chosen_run_is_polished_on_more_points_and_the_rest_are_not():
    memory = _object()
    scene = memory.transformed(
        _pose(Rotation.from_euler("xyz", [0.3, 0.6, -1.2]).as_matrix(), [0, 0, 0])
    )
    res = align(memory, scene, AlignConfig(icp_points=64, icp_polish_points=512))
    runs = res.trace.icp_runs
    chosen = runs[res.trace.chosen]
    assert chosen.polish_from is not None and 1 <= chosen.polish_from <= chosen.n_iterations
    assert all(r.polish_from is None for i, r in enumerate(runs) if i != res.trace.chosen)
    # fitness on 64 points moves in steps of 1/64, on 512 points in steps of 1/512
    pre, post = chosen.fitness[: chosen.polish_from], chosen.fitness[chosen.polish_from :]
    assert np.allclose(pre * 64, np.round(pre * 64)) and np.allclose(
        post * 512, np.round(post * 512)
    )
    off = align(memory, scene, AlignConfig(icp_points=64, icp_polish_iterations=0))
    assert all(r.polish_from is None for r in off.trace.icp_runs)


def test_open3d_icp_and_the_batched_numpy_icp_agree():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.5, 0.1, -0.7]).as_matrix(), [0.05, 0, 0])
    scene = memory.transformed(T_true)
    a = align(memory, scene, AlignConfig(icp_backend="numpy"))
    b = align(memory, scene, AlignConfig(icp_backend="open3d"))
    assert len(a.trace.icp_runs) == len(b.trace.icp_runs) == AlignConfig().top_k
    for ra, rb in zip(a.trace.icp_runs, b.trace.icp_runs, strict=True):
        assert ra.n_iterations == rb.n_iterations
        assert np.allclose(ra.transforms, rb.transforms, atol=1e-8)
        assert np.allclose(ra.fitness, rb.fitness) and np.allclose(ra.rmse, rb.rmse, atol=1e-9)
    assert a.trace.chosen == b.trace.chosen
    assert np.allclose(a.T_scene_from_memory, b.T_scene_from_memory, atol=1e-8)


def test_without_icp_the_result_is_the_best_coarse_pose():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.2, 0.2, 0.2]).as_matrix(), [0, 0, 0.1])
    res = align(memory, memory.transformed(T_true), AlignConfig(icp=False))
    assert res.trace.icp_runs == ()
    assert np.allclose(res.T_scene_from_memory, res.trace.T_coarse_best)
    # a 45-degree grid gets within half a step of the truth about each axis, not closer
    assert _rot_err_deg(res.T_scene_from_memory[:3, :3], T_true[:3, :3]) < 40.0


def test_geometry_only_needs_no_features():
    memory = _object()
    bare = FeatureCloud(memory.points)
    T_true = _pose(Rotation.from_euler("xyz", [1.0, 0.5, -0.5]).as_matrix(), [0.1, 0.1, 0.1])
    res = align(bare, bare.transformed(T_true), AlignConfig(use_features=False))
    assert np.all(res.trace.feature_costs == 0.0)
    assert res.trace.pca_explained.size == 0
    assert _rot_err_deg(res.T_scene_from_memory[:3, :3], T_true[:3, :3]) < 2.0


def test_both_directions_and_dissimilarities_align():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [-0.6, 0.9, 0.3]).as_matrix(), [0, 0.2, 0])
    scene = memory.transformed(T_true)
    for cfg in (
        AlignConfig(direction="memory_to_scene"),
        AlignConfig(dissimilarity="sqeuclidean"),
        AlignConfig(icp_select="fitness"),
        AlignConfig(icp_select="cost"),
        AlignConfig(icp_select="gated"),
    ):
        res = align(memory, scene, cfg)
        assert _rot_err_deg(res.T_scene_from_memory[:3, :3], T_true[:3, :3]) < 2.0, cfg


def test_normalisation_gives_the_geometry_term_a_say():
    """Fact (b) of the module docstring: in metres the weighted geometry term spans ~1e-3
    over the grid, nothing against a feature term spanning ~100, so it can never reorder two
    rotations; divided by the scene's RMS radius it spans ~1 -- a tie-breaker of the size the
    paper's 10 : 100 weights ask for."""
    memory = _object()
    scene = memory.transformed(_pose(np.eye(3), [0.1, 0, 0]))
    cfg_m = AlignConfig(normalization="none", icp=False)
    cfg_n = AlignConfig(normalization="scene_rms", icp=False)
    tm, tn = align(memory, scene, cfg_m).trace, align(memory, scene, cfg_n).trace
    geo_m = np.ptp(cfg_m.w_geo * tm.geo_costs)
    geo_n = np.ptp(cfg_n.w_geo * tn.geo_costs)
    feat = np.ptp(cfg_n.w_feat * tn.feature_costs)
    assert np.allclose(tm.feature_costs, tn.feature_costs)  # features do not scale
    assert geo_m < 1e-4 * feat
    assert 0.2 < geo_n < 20.0
    # the same squared distances, in units of the RMS radius
    assert np.allclose(tn.geo_costs, tm.geo_costs / tn.scale**2)
    assert tm.scale == 1.0
    pts = scene.points.astype(np.float64)
    rms = np.sqrt(((pts - pts.mean(0)) ** 2).sum(1).mean())
    assert tn.scale == pytest.approx(rms)
    td = align(memory, scene, AlignConfig(normalization="scene_diameter", icp=False)).trace
    assert td.scale == pytest.approx(np.linalg.norm(pts.max(0) - pts.min(0)))


# ---- the coarse cost, computed independently ------------------------------------------------


def _hand_coarse_costs(
    memory: FeatureCloud, scene: FeatureCloud, R: np.ndarray, cfg: AlignConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's coarse cost of every rotation ``R`` (n, 3, 3), brute force, written from the
    module docstring and nothing else: both clouds centred and divided by the scene's RMS
    radius; a joint, equally weighted PCA of the features to ``pca_dim`` dims; for each query
    point its K nearest points of the other cloud; geometry = mean squared distance over all
    K, features = mean dissimilarity over all K (``1 - cos`` or ``|u - v|^2 / (2 * total PCA
    variance)``). Needs clouds small enough that nothing is subsampled."""
    pm, ps = memory.points.astype(np.float64), scene.points.astype(np.float64)
    assert len(pm) <= cfg.target_points and len(ps) <= cfg.coarse_points
    rms = np.sqrt(((ps - ps.mean(0)) ** 2).sum(1).mean())
    a, b = (pm - pm.mean(0)) / rms, (ps - ps.mean(0)) / rms
    fm, fs = memory.features.astype(np.float64), scene.features.astype(np.float64)
    mean = (fm.mean(0) + fs.mean(0)) / 2
    cov = 0.5 * (fm - mean).T @ (fm - mean) / len(fm) + 0.5 * (fs - mean).T @ (fs - mean) / len(fs)
    evals, evecs = np.linalg.eigh(cov)
    V = evecs[:, np.argsort(evals)[::-1][: cfg.pca_dim]]
    um, us = (fm - mean) @ V, (fs - mean) @ V
    total_var = np.sort(evals)[::-1][: cfg.pca_dim].sum()
    geo, feat = np.empty(len(R)), np.empty(len(R))
    for r, Rr in enumerate(R):
        moved = a @ Rr.T  # memory rotated about its centroid onto the scene centroid
        if cfg.direction == "scene_to_memory":
            q, t, uq, ut = b, moved, us, um
        else:
            q, t, uq, ut = moved, b, um, us
        d2 = ((q[:, None, :] - t[None, :, :]) ** 2).sum(-1)
        nn = np.argsort(d2, axis=1)[:, : cfg.k_neighbors]  # (nq, K)
        geo[r] = np.take_along_axis(d2, nn, axis=1).mean()
        nb = ut[nn]  # (nq, K, pca_dim)
        if cfg.dissimilarity == "cosine":
            cos = np.einsum("nd,nkd->nk", uq, nb) / (
                np.linalg.norm(uq, axis=1)[:, None] * np.linalg.norm(nb, axis=2)
            )
            feat[r] = (1.0 - cos).mean()
        else:
            feat[r] = (((nb - uq[:, None, :]) ** 2).sum(-1) / (2.0 * total_var)).mean()
    return geo, feat


def _random_cloud(n: int, seed: int) -> FeatureCloud:
    """Points and 8-d features drawn independently: no feature is a function of position."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * [0.05, 0.03, 0.02]
    return FeatureCloud(pts, features=rng.normal(size=(n, 8)), feature_model="random")


@pytest.mark.parametrize("direction", ["scene_to_memory", "memory_to_scene"])
@pytest.mark.parametrize("dissimilarity", ["cosine", "sqeuclidean"])
def test_the_coarse_cost_of_every_rotation_matches_a_brute_force_computation(
    direction, dissimilarity
):
    memory, scene = (
        _random_cloud(100, 1),
        _random_cloud(100, 2).transformed(_pose(np.eye(3), [0.3, -0.2, 0.1])),
    )
    cfg = AlignConfig(direction=direction, dissimilarity=dissimilarity, icp=False)
    tr = align(memory, scene, cfg).trace
    assert tr.n_query_coarse == 100 and tr.n_target_coarse == 100  # nothing subsampled
    geo, feat = _hand_coarse_costs(memory, scene, tr.rotations, cfg)
    np.testing.assert_allclose(tr.geo_costs, geo, rtol=1e-9)
    np.testing.assert_allclose(tr.feature_costs, feat, rtol=1e-4)  # float32 PCA projection
    np.testing.assert_allclose(tr.costs, 10.0 * geo + 100.0 * feat, rtol=1e-4)
    # and the cost really has both terms: neither is negligible against the other here
    assert np.ptp(10.0 * geo) > 0.05 * np.ptp(100.0 * feat) > 0


# ---- features that disagree with geometry -----------------------------------------------------

_HALF = np.array([0.05, 0.03, 0.015])
_D2 = {  # the rotations that map a box onto itself
    "identity": np.diag([1.0, 1.0, 1.0]),
    "x180": np.diag([1.0, -1.0, -1.0]),
    "y180": np.diag([-1.0, 1.0, -1.0]),
    "z180": np.diag([-1.0, -1.0, 1.0]),
}
_LABELS = np.random.default_rng(5).normal(size=(4, 8))


def _box_surface(n: int, seed: int) -> np.ndarray:
    """``n`` points uniform on the surface of a 10 x 6 x 3 cm box centred at the origin."""
    rng = np.random.default_rng(seed)
    areas = np.array([_HALF[1] * _HALF[2], _HALF[0] * _HALF[2], _HALF[0] * _HALF[1]])
    axis = rng.choice(3, size=n, p=areas / areas.sum())
    pts = rng.uniform(-1.0, 1.0, size=(n, 3))
    pts[np.arange(n), axis] = rng.choice([-1.0, 1.0], size=n)
    return pts * _HALF


def _quadrant_features(pts: np.ndarray, seed: int) -> np.ndarray:
    """One 8-d feature per quadrant of (sign x, sign y), plus a little noise: every symmetry
    of the box except the identity moves every point into another quadrant."""
    q = (pts[:, 0] > 0).astype(int) * 2 + (pts[:, 1] > 0).astype(int)
    return _LABELS[q] + np.random.default_rng(seed).normal(scale=0.05, size=(len(pts), 8))


def _symmetric_box_memory(labelling: np.ndarray) -> FeatureCloud:
    """A box whose POINT SET is exactly symmetric under the four rotations of ``_D2`` (each
    point comes with its three images), so geometry cannot tell those poses apart at all;
    features: those of the box's quadrants after the symmetry ``labelling``."""
    half = _box_surface(300, seed=3)
    pts = np.concatenate([half @ g.T for g in _D2.values()])
    return FeatureCloud(pts, features=_quadrant_features(pts @ labelling.T, 4), feature_model="q")


def test_features_pick_the_pose_among_geometrically_identical_ones_geometry_alone_cannot():
    """The box looks the same in four poses; only the features say which one is right. For
    each of the four labellings of the memory, GRIM finds ITS pose (true pose composed with
    the labelling's symmetry); the geometry-only ablation gives one pose whatever the
    labelling, so it is right for at most one of them."""
    scene_local = _box_surface(1200, seed=7)  # another sampling of the same box
    T_true = off_grid_pose(11, max_shift=0.2)
    scene = FeatureCloud(
        scene_local, features=_quadrant_features(scene_local, 8), feature_model="q"
    ).transformed(T_true)
    grim_right, geo_right = 0, 0
    for name, g in _D2.items():
        memory = _symmetric_box_memory(g)
        want = T_true @ _pose(g, [0, 0, 0])
        for cfg, use in ((AlignConfig(), "grim"), (AlignConfig(use_features=False), "geo")):
            T = align(memory, scene, cfg).T_scene_from_memory
            dt, ang = grasp_error(T, want)
            ok = dt < 0.003 and ang < 2.0
            if use == "grim":
                assert ok, f"{name}: GRIM is {dt * 100:.1f} cm / {ang:.1f} deg off"
                grim_right += 1
            else:
                # geometry alone still fits the box: it lands on one of the four poses
                fits = min(grasp_error(T, T_true @ _pose(h, [0, 0, 0]))[1] for h in _D2.values())
                assert fits < 2.0, f"{name}: geometry-only does not even fit the box"
                geo_right += ok
    assert grim_right == 4 and geo_right <= 1


def test_the_same_seed_gives_the_same_alignment():
    memory = _object()
    scene = memory.transformed(
        _pose(Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix(), [0, 0, 0])
    )
    a, b = align(memory, scene), align(memory, scene)
    assert np.array_equal(a.T_scene_from_memory, b.T_scene_from_memory)
    assert np.array_equal(a.trace.costs, b.trace.costs)


# ---- bad input -------------------------------------------------------------------------------


# ---- the translation search ------------------------------------------------------------------


def test_without_the_translation_search_every_start_sits_on_the_centroids():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix(), [0.1, 0, 0])
    tr = align(memory, memory.transformed(T_true), AlignConfig(translation_search=0)).trace
    assert np.array_equal(tr.offsets, np.zeros((1, 3))) and tr.zero_offset == 0
    assert tr.searched_indices.shape == (0,) and tr.offset_costs.shape == (0, 1)
    assert np.array_equal(tr.top_offsets, np.zeros((AlignConfig().top_k, 3)))
    assert np.array_equal(tr.top_costs, tr.costs[tr.top_indices])
    assert np.allclose(tr.start_transforms(), tr.coarse_transforms(tr.top_indices))


def test_the_translation_search_scores_each_cheap_rotation_at_every_offset():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix(), [0.1, 0, 0])
    scene = memory.transformed(T_true)
    # every coarse query point in the offset search too, so its zero column is the centroid cost
    points = AlignConfig().coarse_points
    cfg = AlignConfig(
        top_k=10,
        translation_search=1,
        translation_step=0.5,
        translation_rotations=20,
        translation_points=points,
    )
    tr = align(memory, scene, cfg).trace
    # the 208 rotations about the centroids are scored as before (the studio steps through them)
    plain = align(memory, scene, AlignConfig()).trace
    assert np.array_equal(tr.costs, plain.costs) and tr.n_distinct == 208
    # 27 offsets along the scene's principal axes, 0.5 scene RMS radii apart, zero in the middle
    assert tr.offsets.shape == (27, 3) and np.array_equal(tr.offsets[tr.zero_offset], np.zeros(3))
    p = scene.points - scene.points.mean(axis=0)
    rms = np.sqrt((p**2).sum(axis=1).mean())
    axes = np.linalg.eigh(np.cov(p.T))[1][:, ::-1]
    coords = tr.offsets @ axes / (0.5 * rms)
    assert np.allclose(coords, np.round(coords), atol=1e-6)
    assert {tuple(c) for c in np.round(coords).astype(int)} == {
        (i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
    }
    # the 20 cheapest rotations were searched; the zero column is their centroid cost
    assert np.array_equal(tr.searched_indices, np.argsort(tr.costs, kind="stable")[:20])
    assert tr.offset_costs.shape == (20, 27)
    assert np.allclose(tr.offset_costs[:, tr.zero_offset], tr.costs[tr.searched_indices])
    # the top 10: distinct rotations, each at its cheapest offset, cheapest first
    assert len(set(tr.top_indices.tolist())) == 10
    row = {int(r): m for m, r in enumerate(tr.searched_indices)}
    best = tr.offset_costs.min(axis=1)
    for i, r in enumerate(tr.top_indices):
        m = row[int(r)]
        assert tr.top_costs[i] == pytest.approx(best[m])
        o = int(np.argmin(tr.offset_costs[m]))
        assert np.allclose(tr.top_offsets[i], tr.offsets[o])
    assert np.all(np.diff(tr.top_costs) >= 0)
    assert np.array_equal(np.sort(tr.top_costs), np.sort(best)[:10])
    # ICP starts from those poses: the rotation about the memory centroid, moved by the offset
    starts = tr.start_transforms()
    for run in tr.icp_runs:
        assert np.allclose(run.transforms[0], starts[run.start], atol=1e-9)
    moved = np.einsum("nij,j->ni", starts[:, :3, :3], tr.centroid_memory) + starts[:, :3, 3]
    assert np.allclose(moved, tr.centroid_scene + tr.top_offsets)
    assert not tr.offset_costs.flags.writeable


def test_the_translation_search_without_icp_returns_the_best_pose_with_its_offset():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.2, 0.2, 0.2]).as_matrix(), [0, 0, 0.1])
    res = align(memory, memory.transformed(T_true), AlignConfig(icp=False, translation_search=1))
    assert np.allclose(res.T_scene_from_memory, res.trace.T_coarse_best)
    moved = res.T_scene_from_memory[:3, :3] @ res.trace.centroid_memory
    assert np.allclose(
        moved + res.T_scene_from_memory[:3, 3],
        res.trace.centroid_scene + res.trace.top_offsets[0],
    )


def test_a_real_crop_far_off_the_full_clouds_centroid_is_found_only_with_the_translation_search(
    shared_data,
):
    """The real TaskGrasp demo tongs; the scene keeps the 60 % of the points furthest along the
    long axis, so its centroid is 0.95 of its RMS radii from the full cloud's. About the two
    centroids the best start is a 178-deg flip that ICP cannot leave (6.6 cm off); the offsets
    along the scene's long axis find the pose."""
    from grim.io import load_cloud

    full = load_cloud(shared_data / "taskgrasp" / "demo_objects" / "tongs" / "fused_pc.npy")
    idx = np.random.default_rng(0).choice(len(full), min(4000, len(full)), replace=False)
    full = full.subset(np.sort(idx))
    c = full.points.mean(axis=0)
    long_axis = np.linalg.eigh(np.cov((full.points - c).T))[1][:, -1]
    s = (full.points - c) @ long_axis
    crop = full.subset(s >= np.quantile(s, 0.4))
    rms = np.sqrt(((crop.points - crop.points.mean(axis=0)) ** 2).sum(axis=1).mean())
    assert np.linalg.norm(crop.points.mean(axis=0) - c) > 0.8 * rms
    T_true = _pose(Rotation.from_euler("xyz", [0.5, -0.9, 2.2]).as_matrix(), [0.1, -0.05, 0.2])
    scene = crop.transformed(T_true)

    def errors(cfg: AlignConfig) -> tuple[float, float]:
        T = align(full, scene, cfg).T_scene_from_memory
        moved = T[:3, :3] @ c + T[:3, 3]
        return _rot_err_deg(T[:3, :3], T_true[:3, :3]), float(
            np.linalg.norm(moved - (T_true[:3, :3] @ c + T_true[:3, 3]))
        )

    rot0, trans0 = errors(AlignConfig(use_features=False))
    rot1, trans1 = errors(AlignConfig(use_features=False, translation_search=1))
    assert not (rot0 < 10.0 and trans0 < 0.01)  # about the centroids: lost
    assert rot1 < 10.0 and trans1 < 0.01


def test_fewer_points_than_k_is_refused():
    memory = _object()
    tiny = FeatureCloud(memory.points[:2], features=memory.features[:2], feature_model="synthetic")
    with pytest.raises(InputError, match="at least 3"):
        align(memory, tiny)
    with pytest.raises(InputError, match="at least 5"):
        align(tiny, memory, AlignConfig(k_neighbors=5))


def test_nan_points_never_reach_the_alignment():
    pts = np.zeros((10, 3))
    pts[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        FeatureCloud(pts)


def test_an_empty_cloud_is_refused():
    with pytest.raises(InputError, match="at least 1 rows"):
        FeatureCloud(np.zeros((0, 3)))


def test_feature_dimension_and_model_mismatches_are_refused():
    memory = _object()
    other_dim = FeatureCloud(
        memory.points, features=memory.features[:, :8], feature_model="synthetic"
    )
    with pytest.raises(FeatureMismatchError, match="dimension 16.*8"):
        align(memory, other_dim)
    other_model = _object(model="another-backbone")
    with pytest.raises(FeatureMismatchError, match="another-backbone"):
        align(memory, other_model)


def test_a_cloud_without_features_needs_geometry_only():
    memory = _object()
    with pytest.raises(InputError, match="use_features=False"):
        align(memory, FeatureCloud(memory.points))


def test_a_scene_of_one_repeated_point_is_refused():
    memory = _object()
    same = FeatureCloud(np.ones((20, 3)), features=np.ones((20, 16)), feature_model="synthetic")
    with pytest.raises(InputError, match="coincide"):
        align(memory, same)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"top_k": 0}, "top_k"),
        ({"normalization": "metres"}, "scene_rms, scene_diameter, none"),
        ({"icp_backend": "pcl"}, "numpy, open3d"),
        ({"icp_select": "best"}, "truncated, gated, cost, fitness"),
        ({"memory_scale": "fit"}, "extent, none"),
        ({"memory_scale_ratio": 0.9}, "memory_scale_ratio"),
        ({"icp_tie": -0.1}, "icp_tie"),
        ({"icp_select_points": 0}, "icp_select_points"),
        ({"w_feat": -1.0}, "w_feat"),
        ({"icp_max_distance": 0.0}, "icp_max_distance"),
        ({"direction": "both"}, "scene_to_memory, memory_to_scene"),
        ({"translation_search": -1}, "translation_search"),
        ({"translation_step": 0.0}, "translation_step"),
        ({"translation_rotations": 0}, "translation_rotations"),
        ({"translation_points": 0}, "translation_points"),
    ],
)
def test_bad_config_values_are_refused_with_the_choices(kwargs, match):
    with pytest.raises(InputError, match=match):
        AlignConfig(**kwargs)


def test_align_needs_feature_clouds_and_a_config():
    memory = _object()
    with pytest.raises(InputError, match="FeatureCloud"):
        align(memory.points, memory)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="AlignConfig"):
        align(memory, memory, {"top_k": 3})  # type: ignore[arg-type]


def test_config_is_a_frozen_record():
    cfg = AlignConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.top_k = 3  # type: ignore[misc]


# ---- the run selection and the memory scale --------------------------------------------------


def test_truncated_selection_takes_the_best_fit_and_features_only_among_its_near_equals():
    """``"truncated"``: the lowest truncated error wins; runs within ``icp_tie`` of it are
    equals and the cheapest joint cost among them wins. The ``"gated"`` selection's wide gate
    hands the choice to the feature cost, which on cross-instance views is nearly flat."""
    from grim.align.icp import _select_run

    costs = np.array([1.0, 5.0, 2.0])
    truncated = np.array([0.21, 0.20, 0.2015])
    fitness, rmse = np.ones(3), np.ones(3)

    def pick(**kw: object) -> int:
        cfg = AlignConfig(**kw)  # type: ignore[arg-type]
        in_gate = truncated <= truncated.min() * (1.0 + cfg.icp_gate) + 1e-12
        return _select_run(costs, truncated, in_gate, fitness, rmse, cfg)

    assert pick() == 2  # 0.2015 is within 1 % of 0.20 and cheaper; 0.21 is not an equal
    assert pick(icp_tie=0.0) == 1
    assert pick(icp_select="gated") == 0  # the 10 % gate lets the cheapest (worse fit) win
    assert pick(use_features=False) == 1


def test_the_truncated_selection_measures_every_run_on_more_points():
    memory = _object()
    T_true = _pose(Rotation.from_euler("xyz", [0.3, -0.4, 1.0]).as_matrix(), [0.0, 0.1, 0.0])
    tr = align(memory, memory.transformed(T_true)).trace
    errors = np.array([r.truncated_error for r in tr.icp_runs])
    assert tr.icp_runs[tr.chosen].truncated_error <= errors.min() * 1.01 + 1e-12
    assert _rot_err_deg(tr.icp_runs[tr.chosen].transforms[-1][:3, :3], T_true[:3, :3]) < 2.0


def test_a_memory_twice_the_scene_objects_size_is_scaled_onto_it():
    """No rigid pose fits a memory instance of twice the size; ``memory_scale="extent"`` scales
    it by the ratio of the spreads, and the scaled memory (points and grasp) lands on the
    scene. ``"none"`` is the paper's rigid alignment."""
    scene_object = _object()
    big = dataclasses.replace(scene_object, points=scene_object.points * 2.0)
    T_true = _pose(Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix(), [0.1, 0, 0])
    scene = scene_object.transformed(T_true)
    res = align(big, scene)
    assert res.memory_scale == pytest.approx(0.5, rel=0.02)
    moved = res.memory_points_in_scene(big.points)
    assert np.sqrt(((moved - scene.points) ** 2).sum(axis=1).mean()) < 0.003
    grasp_pose = _pose(np.eye(3), [0.08, 0.0, 0.0])  # in the big memory's frame
    expected = T_true @ _pose(np.eye(3), [0.04, 0.0, 0.0])
    got = res.T_scene_from_memory @ res.memory_grasp_pose(grasp_pose)
    assert np.linalg.norm(got[:3, 3] - expected[:3, 3]) < 0.003
    assert _rot_err_deg(got[:3, :3], expected[:3, :3]) < 2.0
    # a correction made in the scene goes back to the entry's own (big) frame exactly
    np.testing.assert_allclose(res.scene_pose_in_memory(got), grasp_pose, atol=1e-9)
    rigid = align(big, scene, AlignConfig(memory_scale="none"))
    assert rigid.memory_scale == 1.0
    assert np.array_equal(
        rigid.memory_points_in_scene(big.points)[:, 0],
        (
            big.points.astype(np.float64) @ rigid.T_scene_from_memory[:3, :3].T
            + rigid.T_scene_from_memory[:3, 3]
        )[:, 0],
    )


def test_a_size_difference_within_the_ratio_is_never_scaled():
    scene_object = _object()
    bigger = dataclasses.replace(scene_object, points=scene_object.points * 1.3)
    res = align(bigger, scene_object)
    assert res.memory_scale == 1.0
