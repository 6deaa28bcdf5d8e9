"""grim.transfer: G_S = T · G_M and the re-ranking of candidates against it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from grim.candidates import candidates_from_poses
from grim.errors import InputError
from grim.transfer import SCORE_FIELDS, RankedGrasps, rerank, transfer_grasp
from grim.types import Grasp, GraspSet

# ---- helpers ----------------------------------------------------------------------------------


def pose(rotvec: np.ndarray | list[float], t: np.ndarray | list[float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = t
    return out


def random_set(n: int, seed: int, spread: float = 0.05) -> GraspSet:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=spread, size=(n, 3))
    return GraspSet.from_poses(poses, rng.uniform(0.01, 0.08, n))


seeds = st.integers(min_value=0, max_value=2**32 - 1)
quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-3
)
coords = st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3)
widths = st.floats(0.0, 0.08, allow_nan=False)


def grasp_from(q: list[float], t: list[float], w: float) -> Grasp:
    p = np.eye(4)
    p[:3, :3] = Rotation.from_quat(q).as_matrix()
    p[:3, 3] = t
    return Grasp(p, w)


# ---- transfer ---------------------------------------------------------------------------------


def test_transfer_is_the_transform_applied_on_the_left():
    g_m = Grasp(pose([0.0, 0.0, 0.0], [0.1, 0.0, 0.0]), 0.05)
    T = pose([0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.2])  # 90° about z, then up 0.2
    g_s = transfer_grasp(g_m, T)
    np.testing.assert_allclose(g_s.pose[:3, 3], [0.0, 0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(g_s.pose[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)  # approach x -> y
    np.testing.assert_allclose(g_s.pose, T @ g_m.pose)
    assert g_s.width == 0.05


@settings(max_examples=60, deadline=None)
@given(quats, coords, widths)
def test_identity_transfer_leaves_a_grasp_unchanged(q, t, w):
    g = grasp_from(q, t, w)
    same = transfer_grasp(g, np.eye(4))
    np.testing.assert_array_equal(same.pose, g.pose)
    assert same.width == g.width


@settings(max_examples=60, deadline=None)
@given(quats, coords, quats, coords)
def test_transfer_there_and_back_returns_the_grasp(q, t, q2, t2):
    g = grasp_from(q, t, 0.04)
    T = grasp_from(q2, t2, 0.0).pose
    back = transfer_grasp(transfer_grasp(g, T), np.linalg.inv(T))
    np.testing.assert_allclose(back.pose, g.pose, atol=1e-9)


@pytest.mark.parametrize(
    ("T", "match"),
    [
        (np.eye(3), r"\(4, 4\)"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "rotation"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.r_[np.eye(4)[:3], [[0.0, 0.0, 1.0, 1.0]]], "last row"),
    ],
)
def test_a_bad_transform_is_refused_with_its_name(T, match):
    g = Grasp(np.eye(4))
    with pytest.raises(InputError, match="T_scene_from_memory") as err:
        transfer_grasp(g, T)
    assert err.match(match)


def test_transfer_needs_a_grasp():
    with pytest.raises(InputError, match="Grasp"):
        transfer_grasp(np.eye(4), np.eye(4))  # type: ignore[arg-type]


# ---- rerank: known answers --------------------------------------------------------------------


def test_scores_follow_the_paper_formula():
    target = Grasp(pose([0, 0, 0], [0, 0, 0]))
    same = pose([0, 0, 0], [0, 0, 0])
    flipped_2cm = pose([0, 0, math.pi], [0.02, 0, 0])  # approach -x, 2 cm away
    side_1cm = pose([0, 0, math.pi / 2], [0, 0.01, 0])  # approach +y, 1 cm away
    cands = GraspSet.from_poses(np.stack([flipped_2cm, side_1cm, same]))
    r = rerank(target, cands)
    np.testing.assert_array_equal(r.order, [2, 1, 0])
    np.testing.assert_allclose(r.s_orientation, [1.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(r.s_position, [1.0, math.exp(-0.125), math.exp(-0.5)])
    np.testing.assert_allclose(r.s_task, r.s_orientation + r.s_position)
    np.testing.assert_allclose(r.s_final, 0.95 * r.s_task)
    assert r.s_geo is None and r.w_geo == 0.0 and r.w_task == 0.95 and r.sigma == 0.02
    assert r.best_index == 2
    np.testing.assert_array_equal(r.best.pose, same)


def test_s_geo_is_weighted_in_when_present():
    target = Grasp(np.eye(4))
    poses = np.stack([pose([0, 0, 0], [0.001, 0, 0]), pose([0, 0, 0], [0, 0.001, 0])])
    # equal task scores; geometry decides
    cands = candidates_from_poses(poses, scores=[0.2, 0.9])
    r = rerank(target, cands)
    assert r.w_geo == 0.05
    np.testing.assert_array_equal(r.order, [1, 0])
    np.testing.assert_allclose(r.s_geo, [0.9, 0.2])
    np.testing.assert_allclose(r.s_final, 0.95 * r.s_task + 0.05 * r.s_geo)
    # custom weights and bandwidth
    r2 = rerank(target, cands, sigma=0.5, w_task=1.0, w_geo=2.0)
    np.testing.assert_allclose(r2.s_final, r2.s_task + 2.0 * r2.s_geo)
    assert r2.sigma == 0.5


def test_without_s_geo_w_geo_is_zero_even_if_asked():
    r = rerank(Grasp(np.eye(4)), random_set(5, 0), w_geo=0.7)
    assert r.w_geo == 0.0 and r.s_geo is None
    np.testing.assert_allclose(r.s_final, 0.95 * r.s_task)


def test_ranked_candidates_carry_their_scores_and_fields():
    base = random_set(6, 1)
    cands = base.with_fields(s_geo=np.linspace(0, 1, 6), height=np.arange(6.0))
    r = rerank(Grasp(np.eye(4)), cands)
    assert len(r) == 6 and not r.is_empty
    for name in SCORE_FIELDS:
        np.testing.assert_array_equal(r.candidates.fields[name], getattr(r, name))
    np.testing.assert_array_equal(r.candidates.fields["height"], np.arange(6.0)[r.order])
    np.testing.assert_array_equal(r.candidates.translations, base.translations[r.order])
    assert np.all(np.diff(r.s_final) <= 0)


def test_zero_candidates_give_an_empty_result_not_an_error():
    r = rerank(Grasp(np.eye(4)), GraspSet.empty())
    assert r.is_empty and len(r) == 0
    assert r.best is None and r.best_index is None
    assert r.s_final.shape == (0,) and r.order.shape == (0,)


def test_result_arrays_are_read_only():
    r = rerank(Grasp(np.eye(4)), random_set(4, 2))
    for name in ("order", "s_orientation", "s_position", "s_task", "s_final"):
        with pytest.raises(ValueError):
            getattr(r, name)[0] = 0
    assert isinstance(r, RankedGrasps)


def test_ties_are_broken_by_the_candidates_own_pose():
    target = Grasp(np.eye(4))
    # mirror images about the target: identical scores
    a = pose([0, 0, 0], [0.01, 0, 0])
    b = pose([0, 0, 0], [-0.01, 0, 0])
    r_ab = rerank(target, GraspSet.from_poses(np.stack([a, b])))
    r_ba = rerank(target, GraspSet.from_poses(np.stack([b, a])))
    assert r_ab.s_final[0] == r_ab.s_final[1]
    np.testing.assert_array_equal(r_ab.candidates.poses(), r_ba.candidates.poses())


def test_equal_final_scores_are_ordered_by_the_task_score_first():
    """A aligns with the transferred approach (s_task 1), B is perpendicular but has the
    higher s_geo: equal s_final (0.5 each, exactly). The higher s_task must win, in either
    input order, although B's own pose would sort first."""
    target = Grasp(np.eye(4))
    a = pose([0, 0, 0], [1.0, 0, 0])  # 1 m away: s_position is exactly 0 for both
    b = a.copy()
    b[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # exactly 90 deg about z
    for poses, geo in ((np.stack([a, b]), [0.0, 1.0]), (np.stack([b, a]), [1.0, 0.0])):
        cands = GraspSet.from_poses(poses).with_fields(s_geo=np.array(geo))
        r = rerank(target, cands, w_task=0.5, w_geo=0.5)
        assert r.s_final[0] == r.s_final[1] == 0.5
        np.testing.assert_array_equal(r.s_task, [1.0, 0.0])
        np.testing.assert_array_equal(r.candidates.poses()[0], a)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": -0.02}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"w_task": -1.0}, "w_task"),
        ({"w_geo": float("inf")}, "w_geo"),
        ({"w_task": "0.95"}, "w_task"),
    ],
)
def test_bad_rerank_parameters_are_refused(kwargs, match):
    cands = candidates_from_poses(np.eye(4), scores=[0.5])
    with pytest.raises(InputError, match=match):
        rerank(Grasp(np.eye(4)), cands, **kwargs)


