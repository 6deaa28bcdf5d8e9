"""Joint PCA of two feature sets, and PCA colours on one shared scale.

GRIM reduces the per-point features of the memory object and the new object with ONE PCA fitted
on both (4 components for alignment, 3 for colouring in the studio), so that a component means
the same thing on both objects.

Fitting: the two sets get equal weight whatever their point counts (the mean is the average of
the two means, the covariance the average of the two covariances about that mean), so a dense
scan does not drown a sparse one. The basis comes from ``eigh`` of the ``D x D`` covariance for
``D <= 256`` (exact), and from randomized subspace iteration (oversampling 16, 6 power
iterations, fixed seed) above that, which costs ``O(N D k)`` instead of ``O(N D^2)``; both are
deterministic.

Sign convention: an eigenvector's sign is arbitrary, so each component is flipped to make the
(equally weighted) third moment of the projections positive -- the long tail of the
distribution points to +. This depends only on the data (not on point order, not on the
LAPACK build) and is the same whichever of the two sets is passed first, so the same part of
two objects gets the same colour every time. Components with a vanishing skew (a symmetric
distribution, where any rule based on the projections is fragile) fall back to making the
largest-magnitude loading positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import FeatureMismatchError, InputError

__all__ = ["PCABasis", "joint_pca", "pca_colors"]


@dataclass(frozen=True, eq=False)
class PCABasis:
    """A fitted PCA basis.

    Attributes:
        mean: ``(D,)`` float64, subtracted before projecting.
        components: ``(k, D)`` float64 orthonormal rows, by decreasing variance, signs fixed by
            the module's convention.
        explained_variance: ``(k,)`` float64 variance along each component.
        explained_ratio: ``(k,)`` float64 share of the total variance per component.
    """

    mean: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    explained_ratio: np.ndarray

    def __post_init__(self) -> None:
        for name in ("mean", "components", "explained_variance", "explained_ratio"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name), np.float64)))

    @property
    def k(self) -> int:
        return int(self.components.shape[0])

    @property
    def dim(self) -> int:
        return int(self.components.shape[1])

    def transform(self, x: np.ndarray) -> np.ndarray:
        """``(N, D)`` features -> ``(N, k)`` float32 projections."""
        arr = as_array(x, "x", shape=(None, self.dim), dtype=np.float32)
        mean = self.mean.astype(np.float32)
        return np.asarray((arr - mean) @ self.components.astype(np.float32).T, dtype=np.float32)


_EXACT_MAX_DIM = 256
_OVERSAMPLE = 16
_POWER_ITERS = 6


def _randomized_top(X: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` right singular vectors of ``X`` by subspace iteration (Halko et al. 2011).

    The start matrix comes from a fixed seed, so the result is deterministic; it does not
    depend on the row order of ``X`` (up to rounding).
    """
    d = X.shape[1]
    q = min(d, k + _OVERSAMPLE)
    G = np.random.default_rng(0).standard_normal((d, q)).astype(X.dtype)
    Q, _ = np.linalg.qr(X @ G)
    for _ in range(_POWER_ITERS):
        Z, _ = np.linalg.qr(X.T @ Q)
        Q, _ = np.linalg.qr(X @ Z)
    _, sv, vt = np.linalg.svd((X.T @ Q).T.astype(np.float64), full_matrices=False)
    return vt[:k].copy(), sv[:k] ** 2


def _check_features(x: np.ndarray, name: str) -> np.ndarray:
    return as_array(x, name, shape=(None, None), dtype=np.float32, min_rows=1)


