"""Semantic 3D alignment (paper, "Semantic 3D Alignment"): memory object -> scene object.

:func:`align` runs the paper's steps, each in its own module and recorded in an
:class:`AlignmentTrace`:

1. **Joint PCA** of both clouds' per-point features to ``pca_dim`` (4) dims (:mod:`.coarse`).
2. **Coarse search** (:mod:`.coarse`, :mod:`.grid`) over the ``8 x 8 x 8`` roll/pitch/yaw grid
   of rotations about the two centroids: each query point's ``K = 3`` nearest target points give
   ``cost = w_geo * mean squared distance + w_feat * mean feature dissimilarity`` (``10 : 100``),
   and the ``top_k`` cheapest rotations are kept (paper: 10; default 20). The grid's 512 triples hold only 208
   distinct rotations, each scored once so that the top 10 are ten different poses. Both clouds
   are first divided by the scene's RMS radius: in metres ``10 * d^2`` (~1e-3) could never
   reorder two rotations against a feature term of ~20-120.
3. **ICP** (:mod:`.icp`, point-to-point) from each of them, batched; the best run by geometry
   (its truncated error on many scene points; the joint cost among near-equals) is polished on
   more points and gives ``T_scene_from_memory``.

Beyond the paper, a memory object whose size differs from the scene object's by more than
1.5x is also aligned scaled to it, and the scaled result is kept when it fits better
(``AlignConfig.memory_scale``; ``AlignmentResult.memory_scale``).

Options are in :class:`AlignConfig` (:mod:`.config`), the records in :mod:`.trace`. The
measurements behind these choices are in ``docs/benchmarks/alignment.md``.
"""

from grim.align.config import AlignConfig
from grim.align.core import align
from grim.align.grid import distinct_grid_rotations, euler_grid
from grim.align.trace import AlignmentResult, AlignmentTrace, IcpRun

__all__ = [
    "AlignConfig",
    "AlignmentResult",
    "AlignmentTrace",
    "IcpRun",
    "align",
    "euler_grid",
    "distinct_grid_rotations",
]
