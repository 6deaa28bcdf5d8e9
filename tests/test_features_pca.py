"""Joint PCA: correct components, a sign convention that makes colours repeatable, one scale."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grim.errors import FeatureMismatchError, InputError
from grim.features.pca import PCABasis, joint_pca, pca_colors


def _skewed(rng: np.random.Generator, n: int, d: int, scales: np.ndarray) -> np.ndarray:
    """Skewed (exponential) sources mixed by a fixed random rotation."""
    src = rng.exponential(size=(n, d)) * scales
    Q, _ = np.linalg.qr(np.random.default_rng(123).normal(size=(d, d)))
    return src @ Q.T + 5.0


def test_components_are_the_top_eigenvectors_of_the_pooled_covariance(rng):
    a = _skewed(rng, 3000, 12, np.geomspace(4, 0.1, 12))
    b = _skewed(rng, 3000, 12, np.geomspace(4, 0.1, 12))
    a_k, b_k, basis = joint_pca(a, b, 4)
    assert isinstance(basis, PCABasis) and basis.k == 4 and basis.dim == 12
    assert a_k.shape == (3000, 4) and b_k.shape == (3000, 4) and a_k.dtype == np.float32
    both = np.concatenate([a, b])
    evals, evecs = np.linalg.eigh(np.cov(both.T, bias=True))
    top = evecs[:, ::-1][:, :4].T
    np.testing.assert_allclose(np.abs(np.sum(top * basis.components, axis=1)), 1.0, atol=1e-4)
    np.testing.assert_allclose(basis.explained_variance, evals[::-1][:4], rtol=1e-3)
    assert np.all(np.diff(basis.explained_variance) <= 0)
    np.testing.assert_allclose(basis.components @ basis.components.T, np.eye(4), atol=1e-6)


def test_the_two_sets_weigh_equally_whatever_their_sizes(rng):
    a = rng.normal(size=(4000, 3)) * [3.0, 1.0, 0.2]  # long along x
    b = rng.normal(size=(400, 3)) * [0.2, 1.0, 4.0]  # longer along z, ten times fewer points
    _, _, basis = joint_pca(a, b, 1)
    # point-weighted pooling would give x variance 8.2 vs z 1.5 and pick x; equal weights give
    # x 4.5 vs z 8.0 and pick z
    assert abs(basis.components[0, 2]) > 0.99


def test_sign_convention_gives_positive_skew_and_ignores_the_order_of_sets_and_points(rng):
    a = _skewed(rng, 2000, 16, np.geomspace(3, 0.2, 16))
    b = _skewed(rng, 1500, 16, np.geomspace(3, 0.2, 16))
    a_k, b_k, basis = joint_pca(a, b, 4)
    proj = np.concatenate([a_k, b_k]) - np.concatenate([a_k, b_k]).mean(0)
    assert np.all((proj**3).mean(axis=0) > 0)
    perm_a, perm_b = rng.permutation(len(a)), rng.permutation(len(b))
    b2, a2, basis2 = joint_pca(b[perm_b], a[perm_a], 4)
    np.testing.assert_allclose(basis2.components, basis.components, atol=1e-5)
    np.testing.assert_allclose(a2, a_k[perm_a], atol=1e-4)
    np.testing.assert_allclose(b2, b_k[perm_b], atol=1e-4)


def test_the_same_part_of_two_objects_gets_the_same_colour(rng):
    """Object B = object A resampled (another point count and order, sensor noise): the
    colours of corresponding points agree, and agree again when B is paired with itself."""
    n, d = 3000, 32
    parts = rng.integers(0, 4, n)  # four parts, each with its own feature centre
    centres = rng.normal(size=(4, d)) * 3.0
    a = centres[parts] + rng.normal(scale=0.3, size=(n, d))
    pick = rng.choice(n, 2000, replace=False)
    b = centres[parts[pick]] + rng.normal(scale=0.3, size=(2000, d))
    a3, b3, _ = joint_pca(a, b, 3)
    ca, cb = pca_colors(a3, b3)
    for p in range(4):
        mean_a = ca[parts == p].astype(float).mean(0)
        mean_b = cb[parts[pick] == p].astype(float).mean(0)
        assert np.abs(mean_a - mean_b).max() < 20, (p, mean_a, mean_b)
    # a second run on fresh noise colours the same parts the same way
    a_again = centres[parts] + rng.normal(scale=0.3, size=(n, d))
    a3b, b3b, _ = joint_pca(a_again, b, 3)
    cab, _ = pca_colors(a3b, b3b)
    for p in range(4):
        diff = ca[parts == p].astype(float).mean(0) - cab[parts == p].astype(float).mean(0)
        assert np.abs(diff).max() < 20


def test_single_set_and_k_equal_to_d(rng):
    a = rng.normal(size=(100, 3)) * [3, 2, 1]
    a_k, b_k, basis = joint_pca(a, None, 3)
    assert b_k is None and a_k.shape == (100, 3)
    back = a_k.astype(np.float64) @ basis.components + basis.mean  # full basis reconstructs
    np.testing.assert_allclose(back, a, atol=1e-4)
    np.testing.assert_allclose(basis.explained_ratio.sum(), 1.0, atol=1e-6)


def test_randomized_path_for_wide_features_matches_the_exact_one(rng, monkeypatch):
    import grim.features.pca as pca_mod

    d = 600
    scales = np.concatenate([[6.0, 5.0, 4.0, 3.0], 0.5 * np.geomspace(1, 0.01, d - 4)])
    a = _skewed(rng, 1500, d, scales).astype(np.float32)
    b = _skewed(rng, 1200, d, scales).astype(np.float32)
    a_r, b_r, fast = joint_pca(a, b, 4)
    monkeypatch.setattr(pca_mod, "_EXACT_MAX_DIM", 10_000)
    a_e, b_e, exact = joint_pca(a, b, 4)
    np.testing.assert_allclose(
        np.abs(np.sum(fast.components * exact.components, 1)), 1.0, atol=1e-3
    )
    np.testing.assert_allclose(fast.explained_variance, exact.explained_variance, rtol=1e-3)
    np.testing.assert_allclose(a_r, a_e, atol=2e-2 * float(np.abs(a_e).max()))
    # deterministic: a second call is identical
    np.testing.assert_array_equal(joint_pca(a, b, 4)[0], joint_pca(a, b, 4)[0])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(8, 60), d=st.integers(2, 8))
def test_projections_do_not_depend_on_point_order(seed, n, d):
    r = np.random.default_rng(seed)
    a = r.exponential(size=(n, d)) * r.uniform(0.1, 3, d)
    perm = r.permutation(n)
    k = min(3, d)
    a_k, _, basis = joint_pca(a, None, k)
    a_p, _, basis_p = joint_pca(a[perm], None, k)
    np.testing.assert_allclose(
        np.abs(basis.components @ basis_p.components.T).diagonal(), 1, atol=1e-3
    )
    # where the convention decides the sign (clear skew), it decides it the same way
    np.testing.assert_allclose(a_p, a_k[perm], atol=1e-3 * (1 + float(np.abs(a_k).max())))


def test_pca_colors_share_one_robust_scale(rng):
    a = rng.normal(size=(1000, 3))
    b = a + 10.0  # the same shape, shifted: on a shared scale b is brighter
    ca, cb = pca_colors(a, b)
    assert ca.dtype == np.uint8 and ca.shape == (1000, 3)
    assert np.all(cb.astype(int).mean(0) > ca.astype(int).mean(0) + 100)
    same_a, same_b = pca_colors(a, a.copy())
    np.testing.assert_array_equal(same_a, same_b)
    # a few wild outliers do not squash everyone else into one colour
    c = a.copy()
    c[:5] = 1e6
    cc, _ = pca_colors(c)
    assert cc[5:].astype(float).std(0).min() > 40
    assert np.all(cc[:5] == 255)


def test_bad_inputs_are_refused_with_clear_messages(rng):
    a = rng.normal(size=(10, 4))
    with pytest.raises(FeatureMismatchError, match="dimensions differ"):
        joint_pca(a, rng.normal(size=(10, 5)), 2)
    for k in (0, 5, 2.5, True):
        with pytest.raises(InputError, match="k: must be an integer in 1..4"):
            joint_pca(a, None, k)
    with pytest.raises(InputError, match="non-finite"):
        joint_pca(np.full((3, 4), np.nan), None, 2)
    with pytest.raises(InputError, match="shape"):
        pca_colors(rng.normal(size=(10, 4)))
    with pytest.raises(InputError, match="percentile"):
        pca_colors(rng.normal(size=(10, 3)), percentile=60)
