"""THE parallel-jaw gripper convention of GRIM, the converters to outside formats, and the
gripper model used for drawing and collision checks.

Internal convention (every grasp pose inside ``grim`` uses it)
-------------------------------------------------------------
A grasp pose is a rigid transform ``T_object_from_gripper`` (4x4, metres) whose gripper frame is:

* origin  -- the **grasp centre**: the midpoint between the two finger pads, i.e. the point the
  jaws close on;
* ``+x``  -- the **approach** direction (from the palm towards the object);
* ``+y``  -- the **closing** axis (the two fingers sit at ``±width/2`` along it);
* ``+z``  -- ``x × y`` (right-handed), the finger "thickness" direction.

In a :class:`~grim.types.GraspSet` this is ``rotations[i]`` (columns are the x/y/z axes above,
expressed in the object/scene frame) and ``translations[i]`` (the grasp centre).

Outside formats and the exact maps
----------------------------------
* **TaskGrasp** 4x4 (``grasps/<id>/grasp.npy``): approach ``+x``, fingers at ``±y``, origin
  between the fingers -- the same frame as ours, so the map is the identity (exact; checked on
  TaskGrasp's annotated grasps by ``tests/test_gripper.py``, numbers in
  ``docs/benchmarks/gripper.md``).
* **graspnet** ``GraspGroup`` rows, 17 floats ``[score, width, height, depth, R (9, row-major),
  t (3), object_id]``: rotation columns are approach ``x`` / closing ``y`` / ``z``; ``t`` is the
  grasp centre. Identity on the pose; ``score/height/depth/object_id`` ride along as named fields
  so the round trip is exact.
* **ACRONYM / GraspGen** 4x4: approach ``+z``, closing ``+x``, origin at the gripper *base*
  (the Franka hand flange side). ``R_ours = R_acronym @ P`` with ``P = [e_z | e_x | e_y]`` and
  ``t_ours = t_acronym + ACRONYM_BASE_TO_CENTRE · z_acronym`` (0.1034 m, the Franka hand's
  flange-to-TCP distance, the centre between the finger pads; checked on ACRONYM's simulated
  grasps by ``tests/test_gripper.py``, numbers in ``docs/benchmarks/gripper.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from grim._validate import as_array
from grim.errors import InputError
from grim.geometry import check_rotations as check_rotations

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

GraspFormat = Literal["internal", "taskgrasp", "graspnet", "acronym"]
"""The grasp conventions GRIM converts between (module docstring): ours, TaskGrasp's 4x4,
graspnet's 17-float rows and ACRONYM/GraspGen's 4x4."""
GRASP_FORMATS: tuple[str, ...] = get_args(GraspFormat)

APPROACH_AXIS = 0
"""Column of a grasp rotation that is the approach direction (``x``)."""
CLOSING_AXIS = 1
"""Column of a grasp rotation that is the closing direction (``y``)."""

ACRONYM_BASE_TO_CENTRE = 0.1034
"""Metres from ACRONYM's gripper origin (hand base) to the grasp centre, along its ``+z``."""

# Columns of P are the ACRONYM-frame coordinates of our x (approach = acronym z),
# y (closing = acronym x) and z (= acronym y) axes.
_P_ACRONYM_FROM_OURS = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

GRASPNET_ROW_LEN = 17


def _as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    arr = as_array(poses, name)
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"{name}: expected 4x4 pose(s), shape (4,4) or (N,4,4); got {arr.shape}")
    return arr


# ---- TaskGrasp -------------------------------------------------------------------------------


def taskgrasp_to_internal(poses: np.ndarray) -> np.ndarray:
    """TaskGrasp 4x4 pose(s) -> internal ``(N,4,4)`` (identity map; validated)."""
    arr = _as_poses(poses, "taskgrasp poses")
    check_rotations(arr[:, :3, :3], "taskgrasp poses")
    return arr.copy()


def internal_to_taskgrasp(poses: np.ndarray) -> np.ndarray:
    """Internal ``(N,4,4)`` -> TaskGrasp 4x4 (identity map)."""
    return _as_poses(poses, "internal poses").copy()


# ---- ACRONYM / GraspGen ----------------------------------------------------------------------


