"""Shared helpers of the I/O package: safe array reading, value checks, atomic writes."""

from __future__ import annotations

import contextlib
import os
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import InputError, LoadError

PathLike = str | os.PathLike[str]

# What reading a damaged .npy/.npz can raise (numpy, zipfile and zlib all have their own).
READ_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    zipfile.BadZipFile,
    zlib.error,
)


def label_of(path: PathLike, name: str | None) -> str:
    """How messages name a file: ``name`` when given (e.g. an upload's name), else the path."""
    return name if name else str(path)


def check_suffix(path: Path, label: str, allowed: tuple[str, ...], action: str) -> str:
    """``path``'s lower-case suffix, or a :class:`LoadError` saying it cannot ``action`` (e.g.
    "read point clouds") with it and which suffixes can."""
    suffix = path.suffix.lower()
    if suffix not in allowed:
        shown = repr(path.suffix) if path.suffix else "no suffix"
        raise LoadError(f"{label}: cannot {action} with {shown} (supported: {', '.join(allowed)})")
    return suffix


def check_exists(path: Path, label: str) -> None:
    if not path.exists():
        raise LoadError(f"{label}: no such file")
    if not path.is_file():
        raise LoadError(f"{label}: not a regular file")
    if path.stat().st_size == 0:
        raise LoadError(f"{label}: file is empty (0 bytes)")


def _explain_numpy_error(label: str, exc: BaseException) -> LoadError:
    text = str(exc)
    if "allow_pickle" in text or "pickled" in text.lower() or "Object arrays" in text:
        return LoadError(
            f"{label}: holds a pickled (object) array; pickles are never loaded "
            "(store plain numeric arrays)"
        )
    return LoadError(f"{label}: not a readable NumPy file, truncated or corrupt ({text})")


def load_npy(path: Path, label: str) -> np.ndarray:
    """``np.load`` of a ``.npy`` with ``allow_pickle=False``; every failure a :class:`LoadError`."""
    check_exists(path, label)
    try:
        arr = np.load(path, allow_pickle=False)
    except READ_ERRORS as exc:
        raise _explain_numpy_error(label, exc) from exc
    if not isinstance(arr, np.ndarray):
        with contextlib.suppress(Exception):
            arr.close()
        raise LoadError(f"{label}: is a .npz archive, not a .npy array (rename it to .npz)")
    return arr


@contextlib.contextmanager
def open_npz(path: Path, label: str) -> Iterator[Any]:
    """Open a ``.npz`` with ``allow_pickle=False``; yields ``get(key) -> array | None``
    and the list of keys is ``get.keys``."""
    check_exists(path, label)
    try:
        npz = np.load(path, allow_pickle=False)
    except READ_ERRORS as exc:
        raise _explain_numpy_error(label, exc) from exc
    if isinstance(npz, np.ndarray):
        raise LoadError(f"{label}: is a .npy array, not a .npz archive (rename it to .npy)")
    try:
        keys = list(npz.files)

        def get(key: str) -> np.ndarray | None:
            if key not in keys:
                return None
            try:
                return np.asarray(npz[key])
            except READ_ERRORS as exc:
                err = _explain_numpy_error(f"{label}[{key!r}]", exc)
                raise err from exc

        get.keys = keys  # type: ignore[attr-defined]
        yield get
    finally:
        npz.close()


def check_numeric(arr: np.ndarray, label: str, what: str) -> np.ndarray:
    """Refuse non-numeric dtypes and non-finite values; returns ``arr`` unchanged."""
    if arr.dtype == object:
        raise LoadError(f"{label}: {what} is an object array (only numeric arrays are read)")
    if arr.dtype.kind not in "iuf":
        raise LoadError(
            f"{label}: {what} has dtype {arr.dtype} (expected integer or floating-point numbers)"
        )
    if arr.size == 0:
        raise LoadError(f"{label}: {what} is empty (shape {tuple(arr.shape)})")
    if arr.dtype.kind == "f":
        n_nan = int(np.count_nonzero(np.isnan(arr)))
        n_inf = int(np.count_nonzero(np.isinf(arr)))
        if n_nan or n_inf:
            parts = [
                f"{n} {kind} value{'s' if n != 1 else ''}"
                for n, kind in ((n_nan, "NaN"), (n_inf, "infinite"))
                if n
            ]
            raise LoadError(f"{label}: {what} contains {' and '.join(parts)}")
    return arr


@contextlib.contextmanager
def as_load_error(label: str) -> Iterator[None]:
    """Turn an :class:`InputError` raised while building records into a :class:`LoadError`
    that names the file."""
    try:
        yield
    except InputError as exc:
        raise LoadError(f"{label}: {exc}") from exc
