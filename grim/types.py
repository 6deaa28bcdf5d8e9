"""The records of GRIM: frozen dataclasses with documented fields and shapes.

Arrays inside records are private read-only copies: a record never changes after it is built,
and a caller's buffer can be reused freely. Build a changed record with the ``with_*`` helpers
or :func:`dataclasses.replace`.

Frames: every pose is named ``T_<to>_from_<from>`` (a 4x4 that maps points from ``<from>``
coordinates to ``<to>`` coordinates). Grasp poses follow the convention in :mod:`grim.gripper`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal, get_args

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import InputError
from grim.geometry import check_rigid_transform, check_rotations, to_homogeneous, transform_points
from grim.gripper import APPROACH_AXIS, CLOSING_AXIS

Source = Literal["generated_video", "web_image", "human_demo", "expert_demo", "import"]
"""Where a memory entry came from."""
SOURCES: tuple[str, ...] = get_args(Source)


TEXT_LIMITS: Mapping[str, int] = MappingProxyType(
    {"object_name": 200, "task": 500, "provenance": 20_000, "text_model": 300}
)
"""Longest value (characters) of each text field of a memory entry: long enough for any real
name, task sentence or provenance note, short enough that no field can bloat the store."""

MIN_ENTRY_POINTS = 3
"""Fewest points of a memory entry's cloud: alignment needs its K = 3 nearest neighbours and
a rigid fit three points."""


def check_text(value: object, name: str, *, multiline: bool = False) -> str:
    """``value`` (stripped, unless ``multiline``), or :class:`InputError` unless it is a non-empty string of valid
    Unicode (no lone surrogates, as undecodable command-line bytes become), without NUL or other
    control characters (newlines and tabs allowed where ``multiline``), within
    :data:`TEXT_LIMITS`. One rule for every text a memory entry stores."""
    if not isinstance(value, str):
        raise InputError(f"{name}: must be a string, got {type(value).__name__}")
    limit = TEXT_LIMITS.get(name, 500)
    if len(value) > limit:
        raise InputError(f"{name}: {len(value):,} characters, more than the {limit:,} allowed")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise InputError(
            f"{name}: not valid text (undecodable bytes or a lone surrogate at character "
            f"{exc.start})"
        ) from None
    allowed = "\n\t" if multiline else ""
    for i, ch in enumerate(value):
        if ch not in allowed and unicodedata.category(ch) in ("Cc", "Zl", "Zp"):
            raise InputError(f"{name}: control character {ch!r} at character {i}")
    if multiline:
        return value
    if not value.strip():
        raise InputError(f"{name}: must be a non-empty string")
    return value.strip()


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    """:func:`~grim.geometry.check_rigid_transform`, the rotation checked first (so a 4x4 that
    is no rotation at all reports that, not its last row)."""
    arr = as_array(T, name, shape=(4, 4))
    check_rotations(arr[None, :3, :3], name)
    return check_rigid_transform(arr, name)


# ---- feature cloud ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FeatureCloud:
    """An object point cloud with optional colours, normals and per-point features.

    Attributes:
        points: ``(N, 3)`` float32, metres, in the cloud's own frame.
        colors: ``(N, 3)`` uint8 RGB, or ``None``.
        normals: ``(N, 3)`` float32 unit normals, or ``None``.
        features: ``(N, D)`` float32 per-point features (e.g. lifted image features), or ``None``.
        feature_model: id of the model that produced ``features`` (e.g. ``"efficientnet-lite0"``);
            required when ``features`` is set.
        feature_filled: ``(N,)`` bool, True where a point was seen by no view and got its
            feature by nearest-neighbour fill; or ``None``.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    features: np.ndarray | None = None
    feature_model: str | None = None
    feature_filled: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = as_array(self.points, "points", shape=(None, 3), dtype=np.float32, min_rows=1)
        n = len(pts)
        object.__setattr__(self, "points", readonly(pts))
        if self.colors is not None:
            raw = np.asarray(self.colors)
            if raw.dtype.kind == "f":
                arr = as_array(raw, "colors", shape=(n, 3))
                if arr.size and arr.max() <= 1.0:
                    arr = arr * 255.0
                if arr.size and (arr.min() < 0 or arr.max() > 255.0 + 1e-6):
                    raise InputError("colors: float colours must lie in [0, 1] or [0, 255]")
                cols = np.round(arr).astype(np.uint8)
            else:
                cols = as_array(raw, "colors", shape=(n, 3), dtype=None)
                if (
                    cols.dtype.kind not in "ui"
                    or cols.min(initial=0) < 0
                    or cols.max(initial=0) > 255
                ):
                    raise InputError("colors: integer colours must lie in [0, 255]")
                cols = cols.astype(np.uint8)
            object.__setattr__(self, "colors", readonly(cols))
        if self.normals is not None:
            nrm = as_array(self.normals, "normals", shape=(n, 3), dtype=np.float32)
            object.__setattr__(self, "normals", readonly(nrm))
        if self.features is not None:
            feats = as_array(self.features, "features", shape=(n, None), dtype=np.float32)
            if feats.shape[1] == 0:
                raise InputError("features: feature dimension D must be at least 1")
            if not self.feature_model:
                raise InputError("features given without feature_model (the id of the model)")
            object.__setattr__(self, "features", readonly(feats))
        elif self.feature_filled is not None:
            raise InputError("feature_filled given without features")
        if self.feature_filled is not None:
            filled = as_array(self.feature_filled, "feature_filled", shape=(n,), dtype=bool)
            object.__setattr__(self, "feature_filled", readonly(filled))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def feature_dim(self) -> int:
        """``D``, or 0 when the cloud has no features."""
        return 0 if self.features is None else int(self.features.shape[1])

    @property
    def centroid(self) -> np.ndarray:
        """``(3,)`` float64 mean of the points."""
        return self.points.astype(np.float64).mean(axis=0)

    def mean_feature(self) -> np.ndarray:
        """``(D,)`` float64 mean feature -- GRIM's global visual descriptor."""
        if self.features is None:
            raise InputError("this cloud has no features; featurize it first")
        return self.features.astype(np.float64).mean(axis=0)

    def subset(self, index: np.ndarray) -> FeatureCloud:
        """The cloud restricted to ``index`` (a boolean mask or integer indices)."""
        idx = np.asarray(index)
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return FeatureCloud(
            points=self.points[idx],
            colors=pick(self.colors),
            normals=pick(self.normals),
            features=pick(self.features),
            feature_model=self.feature_model if self.features is not None else None,
            feature_filled=pick(self.feature_filled),
        )

    def transformed(self, T_new_from_old: np.ndarray) -> FeatureCloud:
        """The cloud with points (and normals) mapped by a rigid 4x4 transform."""
        T = _check_pose(T_new_from_old, "T_new_from_old")
        R = T[:3, :3]
        pts = transform_points(T, self.points)
        nrm = None if self.normals is None else self.normals.astype(np.float64) @ R.T
        return dataclasses.replace(self, points=pts, normals=nrm)

    def with_features(
        self, features: np.ndarray, feature_model: str, filled: np.ndarray | None = None
    ) -> FeatureCloud:
        """The same cloud with new per-point features."""
        return dataclasses.replace(
            self, features=features, feature_model=feature_model, feature_filled=filled
        )

    def with_normals(self, normals: np.ndarray) -> FeatureCloud:
        return dataclasses.replace(self, normals=normals)


