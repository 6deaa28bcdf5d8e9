"""Grasp files in the four conventions of :mod:`grim.gripper`.

* ``"internal"``, ``"taskgrasp"``, ``"acronym"``: ``.npy`` of one ``(4, 4)`` pose or ``(N, 4, 4)``
  poses in that convention (they carry no width: :data:`DEFAULT_GRIPPER.max_width` is used);
* ``"graspnet"``: ``.npy`` of one ``(17,)`` row or ``(N, 17)`` rows ``[score, width, height,
  depth, R (9, row-major), t (3), object_id]``; ``score``, ``height``, ``depth`` and
  ``object_id`` are kept as :class:`GraspSet` fields of those names, so rows round-trip exactly;
* ``"internal"`` also reads/writes ``.npz`` with ``rotations`` ``(N, 3, 3)``, ``translations``
  ``(N, 3)``, optional ``widths`` ``(N,)`` and one ``field_<name>`` ``(N,)`` array per field.
  A ``.npz`` with ``poses`` ``(N, 4, 4)`` (+ optional ``widths``) is read in any 4x4 convention.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grim._atomic import atomic_target
from grim.errors import InputError, LoadError
from grim.geometry import check_last_rows
from grim.gripper import (
    DEFAULT_GRIPPER,
    GRASP_FORMATS,
    GRASPNET_ROW_LEN,
    GraspFormat,
    acronym_to_internal,
    graspnet_rows_join,
    graspnet_rows_split,
    internal_to_acronym,
    internal_to_taskgrasp,
    taskgrasp_to_internal,
)
from grim.io._files import (
    PathLike,
    as_load_error,
    check_numeric,
    check_suffix,
    label_of,
    load_npy,
    open_npz,
)
from grim.types import GraspSet

GRASP_SUFFIXES: tuple[str, ...] = (".npy", ".npz")
GRASPNET_FIELDS: tuple[str, ...] = ("score", "height", "depth", "object_id")
"""Graspnet row columns kept as :class:`GraspSet` fields."""
_FIELD_PREFIX = "field_"


def _check_format(fmt: str) -> str:
    if fmt not in GRASP_FORMATS:
        raise InputError(f"grasp format {fmt!r} is not one of {', '.join(GRASP_FORMATS)}")
    return fmt


def _check_suffix(path: Path, label: str) -> str:
    return check_suffix(path, label, GRASP_SUFFIXES, "use grasp files")


def _poses_to_set(poses: np.ndarray, fmt: str, widths: np.ndarray | None) -> GraspSet:
    arr = poses[None] if poses.shape == (4, 4) else poses
    check_last_rows(arr, "pose")
    if fmt == "acronym":
        internal = acronym_to_internal(arr)
    elif fmt == "taskgrasp":
        internal = taskgrasp_to_internal(arr)
    else:
        internal = arr
    w = np.full(len(arr), DEFAULT_GRIPPER.max_width) if widths is None else widths
    return GraspSet.from_poses(internal, w)


def _array_to_set(arr: np.ndarray, fmt: str, label: str) -> GraspSet:
    check_numeric(arr, label, "grasp array")
    shape = tuple(arr.shape)
    is_pose = arr.shape == (4, 4) or (arr.ndim == 3 and arr.shape[1:] == (4, 4))
    is_row = arr.shape == (GRASPNET_ROW_LEN,) or (
        arr.ndim == 2 and arr.shape[1] == GRASPNET_ROW_LEN
    )
    if fmt == "graspnet":
        if not is_row:
            hint = " (these look like 4x4 poses: use format internal, taskgrasp or acronym)"
            raise LoadError(
                f"{label}: graspnet grasps must have shape (17,) or (N, 17), got {shape}"
                + (hint if is_pose else "")
            )
        with as_load_error(label):
            parts = graspnet_rows_split(arr.astype(np.float64))
            return GraspSet(
                parts["rotations"],
                parts["translations"],
                parts["width"],
                {k: parts[k] for k in GRASPNET_FIELDS},
            )
    if not is_pose:
        hint = " (these look like graspnet rows: use format graspnet)" if is_row else ""
        raise LoadError(
            f"{label}: {fmt} grasps must have shape (4, 4) or (N, 4, 4), got {shape}{hint}"
        )
    with as_load_error(label):
        return _poses_to_set(arr.astype(np.float64), fmt, None)


def _npz_to_set(path: Path, fmt: str, label: str) -> GraspSet:
    with open_npz(path, label) as get:
        keys = get.keys
        has = ", ".join(sorted(keys)) or "no arrays"
        widths = get("widths")
        if widths is not None:
            check_numeric(widths, label, "'widths'")
        if "poses" in keys:
            if fmt == "graspnet":
                raise LoadError(f"{label}: graspnet grasps are read from .npy rows, not .npz")
            poses = get("poses")
            assert poses is not None
            check_numeric(poses, label, "'poses'")
            if not (poses.ndim == 3 and poses.shape[1:] == (4, 4)) and poses.shape != (4, 4):
                raise LoadError(f"{label}: 'poses' must be (N, 4, 4), got {poses.shape}")
            with as_load_error(label):
                return _poses_to_set(poses.astype(np.float64), fmt, widths)
        if fmt != "internal":
            raise LoadError(
                f"{label}: a .npz in format {fmt!r} needs key 'poses' (has: {has}); "
                "rotations/translations archives are internal-format only"
            )
        missing = [k for k in ("rotations", "translations") if k not in keys]
        if missing:
            raise LoadError(f"{label}: missing key {missing[0]!r} (has: {has})")
        rot, tr = get("rotations"), get("translations")
        assert rot is not None and tr is not None
        check_numeric(rot, label, "'rotations'")
        check_numeric(tr, label, "'translations'")
        fields = {}
        for key in keys:
            if key.startswith(_FIELD_PREFIX) and len(key) > len(_FIELD_PREFIX):
                val = get(key)
                assert val is not None
                check_numeric(val, label, repr(key))
                fields[key[len(_FIELD_PREFIX) :]] = val
        if widths is None:
            widths = np.full(len(rot), DEFAULT_GRIPPER.max_width)
        with as_load_error(label):
            return GraspSet(rot, tr, widths, fields)


def load_grasps(path: PathLike, fmt: GraspFormat, *, name: str | None = None) -> GraspSet:
    """Read grasps stored in convention ``fmt``; returns them in the internal convention.

    Args:
        path: a ``.npy`` (4x4 poses or graspnet rows) or ``.npz`` (see the module docstring).
        fmt: ``"internal"``, ``"taskgrasp"``, ``"graspnet"`` or ``"acronym"``.
        name: how error messages name the file (default: ``path``).

    Raises:
        InputError: unknown ``fmt``.
        LoadError: wrong suffix, missing/empty/truncated/pickled file, wrong shape for ``fmt``,
            non-finite values, matrices that are not rotations -- naming the file.
    """
    _check_format(fmt)
    p = Path(path)
    label = label_of(p, name)
    if _check_suffix(p, label) == ".npz":
        return _npz_to_set(p, fmt, label)
    return _array_to_set(load_npy(p, label), fmt, label)


def grasps_to_format(grasps: GraspSet, fmt: GraspFormat) -> np.ndarray:
    """``grasps`` as a ``(N, 4, 4)`` stack in ``fmt`` (internal/taskgrasp/acronym) or
    ``(N, 17)`` graspnet rows (width from ``widths``; ``score``/``height``/``depth``/
    ``object_id`` from the fields of those names, graspnet defaults where absent)."""
    _check_format(fmt)
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if fmt == "graspnet":
        f = grasps.fields
        return graspnet_rows_join(
            grasps.rotations,
            grasps.translations,
            grasps.widths,
            score=f.get("score"),
            height=f.get("height"),
            depth=f.get("depth"),
            object_id=f.get("object_id"),
        )
    poses = grasps.poses()
    if fmt == "acronym":
        return internal_to_acronym(poses) if len(poses) else poses
    if fmt == "taskgrasp":
        return internal_to_taskgrasp(poses) if len(poses) else poses
    return poses


def save_grasps(path: PathLike, grasps: GraspSet, fmt: GraspFormat) -> None:
    """Write ``grasps`` in convention ``fmt``: ``.npy`` of :func:`grasps_to_format`, or (only
    for ``"internal"``) a ``.npz`` that keeps widths and fields. Atomic (temp, fsync, rename).

    Raises:
        InputError: unknown ``fmt``, an empty set, ``.npz`` asked for a non-internal format,
            or a missing folder.
        LoadError: an unsupported suffix.
    """
    _check_format(fmt)
    p = Path(path)
    suffix = _check_suffix(p, str(p))
    if not isinstance(grasps, GraspSet):
        raise InputError(f"grasps: expected a GraspSet, got {type(grasps).__name__}")
    if len(grasps) == 0:
        raise InputError(f"{p}: refusing to save an empty grasp set")
    if suffix == ".npz" and fmt != "internal":
        raise InputError(f"{p}: .npz grasp files are internal-format only; use .npy for {fmt}")
    with atomic_target(p) as tmp, open(tmp, "wb") as fh:
        if suffix == ".npy":
            np.save(fh, grasps_to_format(grasps, fmt), allow_pickle=False)
        else:
            arrays = {
                "rotations": np.asarray(grasps.rotations),
                "translations": np.asarray(grasps.translations),
                "widths": np.asarray(grasps.widths),
            }
            for key, val in grasps.fields.items():
                arrays[_FIELD_PREFIX + key] = np.asarray(val)
            np.savez(fh, **arrays)  # type: ignore[arg-type]
