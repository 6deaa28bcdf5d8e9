"""Reading hand keypoints (21 x 3, metres) for :func:`grim.hand.hand_keypoints_to_grasp`.

Accepted files:

* ``.npy`` -- a float array ``(21, 3)`` or ``(1, 21, 3)`` (read with ``allow_pickle=False``);
* ``.json`` -- a list of 21 ``[x, y, z]`` lists, or of 21 ``{"x": .., "y": .., "z": ..}``
  objects (MediaPipe's world landmarks), optionally under a ``"keypoints"`` or
  ``"landmarks"`` key;
* ``.txt`` / ``.csv`` -- 21 rows of 3 numbers (whitespace or comma separated; ``#`` comments).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import LoadError
from grim.hand import N_KEYPOINTS

HAND_KEYPOINT_SUFFIXES: tuple[str, ...] = (".npy", ".json", ".txt", ".csv")


def _from_json(doc: Any, path: Path) -> np.ndarray:
    if isinstance(doc, dict):
        for key in ("keypoints", "landmarks"):
            if key in doc:
                doc = doc[key]
                break
        else:
            raise LoadError(f"{path}: a JSON object needs a 'keypoints' or 'landmarks' list")
    if not isinstance(doc, list):
        raise LoadError(f"{path}: expected a list of {N_KEYPOINTS} keypoints")
    rows = []
    for k, item in enumerate(doc):
        if isinstance(item, dict):
            try:
                item = [item["x"], item["y"], item["z"]]
            except KeyError as exc:
                raise LoadError(f"{path}: keypoint {k} lacks {exc.args[0]!r}") from exc
        rows.append(item)
    try:
        return np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LoadError(f"{path}: keypoints are not all numbers ({exc})") from exc


def load_hand_keypoints(path: str | Path) -> np.ndarray:
    """``(21, 3)`` float64 hand keypoints from ``path`` (see the module doc for formats).

    Raises :class:`LoadError` (naming the file) when it is missing, unreadable, of an unknown
    type or does not hold 21 finite 3-D points.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in HAND_KEYPOINT_SUFFIXES:
        raise LoadError(
            f"{p}: unknown hand keypoint file type {suffix!r}; use one of "
            + ", ".join(HAND_KEYPOINT_SUFFIXES)
        )
    if not p.is_file():
        raise LoadError(f"{p}: no such file")
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix == ".json":
            arr = _from_json(json.loads(p.read_text(encoding="utf-8")), p)
        else:
            arr = np.loadtxt(p, delimiter="," if suffix == ".csv" else None, ndmin=2)
    except LoadError:
        raise
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise LoadError(f"{p}: cannot read hand keypoints ({exc})") from exc
    if arr.dtype.kind not in "fiu":
        raise LoadError(f"{p}: expected numbers, got dtype={arr.dtype}")
    if arr.shape == (1, N_KEYPOINTS, 3):
        arr = arr[0]
    if arr.shape != (N_KEYPOINTS, 3):
        raise LoadError(f"{p}: expected {N_KEYPOINTS} keypoints x 3 (x, y, z), got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise LoadError(f"{p}: {int(np.count_nonzero(~np.isfinite(arr)))} non-finite values")
    return arr


__all__ = ["HAND_KEYPOINT_SUFFIXES", "load_hand_keypoints"]