# ---- grasps ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GraspSet:
    """A batch of parallel-jaw grasps in the internal convention (:mod:`grim.gripper`).

    Attributes:
        rotations: ``(N, 3, 3)`` float64; columns are the approach (x), closing (y) and z axes
            of each gripper, in the frame the set lives in.
        translations: ``(N, 3)`` float64 grasp centres, metres.
        widths: ``(N,)`` float64 jaw openings, metres.
        fields: named ``(N,)`` float64 per-grasp values -- scores (``"s_geo"``, ``"s_task"``,
            ``"s_final"`` ...) and carried-along attributes (graspnet ``"height"`` ...).
    """

    rotations: np.ndarray
    translations: np.ndarray
    widths: np.ndarray
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        rot = as_array(self.rotations, "rotations", shape=(None, 3, 3))
        n = len(rot)
        check_rotations(rot, "rotations")
        tr = as_array(self.translations, "translations", shape=(n, 3))
        wd = as_array(self.widths, "widths", shape=(n,))
        if np.any(wd < 0):
            raise InputError("widths: must be non-negative")
        fields = {}
        for key, val in dict(self.fields).items():
            if not isinstance(key, str) or not key:
                raise InputError(f"fields: names must be non-empty strings, got {key!r}")
            fields[key] = readonly(as_array(val, f"fields[{key!r}]", shape=(n,)))
        object.__setattr__(self, "rotations", readonly(rot))
        object.__setattr__(self, "translations", readonly(tr))
        object.__setattr__(self, "widths", readonly(wd))
        object.__setattr__(self, "fields", MappingProxyType(fields))

    def __len__(self) -> int:
        return int(self.rotations.shape[0])

    @classmethod
    def empty(cls) -> GraspSet:
        return cls(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0))

    @classmethod
    def from_poses(
        cls,
        poses: np.ndarray,
        widths: np.ndarray | float = 0.08,
        fields: Mapping[str, np.ndarray] | None = None,
    ) -> GraspSet:
        """Build from ``(N,4,4)`` (or one ``(4,4)``) internal-convention poses."""
        arr = as_array(poses, "poses")
        if arr.shape == (4, 4):
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise InputError(f"poses: expected (N,4,4) or (4,4), got {arr.shape}")
        w = np.broadcast_to(np.asarray(widths, dtype=np.float64), (len(arr),)).copy()
        return cls(arr[:, :3, :3], arr[:, :3, 3], w, dict(fields or {}))

    def poses(self) -> np.ndarray:
        """``(N, 4, 4)`` poses ``T_frame_from_gripper``."""
        return to_homogeneous(self.rotations, self.translations)

    @property
    def approach(self) -> np.ndarray:
        """``(N, 3)`` unit approach vectors."""
        return self.rotations[:, :, APPROACH_AXIS]

    @property
    def closing(self) -> np.ndarray:
        """``(N, 3)`` unit closing-axis vectors."""
        return self.rotations[:, :, CLOSING_AXIS]

    def take(self, index: np.ndarray | int | slice) -> GraspSet:
        """The grasps at ``index`` (integer array, mask, slice or one int)."""
        idx = np.atleast_1d(np.arange(len(self))[index])
        return GraspSet(
            self.rotations[idx],
            self.translations[idx],
            self.widths[idx],
            {k: v[idx] for k, v in self.fields.items()},
        )

    def transformed(self, T_new_from_old: np.ndarray) -> GraspSet:
        """All grasps mapped by a rigid transform (``G_new = T · G_old``)."""
        T = _check_pose(T_new_from_old, "T_new_from_old")
        R = T[:3, :3]
        return GraspSet(
            R @ self.rotations,
            transform_points(T, self.translations),
            self.widths,
            dict(self.fields),
        )

    def with_fields(self, **fields: np.ndarray) -> GraspSet:
        """The same grasps with fields added or replaced."""
        merged = dict(self.fields)
        merged.update(fields)
        return GraspSet(self.rotations, self.translations, self.widths, merged)


