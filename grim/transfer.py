"""Grasp transfer and re-ranking (the paper's "Grasp Transfer and Refinement").

The memory grasp ``G_M`` (in the memory object's frame) is carried to the scene by the
alignment: ``G_S = T_scene_from_memory · G_M`` (:func:`transfer_grasp`). The scene's candidate
grasps are then re-ranked against it (:func:`rerank`)::

    S_task,i  = v_S · v_i + exp(-‖t_i - t_S‖² / (2σ²))      (v = approach axis, σ = 0.02 m)
    S_i       = w_task · S_task,i + w_geo · S_geo,i          (0.95 / 0.05)

``w_geo`` is 0 when the candidates carry no ``s_geo`` field (external candidates without a
quality). The best candidate is the grasp GRIM executes.

Ranking is deterministic and does not depend on the order the candidates come in: every score
is computed element-wise (no BLAS reduction whose rounding could depend on a row's position),
and ties in ``s_final`` are broken by ``s_task`` and then by the candidate's own pose and width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import InputError
from grim.geometry import check_rigid_transform
from grim.gripper import APPROACH_AXIS
from grim.types import Grasp, GraspSet

SCORE_FIELDS: tuple[str, ...] = ("s_orientation", "s_position", "s_task", "s_final")
"""Fields :func:`rerank` adds to the ranked candidates (``s_geo`` is kept when present)."""


def transfer_grasp(grasp: Grasp, T_scene_from_memory: np.ndarray) -> Grasp:
    """The memory grasp carried into the scene: ``G_S = T_scene_from_memory · G_M``.

    ``grasp.pose`` is ``T_memory_from_gripper``; the result's pose is ``T_scene_from_gripper``.
    The width is unchanged.
    """
    if not isinstance(grasp, Grasp):
        raise InputError(f"grasp: expected a Grasp, got {type(grasp).__name__}")
    T = check_rigid_transform(T_scene_from_memory, "T_scene_from_memory")
    return Grasp(T @ grasp.pose, grasp.width)


@dataclass(frozen=True, eq=False)
class RankedGrasps:
    """Candidates re-ranked against a transferred grasp, best first, with every score.

    All per-candidate arrays are ``(N,)`` float64 in ranked order (row ``k`` belongs to
    ``candidates`` row ``k``, which is input candidate ``order[k]``).

    Attributes:
        transferred: the grasp ``G_S`` the candidates were ranked against (scene frame).
        candidates: the candidates in ranked order; their fields also hold the scores below.
        order: ``(N,)`` int64 indices into the input candidates.
        s_orientation: ``v_S · v_i`` (approach vectors), in [-1, 1].
        s_position: ``exp(-‖t_i - t_S‖² / (2σ²))``, in [0, 1].
        s_task: ``s_orientation + s_position``, in [-1, 2].
        s_geo: the candidates' geometric quality, or ``None`` when they had none.
        s_final: ``w_task · s_task + w_geo · s_geo`` (``w_task · s_task`` without ``s_geo``).
        sigma: the position bandwidth used, metres.
        w_task: the task weight used.
        w_geo: the geometric weight used (0 when the candidates had no ``s_geo``).
    """

    transferred: Grasp
    candidates: GraspSet
    order: np.ndarray
    s_orientation: np.ndarray
    s_position: np.ndarray
    s_task: np.ndarray
    s_geo: np.ndarray | None
    s_final: np.ndarray
    sigma: float
    w_task: float
    w_geo: float

    def __post_init__(self) -> None:
        n = len(self.candidates)
        order = as_array(self.order, "order", shape=(n,), dtype=np.int64)
        object.__setattr__(self, "order", readonly(order))
        for name in ("s_orientation", "s_position", "s_task", "s_final"):
            object.__setattr__(
                self, name, readonly(as_array(getattr(self, name), name, shape=(n,)))
            )
        if self.s_geo is not None:
            object.__setattr__(self, "s_geo", readonly(as_array(self.s_geo, "s_geo", shape=(n,))))

    def __len__(self) -> int:
        return len(self.candidates)

    @property
    def is_empty(self) -> bool:
        """True when there were no candidates (a valid result: nothing to refine with)."""
        return len(self.candidates) == 0

    @property
    def best(self) -> Grasp | None:
        """The top-ranked candidate as a :class:`Grasp`, or ``None`` when there are none."""
        if self.is_empty:
            return None
        return Grasp(self.candidates.poses()[0], float(self.candidates.widths[0]))

    @property
    def best_index(self) -> int | None:
        """Index of the best candidate in the input set, or ``None`` when there are none."""
        return None if self.is_empty else int(self.order[0])


def _weight(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{name}: must be a finite number, got {value!r}")
    if value < 0:
        raise InputError(f"{name}: must be >= 0, got {value!r}")
    return float(value)


def rerank(
    transferred: Grasp,
    candidates: GraspSet,
    *,
    sigma: float = 0.02,
    w_task: float = 0.95,
    w_geo: float = 0.05,
) -> RankedGrasps:
    """Rank ``candidates`` by compatibility with the transferred grasp (see the module doc).

    Both must be in the same (scene) frame. ``w_geo`` is used only when ``candidates`` has an
    ``s_geo`` field; otherwise it is 0 and :attr:`RankedGrasps.w_geo` says so. Zero candidates
    give an empty :class:`RankedGrasps` (``is_empty``, ``best is None``).
    """
    if not isinstance(transferred, Grasp):
        raise InputError(f"transferred: expected a Grasp, got {type(transferred).__name__}")
    if not isinstance(candidates, GraspSet):
        raise InputError(f"candidates: expected a GraspSet, got {type(candidates).__name__}")
    sig = _weight(sigma, "sigma")
    if sig <= 0:
        raise InputError(f"sigma: must be > 0 (metres), got {sigma!r}")
    wt = _weight(w_task, "w_task")
    geo = candidates.fields.get("s_geo")
    wg = _weight(w_geo, "w_geo") if geo is not None else 0.0

    v = transferred.pose[:3, APPROACH_AXIS]
    t = transferred.pose[:3, 3]
    a = candidates.rotations[:, :, APPROACH_AXIS]
    d = candidates.translations - t
    # element-wise on purpose: each candidate's score is the same bits wherever it sits
    s_orientation = a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]
    sq = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    s_position = np.exp(-sq / (2.0 * sig * sig))
    s_task = s_orientation + s_position
    s_final = wt * s_task + (wg * geo if geo is not None else 0.0)

    # best first; ties by s_task, then by the candidate's own pose and width (not its index)
    n = len(candidates)
    content = [candidates.widths]
    content += [candidates.translations[:, k] for k in range(2, -1, -1)]
    content += [candidates.rotations.reshape(n, 9)[:, k] for k in range(8, -1, -1)]
    order = np.lexsort((*content, -s_task, -s_final)).astype(np.int64)

    ranked = candidates.take(order).with_fields(
        s_orientation=s_orientation[order],
        s_position=s_position[order],
        s_task=s_task[order],
        s_final=s_final[order],
    )
    return RankedGrasps(
        transferred=transferred,
        candidates=ranked,
        order=order,
        s_orientation=s_orientation[order],
        s_position=s_position[order],
        s_task=s_task[order],
        s_geo=None if geo is None else geo[order],
        s_final=s_final[order],
        sigma=sig,
        w_task=wt,
        w_geo=wg,
    )
