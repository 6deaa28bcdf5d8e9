"""Grasp files in the four conventions of :mod:`grim.gripper`.

* ``"internal"``, ``"taskgrasp"``, ``"acronym"``: ``.npy`` of one ``(4, 4)`` pose or ``(N, 4, 4)``
  poses in that convention (they carry no width: :data:`DEFAULT_GRIPPER.max_width` is used);
* ``"graspnet"``: ``.npy`` of one ``(17,)`` row or ``(N, 17)`` rows ``[score, width, height,
  depth, R (9, row-major), t (3), object_id]``; ``score``, ``height``, ``depth`` and
  ``object_id`` are kept as :class:`GraspSet` fields of those names, so rows round-trip exactly;
* ``"internal"`` also reads/writes ``.npz`` with ``rotations`` ``(N, 3, 3)``, ``translations``
  ``(N, 3)``, optional ``widths`` ``(N,)`` and one ``field_<name>`` ``(N,)`` array per field.
  A ``.npz`` with ``poses`` ``(N, 4, 4)`` (+ optional ``widths``) is read in any 4x4 convention;
* ``"acronym"`` also reads the ACRONYM dataset's own ``.h5`` (:func:`load_acronym_h5`; needs
  h5py, the ``acronym`` extra): ``grasps/transforms`` ``(N, 4, 4)`` and, when present, the
  simulated success labels ``grasps/qualities/flex/object_in_gripper`` ``(N,)``, kept as the
  ``"success"`` field (1.0 / 0.0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    MAX_ARRAY_BYTES,
    MAX_POINTS,
    PathLike,
    as_load_error,
    check_exists,
    check_file_size,
    check_numeric,
    check_suffix,
    label_of,
    load_npy,
    open_npz,
)
from grim.types import GraspSet

GRASP_SUFFIXES: tuple[str, ...] = (".npy", ".npz")
"""Suffixes :func:`save_grasps` writes."""
H5_SUFFIXES: tuple[str, ...] = (".h5", ".hdf5")
"""ACRONYM's own grasp files, read by :func:`load_grasps` (format ``"acronym"``) only."""
ACRONYM_TRANSFORMS = "grasps/transforms"
ACRONYM_SUCCESS = "grasps/qualities/flex/object_in_gripper"
ACRONYM_SCALE = "object/scale"
GRASPNET_FIELDS: tuple[str, ...] = ("score", "height", "depth", "object_id")
"""Graspnet row columns kept as :class:`GraspSet` fields."""
_FIELD_PREFIX = "field_"


def _check_format(fmt: str) -> str:
    if fmt not in GRASP_FORMATS:
        raise InputError(f"grasp format {fmt!r} is not one of {', '.join(GRASP_FORMATS)}")
    return fmt