def acronym_to_internal(poses: np.ndarray) -> np.ndarray:
    """ACRONYM/GraspGen 4x4 (approach +z, closing x, origin at the base) -> internal."""
    arr = _as_poses(poses, "acronym poses")
    check_rotations(arr[:, :3, :3], "acronym poses")
    out = np.zeros_like(arr)
    out[:, :3, :3] = arr[:, :3, :3] @ _P_ACRONYM_FROM_OURS
    out[:, :3, 3] = arr[:, :3, 3] + ACRONYM_BASE_TO_CENTRE * arr[:, :3, 2]
    out[:, 3, 3] = 1.0
    return out


def internal_to_acronym(poses: np.ndarray) -> np.ndarray:
    """Internal -> ACRONYM/GraspGen 4x4 (exact inverse of :func:`acronym_to_internal`)."""
    arr = _as_poses(poses, "internal poses")
    out = np.zeros_like(arr)
    out[:, :3, :3] = arr[:, :3, :3] @ _P_ACRONYM_FROM_OURS.T
    out[:, :3, 3] = arr[:, :3, 3] - ACRONYM_BASE_TO_CENTRE * arr[:, :3, APPROACH_AXIS]
    out[:, 3, 3] = 1.0
    return out


# ---- graspnet --------------------------------------------------------------------------------


