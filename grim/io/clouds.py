"""Point-cloud files: ``.ply`` / ``.pcd`` (open3d), ``.npy`` and ``.npz`` (NumPy, never pickled).

``.npy``: an ``(N, 3)`` xyz or ``(N, 6)`` xyz + rgb array (rgb in 0-255 or 0-1).

``.npz``: ``points`` (or ``xyz``) ``(N, 3)`` (or ``(N, 6)`` with rgb when there is no colour key),
optional ``colors`` (or ``rgb``) ``(N, 3)``, ``normals`` ``(N, 3)``, ``features`` ``(N, D)`` with
``feature_model`` (a 0-d string array naming the model) and ``feature_filled`` ``(N,)`` bool.
:func:`save_cloud` writes this layout, so ``.npz`` keeps everything a :class:`FeatureCloud` holds.
"""

from __future__ import annotations

import io
import struct
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from grim._atomic import atomic_target
from grim.errors import InputError, LoadError
from grim.io._files import (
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
from grim.types import FeatureCloud

CLOUD_SUFFIXES: tuple[str, ...] = (".ply", ".pcd", ".npy", ".npz")
"""File suffixes :func:`load_cloud` reads."""
SAVE_SUFFIXES: tuple[str, ...] = (".npz", ".ply")
"""File suffixes :func:`save_cloud` writes."""


def _suffix(path: Path, label: str, allowed: tuple[str, ...], verb: str) -> str:
    return check_suffix(path, label, allowed, f"{verb} point clouds")


def _points_colors(arr: np.ndarray, label: str, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    check_numeric(arr, label, what)
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise LoadError(
            f"{label}: {what} has shape {tuple(arr.shape)}; expected (N, 3) xyz or (N, 6) xyz+rgb"
        )
    if arr.shape[1] == 6:
        return arr[:, :3], arr[:, 3:]
    return arr, None


def _colors(cols: np.ndarray, label: str, n: int) -> np.ndarray:
    check_numeric(cols, label, "rgb")
    if cols.shape != (n, 3):
        raise LoadError(f"{label}: colours have shape {tuple(cols.shape)}; expected ({n}, 3)")
    lo, hi = float(cols.min()), float(cols.max())
    if lo < 0 or hi > 255:
        raise LoadError(f"{label}: colours must lie in 0-255 (or 0-1), got {lo:g} to {hi:g}")
    if cols.dtype.kind in "iu":
        return cols.astype(np.uint8)
    if hi <= 1.0:
        cols = cols * 255.0
    return np.round(cols).astype(np.uint8)


def cloud_from_array(arr: np.ndarray, label: str) -> FeatureCloud:
    """A cloud from an ``(N, 3)`` / ``(N, 6)`` array read from the file ``label``."""
    pts, cols = _points_colors(arr, label, "array")
    colors = None if cols is None else _colors(cols, label, len(pts))
    with as_load_error(label):
        return FeatureCloud(points=pts, colors=colors)


def _load_npz_cloud(path: Path, label: str) -> FeatureCloud:
    with open_npz(path, label) as get:
        keys = get.keys
        pts_key = next((k for k in ("points", "xyz") if k in keys), None)
        if pts_key is None:
            has = ", ".join(sorted(keys)) if keys else "no arrays"
            raise LoadError(f"{label}: missing key 'points' (has: {has})")
        raw = get(pts_key)
        assert raw is not None
        pts, cols = _points_colors(raw, label, f"'{pts_key}'")
        n = len(pts)
        col_key = next((k for k in ("colors", "rgb") if k in keys), None)
        if col_key is not None:
            if cols is not None:
                raise LoadError(
                    f"{label}: '{pts_key}' has rgb columns and '{col_key}' is given too"
                )
            cols = get(col_key)
        colors = None if cols is None else _colors(cols, f"{label}[{col_key or pts_key!r}]", n)
        normals = get("normals")
        if normals is not None:
            check_numeric(normals, label, "'normals'")
        features = get("features")
        feature_model = None
        filled = get("feature_filled")
        if features is not None:
            check_numeric(features, label, "'features'")
            fm = get("feature_model")
            if fm is None:
                raise LoadError(
                    f"{label}: has 'features' but no 'feature_model' (the id of the model that "
                    "made them, a 0-d string array)"
                )
            if fm.dtype.kind not in "US" or fm.size != 1:
                raise LoadError(
                    f"{label}: 'feature_model' must be one string, got dtype {fm.dtype} "
                    f"shape {tuple(fm.shape)}"
                )
            feature_model = str(fm.reshape(()).item())
            if isinstance(fm.reshape(()).item(), bytes):
                feature_model = fm.reshape(()).item().decode("utf-8", "replace")
        elif filled is not None:
            raise LoadError(f"{label}: has 'feature_filled' but no 'features'")
        if filled is not None and filled.dtype != bool:
            raise LoadError(f"{label}: 'feature_filled' must be a bool array, got {filled.dtype}")
    with as_load_error(label):
        return FeatureCloud(
            points=pts,
            colors=colors,
            normals=normals,
            features=features,
            feature_model=feature_model,
            feature_filled=filled,
        )


_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip


def _numbers(lines: list[tuple[int, bytes]], n_values: int, label: str, what: str) -> None:
    """Every line holds ``n_values`` finite numbers, or a :class:`LoadError` naming the first
    line that does not (open3d would store zeros for it). Never quotes the file's text."""

    def first_bad() -> int:
        for no, ln in lines:
            words = ln.split()
            try:
                if len(words) != n_values or not all(np.isfinite([float(w) for w in words])):
                    return no
            except ValueError:
                return no
        return lines[0][0]

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            text = b"\n".join(ln for _no, ln in lines)
            arr = np.loadtxt(io.BytesIO(text), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        raise LoadError(f"{label}: {what} at line {first_bad()} is not {n_values} numbers") from exc
    if arr.shape[1] != n_values:
        raise LoadError(f"{label}: {what} at line {first_bad()} is not {n_values} numbers")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = lines[int(np.argmin(finite))][0]
        raise LoadError(f"{label}: {what} at line {bad} holds a NaN or infinite value")


def _text_lines(body: bytes, first_line: int) -> list[tuple[int, bytes]]:
    """The non-blank lines of ``body`` with their line numbers in the file."""
    return [(no, ln) for no, ln in enumerate(body.split(b"\n"), first_line) if ln.strip()]


def _check_ply(data: bytes, label: str) -> None:
    cut = data.find(b"end_header")
    eol = data.find(b"\n", cut + 1) if cut >= 0 else -1
    if eol < 0:
        return  # no header or no data: open3d reads no points and that is reported
    header = data[: eol + 1].decode("ascii", "replace").splitlines()
    body = data[eol + 1 :]
    fmt = ""
    # (name, count, fixed bytes per record, value lines for ascii, has a list property)
    elements: list[list[Any]] = []
    for line in header:
        w = line.split()
        if w[:1] == ["format"] and len(w) >= 2:
            fmt = w[1]
        elif w[:1] == ["element"]:
            if len(w) != 3 or not w[2].isdigit():
                raise LoadError(f"{label}: bad PLY header (an element without a count)")
            elements.append([w[1], int(w[2]), 0, 0, False])
        elif w[:1] == ["property"] and elements:
            el = elements[-1]
            if len(w) >= 5 and w[1] == "list":
                if w[2] not in _PLY_SIZES or w[3] not in _PLY_SIZES:
                    raise LoadError(f"{label}: bad PLY header (unknown list type)")
                el[2] += _PLY_SIZES[w[2]]  # an empty list: just its length
                el[4] = True
            elif len(w) >= 3 and w[1] in _PLY_SIZES:
                el[2] += _PLY_SIZES[w[1]]
                el[3] += 1
            else:
                raise LoadError(f"{label}: bad PLY header (unknown property type)")
    n_vertex = next((el[1] for el in elements if el[0] == "vertex"), 0)
    if fmt == "ascii":
        lines = _text_lines(body, len(header) + 1)
        need = sum(el[1] for el in elements)
        if len(lines) < need:
            raise LoadError(
                f"{label}: truncated: the header declares {need:,} element lines, the file "
                f"holds {len(lines):,}"
            )
    else:
        need = sum(el[1] * el[2] for el in elements)
        if len(body) < need:
            raise LoadError(
                f"{label}: truncated: the header declares {n_vertex:,} vertices "
                f"({need:,} bytes at least), the file holds {len(body):,} bytes after it"
            )
    if n_vertex > MAX_POINTS:
        raise LoadError(f"{label}: {n_vertex:,} vertices is over the {MAX_POINTS:,} point limit")
    if fmt == "ascii":
        first = 0
        for name, count, _rec, n_values, has_list in elements:
            if name == "vertex" and not has_list and count:
                _numbers(lines[first : first + count], n_values, label, "vertex")
            first += count


def _check_pcd(data: bytes, label: str) -> None:
    cut = data.find(b"\nDATA")
    eol = data.find(b"\n", cut + 1) if cut >= 0 else -1
    if eol < 0:
        return
    header = data[: eol + 1].decode("ascii", "replace").splitlines()
    body = data[eol + 1 :]
    fields: dict[str, list[str]] = {}
    for line in header:
        w = line.split()
        if w and not w[0].startswith("#"):
            fields[w[0].upper()] = w[1:]
    try:
        count = int(fields["POINTS"][0])
        width, height = int(fields.get("WIDTH", ["0"])[0]), int(fields.get("HEIGHT", ["1"])[0])
        sizes = [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    except (KeyError, IndexError, ValueError) as exc:
        raise LoadError(f"{label}: bad PCD header (POINTS, WIDTH, HEIGHT, SIZE or COUNT)") from exc
    if min(count, width, height, *sizes, *counts) < 0:
        raise LoadError(f"{label}: bad PCD header (a negative size)")
    kind = fields.get("DATA", [""])[0].lower()
    rec = sum(a * b for a, b in zip(sizes, counts, strict=False))
    declared = max(count, width * height)
    if kind == "ascii":
        lines = _text_lines(body, len(header) + 1)
        if len(lines) < count:
            raise LoadError(
                f"{label}: truncated: the header declares {count:,} point lines, the file "
                f"holds {len(lines):,}"
            )
    elif kind == "binary":
        if len(body) < declared * rec:
            raise LoadError(
                f"{label}: truncated: the header declares {declared:,} points "
                f"({declared * rec:,} bytes), the file holds {len(body):,} bytes after it"
            )
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise LoadError(f"{label}: truncated: no compressed data after the header")
        packed, unpacked = struct.unpack("<II", body[:8])
        if packed > len(body) - 8 or unpacked != declared * rec:
            raise LoadError(
                f"{label}: the compressed data's sizes do not match the header's {declared:,} "
                "points"
            )
    if declared > MAX_POINTS:
        raise LoadError(f"{label}: {declared:,} points is over the {MAX_POINTS:,} point limit")
    if kind == "ascii" and count:
        _numbers(lines[:count], sum(counts), label, "point")


def _check_declared(path: Path, label: str, suffix: str) -> None:
    """Check what a PLY/PCD header declares against the file before open3d reads it: open3d
    allocates the declared count (10^8 vertices from a 6 KB file), pads a short file with zeros
    and stores zero for a token it cannot parse. ASCII bodies are parsed here, every line."""
    check_file_size(path, label)
    data = path.read_bytes()
    if suffix == ".ply":
        _check_ply(data, label)
    else:
        _check_pcd(data, label)


def _load_o3d_cloud(path: Path, label: str) -> FeatureCloud:
    check_exists(path, label)
    _check_declared(path, label, path.suffix.lower())
    import open3d as o3d  # slow to import: only when a .ply/.pcd is read

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(path, remove_nan_points=False)
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise LoadError(
            f"{label}: no points could be read (the file is empty, truncated, or not a point "
            "cloud open3d can parse)"
        )
    check_numeric(pts, label, "points")
    colors = None
    if pcd.has_colors():
        c = np.asarray(pcd.colors)
        check_numeric(c, label, "colours")
        colors = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)
    normals = None
    if pcd.has_normals():
        normals = np.asarray(pcd.normals)
        check_numeric(normals, label, "normals")
    with as_load_error(label):
        return FeatureCloud(points=pts, colors=colors, normals=normals)


def load_cloud(path: PathLike, *, name: str | None = None) -> FeatureCloud:
    """Read a point cloud from ``.ply``, ``.pcd``, ``.npy`` or ``.npz``.

    Args:
        path: the file.
        name: how error messages name the file (default: ``path``); an upload's own name.

    Raises:
        LoadError: unknown suffix, missing/empty/truncated file, a pickled or non-numeric array,
            wrong shape, NaN/inf values, colours out of range -- the message names the file.
    """
    p = Path(path)
    label = label_of(p, name)
    suffix = _suffix(p, label, CLOUD_SUFFIXES, "read")
    if suffix == ".npy":
        return cloud_from_array(load_npy(p, label), label)
    if suffix == ".npz":
        return _load_npz_cloud(p, label)
    return _load_o3d_cloud(p, label)


def load_cloud_bytes(data: bytes, filename: str) -> FeatureCloud:
    """Read a point cloud from the bytes of an uploaded file; ``filename``'s suffix picks the
    format and messages name it. Same checks as :func:`load_cloud`; nothing is unpickled."""
    label = Path(str(filename)).name or "upload"
    suffix = _suffix(Path(label), label, CLOUD_SUFFIXES, "read")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise InputError(f"{label}: upload data must be bytes, got {type(data).__name__}")
    if len(data) == 0:
        raise LoadError(f"{label}: file is empty (0 bytes)")
    with tempfile.TemporaryDirectory(prefix="grim-upload-") as tmp:
        target = Path(tmp) / f"upload{suffix}"
        target.write_bytes(bytes(data))
        return load_cloud(target, name=label)


def save_cloud(path: PathLike, cloud: FeatureCloud) -> None:
    """Write ``cloud`` to ``.npz`` (everything it holds) or ``.ply`` (points, colours, normals).

    The write is atomic: a temporary file next to ``path`` is written, fsynced and renamed, so
    ``path`` is either the old file or the complete new one.

    Raises:
        InputError: ``cloud`` is not a :class:`FeatureCloud`, the folder is missing, or a
            ``.ply`` is asked for a cloud with per-point features (PLY cannot hold them).
        LoadError: an unsupported suffix.
    """
    if not isinstance(cloud, FeatureCloud):
        raise InputError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    p = Path(path)
    suffix = _suffix(p, str(p), SAVE_SUFFIXES, "write")
    if suffix == ".ply" and cloud.features is not None:
        raise InputError(
            f"{p}: PLY cannot hold per-point features ({cloud.feature_model}); save as .npz"
        )
    with atomic_target(p) as tmp:
        if suffix == ".npz":
            arrays: dict[str, np.ndarray] = {"points": np.asarray(cloud.points)}
            if cloud.colors is not None:
                arrays["colors"] = np.asarray(cloud.colors)
            if cloud.normals is not None:
                arrays["normals"] = np.asarray(cloud.normals)
            if cloud.features is not None:
                arrays["features"] = np.asarray(cloud.features)
                arrays["feature_model"] = np.array(str(cloud.feature_model))
                if cloud.feature_filled is not None:
                    arrays["feature_filled"] = np.asarray(cloud.feature_filled)
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)  # type: ignore[arg-type]
        else:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(
                o3d.utility.Vector3dVector(cloud.points.astype(np.float64))
            )
            if cloud.colors is not None:
                pcd.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)
            if cloud.normals is not None:
                pcd.normals = o3d.utility.Vector3dVector(cloud.normals.astype(np.float64))
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                ok = o3d.io.write_point_cloud(tmp, pcd, write_ascii=False)
            if not ok:
                raise InputError(f"{p}: open3d could not write the PLY file")