def joint_pca(
    a: np.ndarray, b: np.ndarray | None, k: int
) -> tuple[np.ndarray, np.ndarray | None, PCABasis]:
    """Fit one PCA on ``a`` (N, D) and ``b`` (M, D) together and project both to ``k`` dims.

    Returns ``(a_k (N, k) float32, b_k (M, k) float32 or None, basis)``. ``b=None`` fits on
    ``a`` alone. Raises :class:`FeatureMismatchError` when the dimensions differ and
    :class:`InputError` when ``k`` is not in ``1..D``.
    """
    A = _check_features(a, "a")
    B = None if b is None else _check_features(b, "b")
    if B is not None and B.shape[1] != A.shape[1]:
        raise FeatureMismatchError(
            f"joint_pca: feature dimensions differ ({A.shape[1]} vs {B.shape[1]})"
        )
    d = A.shape[1]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= int(k) <= d:
        raise InputError(f"k: must be an integer in 1..{d} (the feature dimension), got {k!r}")
    k = int(k)
    sets = [A] if B is None else [A, B]
    w = 1.0 / len(sets)
    mean = np.mean([s.mean(axis=0, dtype=np.float64) for s in sets], axis=0)
    mean32 = mean.astype(np.float32)
    # Rows scaled so that X.T @ X is the equally weighted covariance.
    # float32 products (memory-bound at N x D), float64 for the small decompositions.
    X = np.concatenate([(s - mean32) * np.float32(np.sqrt(w / len(s))) for s in sets])
    total = float(np.einsum("ij,ij->", X, X, dtype=np.float64))
    if d <= _EXACT_MAX_DIM or k + _OVERSAMPLE >= d:
        evals, evecs = np.linalg.eigh((X.T @ X).astype(np.float64))
        order = np.argsort(evals)[::-1][:k]
        evals = np.clip(evals[order], 0.0, None)
        comps = evecs[:, order].T.copy()  # (k, D)
    else:
        comps, evals = _randomized_top(X, k)

    # Sign convention: positive equally-weighted third moment, else largest loading positive.
    third = np.zeros(k)
    comps32 = comps.astype(np.float32)
    for s in sets:
        proj = ((s - mean32) @ comps32.T).astype(np.float64)
        third += w * (proj**3).mean(axis=0)
    scale = np.maximum(evals, 1e-30) ** 1.5
    skew = third / scale
    sign = np.sign(skew)
    weak = np.abs(skew) < 1e-3
    if np.any(weak):
        big = comps[np.arange(k), np.argmax(np.abs(comps), axis=1)]
        sign[weak] = np.sign(big[weak])
    sign[sign == 0] = 1.0
    comps *= sign[:, None]

    ratio = evals / total if total > 0 else np.zeros(k)
    basis = PCABasis(mean=mean, components=comps, explained_variance=evals, explained_ratio=ratio)
    a_k = basis.transform(A)
    b_k = None if B is None else basis.transform(B)
    return a_k, b_k, basis


def pca_colors(
    a_3: np.ndarray,
    b_3: np.ndarray | None = None,
    *,
    percentile: float = 2.0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Map 3-d PCA projections to uint8 RGB on one shared, outlier-robust scale.

    Each channel maps one range to 0..255 and clips beyond it: from the lower of the two sets'
    ``percentile`` values to the higher of their ``100 - percentile`` values (so a small set is
    not clipped away by a large one). Both clouds share that scale, so equal projections get
    equal colours.
    Returns ``(colors_a (N, 3) uint8, colors_b (M, 3) uint8 or None)``.
    """
    A = as_array(a_3, "a_3", shape=(None, 3), min_rows=1)
    B = None if b_3 is None else as_array(b_3, "b_3", shape=(None, 3), min_rows=1)
    if not 0.0 <= float(percentile) < 50.0:
        raise InputError(f"percentile: must be in [0, 50), got {percentile}")
    q = [float(percentile), 100.0 - float(percentile)]
    if B is None:
        lo, hi = np.percentile(A, q, axis=0)
    else:
        pa = np.percentile(A, q, axis=0)
        pb = np.percentile(B, q, axis=0)
        lo, hi = np.minimum(pa[0], pb[0]), np.maximum(pa[1], pb[1])
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)

    def to_rgb(x: np.ndarray) -> np.ndarray:
        return np.round(np.clip((x - lo) / span, 0.0, 1.0) * 255.0).astype(np.uint8)

    return to_rgb(A), None if B is None else to_rgb(B)
