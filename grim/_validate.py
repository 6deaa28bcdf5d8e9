"""Input checks used at the public boundary (convert, then check shape/dtype/finiteness)."""

from __future__ import annotations

from typing import Any

import numpy as np

from grim.errors import InputError


def as_array(
    value: Any,
    name: str,
    *,
    shape: tuple[int | None, ...] | None = None,
    dtype: Any = np.float64,
    finite: bool = True,
    min_rows: int = 0,
) -> np.ndarray:
    """Convert ``value`` to an array of ``dtype`` and check its shape and values.

    ``shape`` uses ``None`` for a free dimension, e.g. ``(None, 3)``. Raises :class:`InputError`
    naming ``name`` and what was wrong.
    """
    try:
        arr = np.asarray(value)
    except Exception as exc:  # pragma: no cover - numpy raises many types
        raise InputError(f"{name}: cannot be converted to an array ({exc})") from exc
    if arr.dtype == object:
        raise InputError(f"{name}: object arrays are not accepted (got dtype=object)")
    if dtype is not None:
        if np.issubdtype(np.dtype(dtype), np.number) and not (
            np.issubdtype(arr.dtype, np.number) or arr.dtype == bool
        ):
            raise InputError(f"{name}: expected numbers, got dtype={arr.dtype}")
        arr = arr.astype(dtype, copy=False)
    if shape is not None:
        if arr.ndim != len(shape) or any(
            s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)
        ):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    if min_rows and (arr.ndim == 0 or arr.shape[0] < min_rows):
        got = 0 if arr.ndim == 0 else arr.shape[0]
        raise InputError(f"{name}: needs at least {min_rows} rows, got {got}")
    if finite and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise InputError(f"{name}: contains {bad} non-finite values (NaN or inf)")
    return arr


def readonly(arr: np.ndarray) -> np.ndarray:
    """Return a private read-only copy of ``arr`` (records never alias caller buffers)."""
    if not arr.flags.writeable:
        return arr
    out = np.array(arr, copy=True)
    out.flags.writeable = False
    return out