def _check_suffix(path: Path, label: str, *, reading: bool = False) -> str:
    allowed = GRASP_SUFFIXES + H5_SUFFIXES if reading else GRASP_SUFFIXES
    return check_suffix(path, label, allowed, "read grasps" if reading else "write grasps")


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
        path: a ``.npy`` (4x4 poses or graspnet rows), ``.npz``, or (``fmt="acronym"``) an
            ACRONYM ``.h5`` (see the module docstring).
        fmt: ``"internal"``, ``"taskgrasp"``, ``"graspnet"`` or ``"acronym"``.
        name: how error messages name the file (default: ``path``).

    Raises:
        InputError: unknown ``fmt``.
        LoadError: wrong suffix, missing/empty/truncated/pickled file, wrong shape for ``fmt``,
            non-finite values, matrices that are not rotations, a ``.h5`` in another format
            or without h5py -- naming the file.
    """
    _check_format(fmt)
    p = Path(path)
    label = label_of(p, name)
    suffix = _check_suffix(p, label, reading=True)
    if suffix in H5_SUFFIXES:
        if fmt != "acronym":
            raise LoadError(
                f"{label}: .h5 grasp files are read as ACRONYM files; use format acronym"
            )
        return load_acronym_h5(p, name=name).grasps
    if suffix == ".npz":
        return _npz_to_set(p, fmt, label)
    return _array_to_set(load_npy(p, label), fmt, label)


@dataclass(frozen=True, eq=False)
class AcronymGrasps:
    """What an ACRONYM ``.h5`` says about its object's grasps.

    Attributes:
        grasps: ``grasps/transforms`` converted to the internal convention
            (:func:`grim.gripper.acronym_to_internal`), in the object mesh's frame; widths
            :data:`DEFAULT_GRIPPER.max_width`; the field ``"success"`` (1.0 / 0.0) when the
            file has labels.
        success: ``(N,)`` bool, ``object_in_gripper == 1`` (the grasp held in simulation), or
            ``None`` when the file has no labels.
        object_scale: ``object/scale``, the factor the object's mesh file is scaled by to give
            the frame of the grasps (metres), or ``None`` when absent.
    """

    grasps: GraspSet
    success: np.ndarray | None
    object_scale: float | None


_H5_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, KeyError, TypeError)


def _h5_dataset(f: Any, key: str, label: str, *, required: bool) -> Any:
    """The dataset at ``key`` of an open h5py file, reached through hard links only (an external
    or soft link could make the file read another file), or ``None`` when absent and optional."""
    import h5py

    node: Any = f
    parts = key.split("/")
    for depth, part in enumerate(parts):
        link = node.get(part, getlink=True) if isinstance(node, h5py.Group) else None
        if link is None:
            if required:
                raise LoadError(f"{label}: not an ACRONYM grasp file (no dataset {key!r})")
            return None
        if not isinstance(link, h5py.HardLink):
            raise LoadError(
                f"{label}: {key!r} is a link to elsewhere; only plain datasets are read"
            )
        node = node[part]
        if depth < len(parts) - 1 and not isinstance(node, h5py.Group):
            raise LoadError(f"{label}: {'/'.join(parts[: depth + 1])!r} must be a group")
    if not isinstance(node, h5py.Dataset):
        raise LoadError(f"{label}: {key!r} must be a dataset, not a group")
    if node.is_virtual or node.external:
        raise LoadError(f"{label}: {key!r} keeps its data in other files; it is not read")
    if node.dtype.kind not in "iuf":
        raise LoadError(f"{label}: {key!r} has dtype {node.dtype} (expected numbers)")
    return node


def _h5_read(ds: Any, key: str, label: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Read ``ds`` after checking its declared shape against ``shape`` (``None``: any length up
    to :data:`MAX_POINTS`) and its declared size against :data:`MAX_ARRAY_BYTES` (HDF5 caps a
    chunk at 4 GiB, the same limit, so a chunk cannot allocate more either)."""
    got = tuple(int(d) for d in ds.shape)
    want = "(" + ", ".join("N" if d is None else str(d) for d in shape) + ")"
    if len(got) != len(shape) or any(
        w is not None and g != w for g, w in zip(got, shape, strict=True)
    ):
        raise LoadError(f"{label}: {key!r} must have shape {want}, got {got}")
    if any(w is None and g > MAX_POINTS for g, w in zip(got, shape, strict=True)):
        raise LoadError(
            f"{label}: {key!r} declares {max(got):,} rows, over the {MAX_POINTS:,} limit"
        )
    nbytes = int(np.prod(got, dtype=np.int64)) * ds.dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise LoadError(
            f"{label}: {key!r} declares {nbytes:,} bytes, over the {MAX_ARRAY_BYTES:,} byte limit"
        )
    try:
        arr = np.asarray(ds[()])
    except _H5_ERRORS as exc:
        raise LoadError(f"{label}: {key!r} is unreadable (truncated or corrupt)") from exc
    return check_numeric(arr, label, repr(key))


def load_acronym_h5(path: PathLike, *, name: str | None = None) -> AcronymGrasps:
    """Read an ACRONYM ``.h5``: its grasps in the internal convention, their simulated success
    labels and the object's mesh scale.

    Every size the file declares is checked before the data is read, and only plain datasets
    inside the file are followed (never an external link or external storage).

    Raises:
        LoadError: h5py is missing (install the ``acronym`` extra), the file is missing, not
            HDF5, or lacks ``grasps/transforms``; a dataset has the wrong shape or dtype, is too
            large, holds non-finite values or poses that are not rigid -- naming the file.
    """
    p = Path(path)
    label = label_of(p, name)
    try:
        import h5py
    except ImportError as exc:
        raise LoadError(
            f"{label}: reading ACRONYM .h5 grasps needs h5py: pip install 'grim-studio[acronym]'"
        ) from exc
    check_exists(p, label)
    check_file_size(p, label)
    try:
        f = h5py.File(p, "r")
    except _H5_ERRORS as exc:
        raise LoadError(f"{label}: not a readable HDF5 file") from exc
    with f:
        try:
            tds = _h5_dataset(f, ACRONYM_TRANSFORMS, label, required=True)
            poses = _h5_read(tds, ACRONYM_TRANSFORMS, label, (None, 4, 4)).astype(np.float64)
            n = len(poses)
            sds = _h5_dataset(f, ACRONYM_SUCCESS, label, required=False)
            labels = None if sds is None else _h5_read(sds, ACRONYM_SUCCESS, label, (n,))
            cds = _h5_dataset(f, ACRONYM_SCALE, label, required=False)
            scale = None if cds is None else float(_h5_read(cds, ACRONYM_SCALE, label, ()))
        except _H5_ERRORS as exc:
            raise LoadError(f"{label}: not a readable ACRONYM file (corrupt HDF5)") from exc
    if scale is not None and scale <= 0:
        raise LoadError(f"{label}: {ACRONYM_SCALE!r} must be positive, got {scale:g}")
    success = None if labels is None else labels == 1
    with as_load_error(label):
        grasps = _poses_to_set(poses, "acronym", None)
        if success is not None:
            grasps = grasps.with_fields(success=success.astype(np.float64))
    return AcronymGrasps(grasps=grasps, success=success, object_scale=scale)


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