def test_rerank_needs_a_grasp_and_a_grasp_set():
    with pytest.raises(InputError, match="transferred"):
        rerank(np.eye(4), random_set(2, 0))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="candidates"):
        rerank(Grasp(np.eye(4)), np.eye(4)[None])  # type: ignore[arg-type]


# ---- rerank: properties -----------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(1, 40), st.booleans())
def test_scores_are_invariant_to_candidate_order(seed, n, with_geo):
    rng = np.random.default_rng(seed)
    cands = random_set(n, seed)
    if with_geo:
        cands = cands.with_fields(s_geo=rng.uniform(0, 1, n))
    target = Grasp(random_set(1, seed + 1).poses()[0])
    perm = rng.permutation(n)
    r = rerank(target, cands)
    r_perm = rerank(target, cands.take(perm))
    np.testing.assert_array_equal(r.s_final, r_perm.s_final)
    np.testing.assert_array_equal(r.s_task, r_perm.s_task)
    np.testing.assert_array_equal(r.candidates.poses(), r_perm.candidates.poses())
    # order maps back to the same candidates
    np.testing.assert_array_equal(perm[r_perm.order], r.order)


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(0, 30), st.booleans())
def test_the_transferred_grasp_wins_when_it_is_a_candidate(seed, n, with_geo):
    rng = np.random.default_rng(seed)
    target = Grasp(random_set(1, seed, spread=0.03).poses()[0], 0.05)
    others = random_set(n, seed + 1, spread=0.03)
    cands = GraspSet(
        np.concatenate([others.rotations, target.pose[None, :3, :3]]),
        np.concatenate([others.translations, target.pose[None, :3, 3]]),
        np.r_[others.widths, target.width],
    )
    k = int(rng.integers(0, n + 1))  # put it anywhere
    order = np.r_[np.arange(k), n, np.arange(k, n)]
    cands = cands.take(order)
    if with_geo:  # the transferred grasp is also geometrically the best
        geo = rng.uniform(0, 0.99, n + 1)
        geo[k] = 1.0
        cands = cands.with_fields(s_geo=geo)
    r = rerank(target, cands)
    assert r.best_index == k
    np.testing.assert_array_equal(r.best.pose, target.pose)
    assert r.s_task[0] == pytest.approx(2.0, abs=1e-12)
