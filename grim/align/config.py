"""The options of :func:`grim.align.align`, checked once when they are made.

Why the defaults are what they are (and what was tried instead) is measured in
``docs/benchmarks/alignment.md``, section "Design measurements behind grim.align".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from grim.errors import InputError

Normalization = Literal["scene_rms", "scene_diameter", "none"]
NORMALIZATIONS: tuple[str, ...] = ("scene_rms", "scene_diameter", "none")
Dissimilarity = Literal["cosine", "sqeuclidean"]
DISSIMILARITIES: tuple[str, ...] = ("cosine", "sqeuclidean")
IcpSelect = Literal["truncated", "gated", "cost", "fitness"]
ICP_SELECTS: tuple[str, ...] = ("truncated", "gated", "cost", "fitness")
IcpBackend = Literal["numpy", "open3d"]
ICP_BACKENDS: tuple[str, ...] = ("numpy", "open3d")
Direction = Literal["scene_to_memory", "memory_to_scene"]
DIRECTIONS: tuple[str, ...] = ("scene_to_memory", "memory_to_scene")
MemoryScale = Literal["extent", "none"]
MEMORY_SCALES: tuple[str, ...] = ("extent", "none")

_POSITIVE_INTS = (
    "pca_dim",
    "grid_steps",
    "k_neighbors",
    "top_k",
    "coarse_points",
    "target_points",
    "icp_points",
    "translation_rotations",
    "translation_points",
    "icp_select_points",
)
_NON_NEGATIVE_INTS = (
    "icp_max_iterations",
    "icp_polish_iterations",
    "icp_polish_points",
    "translation_search",
)
_NON_NEGATIVE_FLOATS = ("w_geo", "w_feat", "icp_tolerance", "icp_gate", "icp_tie")
_POSITIVE_FLOATS = ("icp_max_distance", "translation_step")
_AT_LEAST_ONE_FLOATS = ("memory_scale_ratio",)
_CHOICES = (
    ("dissimilarity", DISSIMILARITIES),
    ("normalization", NORMALIZATIONS),
    ("direction", DIRECTIONS),
    ("memory_scale", MEMORY_SCALES),
    ("icp_backend", ICP_BACKENDS),
    ("icp_select", ICP_SELECTS),
)


@dataclass(frozen=True)
class AlignConfig:
    """Options of :func:`grim.align.align` (defaults = the paper's values where it gives them).

    The measurements behind the defaults: ``docs/benchmarks/alignment.md``, "Design
    measurements behind grim.align".

    Attributes:
        pca_dim: dimensions of the joint feature PCA (paper: 4).
        grid_steps: Euler angle steps per axis; angles are ``k * 360 / grid_steps`` deg (paper: 8).
        k_neighbors: nearest target points per query point in the coarse cost (paper: 3).
        w_geo: weight of the mean squared K-NN distance (paper: 10).
        w_feat: weight of the mean feature dissimilarity (paper: 100).
        top_k: distinct coarse rotations refined by ICP (paper: 10; 20 here: on cross-instance
            views the coarse cost is flat enough that the right rotation often ranks 11-20,
            and the ``"truncated"`` selection finds it among the refined runs).
        use_features: ``False`` is the geometry-only ablation (cost = ``w_geo * d^2`` only; the
            clouds then need no features).
        dissimilarity: between a query point's PCA feature ``u`` and a neighbour's ``v`` (both
            centred by the joint PCA): ``"cosine"`` is ``1 - cos(u, v)`` in ``[0, 2]``;
            ``"sqeuclidean"`` is ``|u - v|^2 / (2 * total PCA variance)``, ~1 on average for
            unrelated points.
        normalization: the common length both clouds are divided by before the coarse cost, so
            that in metres the geometric term does not vanish against the feature term:
            ``"scene_rms"`` (RMS distance of the scene points to their centroid: uses every
            point, exists for partial views, makes both terms of order one),
            ``"scene_diameter"`` (bounding-box diagonal) or ``"none"`` (metres).
        direction: which cloud is queried against which. ``"scene_to_memory"`` (default): each
            scene point looks for its K nearest memory points (mapped by the candidate pose) --
            every point of a partial scene view has a true partner on the memory object, while
            many memory points (the unseen back) have none in a partial scene, so this direction
            is the unbiased one for the cost and for ICP. ``"memory_to_scene"`` is the paper's
            wording taken literally. The candidate rotations and ``T_scene_from_memory`` are
            the same either way.
        coarse_points: at most this many query points (seeded subsample) in the coarse search
            (512: with 128, which pose of several near-equal ones won on real cross-instance
            views depended on the seed; ``docs/benchmarks/real.md``, "Alignment seeds").
        target_points: at most this many points in the KD-tree cloud (seeded subsample).
        icp: ``False`` skips ICP (the result is the best coarse pose).
        icp_backend: ``"numpy"`` (all starts batched) or ``"open3d"`` (one open3d call per
            iteration so that every iteration is recorded; same result, slower).
        icp_points: at most this many query points in ICP (seeded subsample).
        icp_max_iterations: iteration cap per ICP run.
        icp_polish_points: the chosen run then continues on this many query points (seeded
            subsample) -- the starts are refined on few points, the winner on many.
        icp_polish_iterations: iteration cap of that polish (0: no polish).
        icp_max_distance: correspondence cut-off, as a fraction of the scene's RMS radius.
        icp_tolerance: a run stops when one iteration moves its pose by less than this: the
            rotation angle in radians plus the translation in normalised units.
        icp_select: which ICP run wins. ``"truncated"`` (default, beyond the paper, which does
            not say how the refined top-k are compared): the lowest truncated geometric error
            (:attr:`IcpRun.truncated_error`'s measure) at each run's final pose, measured again
            on ``icp_select_points`` query points rather than the few ICP ran on; runs within
            ``icp_tie`` (relative) of the best are geometric equals, and the lowest joint cost
            among them wins. The runs start from poses the features chose; among them, on
            cross-instance views, the feature term is too flat to tell the pose whose handle
            meets the scene's handle from one that tucks it into the body, while how much of
            the scene the memory covers does. ``"gated"``: geometry first, features among
            the geometric equals -- the runs whose truncated geometric error
            (:attr:`IcpRun.truncated_error`) is within ``icp_gate`` (relative) of the best run's
            fit the scene equally well (symmetry, a partial view), and of those the one with the
            lowest joint cost at its refined pose wins (geometry only: the lowest error).
            ``"cost"``: lowest joint cost alone; ``"fitness"``: highest inlier fraction, then
            lowest RMSE (open3d's convention).
        icp_gate: relative tolerance of the ``"gated"`` selection.
        icp_tie: relative tolerance of the ``"truncated"`` selection (differences below it
            are sampling noise, not a better fit).
        icp_select_points: at most this many query points (seeded subsample of its own) measure
            the runs for ``"truncated"``.
        translation_search: steps per side of the coarse translation search. ``0`` is the paper
            (every rotation about the two centroids only). A partial scene's centroid lies
            toward its seen side, farther than ICP slides, so ``n >= 1`` also tries, for the
            ``translation_rotations`` cheapest rotations, the ``(2n + 1)^3`` offsets
            ``(i, j, k) * translation_step`` (``i, j, k`` in ``-n..n``) of the memory centroid
            from the scene centroid along the scene's principal axes; each rotation keeps its
            cheapest offset. It helps on strongly cropped scenes at 2-3x the coarse time, so
            it is off by default.
        translation_step: spacing of those offsets, in scene RMS radii.
        translation_rotations: how many of the cheapest (centroid-aligned) rotations get the
            offsets (at least ``top_k`` are searched).
        translation_points: at most this many of the coarse query points (seeded subsample)
            score the offsets.
        memory_scale: ``"extent"`` (default, beyond the paper): when the memory object's size
            differs from the scene object's by more than ``memory_scale_ratio`` (ratio of the
            largest principal standard deviations of the two clouds), the memory cloud is
            scaled by that ratio before the alignment, because no rigid pose fits a memory
            instance of another size (a frying pan onto a saucepan: the handle then lands
            wherever the big body fits best). The scaled alignment is kept only when its
            chosen run's truncated error is below the rigid one's (a strongly cropped view of
            the same object has a small spread too); smaller ratios are never tried (a partial
            view's spread differs from the whole object's by itself). ``T_scene_from_memory`` then
            maps the *scaled* memory frame (:attr:`AlignmentResult.memory_scale`).
            ``"none"``: the paper's rigid alignment, never scaled.
        memory_scale_ratio: the size ratio (>= 1, either way) beyond which ``"extent"`` scales.
        seed: seed of the subsampling.
    """

    pca_dim: int = 4
    grid_steps: int = 8
    k_neighbors: int = 3
    w_geo: float = 10.0
    w_feat: float = 100.0
    top_k: int = 20
    use_features: bool = True
    dissimilarity: Dissimilarity = "cosine"
    normalization: Normalization = "scene_rms"
    direction: Direction = "scene_to_memory"
    coarse_points: int = 512
    target_points: int = 2048
    icp: bool = True
    icp_backend: IcpBackend = "numpy"
    icp_points: int = 128
    icp_max_iterations: int = 30
    icp_polish_points: int = 1024
    icp_polish_iterations: int = 10
    icp_max_distance: float = 0.25
    icp_tolerance: float = 1e-3
    icp_select: IcpSelect = "truncated"
    icp_gate: float = 0.1
    icp_tie: float = 0.01
    icp_select_points: int = 8192
    translation_search: int = 0
    translation_step: float = 0.5
    translation_rotations: int = 20
    translation_points: int = 128
    memory_scale: MemoryScale = "extent"
    memory_scale_ratio: float = 1.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in _POSITIVE_INTS:
            val = getattr(self, name)
            _require(
                isinstance(val, int) and val >= 1, f"{name} must be an integer >= 1, got {val!r}"
            )
        for name in _NON_NEGATIVE_INTS:
            val = getattr(self, name)
            _require(
                isinstance(val, int) and val >= 0, f"{name} must be an integer >= 0, got {val!r}"
            )
        for name in _NON_NEGATIVE_FLOATS:
            val = getattr(self, name)
            _require(np.isfinite(val) and val >= 0, f"{name} must be finite and >= 0, got {val!r}")
        for name in _POSITIVE_FLOATS:
            val = getattr(self, name)
            _require(np.isfinite(val) and val > 0, f"{name} must be finite and > 0, got {val!r}")
        for name in _AT_LEAST_ONE_FLOATS:
            val = getattr(self, name)
            _require(np.isfinite(val) and val >= 1, f"{name} must be finite and >= 1, got {val!r}")
        for name, choices in _CHOICES:
            val = getattr(self, name)
            _require(val in choices, f"{name}={val!r} is not one of {', '.join(choices)}")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise InputError(f"AlignConfig: {message}")
