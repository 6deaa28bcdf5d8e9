"""External candidates: grasps from other samplers or files made ready for re-ranking.

They carry ``s_geo`` only when the source gave a quality; otherwise score them on the scene
with :func:`grim.candidates.evaluate_grasps`.
"""

from __future__ import annotations

import numpy as np

from grim._validate import as_array
from grim.errors import InputError
from grim.gripper import (
    DEFAULT_GRIPPER,
    GRASP_FORMATS,
    GraspFormat,
    GripperModel,
    acronym_to_internal,
    graspnet_rows_split,
    taskgrasp_to_internal,
)
from grim.types import GraspSet

PoseFormat = GraspFormat
"""Conventions of 4x4 grasp poses accepted by :func:`candidates_from_poses` (the grasp
formats of :mod:`grim.io.grasps`)."""
POSE_FORMATS: tuple[str, ...] = GRASP_FORMATS


def _quality_fields(scores: np.ndarray | None, n: int) -> dict[str, np.ndarray]:
    if scores is None:
        return {}
    raw = as_array(scores, "scores", shape=(n,))
    return {"s_geo": np.clip(raw, 0.0, 1.0), "score": raw}


def _poses_array(poses_4x4: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` float64 poses after checking the shape and the last rows."""
    arr = as_array(poses_4x4, "poses")
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"poses: expected shape (N, 4, 4) or (4, 4), got {arr.shape}")
    if len(arr) and not np.allclose(arr[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError("poses: the last row of every 4x4 must be [0, 0, 0, 1]")
    return arr


def _widths_array(widths: np.ndarray | float | None, n: int, gripper: GripperModel) -> np.ndarray:
    if widths is None:
        return np.full(n, gripper.max_width)
    w_in = as_array(widths, "widths")
    if w_in.ndim > 1 or (w_in.ndim == 1 and len(w_in) != n):
        raise InputError(f"widths: expected one number or shape ({n},), got {w_in.shape}")
    return np.broadcast_to(w_in, (n,)).copy()


def candidates_from_poses(
    poses_4x4: np.ndarray,
    fmt: PoseFormat = "internal",
    widths: np.ndarray | float | None = None,
    *,
    scores: np.ndarray | None = None,
    gripper: GripperModel = DEFAULT_GRIPPER,
) -> GraspSet:
    """Candidates from ``(N, 4, 4)`` (or one ``(4, 4)``) poses in the convention ``fmt``.

    ``fmt`` is one of ``internal``, ``taskgrasp`` (the same frame), ``graspnet`` (a graspnet
    pose is the internal frame too: identity) or ``acronym`` (approach +z, origin at the hand
    base; converted with :func:`grim.gripper.acronym_to_internal`). ``widths`` (one or ``(N,)``)
    default to ``gripper.max_width``. ``scores`` (a quality per grasp) become the fields
    ``score`` (raw) and ``s_geo`` (clipped to [0, 1]); without them the set has no ``s_geo`` and
    :func:`grim.transfer.rerank` uses ``w_geo = 0``.
    """
    if fmt not in POSE_FORMATS:
        raise InputError(f"fmt: {fmt!r} is not one of {', '.join(POSE_FORMATS)}")
    arr = _poses_array(poses_4x4)
    n = len(arr)
    if n == 0:
        internal = np.zeros((0, 4, 4))
    elif fmt == "acronym":
        internal = acronym_to_internal(arr)
    else:
        internal = taskgrasp_to_internal(arr)  # identity map, rotations validated
    w = _widths_array(widths, n, gripper)
    return GraspSet(internal[:, :3, :3], internal[:, :3, 3], w, _quality_fields(scores, n))


def candidates_from_graspnet_rows(rows: np.ndarray) -> GraspSet:
    """Candidates from graspnet ``GraspGroup`` rows ``(N, 17)``: ``[score, width, height,
    depth, R (9, row-major), t (3), object_id]``.

    The pose is the internal frame (identity). Fields: ``s_geo`` (the score clipped to [0, 1]),
    ``score`` (raw), ``height``, ``depth``, ``object_id``.
    """
    arr = as_array(rows, "graspnet rows")
    names = ("s_geo", "score", "height", "depth", "object_id")
    if arr.ndim == 2 and arr.shape[0] == 0:
        return GraspSet(
            np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), {k: np.zeros(0) for k in names}
        )
    parts = graspnet_rows_split(arr)
    if np.any(parts["width"] < 0):
        raise InputError("graspnet rows: width (column 1) must be non-negative")
    return GraspSet(
        parts["rotations"],
        parts["translations"],
        parts["width"],
        {
            "s_geo": np.clip(parts["score"], 0.0, 1.0),
            "score": parts["score"],
            "height": parts["height"],
            "depth": parts["depth"],
            "object_id": parts["object_id"],
        },
    )


def candidates_from_set(grasps: GraspSet) -> GraspSet:
    """External candidates already in a :class:`GraspSet` (e.g. from
    :func:`grim.io.load_grasps`), made ready for :func:`grim.transfer.rerank`.

    Keeps an ``s_geo`` field if there is one; otherwise a ``score`` field (graspnet's quality)
    becomes ``s_geo`` clipped to [0, 1]; a set with neither stays without quality (then
    ``w_geo = 0`` in the re-ranking).
    """
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if "s_geo" in grasps.fields or "score" not in grasps.fields:
        return grasps
    return grasps.with_fields(s_geo=np.clip(grasps.fields["score"], 0.0, 1.0))