@dataclass(frozen=True, eq=False)
class Grasp:
    """One grasp in the internal convention.

    Attributes:
        pose: ``(4, 4)`` float64 ``T_object_from_gripper``.
        width: jaw opening in metres.
    """

    pose: np.ndarray
    width: float = 0.08

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", readonly(_check_pose(self.pose, "grasp pose")))
        w = float(self.width)
        if not np.isfinite(w) or w < 0:
            raise InputError(f"grasp width must be a finite non-negative number, got {self.width}")
        object.__setattr__(self, "width", w)

    def as_set(self) -> GraspSet:
        return GraspSet.from_poses(self.pose, self.width)

    def transformed(self, T_new_from_old: np.ndarray) -> Grasp:
        T = _check_pose(T_new_from_old, "T_new_from_old")
        return Grasp(T @ self.pose, self.width)


# ---- memory entry ----------------------------------------------------------------------------


def utc_now() -> str:
    """Current time as an ISO-8601 UTC string (seconds)."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


@dataclass(frozen=True, eq=False)
class MemoryEntry:
    """One experience in the memory: an object, a task, and the grasp that serves it.

    Attributes:
        id: stable identifier (letters, digits, ``-``, ``_``; unique in a store).
        object_name: what the object is (``"mug"``).
        task: the task text (``"pour"``, ``"hand over the knife"``).
        cloud: the object's :class:`FeatureCloud`, in the object frame the grasp refers to.
        grasp: the task-oriented :class:`Grasp`, ``T_object_from_gripper``.
        source: one of :data:`SOURCES`.
        created: ISO-8601 UTC time this revision was made.
        provenance: free-text notes (where the data came from, licence, rationale).
        revision: 1 for a new entry, +1 for each correction (earlier revisions are kept).
        task_embedding: ``(E,)`` float32 text embedding of ``task``, or ``None``.
        text_model: id of the model that produced ``task_embedding``.
    """

    id: str
    object_name: str
    task: str
    cloud: FeatureCloud
    grasp: Grasp
    source: Source = "import"
    created: str = field(default_factory=utc_now)
    provenance: str = ""
    revision: int = 1
    task_embedding: np.ndarray | None = None
    text_model: str | None = None

    def __post_init__(self) -> None:
        check_entry_id(self.id)
        for name in ("object_name", "task"):
            object.__setattr__(self, name, check_text(getattr(self, name), name))
        object.__setattr__(
            self, "provenance", check_text(self.provenance, "provenance", multiline=True)
        )
        if self.source not in SOURCES:
            raise InputError(f"source: {self.source!r} is not one of {', '.join(SOURCES)}")
        if not isinstance(self.cloud, FeatureCloud):
            raise InputError("cloud: must be a FeatureCloud")
        if len(self.cloud) < MIN_ENTRY_POINTS:
            raise InputError(
                f"cloud: {len(self.cloud)} points; a memory entry needs at least "
                f"{MIN_ENTRY_POINTS} (alignment matches each point to 3 neighbours)"
            )
        if not isinstance(self.grasp, Grasp):
            raise InputError("grasp: must be a Grasp")
        if not isinstance(self.revision, int) or self.revision < 1:
            raise InputError(f"revision: must be an integer >= 1, got {self.revision!r}")
        try:
            _dt.datetime.fromisoformat(self.created)
        except (TypeError, ValueError) as exc:
            raise InputError(f"created: not an ISO-8601 time: {self.created!r}") from exc
        if self.task_embedding is not None:
            emb = as_array(self.task_embedding, "task_embedding", shape=(None,), dtype=np.float32)
            if not self.text_model:
                raise InputError("task_embedding given without text_model")
            check_text(self.text_model, "text_model")
            object.__setattr__(self, "task_embedding", readonly(emb))

    @property
    def feature_model(self) -> str | None:
        """The backbone id of the cloud's features (``None`` when not featurized)."""
        return self.cloud.feature_model


