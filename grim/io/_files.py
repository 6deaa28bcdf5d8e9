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

MAX_FILE_BYTES = 4 * 1024**3
"""Largest input file read (4 GiB): a bigger one is refused before it is opened."""
MAX_ARRAY_BYTES = 4 * 1024**3
"""Largest array a ``.npy`` header (or all members of a ``.npz``, uncompressed) may declare;
checked before anything is allocated or decompressed, so a 300-byte file declaring 10^12 rows
or a zip bomb is a :class:`LoadError`, not a ``MemoryError``."""
MAX_POINTS = 5_000_000
"""Most points (rows) a cloud file may declare: five times a dense 1280x720 depth frame."""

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


def check_file_size(path: Path, label: str) -> int:
    """``path``'s size in bytes; :class:`LoadError` when over :data:`MAX_FILE_BYTES`."""
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise LoadError(f"{label}: {size:,} bytes is over the {MAX_FILE_BYTES:,} byte file limit")
    return size


def _declared_npy(fp: Any, label: str) -> tuple[tuple[int, ...], Any, int]:
    """``(shape, dtype, data bytes)`` from the header of the ``.npy`` at ``fp``'s position,
    refusing object dtypes and sizes over :data:`MAX_ARRAY_BYTES` (nothing is allocated)."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fp)
        if version == (1, 0):
            shape, _fortran, dtype = fmt.read_array_header_1_0(fp)
        else:
            shape, _fortran, dtype = fmt.read_array_header_2_0(fp)
    except READ_ERRORS as exc:
        raise LoadError(f"{label}: not a readable NumPy file (bad .npy header)") from exc
    if dtype.hasobject:
        raise LoadError(
            f"{label}: holds a pickled (object) array; pickles are never loaded "
            "(store plain numeric arrays)"
        )
    count = 1
    for dim in shape:
        count *= int(dim)
    nbytes = count * dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise LoadError(
            f"{label}: declares a {'x'.join(map(str, shape))} array of {nbytes:,} bytes, over "
            f"the {MAX_ARRAY_BYTES:,} byte limit"
        )
    return tuple(int(d) for d in shape), dtype, nbytes


def _explain_numpy_error(label: str, exc: BaseException) -> LoadError:
    text = str(exc)
    if "allow_pickle" in text or "pickled" in text.lower() or "Object arrays" in text:
        return LoadError(
            f"{label}: holds a pickled (object) array; pickles are never loaded "
            "(store plain numeric arrays)"
        )
    return LoadError(f"{label}: not a readable NumPy file, truncated or corrupt ({text})")


def load_npy(path: Path, label: str) -> np.ndarray:
    """``np.load`` of a ``.npy`` with ``allow_pickle=False``; every failure a :class:`LoadError`.

    The header's declared size is checked against :data:`MAX_ARRAY_BYTES` and the file's size
    before the array is allocated."""
    check_exists(path, label)
    size = check_file_size(path, label)
    with open(path, "rb") as fh:
        is_npy = fh.read(6) == np.lib.format.MAGIC_PREFIX
        fh.seek(0)
        # Not an .npy (a zip, a pickle): np.load below says what it is; it allocates nothing.
        _shape, _dtype, nbytes = _declared_npy(fh, label) if is_npy else ((), None, 0)
        have = size - fh.tell()
        if nbytes > have:
            raise LoadError(
                f"{label}: not a readable NumPy file, truncated (the header declares {nbytes:,} "
                f"data bytes, the file holds {have:,})"
            )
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
    and the list of keys is ``get.keys``.

    Before anything is decompressed, the members' declared uncompressed sizes (the zip's
    directory) and each member's ``.npy`` header are checked against :data:`MAX_ARRAY_BYTES`."""
    check_exists(path, label)
    check_file_size(path, label)
    check_npz_sizes(path, label)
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


def check_npz_sizes(path: Path, label: str) -> None:
    """Refuse a ``.npz`` whose members declare more than :data:`MAX_ARRAY_BYTES` in all, or
    whose ``.npy`` headers declare more data than the member holds (a zip bomb)."""
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_ARRAY_BYTES:
                raise LoadError(
                    f"{label}: its arrays declare {total:,} bytes uncompressed, over the "
                    f"{MAX_ARRAY_BYTES:,} byte limit"
                )
            for info in infos:
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as fh:  # reads only the header, not the whole member
                    _shape, _dtype, nbytes = _declared_npy(fh, f"{label}[{info.filename[:-4]!r}]")
                    if nbytes > info.file_size:
                        raise LoadError(
                            f"{label}[{info.filename[:-4]!r}]: the header declares {nbytes:,} "
                            f"bytes, the member holds {info.file_size:,}"
                        )
    except READ_ERRORS as exc:
        raise LoadError(f"{label}: not a readable .npz archive, truncated or corrupt") from exc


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
