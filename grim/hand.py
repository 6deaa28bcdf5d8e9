"""Hand → parallel-jaw gripper: how GRIM turns a human (or generated) demonstration into a
grasp for its memory (the paper's "Memory Creation").

From the hand's segments -- the thumb, the index and middle fingers together, and the palm:

* **centre** = midpoint of the thumb centroid and the index+middle centroid;
* **closing axis** (``+y``) = from the thumb centroid towards the index+middle centroid;
* **approach** (``+x``) = from the palm centroid towards the centre, with its component along
  the closing axis removed (so the frame is orthonormal), ``z = x × y``;
* **width** = the distance between the two centroids, clipped to the gripper's maximum
  opening. Keypoints and mesh centroids lie inside the fingers, so this is an upper bound on
  the object's thickness between them; GRIM's re-ranking does not use the width.

Two inputs:

* :func:`hand_keypoints_to_grasp` -- 21 keypoints in the common MediaPipe / OpenPose order
  (``0`` wrist; ``1-4`` thumb CMC, MCP, IP, tip; ``5-8`` index MCP, PIP, DIP, tip; ``9-12``
  middle; ``13-16`` ring; ``17-20`` pinky). The finger segments are the joints past each
  finger's root (:data:`THUMB_KEYPOINTS`, :data:`INDEX_MIDDLE_KEYPOINTS`); the palm is the
  wrist and the five roots (:data:`PALM_KEYPOINTS`) -- the part of the hand behind the object.
* :func:`hand_mesh_to_grasp` -- a hand mesh's vertices with a part label per vertex, as
  names (:data:`HAND_PARTS`, plus the alias ``little`` for ``pinky``) or integers through a
  label map (default :data:`MANO_JOINT_PARTS`: the 16 MANO joints, the usual labels when each
  vertex takes the joint of its largest skinning weight).

Keypoints and vertices are in metres, in the object's frame; the grasp is
``T_object_from_gripper`` in the convention of :mod:`grim.gripper`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from grim._validate import as_array
from grim.errors import InputError
from grim.geometry import to_homogeneous
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.types import Grasp

N_KEYPOINTS = 21
THUMB_KEYPOINTS: tuple[int, ...] = (2, 3, 4)
"""Thumb MCP, IP and tip (MediaPipe / OpenPose indices)."""
INDEX_MIDDLE_KEYPOINTS: tuple[int, ...] = (6, 7, 8, 10, 11, 12)
"""Index and middle PIP, DIP and tip."""
PALM_KEYPOINTS: tuple[int, ...] = (0, 1, 5, 9, 13, 17)
"""Wrist, thumb CMC and the index / middle / ring / pinky MCPs."""

HAND_PARTS: tuple[str, ...] = ("palm", "thumb", "index", "middle", "ring", "pinky")
"""Part names accepted as mesh labels (``little`` is accepted for ``pinky``)."""
_ALIASES = {"little": "pinky"}

MANO_JOINT_PARTS: tuple[str, ...] = (
    "palm",  # 0 global / wrist
    "index",  # 1-3
    "index",
    "index",
    "middle",  # 4-6
    "middle",
    "middle",
    "pinky",  # 7-9
    "pinky",
    "pinky",
    "ring",  # 10-12
    "ring",
    "ring",
    "thumb",  # 13-15
    "thumb",
    "thumb",
)
"""Default map for integer mesh labels: MANO's 16 joints in MANO order (label ``i`` is joint
``i``)."""

MIN_GAP = 1e-3
"""Thumb and index+middle centroids closer than this (metres) are degenerate."""
MAX_HAND_SPAN = 0.5
"""A hand larger than this (metres) is refused -- usually millimetres given as metres."""


def _frame_from_centroids(
    thumb: np.ndarray, fingers: np.ndarray, palm: np.ndarray, gripper: GripperModel, what: str
) -> Grasp:
    span = fingers - thumb
    gap = float(np.linalg.norm(span))
    if not gap >= MIN_GAP:
        raise InputError(
            f"{what}: the thumb centroid and the index+middle centroid are {gap * 1000:.2f} mm "
            f"apart (need >= {MIN_GAP * 1000:.0f} mm); the closing axis is undefined"
        )
    y = span / gap
    centre = (thumb + fingers) / 2
    approach = centre - palm
    approach = approach - (approach @ y) * y
    reach = float(np.linalg.norm(approach))
    if not reach >= MIN_GAP:
        raise InputError(
            f"{what}: the palm centroid lies on the thumb-finger line ({reach * 1000:.2f} mm "
            "off it); the approach direction is undefined"
        )
    x = approach / reach
    z = np.cross(x, y)
    pose = to_homogeneous(np.stack([x, y, z], axis=1), centre)
    return Grasp(pose, float(np.clip(gap, 0.0, gripper.max_width)))


def _check_span(points: np.ndarray, what: str) -> None:
    span = float(np.max(points.max(axis=0) - points.min(axis=0)))
    if span > MAX_HAND_SPAN:
        raise InputError(
            f"{what}: the hand spans {span:.3g} m; GRIM expects metres (a hand is ~0.2 m) -- "
            "were these millimetres?"
        )


def hand_keypoints_to_grasp(
    keypoints: np.ndarray, *, gripper: GripperModel = DEFAULT_GRIPPER
) -> Grasp:
    """The parallel-jaw grasp of a hand given as ``(21, 3)`` keypoints (see the module doc).

    Raises :class:`InputError` for a wrong shape, NaN / inf, a hand larger than
    :data:`MAX_HAND_SPAN`, the thumb on the index+middle centroid, or the palm on the closing
    axis.
    """
    if not isinstance(gripper, GripperModel):
        raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
    kp = as_array(keypoints, "hand keypoints", shape=(N_KEYPOINTS, 3))
    _check_span(kp, "hand keypoints")
    return _frame_from_centroids(
        kp[list(THUMB_KEYPOINTS)].mean(axis=0),
        kp[list(INDEX_MIDDLE_KEYPOINTS)].mean(axis=0),
        kp[list(PALM_KEYPOINTS)].mean(axis=0),
        gripper,
        "hand keypoints",
    )


def _part_names(
    labels: np.ndarray, label_map: Mapping[int, str] | Sequence[str] | None
) -> np.ndarray:
    """Per-vertex part names from string or integer labels."""
    if labels.dtype.kind in "US":
        names = np.char.lower(np.char.strip(labels.astype(str)))
    elif labels.dtype.kind in "iu":
        table: Mapping[int, str]
        if label_map is None:
            table = dict(enumerate(MANO_JOINT_PARTS))
        elif isinstance(label_map, Mapping):
            table = label_map
        else:
            table = dict(enumerate(label_map))
        keys = np.unique(labels)
        unknown = [int(k) for k in keys if int(k) not in table]
        if unknown:
            raise InputError(
                f"part labels: integer labels {unknown[:10]} are not in the label map "
                f"(it has {sorted(table)[:20]})"
            )
        lookup = {int(k): str(table[int(k)]).strip().lower() for k in keys}
        names = np.array([lookup[int(k)] for k in keys])[np.searchsorted(keys, labels)]
    else:
        raise InputError(f"part labels: expected strings or integers, got dtype={labels.dtype}")
    for alias, name in _ALIASES.items():
        names = np.where(names == alias, name, names)
    bad = sorted(set(np.unique(names).tolist()) - set(HAND_PARTS))
    if bad:
        raise InputError(
            f"part labels: unknown part names {bad[:10]}; valid: {', '.join(HAND_PARTS)} "
            f"(and {', '.join(_ALIASES)})"
        )
    return names


def hand_mesh_to_grasp(
    vertices: np.ndarray,
    part_labels: np.ndarray,
    *,
    label_map: Mapping[int, str] | Sequence[str] | None = None,
    gripper: GripperModel = DEFAULT_GRIPPER,
) -> Grasp:
    """The parallel-jaw grasp of a hand mesh with a part label per vertex (see the module doc).

    Args:
        vertices: ``(V, 3)`` vertex positions, metres.
        part_labels: ``(V,)`` part names (:data:`HAND_PARTS`, case-insensitive, ``little`` =
            ``pinky``) or integers looked up in ``label_map``.
        label_map: integer label → part name, as a mapping or a sequence indexed by label;
            default :data:`MANO_JOINT_PARTS`.
        gripper: gives the maximum opening the width is clipped to.

    The thumb, index+middle and palm centroids are means over their labelled vertices
    (ring and pinky vertices are not used). Raises :class:`InputError` for bad shapes, NaN,
    unknown labels, a missing thumb / index-or-middle / palm, or a degenerate hand.
    """
    if not isinstance(gripper, GripperModel):
        raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
    verts = as_array(vertices, "hand vertices", shape=(None, 3), min_rows=1)
    raw = np.asarray(part_labels)
    if raw.shape != (len(verts),):
        raise InputError(
            f"part labels: expected shape ({len(verts)},) (one per vertex), got {raw.shape}"
        )
    names = _part_names(raw, label_map)
    _check_span(verts, "hand vertices")
    thumb = names == "thumb"
    fingers = (names == "index") | (names == "middle")
    palm = names == "palm"
    missing = [
        part
        for part, mask in (("thumb", thumb), ("index or middle", fingers), ("palm", palm))
        if not mask.any()
    ]
    if missing:
        raise InputError(f"hand mesh: no vertices labelled {', '.join(missing)}")
    return _frame_from_centroids(
        verts[thumb].mean(axis=0),
        verts[fingers].mean(axis=0),
        verts[palm].mean(axis=0),
        gripper,
        "hand mesh",
    )