_ID_OK = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")


def check_entry_id(entry_id: str) -> str:
    """Raise :class:`InputError` unless ``entry_id`` is a safe identifier (also a file name)."""
    if (
        not isinstance(entry_id, str)
        or not 1 <= len(entry_id) <= 80
        or not set(entry_id) <= _ID_OK
        or entry_id[0] in "-_"
    ):
        raise InputError(f"entry id {entry_id!r}: use 1-80 letters, digits, '-' or '_' (not first)")
    return entry_id


# ---- RGB-D views -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RGBDView:
    """One RGB-D frame from a pinhole camera.

    Attributes:
        color: ``(H, W, 3)`` uint8 RGB.
        depth: ``(H, W)`` float32 depth in metres along the optical axis; 0 where invalid.
        K: ``(3, 3)`` float64 intrinsics ``[[fx,0,cx],[0,fy,cy],[0,0,1]]``.
        T_world_from_camera: ``(4, 4)`` camera pose (OpenCV camera frame: x right, y down,
            z forward), or ``None`` when unknown (then "world" is the camera frame).
        name: a label (e.g. the view index in a TaskGrasp scan).
    """

    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_from_camera: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        col = as_array(self.color, "color", shape=(None, None, 3), dtype=None)
        if col.dtype != np.uint8:
            raise InputError(f"color: expected uint8 RGB, got dtype={col.dtype}")
        h, w = col.shape[:2]
        dep = as_array(self.depth, "depth", shape=(h, w), dtype=np.float32)
        if np.any(dep < 0):
            raise InputError("depth: negative depth values")
        K = as_array(self.K, "K", shape=(3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise InputError("K: expected [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        object.__setattr__(self, "color", readonly(col))
        object.__setattr__(self, "depth", readonly(dep))
        object.__setattr__(self, "K", readonly(K))
        if self.T_world_from_camera is not None:
            T = _check_pose(self.T_world_from_camera, "T_world_from_camera")
            object.__setattr__(self, "T_world_from_camera", readonly(T))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])


# ---- the retrieval index ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MemoryIndex:
    """Global descriptors of every entry of a memory, ready for one matrix product.

    Row ``i`` describes entry ``ids[i]``. Built and cached by the memory store.

    Attributes:
        ids: entry ids, length M.
        object_names: object name per entry.
        tasks: task text per entry.
        sources: source per entry.
        visual: ``(M, D)`` float32 L2-normalised mean visual features (zero rows for entries
            without features).
        feature_model: the backbone id shared by the rows of ``visual`` (``None`` if M == 0 or
            nothing is featurized).
        task_embeddings: ``(M, E)`` float32 L2-normalised task embeddings (zero rows when absent).
        text_model: the text model id of ``task_embeddings``.
    """

    ids: tuple[str, ...]
    object_names: tuple[str, ...]
    tasks: tuple[str, ...]
    sources: tuple[str, ...]
    visual: np.ndarray
    feature_model: str | None
    task_embeddings: np.ndarray
    text_model: str | None

    def __post_init__(self) -> None:
        m = len(self.ids)
        for name in ("object_names", "tasks", "sources"):
            if len(getattr(self, name)) != m:
                raise InputError(f"MemoryIndex.{name}: expected {m} items")
        vis = as_array(self.visual, "visual", dtype=np.float32)
        emb = as_array(self.task_embeddings, "task_embeddings", dtype=np.float32)
        if vis.ndim != 2 or vis.shape[0] != m or emb.ndim != 2 or emb.shape[0] != m:
            raise InputError(
                f"MemoryIndex: visual {vis.shape} / task_embeddings {emb.shape} need {m} rows"
            )
        object.__setattr__(self, "visual", readonly(vis))
        object.__setattr__(self, "task_embeddings", readonly(emb))

    def __len__(self) -> int:
        return len(self.ids)