def graspnet_rows_split(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Split graspnet ``(N,17)`` rows into named parts: score, width, height, depth,
    rotations (N,3,3), translations (N,3), object_id."""
    arr = as_array(rows, "graspnet rows")
    if arr.ndim == 1 and arr.shape[0] == GRASPNET_ROW_LEN:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != GRASPNET_ROW_LEN:
        raise InputError(
            f"graspnet rows: expected shape (N, {GRASPNET_ROW_LEN}) "
            "[score, width, height, depth, R(9), t(3), object_id]; got " + str(arr.shape)
        )
    rot = arr[:, 4:13].reshape(-1, 3, 3)
    check_rotations(rot, "graspnet rows")
    return {
        "score": arr[:, 0].copy(),
        "width": arr[:, 1].copy(),
        "height": arr[:, 2].copy(),
        "depth": arr[:, 3].copy(),
        "rotations": rot.copy(),
        "translations": arr[:, 13:16].copy(),
        "object_id": arr[:, 16].copy(),
    }


def graspnet_rows_join(
    rotations: np.ndarray,
    translations: np.ndarray,
    width: np.ndarray,
    score: np.ndarray | None = None,
    height: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    object_id: np.ndarray | None = None,
) -> np.ndarray:
    """Build graspnet ``(N,17)`` rows; missing score 0, height 0.02, depth 0.02, object_id -1."""
    n = len(rotations)

    def col(v: np.ndarray | None, default: float) -> np.ndarray:
        return np.full(n, default) if v is None else np.asarray(v, dtype=np.float64)

    rows = np.zeros((n, GRASPNET_ROW_LEN))
    rows[:, 0] = col(score, 0.0)
    rows[:, 1] = col(width, 0.0)
    rows[:, 2] = col(height, 0.02)
    rows[:, 3] = col(depth, 0.02)
    rows[:, 4:13] = np.asarray(rotations).reshape(n, 9)
    rows[:, 13:16] = translations
    rows[:, 16] = col(object_id, -1.0)
    return rows


# ---- the gripper model -----------------------------------------------------------------------


@dataclass(frozen=True)
class GripperModel:
    """A parallel-jaw gripper, in the internal gripper frame (see the module docstring).

    Dimensions default to a Franka Emika hand. All lengths in metres.

    Attributes:
        max_width: largest opening between the finger pads.
        finger_length: length of each finger along the approach axis ``x``.
        finger_tip_beyond_centre: how far the finger tips reach past the grasp centre along ``+x``
            (the pads are centred on the origin when this is half the pad length).
        finger_thickness: finger size along the closing axis ``y``.
        finger_breadth: finger size along ``z``.
        palm_depth: palm size along ``x`` (it sits behind the fingers).
        palm_breadth: palm size along ``z``.
        stem_length: a drawn stem behind the palm (the wrist), not used for collision.
    """

    max_width: float = 0.08
    finger_length: float = 0.045
    finger_tip_beyond_centre: float = 0.01
    finger_thickness: float = 0.01
    finger_breadth: float = 0.02
    palm_depth: float = 0.02
    palm_breadth: float = 0.02
    stem_length: float = 0.04

    @property
    def finger_base_x(self) -> float:
        """x of the finger roots (where the palm begins)."""
        return self.finger_tip_beyond_centre - self.finger_length

    def boxes(self, width: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Collision boxes ``(centre (3,), half_extents (3,))`` in the gripper frame for an
        opening ``width``: left finger, right finger, palm."""
        w = float(np.clip(width, 0.0, self.max_width))
        fx = self.finger_tip_beyond_centre - self.finger_length / 2
        fy = w / 2 + self.finger_thickness / 2
        half_f = np.array(
            [self.finger_length / 2, self.finger_thickness / 2, self.finger_breadth / 2]
        )
        palm_c = np.array([self.finger_base_x - self.palm_depth / 2, 0.0, 0.0])
        half_p = np.array(
            [self.palm_depth / 2, w / 2 + self.finger_thickness, self.palm_breadth / 2]
        )
        return [
            (np.array([fx, -fy, 0.0]), half_f),
            (np.array([fx, fy, 0.0]), half_f),
            (palm_c, half_p),
        ]

    def closing_region(self, width: float) -> tuple[np.ndarray, np.ndarray]:
        """Box ``(centre, half_extents)`` swept by the finger pads between the fingers."""
        w = float(np.clip(width, 0.0, self.max_width))
        cx = self.finger_tip_beyond_centre - self.finger_length / 2
        return (
            np.array([cx, 0.0, 0.0]),
            np.array([self.finger_length / 2, w / 2, self.finger_breadth / 2]),
        )

    def mesh(
        self, width: float | None = None, style: Literal["hand", "boxes"] = "hand"
    ) -> trimesh.Trimesh:
        """A triangle mesh of the gripper in the gripper frame, opened to ``width`` (default
        fully open): ``"hand"`` the Franka-like hand of :class:`HandShape` (what users know),
        ``"boxes"`` the collision boxes of :meth:`boxes` plus a stem. Drawing only."""
        import trimesh  # lazily: a 1-3 s import that only drawing needs

        w = float(np.clip(self.max_width if width is None else width, 0.0, self.max_width))
        if style == "hand":
            return FRANKA_HAND.mesh(w, self.finger_tip_beyond_centre)
        parts = []
        for centre, half in self.boxes(w):
            box = trimesh.creation.box(extents=2 * half)
            box.apply_translation(centre)
            parts.append(box)
        stem = trimesh.creation.box(
            extents=[self.stem_length, self.finger_thickness, self.finger_thickness]
        )
        stem.apply_translation(
            [self.finger_base_x - self.palm_depth - self.stem_length / 2, 0.0, 0.0]
        )
        parts.append(stem)
        mesh = trimesh.util.concatenate(parts)
        assert isinstance(mesh, trimesh.Trimesh)
        return mesh


# ---- the drawn hand --------------------------------------------------------------------------


def _loft(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A closed solid through convex rings ``(M, 3)`` (same M, same winding): side quads
    between consecutive rings and a fan on each end ring."""
    m = len(rings[0])
    verts = np.concatenate(rings)
    faces = []
    for i in range(len(rings) - 1):
        for j in range(m):
            a, b = i * m + j, i * m + (j + 1) % m
            c, d = b + m, a + m
            faces += [(a, b, c), (a, c, d)]
    last = (len(rings) - 1) * m
    for j in range(1, m - 1):
        faces += [(0, j + 1, j), (last, last + j, last + j + 1)]
    return verts, np.asarray(faces, dtype=np.int64)


@dataclass(frozen=True)
class HandShape:
    """The drawn shape of a Franka Emika hand, simplified to about 300 triangles (many
    candidates are drawn at once), from its published dimensions. Metres, gripper frame.

    Lengths along the approach axis ``x`` are measured back from the finger tips, so the hand
    sits on whatever tip position the :class:`GripperModel` has; the pads close on ``±width/2``.
    The collision boxes of :meth:`GripperModel.boxes` are not changed by it.

    Attributes:
        body_span: hand body length along the closing axis ``y`` (rounded ends).
        body_depth: hand body size along ``z``.
        body_height: hand body size along ``x``.
        body_corner: radius of the rounded ends, seen along ``x``.
        body_front: from the finger tips back to the hand's front face.
        flange_length: the wrist flange behind the body, along ``x``.
        flange_radius: its radius at the body and at its back end.
        finger_length: from the tips back to the finger roots (inside the body).
        finger_breadth: finger size along ``z``.
        finger_root: finger size along ``y`` at the root.
        finger_tip: finger size along ``y`` from the shoulder to the tip.
        shoulder: from the tips back to where the finger narrows.
        pad_length: the flat pad at the tip; behind it the inner face recedes by ``pad_relief``.
        pad_relief: how far the inner face behind the pad stands back from ``±width/2``.
    """

    body_span: float = 0.204
    body_depth: float = 0.063
    body_height: float = 0.066
    body_corner: float = 0.02
    body_front: float = 0.0462
    flange_length: float = 0.02
    flange_radius: tuple[float, float] = (0.031, 0.025)
    finger_length: float = 0.0537
    finger_breadth: float = 0.021
    finger_root: float = 0.024
    finger_tip: float = 0.0143
    shoulder: float = 0.035
    pad_length: float = 0.0176
    pad_relief: float = 0.0025

    def mesh(self, width: float, tip_x: float) -> trimesh.Trimesh:
        """The hand opened to ``width`` with its finger tips at ``x = tip_x``."""
        import trimesh

        parts = [self._body(tip_x), self._flange(tip_x)]
        for side in (1.0, -1.0):
            parts.append(self._finger(width, tip_x, side))
        meshes = []
        for verts, faces in parts:
            mesh = trimesh.Trimesh(verts, faces, process=False)
            trimesh.repair.fix_normals(mesh)  # outward, whatever the ring order
            meshes.append(mesh)
        out = trimesh.util.concatenate(meshes)
        assert isinstance(out, trimesh.Trimesh)
        return out

    def _body(self, tip_x: float) -> tuple[np.ndarray, np.ndarray]:
        """A prism over a rounded rectangle (y, z), its front edge chamfered."""
        hy, hz, r = self.body_span / 2, self.body_depth / 2, self.body_corner
        corners = [(hy - r, hz - r, 0.0), (-hy + r, hz - r, 90.0)]
        corners += [(-hy + r, -hz + r, 180.0), (hy - r, -hz + r, 270.0)]
        outline = []
        for cy, cz, start in corners:
            for a in np.radians(start + np.linspace(0.0, 90.0, 5)):
                outline.append((cy + r * np.cos(a), cz + r * np.sin(a)))
        yz = np.asarray(outline)
        front = tip_x - self.body_front
        back = front - self.body_height
        chamfer = 0.004
        inset = yz * (1.0 - chamfer / np.array([hy, hz]))

        def ring(x: float, pts: np.ndarray) -> np.ndarray:
            return np.column_stack([np.full(len(pts), x), pts])

        return _loft([ring(back, yz), ring(front - chamfer, yz), ring(front, inset)])

    def _flange(self, tip_x: float) -> tuple[np.ndarray, np.ndarray]:
        """A short cone behind the body: the wrist the hand is mounted on."""
        x0 = tip_x - self.body_front - self.body_height
        a = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
        rings = []
        for x, r in ((x0, self.flange_radius[0]), (x0 - self.flange_length, self.flange_radius[1])):
            rings.append(np.column_stack([np.full(12, x), r * np.cos(a), r * np.sin(a)]))
        return _loft(rings)

    def _finger(self, width: float, tip_x: float, side: float) -> tuple[np.ndarray, np.ndarray]:
        """One finger on the ``side`` (±1) of the closing axis: wide at the root, narrower past
        the shoulder, a flat pad at the tip on ``±width/2``."""
        w2, hz = width / 2, self.finger_breadth / 2
        # (x, inner y, outer y) from the root to the tip
        prof = [
            (tip_x - self.finger_length, w2 + self.pad_relief, w2 + self.finger_root),
            (tip_x - self.shoulder - 0.002, w2 + self.pad_relief, w2 + self.finger_root),
            (tip_x - self.shoulder, w2 + self.pad_relief, w2 + self.finger_tip),
            (tip_x - self.pad_length, w2, w2 + self.finger_tip),
            (tip_x, w2, w2 + self.finger_tip),
        ]
        rings = [
            np.array(
                [[x, side * yi, -hz], [x, side * yo, -hz], [x, side * yo, hz], [x, side * yi, hz]]
            )
            for x, yi, yo in prof
        ]
        return _loft(rings)


FRANKA_HAND = HandShape()
"""The drawn Franka hand (:meth:`GripperModel.mesh`)."""

DEFAULT_GRIPPER = GripperModel()
